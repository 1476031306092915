"""The end of a flight as a pure plan: who is held, who lands when and in what order,
what is asked again, how long the end listens for a silent vehicle.

The plan is a generator (:func:`plan_end`): it yields one :data:`Step` at a time (what
to do now) and is sent what came of it: an :class:`EndView` after an :class:`Observe`,
each vehicle's success after a :class:`Command`, the vehicles heard again after a
:class:`Reclaim`; every other step is sent ``None``. It does no I/O and reads no clock,
so a test drives it with scripted answers in microseconds (``tests/test_end_plan.py``),
and :class:`~swarmctl.fly.end.EndExecutor` applies it to the links, one step at a time,
in the order the steps come. The judgement of what each vehicle's state is at the end
(:func:`~swarmctl.fly.supervisor.end_report`) is the supervisor's, as before.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from swarmctl.fly.events import Level
from swarmctl.fly.states import HOLD_FIRST, MISSION_END, Outcome, Phase, VehicleState
from swarmctl.fly.supervisor import AIRBORNE_ABOVE, clear_to_land, judged_at_end, to_bring_down

#: Link timeouts the end waits at most for a vehicle armed during the flight that is not
#: heard, before judging it (:class:`Listen`).
END_LISTEN = 2.0
#: The end's wait for a vehicle to come down follows it: it gives up only after this
#: many vehicle seconds in which it moved by less than END_PROGRESS metres (an RTL
#: climbs first, then flies home, then descends, for as long as that takes; a vehicle
#: on the ground disarms a few seconds after it touches down; a radio fade of up to
#: this long is waited out, as the fixed 60 s wait did).
END_NO_PROGRESS = 60.0
END_PROGRESS = 0.5
#: Rounds of a LAND or RTL command (each of COMMAND_TRIES tries) before a vehicle is left
#: to its own failsafes at the end.
BRING_DOWN_ROUNDS = 3


class Verb(StrEnum):
    """A command the end sends each of some vehicles, awaited together; the value is the
    word the ``command-failed`` event names it by."""

    HOLD = "hold"
    LAND = "land"
    RTL = "rtl"
    #: Not a command: wait until the vehicle is disarmed (:class:`DownWatch`).
    WAIT_DOWN = "wait-disarmed"


@dataclass(frozen=True)
class EndView:
    """Each vehicle as the end sees it at one moment (index = slot)."""

    states: tuple[VehicleState, ...]
    ned: np.ndarray  # (n, 3), NaN where unknown
    armed: np.ndarray  # (n,) bool
    relative_altitude: np.ndarray  # (n,), NaN where unknown
    heard_age: np.ndarray  # (n,) vehicle seconds
    sysids: tuple[int | str, ...]
    #: (n,) bool: its HEARTBEAT showed it armed at some time during the flight.
    ever_armed: np.ndarray


@dataclass(frozen=True)
class Observe:
    """Answer: a fresh :class:`EndView`."""


@dataclass(frozen=True)
class Reclaim:
    """Lost vehicles heard again become "back" (the supervisor's judgement, reported);
    answer: those vehicles."""


@dataclass(frozen=True)
class SetPhase:
    phase: Phase


@dataclass(frozen=True)
class Emit:
    kind: str
    message: str
    sysid: int | str | None = None
    level: Level = "info"
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SetState:
    vehicles: tuple[int, ...]
    state: VehicleState


@dataclass(frozen=True)
class Command:
    """Send ``verb`` to each of ``vehicles`` together; answer: {vehicle: it succeeded}."""

    vehicles: tuple[int, ...]
    verb: Verb


@dataclass(frozen=True)
class ZeroVelocity:
    """One zero-velocity setpoint each: stop where they are, still in the velocity mode."""

    vehicles: tuple[int, ...]


@dataclass(frozen=True)
class StopStreams:
    """Stop the setpoint stream of each (after its LAND or RTL was sent)."""

    vehicles: tuple[int, ...]


@dataclass(frozen=True)
class WaitHold:
    """Hold until the operator aborts, or ``seconds`` of vehicle time (None: no limit)."""

    seconds: float | None


@dataclass(frozen=True)
class Listen:
    """Wait until no vehicle of ``judged`` is silent (heard ``timeout`` ago or longer),
    at most ``seconds`` of vehicle time."""

    judged: np.ndarray
    timeout: float
    seconds: float


#: One step of the plan.
Step = (Observe | Reclaim | SetPhase | Emit | SetState | Command | ZeroVelocity | StopStreams) | (
    WaitHold | Listen
)


@dataclass(frozen=True)
class EndRules:
    """What the end's plan depends on besides the vehicles: the mission's settings."""

    #: ``flight.end``: "land" or "rtl" after a mission end (MISSION_END).
    mission_end: str
    #: ``failsafe.after_hold``: "land" (after hold_time) or "hold" (until the operator).
    after_hold: str
    hold_time: float
    link_timeout: float
    #: Horizontal distance within which one vehicle is above another.
    column_radius: float


Plan = Generator[Step, Any, None]


def end_action(outcome: Outcome, mission_end: str) -> str:
    """ "land" or "rtl": the mission's own end after a mission end, RTL on the operator's
    return, LAND after anything else."""
    if outcome == Outcome.RTL_ALL:
        return "rtl"
    return mission_end if outcome in MISSION_END else "land"


def plan_end(outcome: Outcome, rules: EndRules) -> Plan:
    """Stop every vehicle we fly, then the end action, then listen for the silent.

    A vehicle lost during the flight (a stall, a radio gap) that is heard again before
    or while the others come down is brought down with them.
    """
    yield Reclaim()
    view: EndView = yield Observe()
    flying = to_bring_down(view.states, view.armed)
    if outcome in HOLD_FIRST:
        yield SetPhase(Phase.ABORT_HOLD if outcome == Outcome.ABORT else Phase.FAILSAFE_HOLD)
        yield from hold(flying)
        if outcome != Outcome.ABORT:
            yield Emit("hold", f"holding (after_hold: {rules.after_hold})", level="warning")
            yield WaitHold(rules.hold_time if rules.after_hold == "land" else None)
    else:
        yield ZeroVelocity(tuple(flying))
    action = end_action(outcome, rules.mission_end)
    yield SetPhase(Phase.LANDING if action == "land" else Phase.RTL)
    # LAND and RTL alike in the safe order: a vehicle comes down only when no vehicle
    # is below it within the column radius.
    yield from land_in_order(flying, action, rules.column_radius)
    # Lost vehicles heard again meanwhile, or while the end listens for the silent
    # ones: hold, then land them too.
    yield from hear_the_silent(rules)
    back = yield Reclaim()
    view = yield Observe()
    late = [k for k in back if view.armed[k]]
    if late:
        yield from hold(late)
        yield from land_in_order(late, "land", rules.column_radius)
    yield SetPhase(Phase.DONE)


def hold(ks: Sequence[int]) -> Plan:
    """Hold ``ks`` where they are (their state first: the views show it at once)."""
    yield SetState(tuple(ks), VehicleState.HOLDING)
    yield Command(tuple(ks), Verb.HOLD)


def land_in_order(ks: Sequence[int], action: str, radius: float) -> Plan:
    """LAND (or RTL, ``action``) ``ks`` in waves: a vehicle lands only when no vehicle is
    below it within ``radius`` (:func:`~swarmctl.fly.supervisor.clear_to_land`), so no
    descent passes through an occupied layer or ends on a vehicle already down. One
    whose column stays occupied (by a vehicle landed there, a pilot's, or one not heard)
    is held, and says why."""
    remaining = list(ks)
    told: set[tuple[int, int]] = set()
    while remaining:
        view: EndView = yield Observe()
        clear, blocked = clear_to_land(view.ned, remaining, radius)
        for k, j in blocked.items():
            if (k, j) in told or not clear:
                continue
            told.add((k, j))
            sid, below = view.sysids[k], view.sysids[j]
            yield Emit(
                "landing-order",
                f"vehicle {sid} waits: vehicle {below} is below it",
                sid,
                data={"below": below},
            )
        if not clear:
            yield from held_in_the_air(view, blocked, radius)
            return
        yield from bring_down(clear, action)
        remaining = [k for k in remaining if k not in clear]


def held_in_the_air(view: EndView, blocked: dict[int, int], radius: float) -> Plan:
    """Each vehicle whose column stays occupied is held, saying what is below it."""
    with np.errstate(invalid="ignore"):
        down = view.relative_altitude <= AIRBORNE_ABOVE
    for k, j in blocked.items():
        sid, below = view.sysids[k], view.sysids[j]
        why = (
            "is down below it: landing would put it on top"
            if down[j]
            else f"({view.states[j]}) is below it and is not landing"
        )
        yield Emit(
            "held",
            f"vehicle {sid} held in the air, not landed: vehicle {below} "
            f"{why} (within {radius:g} m)",
            sid,
            "warning",
            {"below": below},
        )
    yield from hold([k for k in blocked if view.armed[k]])


def bring_down(ks: Sequence[int], action: str) -> Plan:
    """LAND or RTL each, asked again in whole rounds while unanswered; stop its setpoint
    stream; wait until it is disarmed."""
    verb = Verb.LAND if action == "land" else Verb.RTL
    yield SetState(tuple(ks), VehicleState.LANDING if action == "land" else VehicleState.RETURNING)
    done: dict[int, bool] = yield Command(tuple(ks), verb)
    for _ in range(BRING_DOWN_ROUNDS - 1):
        # A command that went unanswered through all its tries (a long radio fade)
        # leaves an armed vehicle in the air: ask again, a few whole rounds.
        view: EndView = yield Observe()
        again = [k for k, ok in done.items() if not ok and view.armed[k]]
        if not again:
            break
        done = done | (yield Command(tuple(again), verb))
    yield StopStreams(tuple(ks))
    down: dict[int, bool] = yield Command(tuple(ks), Verb.WAIT_DOWN)
    landed = tuple(k for k in ks if down.get(k))
    if landed:
        yield SetState(landed, VehicleState.LANDED)


def hear_the_silent(rules: EndRules) -> Plan:
    """Before the end is judged, listen up to END_LISTEN link timeouts for every vehicle
    armed during the flight that is not heard now: one in a radio fade as the last
    vehicle lands would otherwise end "state unknown" although it is down (the
    bursty-loss study, docs/reliability.md)."""
    view: EndView = yield Observe()
    judged = judged_at_end(view.states, view.ever_armed)
    waiting = silent(view, judged, rules.link_timeout)
    if not waiting:
        return
    wait = END_LISTEN * rules.link_timeout
    ids = [view.sysids[k] for k in waiting]
    yield Emit("end-listen", f"waiting up to {wait:g} s to hear vehicles {ids} before the end")
    yield Listen(judged, rules.link_timeout, wait)


def silent(view: EndView, judged: np.ndarray, timeout: float) -> list[int]:
    """The judged vehicles not heard for ``timeout`` or longer."""
    return np.flatnonzero(judged & (view.heard_age >= timeout)).tolist()


@dataclass(frozen=True)
class LeaveNow:
    """What a second abort does, as vehicle indices: left to the landing or return under
    way, sent LAND where they are, sent a hold (a vehicle below them)."""

    landing: list[int]
    land: list[int]
    hold: list[int]


def leave_now(
    modes: Sequence[str],
    states: Sequence[VehicleState],
    armed: Sequence[bool],
    ned: np.ndarray | None,
    radius: float,
    *,
    unjudged: bool = False,
) -> LeaveNow:
    """One command per vehicle and no wait: a vehicle already landing or returning (its
    HEARTBEAT shows LAND or RTL, or we sent it one) is left to it; every other armed
    vehicle is sent LAND where it is, unless a vehicle is below it within ``radius`` (it
    would descend onto it): that one is sent a hold. Disarmed vehicles get nothing.
    ``ned`` None (no plan yet): LAND; ``unjudged`` (the positions failed): hold."""
    down_states = (VehicleState.LANDING, VehicleState.RETURNING)
    up = [k for k, a in enumerate(armed) if a]
    landing = [k for k in up if modes[k] in ("LAND", "RTL") or states[k] in down_states]
    rest = [k for k in up if k not in landing]
    if unjudged and rest:
        return LeaveNow(landing, [], rest)
    if not rest or ned is None:
        return LeaveNow(landing, rest, [])
    land, blocked = clear_to_land(ned, rest, radius)
    return LeaveNow(landing, land, list(blocked))


@dataclass
class DownWatch:
    """Whether a vehicle on its way down has stalled: it is given up on after
    END_NO_PROGRESS vehicle seconds without progress, where progress is a new extreme
    by END_PROGRESS metres: lower than it has been (a descent), higher (an RTL's climb),
    or farther from where the watch began (an RTL's way home). A landing, or an RTL's
    climb, return and descent, of any length, is followed.

    Extremes, not movement: a vehicle holding in the air wanders (PX4's estimate against
    its truth, wind, a GPS fix) by more than END_PROGRESS, so "moved by half a metre"
    reset the wait for ever. A sweep of bursty links found one such vehicle, armed in
    PX4's hold after its OFFBOARD was lost, waited on for 27 000 vehicle seconds. A
    bounded wander sets its extremes in its first seconds, then stops making new ones.
    """

    ref_alt: float
    ref_at: tuple | None
    last: float
    lowest: float = field(init=False)
    highest: float = field(init=False)
    farthest: float = 0.0

    def __post_init__(self) -> None:
        self.lowest = self.highest = self.ref_alt

    def stalled(self, alt: float, at: tuple | None, now: float) -> bool:
        """Feed one look at the vehicle (vehicle time ``now``); True once it stalled."""
        if self.ref_at is None and at is not None:  # its first fix: where the way begins
            self.ref_at, self.last = at, now
            return False
        away = home_distance(at, self.ref_at)
        if (
            alt <= self.lowest - END_PROGRESS
            or alt >= self.highest + END_PROGRESS
            or away >= self.farthest + END_PROGRESS
        ):
            self.last = now
            self.lowest, self.highest = min(self.lowest, alt), max(self.highest, alt)
            self.farthest = max(self.farthest, away)
        return now - self.last > END_NO_PROGRESS


def home_distance(geodetic, home) -> float:
    """Horizontal metres from ``home`` (lat, lon, ...) to ``geodetic`` (0 where either is
    unknown): a flat-earth figure, enough to see a vehicle move."""
    if geodetic is None or home is None or math.isnan(geodetic[0]):
        return 0.0
    dn = (geodetic[0] - home[0]) * 111_320.0
    de = (geodetic[1] - home[1]) * 111_320.0 * math.cos(math.radians(home[0]))
    return math.hypot(dn, de)
