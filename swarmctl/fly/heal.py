"""A swarm that heals (issue 24): the pure paths of vehicles coming back into the
formation, and of vehicles leaving it on a low battery (no I/O, no clock).

The healing decisions (:mod:`swarmctl.fly.healing`, owned by the supervisor) decide
*who* rejoins or leaves and when; this module says *how* each flies meanwhile, tick by
tick:

* **rejoin**: a vehicle lost to its link and heard again is put back into the velocity
  mode by the shell, then flown to a free slot of the formation along a path that keeps
  the separation: on its own altitude layer when that layer is at least
  ``min_separation`` from every other flown vehicle's (then no horizontal path can bring
  it closer than that to one of them), else first up to a free layer above them all,
  across to above its slot, and down onto its layer there. Meanwhile it is pushed away
  horizontally from every other vehicle within twice the separation, so it goes round
  rather than over or under them. Once within :data:`JOIN_DISTANCE` of its slot and on
  its layer, the controller takes it (:meth:`FormationControl.admit`).
* **leave**: a vehicle whose battery fell below ``failsafe.min_battery_flight`` stops
  being flown by the controller, climbs over where it is to a free layer above the
  others and lands from there once no vehicle is below it within the column radius
  (the landing's safe order, :func:`~swarmctl.fly.landing_order.clear_to_land`), or
  returns to launch from there (``failsafe.min_battery_action: rtl``). An operator's
  ``retire`` leaves the same way and lands.
* **spares** (``vehicles.spares``): a slot a vehicle left for good is a
  :class:`Vacancy`; the ready spare nearest it, with nothing flying over it, takes off
  vertically to the vacated layer (or a free one above the others when that layer is
  not free) and is flown to the slot as a rejoining vehicle is, from the transit on.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

#: Horizontal distance (m) to its slot within which a rejoining vehicle is taken by the
#: controller (on its layer, within :data:`LAYER_REACHED`).
JOIN_DISTANCE = 1.0
#: Vertical distance (m) to a layer within which a vehicle is on it.
LAYER_REACHED = 0.5
#: Gain (1/s) of the pull to the slot (and of the hold over a point), on top of the
#: slot's own velocity.
APPROACH_GAIN = 0.8
#: Vehicle seconds a reclaimed vehicle may take to show the velocity mode again.
RECLAIM_TIMEOUT = 10.0
#: Vehicle seconds a spare may take from its launch to the velocity mode: arming, a
#: vertical take-off to its layer, the mode change (a 20 m climb at PX4's 1.5 m/s is
#: 13 s; ArduCopter may wait seconds to be armable in GUIDED).
SPARE_LAUNCH_TIMEOUT = 60.0
#: Vehicle seconds a slot left by a vehicle lost to its link is kept for it under
#: ``on_link_loss: rejoin`` before a spare is called (a fade is usually over by then;
#: a vehicle heard again later rejoins another free slot, if one is left).
SPARE_AFTER_LOSS = 10.0


class RejoinStep(StrEnum):
    """Where a rejoining vehicle is on its way (the ``step`` of its ``rejoin`` events)."""

    RECLAIM = "reclaim"  # the shell puts it back into the velocity mode
    CLIMB = "climb"  # up to a free layer over where it is
    TRANSIT = "transit"  # across to its slot, on its layer or the free one
    DESCEND = "descend"  # down onto its own layer over its slot
    JOINED = "joined"  # the controller flies it again
    LOST = "lost"  # its link fell silent again
    FAILED = "failed"  # it did not come back into the velocity mode


@dataclass
class Approach:
    """One vehicle's way back into the formation."""

    slot: int
    since: float  # mission time it was reclaimed
    step: RejoinStep
    #: The altitude (m above the origin) it crosses at, and the one of its own layer.
    cross_at: float
    layer: float
    #: Whether it has shown the velocity mode since it was reclaimed.
    in_mode: bool = False
    #: Where it holds while climbing ([north, east]).
    hold: np.ndarray | None = None
    #: A spare launched from the ground (not a vehicle coming back): it is not streamed
    #: before it shows the velocity mode (the shell's take-off flies it until then).
    spare: bool = False
    #: Vehicle seconds it may take to show the velocity mode.
    timeout: float = RECLAIM_TIMEOUT


@dataclass
class Vacancy:
    """A slot a vehicle left for good, waiting for a spare."""

    slot: int
    layer: float  # the altitude layer of the vehicle that left it (m above the origin)
    due: float  # mission time from which a spare is called for it
    why: str  # what became of the vehicle that left it (its state)


@dataclass
class Departure:
    """One vehicle leaving the formation (a low battery, the operator's retire)."""

    hold: np.ndarray  # [north, east] it climbs over
    layer: float  # the free layer it lands from
    #: What it does from there once nothing is below it: "land" or "rtl".
    action: str = "land"
    #: The kind of its events: "battery" or "retire".
    kind: str = "battery"


def nearest_spare(candidates: list[int], ned: np.ndarray, goal: np.ndarray) -> int | None:
    """Of the ready spares ``candidates``, the one horizontally nearest ``goal`` (the
    vacated slot now): the shortest flight in, the least time with the slot empty."""
    if not candidates:
        return None
    dist = np.linalg.norm(np.asarray(ned, float)[candidates, :2] - goal[:2], axis=1)
    return candidates[int(np.argmin(dist))]


def column_clear(ned: np.ndarray, k: int, flying: np.ndarray, radius: float) -> bool:
    """Whether no other vehicle flies within ``radius`` horizontally of ``k``: a
    vertical take-off there climbs through nobody's layer."""
    ned = np.asarray(ned, dtype=float)
    others = np.flatnonzero(np.asarray(flying, dtype=bool))
    others = others[others != k]
    if not len(others):
        return True
    dist = np.linalg.norm(ned[others, :2] - ned[k, :2], axis=1)
    return bool(not (dist < radius).any())


def free_layer(flown: np.ndarray, gap: float) -> float:
    """A layer ``gap`` above the highest of the ``flown`` altitudes (m above the origin)."""
    flown = np.asarray(flown, dtype=float)
    flown = flown[np.isfinite(flown)]
    return (float(flown.max()) if len(flown) else 0.0) + gap


def layer_is_free(layer: float, others: np.ndarray, min_separation: float) -> bool:
    """Whether no other layer is closer than the separation to ``layer``."""
    others = np.asarray(others, dtype=float)
    others = others[np.isfinite(others)]
    return bool((np.abs(others - layer) >= min_separation).all())


def push_away(x: np.ndarray, others: np.ndarray, radius: float, speed: float) -> np.ndarray:
    """A horizontal velocity away from each of ``others`` ``(m, 2)`` within ``radius``
    of ``x``, growing linearly to ``speed`` as the distance goes to zero."""
    if not len(others) or radius <= 0:
        return np.zeros(2)
    rel = np.asarray(x, float)[None, :] - np.asarray(others, float)
    dist = np.linalg.norm(rel, axis=1)
    near = np.isfinite(dist) & (dist < radius)
    if not near.any():
        return np.zeros(2)
    unit = rel[near] / np.maximum(dist[near], 1e-6)[:, None]
    return (unit * (speed * (1.0 - dist[near] / radius))[:, None]).sum(axis=0)


def approach_command(
    ap: Approach,
    ne: np.ndarray,
    up: float,
    goal: np.ndarray,
    goal_velocity: np.ndarray,
    push: np.ndarray,
    speed: float,
    max_climb: float,
) -> tuple[np.ndarray, float, RejoinStep]:
    """One tick of a rejoining vehicle at ``ne``, ``up``: the horizontal velocity, the
    climb rate (up) and the step it is at after this tick. ``goal`` is its slot now,
    moving at ``goal_velocity``; ``push`` keeps it off the others."""
    step = ap.step
    if step == RejoinStep.RECLAIM:
        step = (
            RejoinStep.CLIMB if abs(ap.cross_at - ap.layer) > LAYER_REACHED else RejoinStep.TRANSIT
        )
    if step == RejoinStep.CLIMB:
        hold = ap.hold if ap.hold is not None else ne
        v = APPROACH_GAIN * (hold - ne)
        if abs(up - ap.cross_at) <= LAYER_REACHED:
            step = RejoinStep.TRANSIT
        return _capped(v, speed), _climb(ap.cross_at - up, max_climb), step
    off = float(np.linalg.norm(goal - ne))
    v = np.asarray(goal_velocity, float) + APPROACH_GAIN * (goal - ne)
    if step == RejoinStep.TRANSIT:
        v = v + push
        if off <= JOIN_DISTANCE:
            step = RejoinStep.DESCEND if abs(ap.cross_at - ap.layer) > LAYER_REACHED else step
    target = ap.cross_at if step == RejoinStep.TRANSIT else ap.layer
    if step != RejoinStep.CLIMB and off <= JOIN_DISTANCE and abs(up - ap.layer) <= LAYER_REACHED:
        step = RejoinStep.JOINED
    return _capped(v, speed), _climb(target - up, max_climb), step


def departure_command(
    dep: Departure, ne: np.ndarray, up: float, speed: float, max_climb: float
) -> tuple[np.ndarray, float, bool]:
    """One tick of a departing vehicle: hold over its point, climb to its free layer;
    and whether it is on that layer (ready to land once nothing is below it)."""
    v = _capped(APPROACH_GAIN * (dep.hold - ne), speed)
    return v, _climb(dep.layer - up, max_climb), abs(up - dep.layer) <= LAYER_REACHED


def _capped(v: np.ndarray, cap: float) -> np.ndarray:
    v = np.nan_to_num(np.asarray(v, float))
    speed = float(np.linalg.norm(v))
    return v * (cap / speed) if speed > cap else v


def _climb(error: float, max_climb: float) -> float:
    return float(np.clip(APPROACH_GAIN * 1.25 * np.nan_to_num(error), -max_climb, max_climb))
