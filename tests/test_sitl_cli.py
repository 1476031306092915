"""``swarmctl sitl`` and ``python -m swarmctl_sitl`` as a user starts them: a real process on real UDP."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink
from udp_ports import free_udp_base

# Real time: an outside client or a process of its own keeps the wall's clock.
pytestmark = [pytest.mark.integration, pytest.mark.realtime]

ROOT = Path(__file__).resolve().parent.parent


#: After the expected vehicles are heard, how long (wall s) to go on listening for any
#: other: at speedup 4 that is 6 s of vehicle time, six heartbeats of a vehicle that
#: should not be there.
GRACE = 1.5


def _heartbeats(
    sock: socket.socket, expect: set[int], timeout: float = 8.0
) -> dict[int, mavlink.MAVLink_message]:
    """The HEARTBEATs heard until every ``expect``ed vehicle was, and :data:`GRACE` more
    (or ``timeout``): latest per system id."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    seen: dict[int, mavlink.MAVLink_message] = {}
    end = time.monotonic() + timeout
    sock.settimeout(0.2)
    while time.monotonic() < end:
        if expect <= set(seen):
            end = min(end, time.monotonic() + GRACE)
            expect = set()  # (the grace starts once)
        try:
            data, _ = sock.recvfrom(4096)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                seen[m.get_srcSystem()] = m
    return seen


def _run(args: list[str], shared_port: int, expect: set[int]) -> tuple[dict, str, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", shared_port))
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            seen = _heartbeats(sock, expect)
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=20)
    return seen, out + err, proc.returncode


def test_swarmctl_sitl_shared_link_px4() -> None:
    port = free_udp_base(1)
    seen, out, rc = _run(
        [
            "-m",
            "swarmctl",
            "sitl",
            "--count",
            "3",
            "--layout",
            "shared",
            "--shared-port",
            str(port),
            "--speedup",
            "4",
        ],
        port,
        {1, 2, 3},
    )
    assert rc == 0, out
    assert sorted(seen) == [1, 2, 3], out
    assert all(m.autopilot == mavlink.MAV_AUTOPILOT_PX4 for m in seen.values())
    assert "SITL: 3 px4 vehicles" in out and "stopping" in out


def test_python_m_sitl_ardupilot_ports() -> None:
    port = free_udp_base(1)
    # ArduPilot convention: vehicle i sends to base + 10 i; vehicle 1 (i = 0) hits our port.
    seen, out, rc = _run(
        [
            "-m",
            "swarmctl_sitl",
            "--count",
            "2",
            "--autopilot",
            "ardupilot",
            "--ardupilot-port",
            str(port),
            "--sysid-base",
            "7",
            "--speedup",
            "4",
        ],
        port,
        {7},
    )
    assert rc == 0, out
    assert list(seen) == [7], out
    hb = seen[7]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert f"-> 127.0.0.1:{port + 10}" in out  # the second vehicle's port


def test_fault_schedule_file_silences_a_vehicle(tmp_path: Path) -> None:
    port = free_udp_base(1)
    schedule = tmp_path / "faults.yaml"
    schedule.write_text("- {t: 0.0, vehicle: 0, failure: silent}\n")
    seen, out, rc = _run(
        [
            "-m",
            "swarmctl_sitl",
            "--count",
            "2",
            "--layout",
            "shared",
            "--shared-port",
            str(port),
            "--speedup",
            "4",
            "--faults",
            str(schedule),
            "--coalesce",
        ],
        port,
        {2},
    )
    assert rc == 0, out
    assert list(seen) == [2], out  # vehicle 1 (index 0) is silent from the start
