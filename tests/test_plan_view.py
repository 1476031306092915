"""The plan view's map as plain data (pure)."""

from __future__ import annotations

import numpy as np

from swarmctl.control.leader import ConstantVelocity, Waypoints
from swarmctl.control.obstacles import Ball, Box, Polygon
from swarmctl.control.reference import SmoothedTrajectory
from swarmctl.fly.geofence import Geofence
from swarmctl.fly.plan_view import geofence_of, obstacles_of, route_of


def test_the_route_is_the_waypoints_still_ahead_and_none_for_a_velocity() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [24.0, 0.0], [24.0, 10.0]]), 2.0)  # arrive 12, 17 s
    assert route_of(w) == [[24.0, 0.0], [24.0, 10.0]]
    assert route_of(w, tau=12.5) == [[24.0, 10.0]]
    assert route_of(w, tau=20.0) == []
    assert route_of(SmoothedTrajectory(w, 1.0, 2.0), 12.5) == route_of(w, 12.5)
    assert route_of(ConstantVelocity(np.zeros(2), np.array([1.0, 0.0]))) is None


def test_obstacles_are_where_they_are_now_shaped_as_the_missions() -> None:
    moving = Ball(np.array([8.0, 20.0]), 1.5, velocity=np.array([-0.5, 0.0]))
    box = Box(np.array([0.0, 0.0]), np.array([2.0, 1.0]))
    poly = Polygon(np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]]), z_min=0.0, z_max=5.0)
    got = obstacles_of([moving, box, poly], t=4.0, d=2)
    assert got[0] == {
        "type": "circle",
        "radius": 1.5,
        "center": [6.0, 20.0],
        "velocity": [-0.5, 0.0],
    }
    assert got[1] == {"type": "box", "lower": [0.0, 0.0], "upper": [2.0, 1.0]}
    assert got[2]["vertices"] == [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]] and got[2]["z_max"] == 5.0
    sphere = obstacles_of([Ball(np.array([1.0, 2.0, 3.0]), 1.0)], 0.0, 3)[0]
    assert sphere == {"type": "sphere", "radius": 1.0, "center": [1.0, 2.0, 3.0]}


def test_the_fence_is_in_the_shared_frame() -> None:
    assert geofence_of(None) is None
    fence = Geofence(polygon=np.array([[-10.0, -10.0], [10.0, -10.0], [0.0, 10.0]]), radius=40.0)
    g = geofence_of(fence)
    assert g["polygon"] == [[-10.0, -10.0], [10.0, -10.0], [0.0, 10.0]] and g["radius"] == 40.0
