"""Vehicles that differ (issue 20), flown end to end on the in-process stand-in: what a
swarm of non-clones exposed in the bridge, each flown with the stand-in option that
reproduces it (``sitl.power_on``, ``home_altitudes``, ``px4_takeoff_race``, the
``arm_refused`` fault)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_fly import DONE, events, fly, kinds, mission

pytestmark = pytest.mark.integration


def _ticks(path: Path) -> list[dict]:
    return [
        rec
        for rec in (json.loads(line) for line in path.read_text().splitlines())
        if rec["type"] == "tick"
    ]


def test_a_change_of_reference_vehicle_never_leaps_mission_time(tmp_path) -> None:
    """PX4 ×4 powered on 20 s apart (vehicle 1 last), vehicle 1's link cut 20 s into
    formation control: the clock's reference passes to vehicle 2, booted 20 s earlier.
    Mission time must neither leap nor change pace, and the three fly on."""
    m = mission(
        leader={"start": [0, 0], "waypoints": [[90, 0]], "speed": 2.0},
        obstacles=[],
        vehicles={"connect_timeout": 30.0, "ready_timeout": 30.0},
        failsafe={"link_timeout": 2.0, "on_link_loss": "continue"},
        sitl={
            "speedup": 5.0,
            "power_on": [60, 40, 20, 0],
            "faults": {"cut": {"vehicle": 1, "at": 20.0, "for": 100.0}},
        },
    )
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == DONE, kinds(result)
    assert [e.sysid for e in events(result, "vehicle-lost")] == [1]
    assert not truth["armed"][1:].any() and not truth["in_air"][1:].any()
    ticks = _ticks(tmp_path / "flight.jsonl")
    t = np.array([r["t"] for r in ticks])
    dt = np.diff(t)
    median = float(np.median(dt))
    assert dt.max() <= 2 * median, f"mission time step {dt.max():.3f} s, median {median:.3f}"
    # Nor does it change pace: over every ten ticks, mission seconds per wall second
    # (the ticks' wall stamps) stay the stand-in's speedup. Today's clock read ~10 for
    # the 4 s its window held both vehicles' samples, and the leader leapt ahead.
    wall = np.array([r["wall"] for r in ticks])
    pace = (t[10:] - t[:-10]) / (wall[10:] - wall[:-10])
    assert pace.min() >= 4.0 and pace.max() <= 6.0, (pace.min(), pace.max())
    lost_at = events(result, "vehicle-lost")[0].t
    errors = [
        e
        for r in ticks
        if r["t"] > lost_at and r["phase"] == "trajectory"
        for e in r["errors"][1:]
        if e is not None
    ]
    assert len(errors) > 3 * 10 * 5  # three vehicles, at least 5 s of route after the loss
    p95 = float(np.percentile(errors, 95))
    assert p95 <= 1.0, f"trajectory p95 after the loss {p95:.2f} m"
