"""The flight's formation control without I/O: retiring vehicles, routes, formations."""

from __future__ import annotations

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
