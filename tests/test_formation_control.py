"""The flight's formation control without I/O: retiring vehicles, routes, formations."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_fly import mission

from swarmctl.control.formations import line
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.geofence import Geofence, inside_polygon
from swarmctl.mission.setup import setup_from_mission

X = np.array([[-4.0, -3.0], [-4.0, 3.0], [4.0, -3.0], [4.0, 3.0]])


@pytest.mark.parametrize("method", ["mapf", "mapf-assigned"])
def test_retiring_down_to_one_vehicle_keeps_a_finite_command(method: str) -> None:
    fc = FormationControl(setup_from_mission(mission(method=method)), 1.0, 1.0)
    x = X.copy()
    for t in np.arange(0, 1, 0.05):
        fc.step(t, x)
    for _ in range(3):
        fc.retire(1, x)
        x = np.delete(x, 1, axis=0)
        step = fc.step(1.0, x)
        assert np.isfinite(step.v).all() and step.v.shape == x.shape
    assert fc.formation.n == 1


def test_retired_vehicle_frees_its_slot_and_the_rest_keep_theirs() -> None:
    fc = FormationControl(setup_from_mission(mission()), 1.0, 1.0)
    slots = fc.formation.slots(fc.leader.position)
    fc.retire(0, slots.copy())  # formed, then vehicle 0 drops out
    kept = fc.sc.formation.offsets[fc.slots]
    assert len(kept) == 3
    assert not any(np.allclose(k, fc.sc.formation.offsets[0]) for k in kept)


def test_a_new_route_starts_where_the_formation_centre_is() -> None:
    fc = FormationControl(setup_from_mission(mission()), 1.0, 1.0)
    fc.step(0.0, X)
    here = fc.leader.position.copy()
    fc.set_route(5.0, [[10.0, 0.0]], None, 2.0)
    assert fc.released_at == 5.0
    route = fc.leader.trajectory  # smoothed (an SI mission of mapf-assigned)
    assert np.allclose(route.position(0.0), here)
    assert route.nominal.duration == pytest.approx(np.linalg.norm([10, 0] - here) / 2.0)
    assert route.duration == pytest.approx(route.nominal.duration + route.t_accel + route.t_jerk)


def _flying(fc: FormationControl, until: float) -> float:
    """Step ``fc`` with its vehicles riding their slots until ``until``; the last t."""
    t = 0.0
    for t in np.arange(0.0, until, 0.05):
        fc.step(t, fc.formation.slots(fc.leader.position))
    return float(t)


def test_a_new_route_while_flying_runs_on_from_the_reference_being_flown() -> None:
    """Eq. R4: the reference keeps its position and velocity through a move-leader; it
    used to stop dead and start the new route from rest (the formation error jumped)."""
    fc = FormationControl(setup_from_mission(mission(leader={"start_when": "start"})), 1.0, 1.0)
    t = _flying(fc, 8.0) + 0.05
    old, tau = fc.leader.trajectory, t - fc.released_at
    assert np.linalg.norm(old.velocity_at(tau)) > 1.9  # at speed on the first leg
    fc.set_route(t, [[10.0, -30.0]], None, 2.0)
    new = fc.leader.trajectory
    assert new is not old and new.entry_velocity is not None
    assert np.allclose(new.position(0.0), old.position(tau), atol=1e-6)
    assert np.allclose(new.velocity_at(0.0), old.velocity_at(tau), atol=1e-6)
    assert np.allclose(new.position(new.duration + 1.0), [10.0, -30.0])


def test_a_new_route_while_paused_starts_from_rest_where_the_centre_is() -> None:
    fc = FormationControl(setup_from_mission(mission(leader={"start_when": "start"})), 1.0, 1.0)
    t = _flying(fc, 8.0) + 0.05
    here = fc.leader.position.copy()
    fc.set_route(t, [[10.0, -30.0]], None, 2.0, moving=False)
    new = fc.leader.trajectory
    assert new.entry_velocity is None
    assert np.allclose(new.position(0.0), here) and np.allclose(new.velocity_at(0.0), 0.0)


def _errors_around_a_move(
    target: list[float], moving: bool, pacing: bool = True
) -> tuple[float, float]:
    """rect4 on PX4's calibrated response (the stand-in's physics, no I/O), a move-leader
    to ``target`` 15 s after forming: the largest slot error in the 8 s before, and in
    the 12 s after."""
    from pymavlink.dialects.v20 import common as mavlink

    from swarmctl.link.dialects import DIALECTS
    from swarmctl.mission import load_mission
    from swarmctl_sitl.config import SitlConfig
    from swarmctl_sitl.fleet import Dynamics, Fleet
    from swarmctl_sitl.modes import Mode

    m = load_mission(Path(__file__).parent.parent / "configs" / "rect4.yaml")
    loop = DIALECTS[mavlink.MAV_AUTOPILOT_PX4].velocity_loop
    setup = setup_from_mission(m, loop=loop)
    if not pacing:
        setup = replace(setup, pacing=None)
    fc = FormationControl(setup, 3.0, 2.0)
    fleet = Fleet(4, SitlConfig(autopilot="px4", dynamics=Dynamics(F=[0, 0], G=np.eye(2))).dynamics)
    fleet.pos[:] = [[-3, -3, -10], [-3, 3, -12], [3, -3, -14], [3, 3, -16]]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.OFFBOARD)
    sp, moved, errors = np.zeros((4, 3)), None, []
    for k in range(40 * 20):
        t = k / 20
        step = fc.step(t, fleet.pos[:, :2].copy(), velocity=fleet.reported_vel[:, :2].copy())
        if moved is None and fc.formed_at is not None and t - fc.formed_at >= 15.0:
            fc.set_route(t, [target], None, 2.0, moving=moving)
            moved = t
        sp[:, :2] = step.v
        for _ in range(5):
            fleet.step(sp, 0.01)
        errors.append((t, float(step.errors.max())))
        if moved is not None and t > moved + 12:
            break
    e = np.array(errors)
    return e[(e[:, 0] > moved - 8) & (e[:, 0] < moved), 1].max(), e[e[:, 0] >= moved, 1].max()


@pytest.mark.parametrize(("target", "bound"), [([100.0, 0.0], 0.05), ([30.0, -40.0], 0.1)])
def test_a_move_leader_in_flight_turns_the_formation_as_at_a_corner(target, bound) -> None:
    """Straight on, or a right angle away from the obstacle, the error after a
    move-leader stays within ``bound`` of its level before. From rest (as it was, and
    still is when paused) the same moves raised it from 0.33 to 0.86 and 0.97 m.

    The contrast between the two entries is measured with the route's pace fixed
    (formation feedback off): pacing slows a route the vehicles cannot follow, which
    also softens the stop-and-go entry (measured 1.10-1.14 m without it, 0.88 m with)."""
    before, after = _errors_around_a_move(target, moving=True)
    assert after <= before + bound, (before, after)
    unpaced = _errors_around_a_move(target, moving=True, pacing=False)[1]
    stop_and_go = _errors_around_a_move(target, moving=False, pacing=False)[1]
    assert stop_and_go > unpaced + 0.3, (stop_and_go, unpaced)


def test_a_new_formation_is_reassigned_in_phase_two() -> None:
    fc = FormationControl(setup_from_mission(mission()), 1.0, 1.0)
    fc.set_formation(line(4, 5.0), X)
    assert int(fc.ctrl.phase) == 2
    assert np.sort(fc.formation.offsets[:, 0]) == pytest.approx([-7.5, -2.5, 2.5, 7.5])


def test_geofence_polygon_any_shape_and_predicted_breach() -> None:
    # An L-shaped (non-convex) fence.
    fence = np.array([[0, 0], [0, 10], [5, 10], [5, 5], [10, 5], [10, 0]], dtype=float)
    inside = inside_polygon(np.array([[1, 1], [2, 8], [8, 2], [8, 8], [-1, 1]]), fence)
    assert inside.tolist() == [True, True, True, False, False]
    g = Geofence(fence, radius=None, min_altitude=2.0, max_altitude=20.0, lookahead=2.0)
    now = g.violations(np.array([[1.0, 1.0]]), np.array([10.0]))
    assert now == [[]]
    ahead = g.predicted(
        np.array([[4.0, 1.0]]), np.array([19.0]), np.array([[0.0, -1.0]]), np.array([1.0])
    )
    assert [[str(b) for b in w] for w in ahead] == [["outside the fence polygon", "above 20 m"]]
