"""The flight's map as plain data, for plan views (the dashboard, MQTT subscribers).

Pure: no I/O. Everything is in the shared frame of the controller (north, east, and up
in a 3D flight), the frame of every position the views get, so a page needs neither the
mission file nor the flight's origin to draw it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmctl.control.obstacles import Ball, Box, Obstacle, Polygon
from swarmctl.fly.geofence import Geofence


def _floats(a: Any) -> list[float]:
    return [round(float(x), 3) for x in np.ravel(a)]


def route_of(trajectory: Any, tau: float = 0.0) -> list[list[float]] | None:
    """The waypoints the leader has still to reach, ``tau`` seconds into its route
    (None: it flies a velocity, not a route; [] when it has reached the last).

    ``trajectory`` is a ``Waypoints`` or ``ConstantVelocity``, or one smoothed
    (``SmoothedTrajectory.nominal``). Its start is left out: the leader's own position
    (in every status) is where the route goes on from.
    """
    nominal = getattr(trajectory, "nominal", trajectory)
    points = getattr(nominal, "points", None)
    if points is None:
        return None
    arrival = np.asarray(nominal._arrival, dtype=float)
    ahead = np.asarray(points, dtype=float)[1:][arrival[1:] > tau]
    return [_floats(p) for p in ahead]


def obstacle_of(o: Obstacle, t: float, d: int) -> dict[str, Any]:
    """One obstacle where it is at mission time ``t`` (a moving one also with its velocity),
    shaped as the mission's obstacle entries."""
    shift = o.offset(t, d)
    out: dict[str, Any]
    if isinstance(o, Ball):
        out = {"type": "circle" if d == 2 else "sphere", "radius": float(o.radius)}
        out["center"] = _floats(np.asarray(o.center, float)[:d] + shift)
    elif isinstance(o, Box):
        out = {"type": "box", "lower": _floats(np.asarray(o.lower, float)[:d] + shift)}
        out["upper"] = _floats(np.asarray(o.upper, float)[:d] + shift)
    elif isinstance(o, Polygon):
        out = {"type": "polygon", "vertices": [_floats(v + o.offset(t, 2)) for v in o.vertices]}
        if np.isfinite(o.z_min) or np.isfinite(o.z_max):
            out["z_min"], out["z_max"] = float(o.z_min), float(o.z_max)
    else:  # pragma: no cover - every obstacle kind is one of the three
        out = {"type": type(o).__name__.lower()}
    if o.velocity is not None:
        out["velocity"] = _floats(o.velocity)
    return out


def obstacles_of(obstacles: list[Obstacle], t: float, d: int) -> list[dict[str, Any]]:
    return [obstacle_of(o, t, d) for o in obstacles]


def geofence_of(fence: Geofence | None) -> dict[str, Any] | None:
    """The fence in the shared frame: ``polygon`` [[north, east], ...] (a geodetic one
    already converted by the plan), ``radius`` about the origin, altitude limits."""
    if fence is None:
        return None
    return {
        "polygon": None if fence.polygon is None else [_floats(p) for p in fence.polygon],
        "radius": fence.radius,
        "min_altitude": fence.min_altitude,
        "max_altitude": fence.max_altitude,
    }
