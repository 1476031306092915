"""The controllers as the live bridge calls them: one swarm, unbatched, tick by tick.

The simulator always passes a batch; the bridge passes ``(n, d)`` positions and gets the
phase as a scalar. Above 64 agents this is also the neighbour-list path.
"""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control import formations as fm
from swarmctl.control.methods import ControlConfig, make_controller
from swarmctl.control.metrics import formation_status, min_separation


def _fly(method: str, formation: fm.Formation, x0: np.ndarray, steps: int, dt: float = 0.05):
    """Integrate ẋ = v (the vehicle's velocity loop realises the command) unbatched."""
    ctrl = make_controller(method, formation, ControlConfig())
    leader = np.zeros(formation.dim)
    still = np.zeros(formation.dim)
    x = x0.copy()
    closest = np.inf
    for k in range(steps):
        v = ctrl.velocity(x, leader, still, k * dt)
        assert v.shape == x.shape
        assert np.all(np.linalg.norm(v, axis=1) <= ControlConfig().s_max + 1e-12)
        x = x + v * dt
        closest = min(closest, float(min_separation(x)))
    return ctrl, x, closest


def test_unbatched_mapf_forms_the_paper_square() -> None:
    start = np.array([[-2.3, 2.2], [2.2, 2.4], [2.3, -2.2], [9.0, 7.0]])
    square = fm.rectangle(2, 2, 4.0)
    ctrl, x, closest = _fly("mapf", square, start, steps=4000)
    assert ctrl.phase.shape == () and int(ctrl.phase) == 2
    errors, reached = formation_status(x, square.slots(np.zeros(2)), 0.059)
    assert bool(reached), errors
    assert closest > 0.5


@pytest.mark.parametrize("rows", [10])
def test_unbatched_mapf_assigned_forms_a_100_agent_grid(rows: int) -> None:
    """100 agents: the k-d tree neighbour lists and the Hungarian assignment."""
    grid = fm.rectangle(rows, rows, 4.0)
    rng = np.random.default_rng(8)
    lam = grid.covering_radius
    # Scattered around the formation, at least 1 apart.
    pts: list[np.ndarray] = []
    while len(pts) < grid.n:
        p = rng.uniform(-1.5 * lam, 1.5 * lam, 2)
        if all(np.linalg.norm(p - q) >= 1.0 for q in pts):
            pts.append(p)
    start = np.array(pts)
    ctrl, x, closest = _fly("mapf-assigned", grid, start, steps=16000)
    assert int(ctrl.phase) == 2
    errors, reached = formation_status(x, grid.slots(np.zeros(2)), 0.059)
    assert bool(reached), np.sort(errors)[-5:]
    assert sorted(ctrl.assigned.tolist()) == list(range(grid.n))
    assert closest > 0.1 * grid.min_spacing
