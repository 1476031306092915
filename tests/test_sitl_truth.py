"""The stand-in's PX4 against PX4 SIH's ground truth (px4-sih-formation).

The recorded velocity commands of the four vehicles, replayed through the stand-in's
physics (``Fleet.step``, the PX4 flavour's calibrated response), must give the recorded
TRUE speed over command and the recorded disagreement between the reported and the true
velocity; ArduCopter's reported velocity agrees with its positions, PX4's does not.
Figures: ``python benchmarks/fit_px4_truth.py measure|check`` (docs/sitl.md).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from swarmctl_sitl.fleet import ARDUCOPTER, PX4_SIH, Dynamics, Fleet
from swarmctl_sitl.modes import Mode

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location(
    "fit_px4_truth", ROOT / "benchmarks" / "fit_px4_truth.py"
)
fit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fit)


@pytest.fixture(scope="module")
def recorded():
    return fit.load()


@pytest.mark.parametrize("seed", [0, 1])
def test_replayed_commands_give_the_recorded_true_speed_and_disagreement(recorded, seed):
    rec = fit.pooled(recorded)
    sim = fit.pooled(fit.replay(recorded, seed=seed))
    # the recording itself: the truth slower than the report
    assert 0.74 <= rec["true_ratio"] <= 0.80
    assert rec["rep_ratio"] - rec["true_ratio"] > 0.05
    assert abs(sim["true_ratio"] - rec["true_ratio"]) <= 0.05
    assert abs(sim["rep_ratio"] - rec["rep_ratio"]) <= 0.05
    # reported minus true velocity: the same size (p50 and p95 within 30 %)
    assert sim["dis_p50"] == pytest.approx(rec["dis_p50"], rel=0.3)
    assert sim["dis_p95"] == pytest.approx(rec["dis_p95"], rel=0.3)


def test_reported_position_follows_the_truth_and_its_velocity_does_not():
    """The stand-in's steps: fleet.pos (the truth the spy reads) integrates fleet.vel, the
    reported velocity disagrees with the position's derivative as PX4's recording does."""
    t, p, v = fit.replay_steps()
    rec = fit.track_disagreement(*fit.track("px4"))
    sim = fit.track_disagreement(t, p, v)
    assert rec[1] > 0.4
    assert 0.3 <= sim[1] <= 0.8


def test_ardupilot_reports_what_it_flies():
    _, p95 = fit.track_disagreement(*fit.track("ardupilot"))
    assert p95 < 0.15  # recorded: its velocity agrees with its positions
    fleet = Fleet(1, Dynamics(F=[0, 0], G=np.eye(2), response=ARDUCOPTER))
    fleet.pos[:] = [0, 0, -10]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.GUIDED)
    for _ in range(300):
        fleet.step(np.array([[2.0, 0.0, 0.0]]), 0.02)
        assert np.array_equal(fleet.reported_vel, fleet.vel)


def test_px4_truth_is_true_state():
    fleet = Fleet(1, Dynamics(F=[0, 0], G=np.eye(2), response=PX4_SIH))
    fleet.pos[:] = [0, 0, -10]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.OFFBOARD)
    x0 = fleet.pos.copy()
    moved = np.zeros(3)
    for _ in range(500):
        fleet.step(np.array([[2.0, 0.0, 0.0]]), 0.02)
        moved += fleet.vel[0] * 0.02
    assert np.allclose(fleet.pos[0] - x0[0], moved)
    assert not np.allclose(fleet.reported_vel, fleet.vel)
