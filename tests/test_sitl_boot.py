"""The stand-in boots and arms like the recorded firmware (docs/sitl.md, "Boot and arming").

Against /work/shared/real-firmware: ArduCopter refuses to arm with "Arm: ..." reasons
until its EKF has a position (~41 s simulated; ~23 s in STABILIZE), PX4 SIH for ~2.5 s,
and PX4 streams its onboard set unasked until told otherwise.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import run_sitl
from udp_ports import free_udp_base

from swarmctl_sitl import telemetry as tm

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
M = mavlink
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM


class _Gcs:
    """A blocking pymavlink ground station on one UDP port (what a script would do)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = M.MAVLink(None, 255, 190)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.vehicle: tuple[str, int] | None = None
        self.texts: list[str] = []

    def poll(self, seconds: float) -> list[M.MAVLink_message]:
        out: list[M.MAVLink_message] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.vehicle = addr
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                out.append(m)
        return out

    def send(self, msg: M.MAVLink_message) -> None:
        assert self.vehicle is not None
        self.sock.sendto(msg.pack(self.mav), self.vehicle)

    def command(self, cmd: int, *p: float) -> int | None:
        """COMMAND_LONG; the ACK's result (None: no ACK within 0.3 s)."""
        params = [*p] + [0.0] * (7 - len(p))
        self.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *params))
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            for m in self.poll(0.05):
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return None

    def close(self) -> None:
        self.sock.close()


def test_arducopter_cli_refuses_then_arms_in_guided() -> None:
    """Required by issue 10: refused (result 4, an "Arm:" text) early, armed within 6 s wall."""
    port = free_udp_base(1)
    gcs = _Gcs(port)
    cmd = [sys.executable, "-m", "swarmctl", "sitl", "--count", "1", "--autopilot", "ardupilot"]
    cmd += ["--speedup", "10", "--ardupilot-port", str(port)]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        end = time.monotonic() + 15
        while gcs.vehicle is None and time.monotonic() < end:
            gcs.poll(0.1)
        assert gcs.vehicle is not None, "no HEARTBEAT from the stand-in"
        t0 = time.monotonic()
        gcs.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED
        first = gcs.command(ARM, 1)
        assert time.monotonic() - t0 < 2.0
        assert first == M.MAV_RESULT_FAILED
        gcs.poll(0.1)
        assert any(t.startswith(("Arm:", "PreArm:")) for t in gcs.texts), gcs.texts
        result = first
        while result != M.MAV_RESULT_ACCEPTED and time.monotonic() - t0 < 6.0:
            gcs.poll(0.5)
            result = gcs.command(ARM, 1)
        assert result == M.MAV_RESULT_ACCEPTED, f"not armed within 6 s wall: {gcs.texts[-3:]}"
        assert "Arm: Need Position Estimate" in gcs.texts
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=20)
        gcs.close()


def _first_prearm(h, since: int, sysid: int) -> float:
    """Simulated time of the first SYS_STATUS with the pre-arm bit from ``sysid``.

    SYS_STATUS carries no time stamp: it is that of the last timed message before it.
    """
    last = 0.0
    for _, m in h.client.inbox[since:]:
        if m.get_srcSystem() != sysid:
            continue
        if hasattr(m, "time_boot_ms"):
            last = m.time_boot_ms / 1e3
        if m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & PREARM:
            return last
    raise AssertionError("no SYS_STATUS with the pre-arm bit")


def test_arducopter_prearm_bit_depends_on_mode() -> None:
    """STABILIZE: pre-arm bit and arming at ~23 s; GUIDED only with the EKF position, ~41 s."""

    async def main() -> None:
        async with run_sitl("ardupilot", count=2, speedup=20, boot="realistic") as h:
            k = h.mark()
            for sysid in (1, 2):
                for msg_id, us in ((1, 200_000), (24, 500_000), (30, 100_000)):
                    ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us, sysid=sysid)
                    assert ack.result == M.MAV_RESULT_ACCEPTED
            # GUIDED while disarmed is accepted from the start, as the recording shows.
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, 1, 4, sysid=2)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert h.vehicle(1).ap.custom_mode(h.vehicle(1).mode) == 0  # STABILIZE
            await h.until(lambda: h.t > 24.0, 40, "24 s")
            assert (await h.arm(sysid=1)).result == M.MAV_RESULT_ACCEPTED  # STABILIZE
            assert (await h.arm(sysid=2)).result == M.MAV_RESULT_FAILED  # GUIDED
            await h.until(lambda: h.t > 42.5, 40, "42.5 s")
            assert (await h.arm(sysid=2)).result == M.MAV_RESULT_ACCEPTED
            gps = h.received("GPS_RAW_INT", k, 1)
            texts = [m.text for m in h.received("STATUSTEXT", k, 2)]
            t_stab = _first_prearm(h, k, 1)
            t_guided = _first_prearm(h, k, 2)
        fix = next(m.time_usec / 1e6 for m in gps if m.fix_type >= 3)
        assert 9.0 <= fix <= 10.5, fix
        assert 22.5 <= t_stab <= 23.6, t_stab
        assert 41.0 <= t_guided <= 42.0, t_guided
        assert "Arm: Need Position Estimate" in texts
        assert "PreArm: Need Position Estimate" in texts  # the 30 s report

    asyncio.run(main())


def test_px4_armable_at_its_prearm_bit() -> None:
    """PX4 SIH refuses (TEMPORARILY_REJECTED) before ~2.5 s, arms from its pre-arm bit on."""

    async def main() -> None:
        async with run_sitl("px4", speedup=5, boot="realistic") as h:
            assert (await h.wait("HOME_POSITION", timeout=3)).latitude != 0  # from the start
            gps = await h.wait("GPS_RAW_INT", timeout=3)
            assert gps.fix_type >= 3 and gps.time_usec < 1e6
            early = await h.arm()
            assert early.result == M.MAV_RESULT_TEMPORARILY_REJECTED and h.t < 2.5
            bit = await h.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM, 5)
            t_bit = h.t
            assert bit is not None and 2.4 <= t_bit <= 3.6
            assert (await h.arm()).result == M.MAV_RESULT_ACCEPTED

    asyncio.run(main())


# Rates (Hz) measured in px4-sih-boot-and-steps.tlog, boot 6–20 s (docs/sitl.md).
PX4_RECORDED = {
    "HIGHRES_IMU": 49.3,
    "ATTITUDE_QUATERNION": 49.3,
    "ODOMETRY": 29.6,
    "GLOBAL_POSITION_INT": 19.8,
    "LOCAL_POSITION_NED": 19.7,
    "TIMESYNC": 9.86,
    "ATTITUDE": 9.86,
    "ALTITUDE": 9.86,
    "DISTANCE_SENSOR": 9.86,
    "ATTITUDE_TARGET": 9.86,
    "POSITION_TARGET_LOCAL_NED": 9.86,
    "SERVO_OUTPUT_RAW": 9.86,
    "VFR_HUD": 9.86,
    "GPS_RAW_INT": 2.0,
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ESTIMATOR_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "SCALED_PRESSURE": 1.0,
    "PING": 1.0,
    "MISSION_CURRENT": 1.0,
    "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5,
    "VIBRATION": 0.5,
}


def test_px4_unasked_streams_as_recorded_and_off_on_request() -> None:
    async def main() -> None:
        async with run_sitl("px4", speedup=5, boot="realistic") as h:
            await h.sleep(3.0)
            window = 10.0
            k = h.mark()
            await h.sleep(window)
            counts: dict[str, int] = {}
            for m in h.received(None, k, 1):
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
            for kind, hz in PX4_RECORDED.items():
                got = counts.get(kind, 0) / window
                assert abs(got - hz) <= 0.2 * hz + 0.1, f"{kind}: {got:.2f} Hz, recorded {hz}"
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, -1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert not await h.collect("HIGHRES_IMU", 1.0)
            assert await h.collect("ATTITUDE_QUATERNION", 1.0)  # the others stream on

    asyncio.run(main())


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_prearm_fail_fault_refuses_for_good(autopilot: str) -> None:
    """``prearm_fail``: arming refused with the reason, pre-arm bit clear, whatever the time."""

    async def main() -> None:
        async with run_sitl(autopilot, speedup=20, boot="fast", ready_after=0.5) as h:
            h.vehicle().faults.prearm_fail = "PreArm: Compass not calibrated"
            if autopilot == "ardupilot":
                await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 1, 500_000)
            await h.sleep(5.0)
            k = h.mark()
            ack = await h.arm()
            assert ack.result == h.vehicle().ap.refused
            await h.sleep(0.5)
            texts = [m.text for m in h.received("STATUSTEXT", k)]
            assert any(t.endswith("Compass not calibrated") for t in texts), texts
            assert not h.vehicle().armed
            st = await h.wait("SYS_STATUS", timeout=3)
            assert not st.onboard_control_sensors_health & PREARM
            h.vehicle().faults.prearm_fail = ""
            assert (await h.arm()).result == M.MAV_RESULT_ACCEPTED

    asyncio.run(main())


def test_prearm_fail_from_a_fault_schedule() -> None:
    from swarmctl_sitl.faults import Faults, apply_schedule

    class V:
        faults = Faults()

    v = V()
    apply_schedule([v], [{"t": 1, "vehicle": 0, "prearm_fail": "never ready"}])
    v.faults.advance(1.0)
    assert v.faults.prearm_fail == "never ready"
    with pytest.raises(ValueError):
        Faults().prearm_fail = True  # type: ignore[assignment]


def test_ekf_status_report_flags_over_time() -> None:
    """ArduCopter's EKF_STATUS_REPORT (ardupilotmega 193): 0x400, 0xa7, then 0x33f at ~41 s."""
    from swarmctl_sitl.boot import ArduCopterBoot

    b = ArduCopterBoot()
    assert b.ekf_flags(3.0) is None
    assert b.ekf_flags(5.0) == 0x400
    assert b.ekf_flags(20.0) == 0xA7
    assert b.ekf_flags(42.0) == 0x33F
    assert tm.EKF_STATUS_REPORT == 193
