"""The geofence: a polygon, a radius about the origin and altitude limits (pure).

Positions are (north, east) metres in the shared frame and altitudes metres above the
origin. A breach is *predicted* when a vehicle's position plus its commanded velocity
over the look-ahead leaves the fence, so the swarm holds before it crosses.

A breach is a :class:`Breach`: its ``kind`` says which limit (``kind.horizontal`` for
the polygon and the radius, the only limits that apply on the ground), ``str()`` the
message for a person.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from swarmctl.control.tasks import Array


def inside_polygon(p: Array, vertices: Array) -> np.ndarray:
    """Even-odd rule for points ``(..., 2)`` in a simple polygon ``(m, 2)`` (any convexity)."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(vertices, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    px, py = p[..., None, 0], p[..., None, 1]
    crosses = (a[:, 1] > py) != (b[:, 1] > py)
    dy = np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])
    x_at = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
    return (crosses & (px < x_at)).sum(axis=-1) % 2 == 1


class BreachKind(Enum):
    POLYGON = "polygon"
    RADIUS = "radius"
    BELOW = "below"
    ABOVE = "above"

    @property
    def horizontal(self) -> bool:
        """A limit on the (north, east) position, not the altitude."""
        return self in (BreachKind.POLYGON, BreachKind.RADIUS)


@dataclass(frozen=True)
class Breach:
    """One limit a point is outside of; ``limit`` is the radius or altitude (m) crossed."""

    kind: BreachKind
    limit: float | None = None

    def __str__(self) -> str:
        if self.kind is BreachKind.POLYGON:
            return "outside the fence polygon"
        if self.kind is BreachKind.RADIUS:
            return f"more than {self.limit:g} m from the origin"
        if self.kind is BreachKind.BELOW:
            return f"below {self.limit:g} m"
        return f"above {self.limit:g} m"


@dataclass(frozen=True)
class Geofence:
    polygon: Array | None = None
    radius: float | None = None
    min_altitude: float | None = None
    max_altitude: float | None = None
    lookahead: float = 2.0

    def violations(self, ne: Array, altitude: Array) -> list[list[Breach]]:
        """For each vehicle, which limits the point ``(ne, altitude)`` is outside of, in
        the order polygon, radius, below, above. A NaN altitude breaches neither
        altitude limit (to check the horizontal ones only)."""
        ne = np.atleast_2d(np.asarray(ne, dtype=float))
        alt = np.atleast_1d(np.asarray(altitude, dtype=float))
        out: list[list[Breach]] = [[] for _ in range(len(ne))]
        checks: list[tuple[Breach, np.ndarray]] = []
        if self.polygon is not None:
            checks.append((Breach(BreachKind.POLYGON), ~inside_polygon(ne, self.polygon)))
        if self.radius is not None:
            far = np.linalg.norm(ne, axis=-1) > self.radius
            checks.append((Breach(BreachKind.RADIUS, self.radius), far))
        if self.min_altitude is not None:
            low = alt < self.min_altitude
            checks.append((Breach(BreachKind.BELOW, self.min_altitude), low))
        if self.max_altitude is not None:
            high = alt > self.max_altitude
            checks.append((Breach(BreachKind.ABOVE, self.max_altitude), high))
        for breach, bad in checks:
            for i in np.flatnonzero(bad):
                out[i].append(breach)
        return out

    def predicted(
        self, ne: Array, altitude: Array, v_ne: Array, v_up: Array, goal_ne: Array | None = None
    ) -> list[list[Breach]]:
        """Violations of where each vehicle will be after ``lookahead`` at its command;
        with ``goal_ne`` (each vehicle's target, as on the way to the landing layout) a
        vehicle flying to its target brakes onto it: it is judged at most there
        (:func:`braking_lookahead`)."""
        h = self.lookahead
        if goal_ne is None:
            point = np.asarray(ne) + h * np.asarray(v_ne)
        else:
            point = braking_lookahead(ne, v_ne, goal_ne, h)
        return self.violations(point, np.asarray(altitude) + h * np.asarray(v_up))


def braking_lookahead(ne: Array, v_ne: Array, goal_ne: Array, h: float) -> np.ndarray:
    """The look-ahead points ``ne + h · v_ne`` of vehicles flying to ``goal_ne``, but never
    past the goal: a vehicle commanded toward its target stops on it, so a target inside
    the fence, near its edge, is not a predicted breach (issue 20: launch spots 2 m
    inside the fence ended a perfect flight in a failsafe). A command away from the
    goal is looked ahead in full."""
    ne = np.atleast_2d(np.asarray(ne, dtype=float))
    step = h * np.atleast_2d(np.asarray(v_ne, dtype=float))
    to_goal = np.atleast_2d(np.asarray(goal_ne, dtype=float)) - ne
    dist = np.linalg.norm(to_goal, axis=-1)
    length = np.linalg.norm(step, axis=-1)
    toward = (step * to_goal).sum(axis=-1) > 0
    scale = np.where(toward & (length > dist), dist / np.maximum(length, 1e-12), 1.0)
    return ne + step * scale[:, None]
