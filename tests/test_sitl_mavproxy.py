"""MAVProxy, headless, as an independent ground station: it must see every vehicle."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from udp_ports import free_udp_base

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")

if not Path(MAVPROXY).exists():
    if os.environ.get("CI"):
        raise RuntimeError("CI installs the mavproxy extra; mavproxy.py is missing")
    pytest.skip("MAVProxy is not installed (pip install -e '.[mavproxy]')", allow_module_level=True)


def test_mavproxy_detects_every_vehicle_on_a_shared_link(tmp_path: Path) -> None:
    port = free_udp_base(1)
    mavproxy = subprocess.Popen(
        [
            sys.executable,
            MAVPROXY,
            f"--master=udpin:127.0.0.1:{port}",
            "--non-interactive",
            "--daemon",
            f"--state-basedir={tmp_path}",
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sitl = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarmctl_sitl",
            "--count",
            "3",
            "--layout",
            "shared",
            "--shared-port",
            str(port),
            "--speedup",
            "2",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        time.sleep(8)
    finally:
        sitl.send_signal(signal.SIGTERM)
        sitl.communicate(timeout=20)
        mavproxy.send_signal(signal.SIGTERM)
        try:
            out, _ = mavproxy.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            mavproxy.kill()
            out, _ = mavproxy.communicate()
    for sysid in (1, 2, 3):
        assert f"Detected vehicle {sysid}:1" in out, out
    # It logged the traffic to a .tlog that pymavlink can read back.
    from pymavlink import mavutil

    tlogs = list(tmp_path.rglob("*.tlog"))
    assert tlogs, out
    log = mavutil.mavlink_connection(str(tlogs[0]))
    seen = set()
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        seen.add(m.get_srcSystem())
    assert {1, 2, 3} <= seen
