"""End-to-end behaviour of the three methods in the offline simulator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarmctl.control import formations as fm
from swarmctl.control.leader import ConstantVelocity, LeaderParams, Waypoints
from swarmctl.control.methods import ControlConfig
from swarmctl.control.metrics import formation_reached, tracking_error
from swarmctl.control.obstacles import Ball
from swarmctl.control.setup import FormationSetup
from swarmctl.sim.engine import run
from swarmctl.sim.scenario import Plant, Scenario, StartBox
from swarmctl.sim.starts import random_starts

# Figure 7: three agents next to three slots, the fourth far away beyond the occupied
# slot (2, 2); the empty slot (-2, -2) is on the other side of the formation.
FIGURE7_START = np.array([[[-2.3, 2.2], [2.2, 2.4], [2.3, -2.2], [9.0, 7.0]]])


def test_fpf_stalls_where_both_mapf_methods_succeed(paper: Scenario) -> None:
    fpf = run(paper, FIGURE7_START, "fpf")
    assert not fpf.success[0]
    assert fpf.failure[0] == "shared slot"
    for method in ("mapf", "mapf-assigned"):
        out = run(paper, FIGURE7_START, method)
        assert out.success[0], (method, out.failure[0])
        assert np.all(out.final_errors[0] <= paper.tolerance)


def test_mapf_settles_at_the_paper_equilibrium_offset(paper: Scenario) -> None:
    """Paper notes, item 2 (docs/paper-notes.md#item-2): with the plain gradient each agent
    settles 0.0588 off its slot."""
    out = run(paper, FIGURE7_START, "mapf", settle=30.0)
    assert out.success[0]
    np.testing.assert_allclose(out.final_errors[0], 0.0588, atol=5e-4)


def test_mapf_assigned_holds_the_slots_exactly(paper: Scenario) -> None:
    """The truncated repulsion vanishes in the formation, so no equilibrium offset is left."""
    out = run(paper, FIGURE7_START, "mapf-assigned", settle=30.0)
    assert out.success[0]
    assert out.final_errors[0].max() < 1e-3


def test_monte_carlo_success_rates_on_the_paper_setup(paper: Scenario) -> None:
    starts = random_starts(paper.start_box, 100, 4, np.random.default_rng(2024))
    mapf = run(paper, starts, "mapf")
    assigned = run(paper, starts, "mapf-assigned")
    fpf = run(paper, starts, "fpf")
    assert mapf.success.mean() >= 0.97
    assert assigned.success.mean() >= 0.99
    # FPF (model) succeeds about when each quadrant starts with one agent (4!/4⁴ ≈ 9 %).
    assert fpf.success.mean() < 0.3
    # Converged runs really are in formation at the end, one agent per slot.
    slots = paper.formation.slots(np.zeros(2))
    ok = mapf.success
    assert formation_reached(mapf.final_positions[ok], slots, paper.tolerance).all()


def test_stall_rule_does_not_change_outcomes(paper: Scenario) -> None:
    starts = random_starts(paper.start_box, 40, 4, np.random.default_rng(5))
    short = dataclasses.replace(paper, horizon=250.0)
    early = run(short, starts, "fpf")
    full = run(short, starts, "fpf", stop_stalled=False)
    np.testing.assert_array_equal(early.success, full.success)
    assert (early.end_time < full.end_time).any(), "the stall rule never fired"


def _still(form: fm.Formation, horizon: float) -> Scenario:
    d = form.dim
    return Scenario(
        FormationSetup(
            formation=form,
            control=ControlConfig(),
            trajectory=ConstantVelocity(np.zeros(d), np.zeros(d)),
            leader=LeaderParams(),
        ),
        plant=Plant(np.array([2.0, 4.0, 1.0])[:d], 2 * np.eye(d)),
        horizon=horizon,
    )


@pytest.mark.parametrize(
    "name, formation",
    [
        ("4x4 grid", fm.rectangle(4, 4, 4.0)),
        ("16-ring", fm.ring(16, 8.0)),
        ("cube of 8", fm.cube(2, 4.0)),
    ],
)
def test_mapf_assigned_succeeds_where_mapf_fails(name: str, formation: fm.Formation) -> None:
    sc = _still(formation, horizon=700.0)
    d = formation.dim
    starts = random_starts(
        StartBox(-15 * np.ones(d), 15 * np.ones(d), 1.0), 6, formation.n, np.random.default_rng(3)
    )
    assigned = run(sc, starts, "mapf-assigned")
    assert assigned.success.all(), assigned.failure
    assert assigned.min_separation.min() > 0.1 * formation.min_spacing
    mapf = run(sc, starts, "mapf")
    assert mapf.success.mean() <= 0.2, mapf.failure


def _obstacle_scenario(k_c: float) -> Scenario:
    form = fm.rectangle(2, 2, 4.0)
    return Scenario(
        FormationSetup(
            formation=form,
            control=ControlConfig(),
            trajectory=Waypoints(np.array([[0.0, 0.0], [0.0, 30.0]]), speed=0.05),
            leader=LeaderParams(k_c=k_c, speed_cap=0.09),
            # Beside the path: the centre line is 3 from the ball's centre, 1.5 from its
            # surface, but the slots at x = 2 would fly through it.
            obstacles=[Ball(np.array([3.0, 15.0]), 1.5)],
        ),
        plant=Plant(np.array([2.0, 4.0]), 2 * np.eye(2)),
        horizon=1500.0,
    )


def _with_obstacles(sc: Scenario, obstacles: list[Ball], **sim) -> Scenario:
    return dataclasses.replace(sc, setup=dataclasses.replace(sc.setup, obstacles=obstacles), **sim)


@pytest.mark.parametrize("method", ["mapf", "mapf-assigned"])
def test_leader_passes_an_obstacle_beside_its_path(method: str) -> None:
    start = np.array([[[-6.0, -5.0], [5.0, -6.0], [6.0, 4.0], [-5.0, 6.0]]])
    out = run(_obstacle_scenario(k_c=1.0), start, method, record=True)
    h = out.history.arrays()
    assert out.success[0], out.failure[0]
    assert not out.obstacle_entry[0]
    # The leader went round: it left the straight path near the obstacle...
    near = np.abs(h["leader"][:, 1] - 15.0) < 1.0
    assert h["leader"][near, 0].min() < -0.5
    # ...and arrived at the end of its trajectory with the formation around it.
    np.testing.assert_allclose(h["leader"][-1], [0.0, 30.0], atol=0.1)
    assert (
        tracking_error(
            out.final_positions, _obstacle_scenario(1.0).formation.slots(np.array([0.0, 30.0]))
        )[0].max()
        <= 0.059 + 0.01
    )
    # Without the obstacle term the same flight goes through the obstacle (by t = 400:
    # the leader passes it at ~300; the rest of the route would only cost time).
    blind = run(dataclasses.replace(_obstacle_scenario(k_c=1e-9), horizon=400.0), start, method)
    assert blind.obstacle_entry[0]


def test_leader_deadlock_on_an_obstacle_across_the_path() -> None:
    sc = _with_obstacles(_obstacle_scenario(1.0), [Ball(np.array([0.0, 15.0]), 2.0)], horizon=800.0)
    start = np.array([[[-6.0, -5.0], [5.0, -6.0], [6.0, 4.0], [-5.0, 6.0]]])
    out = run(sc, start, "mapf-assigned")
    assert not out.success[0]
    assert out.deadlocked[0]
    assert out.failure[0] == "leader deadlock"
    assert not out.obstacle_entry[0]


@pytest.mark.parametrize("method", ["mapf", "mapf-assigned"])
def test_formation_avoids_a_moving_obstacle(method: str) -> None:
    """A ball drifting west across the path: the leader swerves behind it (east)."""

    def scenario(k_c: float) -> Scenario:
        return _with_obstacles(
            _obstacle_scenario(k_c),
            [Ball(np.array([8.0, 20.0]), 1.5, velocity=np.array([-0.02, 0.0]))],
        )

    start = np.array([[[-6.0, -5.0], [5.0, -6.0], [6.0, 4.0], [-5.0, 6.0]]])
    out = run(scenario(1.0), start, method, record=True)
    assert out.success[0], out.failure[0]
    assert not out.obstacle_entry[0]
    assert out.history.arrays()["leader"][:, 0].max() > 1.0
    # The leader reaches the ball (at north 20) at ~400: a blind flight is in it by 500.
    blind = run(dataclasses.replace(scenario(1e-9), horizon=500.0), start, method)
    assert blind.obstacle_entry[0]
