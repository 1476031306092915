"""A 3D formation's take-off and landing order: who climbs or lands when, and the
synchronised flight to the landing layout (pure, no I/O, no clock).

A 3D formation may stack vehicles in columns, so a vertical climb or descent may pass
through another's layer. :func:`takeoff_waves` orders the take-off (the higher first),
:func:`clear_to_land` says who may land now (the lowest of a column), and
:func:`landing_layout` plans the straight lines, flown in step, to places where no two
share a column, so that the whole formation can then land at once. The supervisor
(:mod:`swarmctl.fly.supervisor`) starts the layout and flies it; the end planner
(:mod:`swarmctl.fly.end_plan`) and the healing (a vehicle leaving) use the landing order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from swarmctl.control.assignment import optimal_assignment
from swarmctl.control.frames import up
from swarmctl.fly.geometry import climb_limited
from swarmctl.fly.states import Outcome

#: A vehicle at least this much lower (m) than another is below it (less: they share a layer
#: and descend side by side).
BELOW_MARGIN = 0.5
#: What sends a 3D formation to its landing layout, as its event says it.
WHY_LAYOUT = {
    Outcome.DONE: "mission done",
    Outcome.MAX_TIME: "mission out of time",
    Outcome.LAND_ALL: "operator: land",
}
#: Gain (1/s) pulling each vehicle back onto its straight line to the landing layout.
LAYOUT_GAIN = 1.0


def _horizontal_neighbours(ne: np.ndarray, radius: float) -> np.ndarray:
    """(n, n) bool: launch spots / positions horizontally closer than ``radius`` (not self)."""
    ne = np.asarray(ne, dtype=float)
    dist = np.linalg.norm(ne[:, None, :2] - ne[None, :, :2], axis=-1)
    with np.errstate(invalid="ignore"):
        near = dist < radius
    near[np.diag_indices(len(ne))] = False
    return near


def takeoff_waves(launch: np.ndarray, altitudes: np.ndarray, radius: float) -> list[list[int]]:
    """The take-off in an order that never climbs through an occupied layer.

    Every vehicle climbs vertically over its launch spot to its layer. One whose spot is
    within ``radius`` (horizontally) of another's with a *higher* layer waits until that
    one is up: the higher climbs first, the lower then stops below it. Vehicles far
    apart climb together, so launch spots at least ``radius`` apart are one wave (as
    before). Returns the waves, each a list of vehicle indices.
    """
    alt = np.asarray(altitudes, dtype=float)
    near = _horizontal_neighbours(launch, radius)
    level = np.zeros(len(alt), dtype=int)
    for k in np.argsort(-alt, kind="stable"):  # highest first: its prerequisites are done
        above = np.flatnonzero(near[k] & (alt > alt[k] + BELOW_MARGIN))
        level[k] = 1 + level[above].max() if len(above) else 0
    return [sorted(np.flatnonzero(level == w).tolist()) for w in range(level.max() + 1)]


def clear_to_land(
    ned: np.ndarray, candidates: Sequence[int], radius: float
) -> tuple[list[int], dict[int, int]]:
    """Which of ``candidates`` may land now: those with no vehicle below them within
    ``radius`` horizontally, whether that one is in the air (a descent would pass through
    its layer) or already down (the descent would end on it). The others are returned
    with the vehicle below each (the highest such one).

    So vehicles side by side land together, and of a stacked column only the lowest
    lands: the ones above it are held, and the end says so. (A normal end of a 3D
    formation flies the landing layout first, where no two share a column.)
    """
    height = up(ned)
    near = _horizontal_neighbours(ned, radius)
    clear: list[int] = []
    blocked: dict[int, int] = {}
    for k in candidates:
        with np.errstate(invalid="ignore"):
            below = np.flatnonzero(near[k] & (height < height[k] - BELOW_MARGIN))
        if len(below):
            blocked[k] = int(below[np.argmax(height[below])])
        else:
            clear.append(k)
    return clear, blocked


@dataclass(frozen=True)
class LandingLayout:
    """A 3D formation's synchronised straight-line flight to where it can land: each
    vehicle to a launch spot at that spot's layer altitude, so that no two share a
    column. Coordinates [north, east, up]; ``vehicles`` are the commanded indices."""

    vehicles: np.ndarray
    start: np.ndarray  # (m, 3)
    goal: np.ndarray  # (m, 3)
    t0: float
    duration: float
    tolerance: float
    #: The smallest distance between two vehicles along the straight lines (m).
    clearance: float

    @property
    def deadline(self) -> float:
        """Past this, the layout counts as not reached (a failsafe)."""
        return self.t0 + 2.0 * self.duration + 20.0

    def nominal(self, t: float) -> np.ndarray:
        s = float(np.clip((t - self.t0) / self.duration, 0.0, 1.0))
        return self.start + s * (self.goal - self.start)

    def command(self, t: float, x: np.ndarray, max_climb: float) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal (m, 2) and climb (m,) velocities: along the line, in step, plus a
        pull back onto the line's point for now."""
        moving = t < self.t0 + self.duration
        v = (self.goal - self.start) / self.duration if moving else np.zeros_like(self.goal)
        v = climb_limited(v + LAYOUT_GAIN * (self.nominal(t) - x), max_climb)
        return v[:, :2], v[:, 2]

    def without(self, j: int) -> LandingLayout:
        """The layout of the others, once the ``j``-th of its vehicles is no longer flown."""
        keep = np.delete(np.arange(len(self.vehicles)), j)
        return replace(
            self, vehicles=self.vehicles[keep], start=self.start[keep], goal=self.goal[keep]
        )

    def reached(self, t: float, x: np.ndarray) -> bool:
        done = t >= self.t0 + self.duration
        return bool(done and (np.linalg.norm(x - self.goal, axis=1) <= self.tolerance).all())


def _line_clearance(start: np.ndarray, goal: np.ndarray) -> float:
    """Smallest distance between two points moving in step on straight lines."""
    m = len(start)
    if m < 2:
        return float("inf")
    r0 = start[:, None] - start[None]  # (m, m, 3) relative positions at s = 0
    dr = (goal[:, None] - goal[None]) - r0
    a = np.einsum("ijk,ijk->ij", dr, dr)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(np.where(a > 0, -np.einsum("ijk,ijk->ij", r0, dr) / a, 0.0), 0.0, 1.0)
    closest = np.linalg.norm(r0 + s[..., None] * dr, axis=-1)
    closest[np.diag_indices(m)] = np.inf
    return float(closest.min())


def landing_layout(
    t: float,
    vehicles: np.ndarray,
    x: np.ndarray,
    launch: np.ndarray,
    altitudes: np.ndarray,
    speed: float,
    max_climb: float,
    tolerance: float,
) -> LandingLayout:
    """The landing layout for the commanded ``vehicles`` at ``x`` (m, 3) [north, east,
    up]: the places are the launch spots at their layer altitudes (one per slot, so a
    lost vehicle's stays free), assigned to minimise the summed squared distance, which
    makes the straight lines flown in step keep clear of one another (Turpin et al.,
    CAPT). The duration makes the longest leg ``speed`` horizontally and within
    ``max_climb`` vertically."""
    places = np.column_stack([np.asarray(launch, float)[:, :2], np.asarray(altitudes, float)])
    x = np.asarray(x, dtype=float)
    chosen = optimal_assignment(x, places)
    goal = places[chosen]
    leg = goal - x
    duration = max(
        float(np.linalg.norm(leg[:, :2], axis=1).max()) / speed,
        float(np.abs(leg[:, 2]).max()) / (0.8 * max_climb),
        1.0,
    )
    return LandingLayout(
        np.asarray(vehicles), x.copy(), goal, t, duration, tolerance, _line_clearance(x, goal)
    )
