"""Measure the stand-in's boot as the real-firmware recordings were measured.

``python -m swarmctl_sitl.measure_boot [--speedup 20]`` starts one vehicle of each flavour
(realistic boot), acts as the recordings' ground station (SET_MESSAGE_INTERVAL on the
first HEARTBEAT; every 2 s until armed: ArduCopter GUIDED then arm, PX4 arm in Hold) and
prints, in the vehicle's time_boot_ms seconds, when each readiness sign first appeared.
The table in docs/sitl.md ("Boot and arming") comes from this.
"""

from __future__ import annotations

import argparse
import asyncio
import socket

from pymavlink.dialects.v20 import ardupilotmega as apm

from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

M = apm
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
INTERVALS = [(33, 50_000), (32, 50_000), (1, 1_000_000), (245, 1_000_000)]
INTERVALS += [(242, 2_000_000), (24, 500_000), (30, 100_000), (193, 1_000_000)]


def _config(autopilot: str, speedup: float, port: int) -> SitlConfig:
    """One vehicle of ``autopilot`` that sends to ``port`` on either flavour's link."""
    return SitlConfig(
        count=1,
        autopilot=autopilot,
        speedup=speedup,
        api_port=port,
        api_bind=0,
        gcs_port=0,
        ardupilot_port=port,
    )


def _receive(sock: socket.socket, parser: M.MAVLink) -> list[tuple[M.MAVLink_message, tuple]]:
    """Every message waiting on ``sock`` with the address it came from."""
    batch = []
    while True:
        try:
            batch.append(sock.recvfrom(65536))
        except BlockingIOError:
            break
    return [(m, addr) for data, addr in batch for m in parser.parse_buffer(data) or []]


def _note(seen: dict[str, float | None], m: M.MAVLink_message, now: float) -> None:
    """Record the first time (s) each readiness sign shows in ``m``."""
    kind = m.get_type()
    if kind == "GPS_RAW_INT" and m.fix_type >= 3:
        seen["GPS fix"] = seen["GPS fix"] or m.time_usec / 1e6
    elif kind == "HOME_POSITION":
        seen["home"] = seen["home"] or now
    elif kind == "SYS_STATUS" and m.onboard_control_sensors_health & PREARM:
        seen["pre-arm bit"] = seen["pre-arm bit"] or now
    elif kind == "EKF_STATUS_REPORT" and m.flags & 16:
        seen["EKF pos horiz abs"] = seen["EKF pos horiz abs"] or now
    elif kind == "COMMAND_ACK" and m.command == 400:
        if m.result == 0:
            seen["armed"] = now
        elif seen["first arm refused"] is None:
            seen["first arm refused"] = now


def _try_to_arm(sitl: Sitl, sock: socket.socket, mav: M.MAVLink, vehicle: tuple) -> None:
    """As the recordings' ground station: switch to the external-control mode first
    where the firmware arms in it (ArduCopter's GUIDED; PX4 refuses OFFBOARD on the
    ground and arms in Hold), then arm."""
    ap = sitl.autopilot
    if ap.external_mode_arm_refusal is None and sitl.vehicles[0].mode != ap.external_mode:
        custom = ap.custom_mode(ap.external_mode)
        cmd = M.MAVLink_command_long_message(1, 1, 176, 0, 1, custom, 0, 0, 0, 0, 0)
        sock.sendto(cmd.pack(mav), vehicle)
    cmd = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    sock.sendto(cmd.pack(mav), vehicle)


async def measure(autopilot: str, speedup: float) -> dict[str, float | None]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    cfg = _config(autopilot, speedup, sock.getsockname()[1])
    mav = M.MAVLink(None, 255, 190)
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    seen: dict[str, float | None] = dict.fromkeys(
        ["first arm refused", "GPS fix", "home", "pre-arm bit", "EKF pos horiz abs", "armed"]
    )
    async with Sitl(cfg) as sitl:
        vehicle = None
        next_try = 0.0
        while sitl.sim_time < 60 and seen["armed"] is None:
            msgs = _receive(sock, parser)
            if not msgs:
                await asyncio.sleep(0.001)
            for m, addr in msgs:
                if vehicle is None and m.get_type() == "HEARTBEAT":
                    vehicle = addr
                    for msg_id, us in INTERVALS:
                        cmd = M.MAVLink_command_long_message(
                            1, 1, 511, 0, msg_id, us, 0, 0, 0, 0, 0
                        )
                        sock.sendto(cmd.pack(mav), vehicle)
                _note(seen, m, sitl.sim_time)
            if vehicle is not None and sitl.sim_time >= next_try:
                next_try = sitl.sim_time + 2.0
                _try_to_arm(sitl, sock, mav, vehicle)
    sock.close()
    return seen


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m swarmctl_sitl.measure_boot")
    p.add_argument("--speedup", type=float, default=5.0, help="ArduCopter's (PX4 runs at 1)")
    a = p.parse_args()
    for autopilot, speedup in (("ardupilot", a.speedup), ("px4", 1.0)):
        seen = asyncio.run(measure(autopilot, speedup))
        row = ", ".join(f"{k} {'-' if v is None else f'{v:.1f}'}" for k, v in seen.items())
        print(f"{autopilot}: {row}")


if __name__ == "__main__":
    main()
