"""Three hundred vehicles on two MAVLink networks: ``swarmctl fly`` forms a grid and lands.

Both sides are real processes on 127.0.0.1, as an operator runs them: the stand-in
(``python -m swarmctl_sitl --networks 2 --count 150``, PX4, fast boot, each network on
its own shared port, the same system ids 1..150 in both) and the bridge
(``python -m swarmctl fly --no-sitl --json``), each on a core of its own. What is
asserted is what the operator sees: the summary (every vehicle named ``net:sysid``,
formed, landed, no failsafe) and the flight log.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from udp_ports import free_udp_base

# Real time: an outside client or a process of its own keeps the wall's clock.
pytestmark = [pytest.mark.integration, pytest.mark.realtime]

ROOT = Path(__file__).resolve().parent.parent
PER_NETWORK = 150
SPEEDUP = 2.0


def launch_centroid() -> list[float]:
    """Where the stand-in stands the 300 (north, east m about network east's vehicle 1,
    the flight's origin): each network on a grid 5 m apart, 13 columns (ceil √150),
    network west's block 65 m north of east's (docs/sitl.md, "Networks")."""
    spots = [
        (65.0 * j + 5.0 * (k // 13), 5.0 * (k % 13)) for j in range(2) for k in range(PER_NETWORK)
    ]
    return [sum(p[0] for p in spots) / len(spots), sum(p[1] for p in spots) / len(spots)]


def mission(port: int) -> dict:
    centre = launch_centroid()
    return {
        "name": "fly-300",
        "units": "si",
        "formation": {"shape": "grid", "rows": 12, "cols": 25, "spacing": 5.0},
        "method": "mapf-assigned",
        "limits": {"s_max": 3.0},
        "tolerance": 1.0,
        "plant": {"F": [0.0, 0.0], "G": [[1.0, 0.0], [0.0, 1.0]]},
        # The grid (25 north × 12 east, as the launch blocks) forms about the vehicles'
        # centroid, then moves 2 m north and holds.
        "leader": {
            "start": centre,
            "waypoints": [[centre[0] + 2.0, centre[1]]],
            "speed": 1.0,
        },
        "vehicles": {
            "networks": [
                {"name": "east", "links": [f"udpin:127.0.0.1:{port}"], "count": PER_NETWORK},
                {"name": "west", "links": [f"udpin:127.0.0.1:{port + 1}"], "count": PER_NETWORK},
            ],
            "connect_timeout": 60,
            "ready_timeout": 90,
        },
        "flight": {
            "altitude": 5.0,
            "rate": 10,
            "telemetry_rate": 10,
            "takeoff_timeout": 60,
            "max_time": 60.0,
            "hold_at_end": 1.0,
            "end": "land",
        },
        "failsafe": {"min_separation": 1.0, "link_timeout": 5.0, "min_battery": 0},
        "log": {"tlog": False, "plots": False},
    }


def test_two_networks_of_150_form_a_grid_and_land(tmp_path) -> None:
    port = free_udp_base(2)
    path = tmp_path / "fly-300.yaml"
    path.write_text(yaml.safe_dump(mission(port)))
    sitl_argv = [
        sys.executable, "-m", "swarmctl_sitl", "--networks", "2",
        "--count", str(PER_NETWORK), "--autopilot", "px4", "--layout", "shared",
        "--shared-port", str(port), "--boot", "fast", "--ready-after", "0.5",
        "--spacing", "5", "--speedup", f"{SPEEDUP:g}", "--F", "0,0", "--G", "1",
        "--gcs-port", "0", "--coalesce",
    ]  # fmt: skip
    out = tmp_path / "out"
    sitl = subprocess.Popen(sitl_argv, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert sitl.stdout.readline().startswith("SITL:")
        t0 = time.monotonic()
        fly = subprocess.run(
            [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--no-sitl"]
            + ["--json", "--no-plots", "--out", str(out)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=240,
        )
        wall = time.monotonic() - t0
    finally:
        sitl.terminate()
        sitl.wait(10)
    lines = [json.loads(x) for x in fly.stdout.splitlines() if x.startswith("{")]
    summary = next((x for x in lines if x.get("kind") == "summary"), None)
    assert summary is not None, fly.stdout[-2000:] + fly.stderr[-2000:]
    assert fly.returncode == 0, summary
    assert summary["outcome"] == "done" and summary["landed"], summary
    assert summary["formed_at"] is not None
    # Every vehicle is named by its network; both networks reuse ids 1..150.
    names = sorted(v["sysid"] for v in summary["vehicles"])
    expected = sorted(f"{net}:{k}" for net in ("east", "west") for k in range(1, 151))
    assert names == expected
    assert all(v["landed"] and v["where"] == "on the ground" for v in summary["vehicles"])
    failsafes = [
        e for e in lines if e.get("kind") in ("separation", "geofence", "stale", "vehicle-lost")
    ]
    assert failsafes == []
    records = [json.loads(x) for x in (out / "flight.jsonl").read_text().splitlines()]
    header = next(r for r in records if r.get("type") == "header")
    assert [net["name"] for net in header["networks"]] == ["east", "west"]
    assert [len(net["vehicles"]) for net in header["networks"]] == [150, 150]
    ticks = [r for r in records if r.get("type") == "tick"]
    assert {"form", "trajectory"} <= {r["phase"] for r in ticks}
    print(f"300 vehicles on 2 networks: done in {wall:.1f} s wall, formed at "
          f"{summary['formed_at']:.1f} s")  # fmt: skip
