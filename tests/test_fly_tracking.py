"""Formation precision on the calibrated stand-in (issue 11): a px4-4-like route with two
corners at 1.5 m/s, on each flavour's fitted velocity response, holds every slot to
p95 ≤ 0.5 m in the trajectory phase (it was 1.3–1.5 m with the paper's law), the
bridge's logged error; the route's flown time within 15 % of nominal (issue 23)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_fly import DONE, fly, mission

pytestmark = pytest.mark.integration


def _route(autopilot: str, tracking: bool = True):
    return mission(
        formation={"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0, "spacing_y": None},
        limits={"s_max": 2.0, "leader_speed_cap": 1.5},
        tolerance=1.0,
        leader={"start": [0, 0], "waypoints": [[20, 0], [20, 20], [0, 20]], "speed": 1.5},
        obstacles=[],
        start={"positions": [[-10, -6], [-10, -1], [-10, 4], [-10, 9]]},
        geofence={"polygon": [[-30, -30], [-30, 45], [45, 45], [45, -30]], "max_altitude": 40},
        flight={"layer_step": 3.0},  # as px4-4: layers 3 m apart, separation 2.5 m
        failsafe={"min_separation": 2.5},
        tracking={"enabled": tracking},
        sitl={"autopilot": autopilot, "dynamics": "calibrated"},
    )


def _trajectory_errors(log: Path) -> np.ndarray:
    errors = []
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        if rec["type"] == "tick" and rec["phase"] == "trajectory":
            errors += [e for e in rec["errors"] if e is not None]
    return np.array(errors)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_slots_are_held_within_half_a_metre_on_the_calibrated_response(autopilot, tmp_path):
    m = _route(autopilot)
    result, _, _ = fly(m, tmp_path)
    assert result.outcome == DONE and result.landed
    errors = _trajectory_errors(result.out_dir / "flight.jsonl")
    assert len(errors) > 4 * m.flight.rate * 40  # four vehicles, ~45 s of route
    p95 = float(np.percentile(errors, 95))
    assert p95 <= 0.5, f"{autopilot}: trajectory p95 {p95:.2f} m"
    assert errors.max() <= 1.0
    summary = result.summary()
    if "tracking" in summary:  # the summary reports the same figures
        assert summary["tracking"]["trajectory"]["p95"] == pytest.approx(p95, abs=0.01)
        # formation feedback (issue 23): the route waits for the vehicles, within 15 %
        route = summary["tracking"]["route"]
        assert 1.0 <= route["ratio"] <= 1.15, route
    assert not [e for e in result.events if e.kind in ("separation", "geofence")]
