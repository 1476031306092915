"""Three hundred vehicles on two MAVLink networks: the flight forms a grid and lands.

Two in-process stand-ins (PX4, fast boot), one per network, each on its own shared
port and with the same system ids 1..150, flown by one bridge on simulated time. What
is asserted is what the operator sees: the summary (every vehicle named ``net:sysid``,
formed, landed, no failsafe) and the flight log.

This test used to run both sides as processes of their own in real time. Its point is
the flight's behaviour at scale, not whether this machine keeps up with 300 vehicles:
on a loaded machine the bridge fell behind and the flight ended in a failsafe. Speed is
the benchmarks' (``benchmarks/bench_tick.py``, ``bench_bridge.py``); the processes and
the CLIs are flown by ``tests/test_fly_cli.py`` and ``tests/test_sitl_networks.py``.
"""

from __future__ import annotations

import asyncio
import json

import pytest

from swarmctl.fly.flight import Flight, Outcome
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn

pytestmark = pytest.mark.integration

PER_NETWORK = 150
SPEEDUP = 2.0
#: Each network's vehicles on a grid 5 m apart, 13 columns (ceil √150), network west's
#: block 65 m north of east's (as ``python -m swarmctl_sitl --networks 2`` stands them).
SPOTS = [(65.0 * j + 5.0 * (k // 13), 5.0 * (k % 13)) for j in range(2) for k in range(PER_NETWORK)]


def launch_centroid() -> list[float]:
    """The 300 vehicles' centroid (north, east m about the stand-in's home)."""
    return [sum(p[0] for p in SPOTS) / len(SPOTS), sum(p[1] for p in SPOTS) / len(SPOTS)]


def mission() -> dict:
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
        "start": {"positions": [list(p) for p in SPOTS]},
        "vehicles": {
            "networks": [
                {"name": "east", "count": PER_NETWORK, "autopilot": "px4"},
                {"name": "west", "count": PER_NETWORK, "autopilot": "px4"},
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
        "sitl": {
            "autopilot": "px4",
            "boot": "fast",
            "ready_after": 0.5,
            "speedup": SPEEDUP,
            "dynamics": "plant",
        },
    }


def test_two_networks_of_150_form_a_grid_and_land(tmp_path) -> None:
    m = parse_mission(mission())

    async def main():
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        return await flight.run(), flight

    result, flight = asyncio.run(main())
    assert result.outcome is Outcome.DONE, result.error
    summary = result.summary()
    assert summary["outcome"] == "done" and summary["landed"], summary
    assert summary["formed_at"] is not None
    # Every vehicle is named by its network; both networks reuse ids 1..150.
    names = sorted(v["sysid"] for v in summary["vehicles"])
    expected = sorted(f"{net}:{k}" for net in ("east", "west") for k in range(1, 151))
    assert names == expected
    assert all(v["landed"] and v["where"] == "on the ground" for v in summary["vehicles"])
    # Both stand-ins' vehicles are down and disarmed: what the vehicles say, not the bridge.
    assert len(flight.sitls) == 2
    for sitl in flight.sitls:
        assert len(sitl.vehicles) == PER_NETWORK
        assert not sitl.fleet.armed.any() and not sitl.fleet.in_air.any()
    records = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    failsafes = [
        r
        for r in records
        if r.get("type") == "event"
        and r.get("kind") in ("separation", "geofence", "stale", "vehicle-lost")
    ]
    assert failsafes == []
    header = next(r for r in records if r.get("type") == "header")
    assert [net["name"] for net in header["networks"]] == ["east", "west"]
    assert [len(net["vehicles"]) for net in header["networks"]] == [150, 150]
    ticks = [r for r in records if r.get("type") == "tick"]
    assert {"form", "trajectory"} <= {r["phase"] for r in ticks}
    print(f"300 vehicles on 2 networks: done, formed at {summary['formed_at']:.1f} s")
