"""The geofence: a polygon, a radius about the origin and altitude limits (pure).

Positions are (north, east) metres in the shared frame and altitudes metres above the
origin. A breach is *predicted* when a vehicle's position plus its commanded velocity
over the look-ahead leaves the fence, so the swarm holds before it crosses.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class Geofence:
    polygon: Array | None = None
    radius: float | None = None
    min_altitude: float | None = None
    max_altitude: float | None = None
    lookahead: float = 2.0

    def violations(self, ne: Array, altitude: Array) -> list[list[str]]:
        """For each vehicle, which limits the point ``(ne, altitude)`` is outside of."""
        ne = np.atleast_2d(np.asarray(ne, dtype=float))
        alt = np.atleast_1d(np.asarray(altitude, dtype=float))
        out: list[list[str]] = [[] for _ in range(len(ne))]
        checks: list[tuple[str, np.ndarray]] = []
        if self.polygon is not None:
            checks.append(("outside the fence polygon", ~inside_polygon(ne, self.polygon)))
        if self.radius is not None:
            far = np.linalg.norm(ne, axis=-1) > self.radius
            checks.append((f"more than {self.radius:g} m from the origin", far))
        if self.min_altitude is not None:
            checks.append((f"below {self.min_altitude:g} m", alt < self.min_altitude))
        if self.max_altitude is not None:
            checks.append((f"above {self.max_altitude:g} m", alt > self.max_altitude))
        for what, bad in checks:
            for i in np.flatnonzero(bad):
                out[i].append(what)
        return out

    def predicted(self, ne: Array, altitude: Array, v_ne: Array, v_up: Array) -> list[list[str]]:
        """Violations of where each vehicle will be after ``lookahead`` at its command."""
        h = self.lookahead
        return self.violations(
            np.asarray(ne) + h * np.asarray(v_ne), np.asarray(altitude) + h * np.asarray(v_up)
        )
