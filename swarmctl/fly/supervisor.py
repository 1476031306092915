"""The flight's decisions, as a pure supervisor over typed snapshots (no I/O, no clock).

Every control tick the async shell (:class:`~swarmctl.fly.flight.Flight`) gathers a
:class:`Snapshot` of the swarm (positions in the shared frame, ages in vehicle seconds,
modes, the setpoint stream's gaps) and hands it to :meth:`Supervisor.decide`, which
returns a :class:`Decision`: the velocities to send, the vehicles to stop commanding,
the events to report, the phase, and, when control must end, the :class:`Outcome`.
The shell applies it and owns the clock; the judgement is here and nowhere else, so it
can be tested tick by tick with made-up snapshots.

What it judges, in order:

1. **a late tick**: our own loop stalled (a blocked event loop, a GC pause, a suspended
   process): what arrived meanwhile may not be read yet, so no link is judged; every
   commanded vehicle gets a zero velocity;
2. **links**: a vehicle silent for ``failsafe.link_timeout`` is lost (policy
   ``on_link_loss``); a lost vehicle heard again is "back" and not re-used;
3. **leaving the velocity mode**: a vehicle whose setpoint stream had a gap as long as
   its autopilot's setpoint timeout (or several vehicles leaving together) left because
   of *us*: that is our own failsafe (:attr:`Outcome.STREAM_GAP`): every airborne
   vehicle is held, then landed. One vehicle leaving alone on an unbroken stream is a
   pilot's takeover: it is no longer commanded and is avoided as an obstacle;
4. **stale positions** (or no fix): hold until fresh;
5. the operator's **pause**; then the controller's step, checked against the
   **geofence** (predicted breach) and the **minimum separation** before it is sent;
6. the end of the mission (**done**) and ``flight.max_time``.

:func:`to_bring_down` and :func:`end_report` judge the end of the flight the same way:
over every vehicle that was armed during the flight, whatever state the bridge has it in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from swarmctl.fly.geofence import Geofence
from swarmctl.fly.states import OURS, Outcome, Phase, VehicleState
from swarmctl.mission.flight import FailsafeSpec

Level = Literal["info", "warning", "error"]

#: Wall seconds between two ticks beyond which our own loop was late.
LATE_TICK = 0.25
#: A setpoint gap of at least this share of the autopilot's setpoint timeout explains a
#: vehicle leaving the velocity mode (measured gaps are a tick or two short of the
#: vehicle's own view of them).
GAP_SHARE = 0.5
#: Vehicle seconds within which two vehicles leaving the velocity mode count as together.
TOGETHER = 3.0
#: A vehicle above this (m above home) is in the air.
AIRBORNE_ABOVE = 0.5


@dataclass(frozen=True)
class Notice:
    """An event the shell reports (to the log, the views, MQTT)."""

    kind: str
    message: str
    level: Level = "info"
    sysid: int | None = None
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Snapshot:
    """The swarm at one tick, every array indexed by vehicle (slot order).

    Ages and gaps are vehicle seconds (the wall times the clock's rate), so the
    failsafe limits mean the same under a SITL speedup as on a real vehicle.
    """

    t: float  # mission time: vehicle seconds since formation control started
    #: Wall seconds since the previous tick (0 for the first).
    since_last_tick: float
    rate: float  # vehicle seconds per wall second
    ned: np.ndarray  # (n, 3) north, east, down in the shared frame; NaN without a fix
    has_fix: np.ndarray  # (n,) bool
    position_age: np.ndarray  # (n,)
    heartbeat_age: np.ndarray  # (n,)
    armed: np.ndarray  # (n,) bool
    in_velocity_mode: np.ndarray  # (n,) bool
    mode: tuple[str, ...]
    relative_altitude: np.ndarray  # (n,) m above home; NaN when unknown
    #: Longest gap between two setpoints sent to each vehicle, recently (vehicle s).
    stream_gap: np.ndarray  # (n,)

    @property
    def n(self) -> int:
        return len(self.ned)


@dataclass(frozen=True)
class Policy:
    """What the mission says the supervisor should do, and what each vehicle tolerates."""

    failsafe: FailsafeSpec
    sysids: tuple[int, ...]
    #: Per vehicle: the mode that follows our setpoints, and how long it does so without one.
    velocity_mode: tuple[str, ...]
    setpoint_timeout: np.ndarray  # (n,) vehicle seconds
    altitudes: np.ndarray  # (n,) target altitude of each vehicle (m above the origin)
    rate: float = 10.0  # control ticks per vehicle second
    max_time: float = np.inf
    altitude_gain: float = 1.0
    max_climb: float = 1.0
    geofence: Geofence | None = None

    def late_after(self, clock_rate: float) -> float:
        """Wall seconds between ticks beyond which a tick is late."""
        return max(LATE_TICK, 5.0 / (self.rate * clock_rate))


class Controller(Protocol):
    """What the supervisor needs of the formation controller (FormationControl)."""

    formed_at: float | None
    t_prev: float | None

    def step(self, t: float, x: np.ndarray, foreign: np.ndarray | None = None) -> Any: ...

    def retire(self, index: int, x: np.ndarray) -> None: ...


@dataclass
class Decision:
    """What one tick does. ``targets[j]`` gets ``velocity[j]`` (NED m/s)."""

    targets: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: Vehicles no longer commanded from now on (they leave the setpoint stream).
    retired: list[int] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)
    #: The flight's phase from now on (None: unchanged).
    phase: Phase | None = None
    #: The phase this tick is logged under (None: the tick is not logged).
    log_phase: Phase | None = None
    step: Any = None
    separation: float | None = None
    outcome: Outcome | None = None
    late: bool = False

    def stop(self, ks: Sequence[int]) -> None:
        self.targets = np.asarray(list(ks), dtype=int)
        self.velocity = np.zeros((len(self.targets), 3))

    def notice(self, kind: str, message: str, level: Level = "info", **data: Any) -> None:
        sysid = data.pop("sysid", None)
        self.notices.append(Notice(kind, message, level, sysid, data))


class Supervisor:
    """The judgement state of one flight: each vehicle's state and who is commanded.

    The shell sets vehicle states through take-off (:meth:`set_state`), then hands over
    the controller with :meth:`start_control`; from then on only :meth:`decide`, the
    operator's verbs (:meth:`pause`, :meth:`resume`, :meth:`request`) and the end
    change them.
    """

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        n = len(policy.sysids)
        self.states: list[VehicleState] = [VehicleState.CONNECTED] * n
        self.commanded: list[int] = []
        self.control: Controller | None = None
        self.late_ticks = 0
        self.paused_at: float | None = None
        self.requested: Outcome | None = None
        self._stale_since: float | None = None
        #: (vehicle, mission time) of recent single takeovers.
        self._takeovers: list[tuple[int, float]] = []

    @property
    def n(self) -> int:
        return len(self.states)

    def set_state(self, k: int, state: VehicleState) -> None:
        self.states[k] = state

    def start_control(self, control: Controller) -> None:
        self.control = control
        self.commanded = list(range(self.n))
        self.states = [VehicleState.CONTROLLED] * self.n

    # --- operator verbs (read on the next tick) -----------------------------------------
    def pause(self, t: float) -> None:
        self.paused_at = t

    def resume(self) -> float:
        """Unpause; returns when the pause began."""
        began, self.paused_at = self.paused_at, None
        return began

    def request(self, outcome: Outcome) -> None:
        self.requested = outcome

    # --- one tick -----------------------------------------------------------------------
    def decide(self, s: Snapshot) -> Decision:
        d = Decision()
        if self.requested is not None:
            d.outcome = self.requested
            return d
        if s.since_last_tick > self.policy.late_after(s.rate):
            self.late_ticks += 1
            d.late = True
            d.stop(self.commanded)
            return d
        outcome = self._judge_links(s, d)
        if outcome is not None:
            d.outcome = outcome
            return d
        if not self.commanded:
            d.outcome = Outcome.NO_VEHICLES
            return d
        self._control(s, d)
        return d

    def _control(self, s: Snapshot, d: Decision) -> None:
        p, fs = self.policy, self.policy.failsafe
        idx = np.array(self.commanded)
        commanded = np.zeros(s.n, dtype=bool)
        commanded[idx] = True
        ne, up = s.ned[:, :2], -s.ned[:, 2]

        stale = (s.position_age[idx] > fs.stale_after) | ~s.has_fix[idx]
        if stale.any():
            if self._stale_since is None:
                self._stale_since = s.t
                old = [p.sysids[k] for k in idx[stale]]
                d.notice("stale", f"stale position from {old}: holding", "warning", sysids=old)
            d.stop(idx)
            d.phase = d.log_phase = Phase.STALE_HOLD
            return
        if self._stale_since is not None:
            d.notice("fresh", "positions fresh again: control resumes")
            self._stale_since = None

        v_up = altitude_hold(p.altitudes[idx], up[idx], p.altitude_gain, p.max_climb)
        if self.paused_at is not None:
            d.targets = idx
            d.velocity = np.column_stack([np.zeros((len(idx), 2)), -v_up])
            self.control.t_prev = s.t  # the controller does not integrate the pause
            d.phase = d.log_phase = Phase.PAUSED
            return

        visible = self._visible(s, commanded)
        foreign = np.flatnonzero(visible)
        step = self.control.step(s.t, ne[idx], ne[foreign] if len(foreign) else None)
        d.step = step

        if p.geofence is not None:
            breach = p.geofence.predicted(ne[idx], up[idx], step.v, v_up)
            bad = [(p.sysids[k], w) for k, w in zip(idx, breach, strict=True) if w]
            if bad:
                text = "; ".join(
                    f"vehicle {sid} would be {', '.join(map(str, w))}" for sid, w in bad
                )
                d.notice(
                    "geofence",
                    f"predicted geofence breach: {text}",
                    "error",
                    sysids=[sid for sid, _ in bad],
                )
                d.log_phase = Phase.FAILSAFE_HOLD
                d.outcome = Outcome.FAILSAFE_HOLD
                return
        if fs.min_separation > 0:
            seen = np.flatnonzero(commanded | visible)
            if len(seen) > 1:
                pts = np.column_stack([ne[seen], up[seen]])
                dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
                dist[np.diag_indices(len(seen))] = np.inf
                d.separation = float(dist.min())
                if d.separation < fs.min_separation:
                    a, b = np.unravel_index(dist.argmin(), dist.shape)
                    pair = [p.sysids[seen[a]], p.sysids[seen[b]]]
                    d.notice(
                        "separation",
                        f"vehicles {pair[0]} and {pair[1]} are {d.separation:.2f} m "
                        f"apart (< {fs.min_separation:g} m)",
                        "error",
                        sysids=pair,
                    )
                    d.log_phase = Phase.FAILSAFE_HOLD
                    d.outcome = Outcome.FAILSAFE_HOLD
                    return

        d.targets = idx
        d.velocity = np.column_stack([step.v, -v_up])
        d.phase = d.log_phase = Phase(step.phase)
        if step.reached and self.control.formed_at == s.t:
            d.notice("formed", f"formation reached at t = {s.t:.1f} s", formed_at=s.t)
        if step.done:
            d.outcome = Outcome.DONE
        elif s.t > p.max_time:
            d.notice("max-time", f"formation control ran {p.max_time:g} s: ending", "warning")
            d.outcome = Outcome.MAX_TIME

    def _visible(self, s: Snapshot, commanded: np.ndarray) -> np.ndarray:
        """Vehicles we see flying but do not command: obstacles, and in the separation check."""
        fs = self.policy.failsafe
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        return (
            ~commanded
            & (s.position_age < fs.link_timeout)
            & (s.heartbeat_age < fs.link_timeout)
            & flying
        )

    def heard_again(self, s: Snapshot) -> tuple[list[int], list[Notice]]:
        """Lost vehicles heard again become "back": not re-used, but ours to land at the
        end. Also for the end itself, where a vehicle lost in a stall may be back.
        Returns those vehicles and the notices naming them."""
        d = Decision()
        return self._back(s, d), d.notices

    def _back(self, s: Snapshot, d: Decision) -> list[int]:
        p, fs = self.policy, self.policy.failsafe
        back = []
        for k in range(s.n):
            fresh = s.position_age[k] < fs.stale_after and s.heartbeat_age[k] < min(
                fs.link_timeout, 2.0
            )
            if self.states[k] == VehicleState.LOST and fresh:
                self.states[k] = VehicleState.BACK
                back.append(k)
                d.notice(
                    "vehicle-back",
                    f"vehicle {p.sysids[k]} is heard again; it is not re-used",
                    "warning",
                    sysid=p.sysids[k],
                )
        return back

    def _judge_links(self, s: Snapshot, d: Decision) -> Outcome | None:
        p, fs = self.policy, self.policy.failsafe
        self._back(s, d)
        for k in list(self.commanded):
            if s.heartbeat_age[k] > fs.link_timeout or s.position_age[k] > fs.link_timeout:
                what = "heartbeat" if s.heartbeat_age[k] > fs.link_timeout else "position"
                self._retire(k, s, d, VehicleState.LOST)
                d.notice(
                    "vehicle-lost",
                    f"vehicle {p.sysids[k]}: no {what} for {fs.link_timeout:g} s "
                    f"(policy: {fs.on_link_loss})",
                    "error",
                    sysid=p.sysids[k],
                )
                if fs.on_link_loss == "hold":
                    return Outcome.FAILSAFE_HOLD
                if fs.on_link_loss == "land":
                    return Outcome.LAND_ALL
        return self._judge_modes(s, d)

    def _judge_modes(self, s: Snapshot, d: Decision) -> Outcome | None:
        """Vehicles that left the velocity mode: our own failure, or a pilot's takeover."""
        p = self.policy
        left = [k for k in self.commanded if not (s.in_velocity_mode[k] and s.armed[k])]
        if not left:
            return None
        self._takeovers = [(k, t) for k, t in self._takeovers if s.t - t <= TOGETHER]
        ours = [k for k in left if s.stream_gap[k] >= GAP_SHARE * p.setpoint_timeout[k]]
        together = len(left) + len(self._takeovers) >= 2
        if ours or together:
            earlier = [k for k, _ in self._takeovers]
            who = sorted(left + earlier)
            for k in earlier:  # re-read as ours: brought down with the others at the end
                self.states[k] = VehicleState.CONTROLLED
            gap = float(s.stream_gap[who].max())
            why = (
                f"our setpoint stream stalled for {gap:.2f} s"
                if ours
                else f"{len(who)} vehicles left at once (stream gap {gap:.2f} s)"
            )
            sysids = [p.sysids[k] for k in who]
            modes = ", ".join(f"{p.sysids[k]}: {s.mode[k] or 'unknown'}" for k in who)
            d.notice(
                "stream-gap",
                f"vehicles {sysids} left {p.velocity_mode[who[0]]} ({modes}): {why}; "
                "our own failsafe: holding every airborne vehicle, then landing",
                "error",
                sysids=sysids,
                gap=gap,
            )
            d.log_phase = Phase.FAILSAFE_HOLD
            return Outcome.STREAM_GAP
        (k,) = left
        self._retire(k, s, d, VehicleState.TAKEN_OVER)
        self._takeovers.append((k, s.t))
        d.notice(
            "takeover",
            f"vehicle {p.sysids[k]} left {p.velocity_mode[k]} "
            f"(now {s.mode[k] or 'unknown'}, {'armed' if s.armed[k] else 'disarmed'}): "
            "no longer commanded, avoided as an obstacle",
            "warning",
            sysid=p.sysids[k],
        )
        return None

    def _retire(self, k: int, s: Snapshot, d: Decision, state: VehicleState) -> None:
        j = self.commanded.index(k)
        x = s.ned[self.commanded, :2]
        self.commanded.remove(k)
        self.states[k] = state
        d.retired.append(k)
        if self.commanded and self.control is not None:
            self.control.retire(j, x)


def altitude_hold(target: np.ndarray, up: np.ndarray, gain: float, max_climb: float) -> np.ndarray:
    """Climb rate (m/s, up) that brings each vehicle to its layer (P, saturated)."""
    return np.clip(gain * (target - up), -max_climb, max_climb)


# --- the end ------------------------------------------------------------------------------
def to_bring_down(states: Sequence[VehicleState], armed: np.ndarray) -> list[int]:
    """The vehicles the end action lands (or returns): those we fly, and any other we
    have that is armed (not yet commanded, or lost and heard again). A pilot's vehicle
    (taken over) and a vehicle not heard (lost) are not ours to command."""
    waiting = (VehicleState.CONNECTED, VehicleState.READY, VehicleState.BACK)
    return [k for k, st in enumerate(states) if st in OURS or (st in waiting and bool(armed[k]))]


@dataclass(frozen=True)
class VehicleEnd:
    """One vehicle at the end of a flight: the bridge's state and the telemetry's truth."""

    sysid: int
    state: VehicleState
    landed: bool  # on the ground and disarmed
    #: "on the ground", "in the air", "armed on the ground" or "unknown" (not heard).
    where: str
    armed: bool
    relative_altitude: float | None
    heard: bool  # heard within failsafe.link_timeout

    def to_dict(self) -> dict[str, Any]:
        return {
            "sysid": self.sysid,
            "state": str(self.state),
            "landed": self.landed,
            "where": self.where,
            "armed": self.armed,
            "relative_altitude": self.relative_altitude,
            "heard": self.heard,
        }


def end_report(
    sysids: Sequence[int],
    states: Sequence[VehicleState],
    ever_armed: np.ndarray,
    armed: np.ndarray,
    relative_altitude: np.ndarray,
    heartbeat_age: np.ndarray,
    link_timeout: float,
) -> tuple[bool, list[VehicleEnd], list[Notice]]:
    """Whether every vehicle armed during the flight is down and disarmed, each one's
    end, and a warning naming each that is not (in the air, armed, or not heard).

    ``states`` are the bridge's; the truth is the telemetry: a vehicle the bridge
    stopped commanding (taken over, lost and back) is judged like any other.
    """
    ends: list[VehicleEnd] = []
    notices: list[Notice] = []
    for k, sid in enumerate(sysids):
        st = states[k]
        if not (ever_armed[k] or st in OURS):
            continue
        heard = bool(heartbeat_age[k] < link_timeout)
        alt = None if np.isnan(relative_altitude[k]) else float(relative_altitude[k])
        is_armed = bool(armed[k])
        if heard and not is_armed:
            ends.append(VehicleEnd(sid, st, True, "on the ground", False, alt, True))
            continue
        if not heard:
            where = "unknown"
            what = f"vehicle {sid} ({st}) not heard for {heartbeat_age[k]:.1f} s: state unknown"
        elif alt is not None and alt > AIRBORNE_ABOVE:
            where = "in the air"
            what = f"vehicle {sid} ({st}) is armed and in the air at {alt:.1f} m"
        else:
            where = "armed on the ground"
            what = f"vehicle {sid} ({st}) is still armed on the ground"
        ends.append(VehicleEnd(sid, st, False, where, is_armed, alt, heard))
        notices.append(Notice("not-landed", what, "warning", sid, {"where": where}))
    return all(e.landed for e in ends), ends, notices
