"""Ground-station forwarding in a real flight: a pymavlink ground station and MAVProxy
(headless, the independent outside client) see the four vehicles of a signed
bundled-SITL flight through the bridge, a parameter read reaches only the vehicle it
addresses, and a mode change from the ground station is a takeover.

(MAVProxy used to meet the stand-in directly in a test of its own; it now meets it
through the bridge here, which covers that and more in one flight.)"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from test_fly import BASE, events, fly, mission, wait_phase
from udp_ports import free_udp_base

# MAVProxy keeps the wall's clock, but it only listens and logs (nothing it does steers
# the flight, and nothing asserted of it depends on how fast the flight runs for it):
# the flight runs on simulated time, so a slow or busy machine slows it down instead of
# leaping its clock (issue 21; on the wall's clock a loaded machine once lost the
# takeover here). MAVProxy is waited for before the flight (``mavproxy_listening``),
# not raced.
pytestmark = [pytest.mark.integration, pytest.mark.simulated_time]

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
HAVE_MAVPROXY = Path(MAVPROXY).exists()
if not HAVE_MAVPROXY and os.environ.get("CI"):
    raise RuntimeError("CI installs the mavproxy extra; mavproxy.py is missing")


class GroundStation:
    """A pymavlink ground station listening where ``udpout:`` forwards to: QGroundControl's
    identity (255:190), unsigned, as a local QGroundControl is."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.parser = M.MAVLink(None, 0, 0)
        self.parser.robust_parsing = True
        self.mav = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
        self.bridge: tuple[str, int] | None = None
        self.seen: dict[str, set[int]] = {}
        self.messages: list[M.MAVLink_message] = []

    def poll(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            self.bridge = addr
            for m in self.parser.parse_buffer(data) or []:
                self.seen.setdefault(m.get_type(), set()).add(m.get_srcSystem())
                self.messages.append(m)

    def send(self, msg: M.MAVLink_message) -> None:
        self.sock.sendto(msg.pack(self.mav), self.bridge)

    async def until(self, what, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while not what():
            assert time.monotonic() < end, f"timed out; saw {self.seen}"
            self.poll()
            await asyncio.sleep(0.01)


def mavproxy_listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Block until MAVProxy listens on ``udpin:127.0.0.1:port``: send it a heartbeat
    (as system 250) and wait for its own heartbeat back. MAVProxy answers the address it
    heard last, so the bridge's forwarder takes over once it sends."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    probe.settimeout(0.5)
    mav = M.MAVLink(None, 250, 1)
    parser = M.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    end = time.monotonic() + timeout
    try:
        while True:
            assert proc.poll() is None, f"MAVProxy exited: {proc.communicate()[0][-2000:]}"
            assert time.monotonic() < end, f"MAVProxy not listening within {timeout:g} s"
            beat = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            probe.sendto(beat.pack(mav), ("127.0.0.1", port))
            try:
                data = probe.recv(65536)
            except TimeoutError:
                continue
            if any(m.get_type() == "HEARTBEAT" for m in parser.parse_buffer(data) or []):
                return
    finally:
        probe.close()


def test_ground_stations_see_every_vehicle_and_route_by_target(tmp_path, monkeypatch) -> None:
    key = bytes(range(32))
    monkeypatch.setenv("SWARMCTL_TEST_KEY", key.hex())
    p_gcs, p_mavproxy = free_udp_base(2), free_udp_base(1)
    gcs = GroundStation(p_gcs)
    mavproxy = None
    if HAVE_MAVPROXY:  # started first: it takes a few seconds to import
        mavproxy = subprocess.Popen(
            [
                sys.executable,
                MAVPROXY,
                f"--master=udpin:127.0.0.1:{p_mavproxy}",
                "--non-interactive",
                "--daemon",
                f"--state-basedir={tmp_path}",
            ],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        mavproxy_listening(p_mavproxy, mavproxy)
    m = mission(
        vehicles={**BASE["vehicles"], "signing": {"key_env": "SWARMCTL_TEST_KEY"}},
        sitl={"speedup": 5.0},
        gcs={
            "endpoints": [f"udpout:127.0.0.1:{p_gcs}", f"udpout:127.0.0.1:{p_mavproxy}"],
            "allow_unsigned": True,  # the ground station has no key: re-signed for the swarm
        },
    )
    answers: list[M.MAVLink_message] = []

    async def ground_station(flight) -> None:
        every = {1, 2, 3, 4}
        await gcs.until(
            lambda: (
                gcs.seen.get("HEARTBEAT", set()) >= every
                and gcs.seen.get("GLOBAL_POSITION_INT", set()) >= every
            )
        )
        # QGroundControl's heartbeat, then a parameter read addressed to vehicle 2 only.
        gcs.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        gcs.messages.clear()
        gcs.send(M.MAVLink_param_request_read_message(2, 1, b"MAV_SYS_ID", -1))
        await gcs.until(lambda: any(x.get_type() == "PARAM_VALUE" for x in gcs.messages))
        await asyncio.sleep(0.5)  # any other vehicle's answer would be here by now
        gcs.poll()
        answers.extend(x for x in gcs.messages if x.get_type() == "PARAM_VALUE")
        # The pilot at the ground station switches vehicle 1 to HOLD (PX4 AUTO.LOITER):
        # at the back of the square, so the rest fly the route on (a pilot's vehicle
        # ahead pins the leader: docs/fly.md, "Known limit: a pilot's vehicle ahead").
        await wait_phase(flight, "trajectory")
        gcs.send(
            M.MAVLink_command_long_message(
                1,
                1,
                M.MAV_CMD_DO_SET_MODE,
                0,
                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                4,
                3,
                0,
                0,
                0,
                0,
            )
        )
        while True:  # keep reading: the test's socket buffer must not fill
            gcs.poll()
            await asyncio.sleep(0.05)

    try:
        result, flight, _truth = fly(m, tmp_path, ground_station, plug=True)
    finally:
        out = ""
        if mavproxy is not None:
            mavproxy.send_signal(signal.SIGTERM)
            try:
                out, _ = mavproxy.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                mavproxy.kill()
                out, _ = mavproxy.communicate()
    # Vehicle 2 answered, and only vehicle 2: the signed SITL took the re-signed request.
    assert answers and {a.get_srcSystem() for a in answers} == {2}, answers
    assert answers[0].param_id == "MAV_SYS_ID" and answers[0].param_value != 0
    # What a ground station shows besides what the bridge reads was asked for and came.
    for kind in ("ATTITUDE", "GPS_RAW_INT", "VFR_HUD", "SYS_STATUS"):
        assert gcs.seen.get(kind, set()) >= {1, 2, 3, 4}, (kind, gcs.seen)
    # The mode change from the ground station is a takeover of vehicle 1, and the rest
    # flew the route.
    (ev,) = events(result, "takeover")
    assert ev.sysid == 1, ev
    assert flight.supervisor.states[0] == "taken-over"
    assert result.outcome.value == "done", [e.kind for e in result.events]
    counters = flight.status.interfaces["gcs"]
    assert counters["to_gcs"] > 0 and counters["routed"] >= 3, counters
    assert counters["refused_unsigned"] == 0 and counters["looped"] == 0, counters
    # The signed SITL refused nothing the bridge forwarded.
    assert flight.sitl.counters()["rejected_signature"] == 0
    if mavproxy is not None:
        for sysid in (1, 2, 3, 4):
            assert f"Detected vehicle {sysid}:1" in out, out
        # It logged what it got to a .tlog that pymavlink reads back: every vehicle.
        from pymavlink import mavutil

        tlogs = list(tmp_path.rglob("mav.tlog"))
        assert tlogs, out
        log = mavutil.mavlink_connection(str(tlogs[0]))
        heard = set()
        while (x := log.recv_match(type="HEARTBEAT")) is not None:
            heard.add(x.get_srcSystem())
        assert {1, 2, 3, 4} <= heard
