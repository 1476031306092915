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
2. **links** (:mod:`~swarmctl.fly.links`): a vehicle whose position is silent for
   ``failsafe.link_timeout`` is lost (policy ``on_link_loss``); a lost vehicle heard
   again is "back";
3. **leaving the velocity mode** (:mod:`~swarmctl.fly.links`): a vehicle whose setpoint
   stream had a gap as long as its autopilot's setpoint timeout (or several vehicles
   leaving together) left because of *us*: that is our own failsafe
   (:attr:`Outcome.STREAM_GAP`): every airborne vehicle is held, then landed. One
   vehicle leaving alone on an unbroken stream is a pilot's takeover: it is no longer
   commanded and is avoided as an obstacle;
4. **healing** (:mod:`~swarmctl.fly.healing`): vehicles on their way back or out, low
   batteries and retires leaving, rejoins, spares taking vacated slots;
5. **stale positions** (or no fix): hold until fresh;
6. the operator's **pause**; then the controller's step, checked against the
   **geofence** (predicted breach) and the **minimum separation** before it is sent;
7. the end of the mission (**done**) and ``flight.max_time`` (a 3D formation flies its
   landing layout first, :mod:`~swarmctl.fly.landing_order`);
8. the velocities of the vehicles coming back or leaving (:mod:`~swarmctl.fly.healing`).

The parts each read alone: the tick's records (:mod:`~swarmctl.fly.snapshot`), the
arithmetic (:mod:`~swarmctl.fly.geometry`), the landing order
(:mod:`~swarmctl.fly.landing_order`), and the end's judgement
(:mod:`~swarmctl.fly.verdict`: :func:`to_bring_down`, :func:`end_report`, over every
vehicle armed during the flight, whatever state the bridge has it in). Their names are
re-exported here, where the shell and the tests have always found them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmctl.control.frames import controller_frame, up
from swarmctl.fly.geometry import (  # noqa: F401  (re-exported)
    CLOSEST_PAIR_DENSE_MAX,
    NEAR_TIE,
    altitude_hold,
    climb_limited,
    closest_pair,
    hold_at,
)
from swarmctl.fly.healing import Healing
from swarmctl.fly.landing_order import (  # noqa: F401  (re-exported)
    BELOW_MARGIN,
    LAYOUT_GAIN,
    WHY_LAYOUT,
    LandingLayout,
    clear_to_land,
    landing_layout,
    takeoff_waves,
)
from swarmctl.fly.links import (  # noqa: F401  (re-exported)
    GAP_LOOKBACK,
    GAP_SHARE,
    LINK_LOSS_OUTCOME,
    SILENCE_SHARE,
    TOGETHER,
    LinkJudge,
)
from swarmctl.fly.snapshot import (  # noqa: F401  (re-exported)
    AIRBORNE_ABOVE,
    LATE_TICK,
    Controller,
    Decision,
    Notice,
    Policy,
    Snapshot,
)
from swarmctl.fly.states import Outcome, Phase, VehicleState
from swarmctl.fly.verdict import (  # noqa: F401  (re-exported)
    VehicleEnd,
    end_report,
    judged_at_end,
    to_bring_down,
)

#: The operator's pause holds each vehicle at a point, not with a zero velocity alone: a
#: zero setpoint leaves PX4's velocity integrator to unwind over ~7 s (its PI loop against
#: drag, docs/sitl.md "Velocity response"), and the calibrated stand-in, at 2.5 m/s when
#: paused, still crept at 0.2 m/s 5 s later, 3.5 m on, and 0.1 m/s after 10 s. The point
#: is PAUSE_LEAD seconds of its velocity ahead (a point it passes as it brakes, so the
#: pull starts as a brake, not as a push); the pull PAUSE_GAIN (1/s; damping ~0.7 against
#: a 0.6 s velocity loop) capped at PAUSE_SPEED (m/s). Measured (the same pause, rect4 at
#: 2.5 m/s): PX4 stops 1.9 m on within 2 s and settles 0.6 m back; ArduCopter likewise.
PAUSE_LEAD = 0.5
PAUSE_GAIN = 0.8
PAUSE_SPEED = 1.0


@dataclass
class _Tick:
    """The values one tick's guards share (:meth:`Supervisor._control`): the snapshot,
    the commanded vehicles, positions and velocities in the controller's frame, and what
    the command guard asks for (``v_ne``, ``v_up``, the controller's ``step``)."""

    s: Snapshot
    idx: np.ndarray
    commanded: np.ndarray  # (n,) bool
    ne: np.ndarray
    up: np.ndarray
    x: np.ndarray
    vel: np.ndarray
    v_ne: np.ndarray | None = None
    v_up: np.ndarray | None = None
    step: Any = None

    @classmethod
    def of(cls, s: Snapshot, idx: np.ndarray, x: np.ndarray, vel: np.ndarray) -> _Tick:
        commanded = np.zeros(s.n, dtype=bool)
        commanded[idx] = True
        return cls(s, idx, commanded, s.ned[:, :2], up(s.ned), x, vel)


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
        #: (n, d) where each vehicle holds while paused (NaN: not fixed yet).
        self._held: np.ndarray | None = None
        self.requested: Outcome | None = None
        #: An operator's land of a 3D formation, to fly via the landing layout.
        self.land_requested = False
        self._stale_since: float | None = None
        #: A 3D formation's flight to its landing layout, once the mission is done.
        self.layout: LandingLayout | None = None
        #: The outcome once the landing layout is reached (done, or max-time).
        self.layout_ending = Outcome.DONE
        #: The link judgement (lost, back, takeovers) and the healing (rejoin, spares,
        #: leaving), each over this supervisor's roster (who is flown, in what state).
        self.links = LinkJudge(self)
        self.healing = Healing(self)

    @property
    def n(self) -> int:
        return len(self.states)

    def set_state(self, k: int, state: VehicleState) -> None:
        self.states[k] = state

    def start_control(self, control: Controller) -> None:
        """Control starts: every vehicle but the spares is flown (they stay ready)."""
        self.control = control
        spares = set(self.policy.spares)
        self.commanded = [k for k in range(self.n) if k not in spares]
        self.states = [
            VehicleState.SPARE if k in spares else VehicleState.CONTROLLED for k in range(self.n)
        ]

    @property
    def altitudes(self) -> np.ndarray:
        """Each vehicle's altitude layer: the plan's, a launched spare the vacated one's."""
        return self.healing.altitudes

    # --- operator verbs (read on the next tick) -----------------------------------------
    def pause(self, t: float) -> None:
        self.paused_at = t
        self._held = None

    def resume(self) -> float:
        """Unpause; returns when the pause began."""
        began, self.paused_at = self.paused_at, None
        self._held = None
        return began

    def _pause_points(self, idx: np.ndarray, x: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Where each commanded vehicle holds during the pause, fixed on the first paused
        tick it is seen in (:data:`PAUSE_LEAD`: where it would stop)."""
        if self._held is None:
            self._held = np.full((self.n, x.shape[1]), np.nan)
        points = self._held[idx]
        new = np.isnan(points).any(axis=1)
        if new.any():
            lead = np.nan_to_num(np.asarray(vel, float)[new]) * PAUSE_LEAD
            self._held[idx[new]] = x[new] + lead
        return self._held[idx]

    def request(self, outcome: Outcome) -> None:
        """An operator's end. A 3D formation asked to land first flies its landing layout
        (a stack would otherwise leave all but its lowest vehicles held in the air)."""
        p = self.policy
        layered = p.dim == 3 and p.launch is not None and self.control is not None
        if outcome == Outcome.LAND_ALL and layered and self.layout is None:
            self.land_requested = True
            return
        self.requested = outcome

    # --- one tick -----------------------------------------------------------------------
    def decide(self, s: Snapshot) -> Decision:
        """One tick, judged in the module's order: the first part to end the tick (an
        outcome, a late tick) leaves the later ones unasked, so their state is as it was."""
        d = Decision()
        if self.requested is not None:
            d.outcome = self.requested
            return d
        if s.since_last_tick > self.policy.late_after(s.rate):
            self.late_ticks += 1
            d.late = True
            d.stop(self.commanded)
            return d
        outcome = self.links.judge(s, d, self.healing.joined_at)
        if outcome is not None:
            d.outcome = outcome
            return d
        self.healing.judge(s, d)
        if not self.commanded:
            d.outcome = Outcome.NO_VEHICLES
            return d
        self._control(s, d)
        if d.outcome is None:
            self.healing.fly(s, d)
        return d

    def _control(self, s: Snapshot, d: Decision) -> None:
        """The control path as a chain of guards: each may end the tick (it returns the
        decision), or passes on (None) what it added to ``d`` and the tick's values."""
        c = _Tick.of(s, np.array(self.commanded), *self.frame(s))
        guards = (
            self._stale_gate,
            self._landing_request,
            self._pause,
            self._command,
            self._climb_limit,
            self._geofence,
            self._separation,
            self._finish,
        )
        for guard in guards:
            if guard(c, d) is not None:
                return

    def _stale_gate(self, c: _Tick, d: Decision) -> Decision | None:
        """Any commanded vehicle's position stale (or no fix): everyone stops and waits."""
        p, s, idx = self.policy, c.s, c.idx
        stale = (s.position_age[idx] > p.failsafe.stale_after) | ~s.has_fix[idx]
        if stale.any():
            if self._stale_since is None:
                self._stale_since = s.t
                old = [p.sysids[k] for k in idx[stale]]
                d.notice("stale", f"stale position from {old}: holding", "warning", sysids=old)
            d.stop(idx)
            d.phase = d.log_phase = Phase.STALE_HOLD
            return d
        if self._stale_since is not None:
            d.notice("fresh", "positions fresh again: control resumes")
            self._stale_since = None
        return None

    def _landing_request(self, c: _Tick, d: Decision) -> Decision | None:
        """An operator's land of a 3D formation: it flies its landing layout first."""
        if self.land_requested and self.layout is None:
            self.land_requested = False
            self.paused_at = None
            self._start_layout(c.s, c.idx, c.x[c.idx], d, Outcome.LAND_ALL)
        return None

    def _pause(self, c: _Tick, d: Decision) -> Decision | None:
        """Paused (and not flying the landing layout): each vehicle holds where it would
        stop; the controller does not integrate the pause."""
        if self.paused_at is None or self.layout is not None:
            return None
        p, idx = self.policy, c.idx
        held = self._pause_points(idx, c.x[idx], c.vel[idx])
        pull = hold_at(held, c.x[idx], PAUSE_GAIN, PAUSE_SPEED)
        if p.dim == 3:  # a pause holds a 3D formation where it is, within the climb limit
            v_up = np.clip(pull[:, 2], -p.max_climb, p.max_climb)
        else:
            v_up = altitude_hold(self.altitudes[idx], c.up[idx], p.altitude_gain, p.max_climb)
        d.targets = idx
        d.velocity = np.column_stack([pull[:, :2], -v_up])
        self.control.hold(c.s.t)
        d.phase = d.log_phase = Phase.PAUSED
        return d

    def _command(self, c: _Tick, d: Decision) -> Decision | None:
        """The velocities asked for: the landing layout's, or the controller's step (a 2D
        formation holds its altitude layers)."""
        p, s, idx = self.policy, c.s, c.idx
        if self.layout is not None:  # a 3D formation on its way to the landing layout
            c.v_ne, c.v_up = self.layout.command(s.t, c.x[idx], p.max_climb)
            return None
        # A vehicle on its way back is no obstacle for the leader (it comes to the
        # formation); the separation check still sees it.
        coming = np.zeros(s.n, dtype=bool)
        coming[list(self.healing.approaches)] = True
        foreign = np.flatnonzero(self._visible(s, c.commanded) & ~coming)
        c.step = d.step = self.control.step(
            s.t,
            c.x[idx],
            c.x[foreign] if len(foreign) else None,
            velocity=c.vel[idx],
            age=s.position_age[idx],
        )
        v = np.asarray(c.step.v, dtype=float)
        if p.dim == 3:  # the vertical from the formation (limited by _climb_limit)
            c.v_ne, c.v_up = v[:, :2], v[:, 2]
        else:
            c.v_ne = v
            c.v_up = altitude_hold(self.altitudes[idx], c.up[idx], p.altitude_gain, p.max_climb)
        return None

    def _climb_limit(self, c: _Tick, d: Decision) -> Decision | None:
        """A 3D formation's step within the climb limit, scaled as one (:func:`climb_limited`)."""
        if self.policy.dim == 3 and c.step is not None:
            v = climb_limited(np.column_stack([c.v_ne, c.v_up]), self.policy.max_climb)
            c.v_ne, c.v_up = v[:, :2], v[:, 2]
        return None

    def _geofence(self, c: _Tick, d: Decision) -> Decision | None:
        """A predicted geofence breach of the velocities asked for: failsafe hold."""
        p, idx = self.policy, c.idx
        if p.geofence is None:
            return None
        goal = None
        if self.layout is not None:  # flying to its launch spot: it brakes there
            row = {int(k): j for j, k in enumerate(self.layout.vehicles)}
            if all(int(k) in row for k in idx):
                goal = self.layout.goal[[row[int(k)] for k in idx], :2]
        breach = p.geofence.predicted(c.ne[idx], c.up[idx], c.v_ne, c.v_up, goal)
        bad = [(p.sysids[k], w) for k, w in zip(idx, breach, strict=True) if w]
        if not bad:
            return None
        text = "; ".join(f"vehicle {sid} would be {', '.join(map(str, w))}" for sid, w in bad)
        d.notice(
            "geofence",
            f"predicted geofence breach: {text}",
            "error",
            sysids=[sid for sid, _ in bad],
        )
        d.log_phase = Phase.FAILSAFE_HOLD
        d.outcome = Outcome.FAILSAFE_HOLD
        return d

    def _separation(self, c: _Tick, d: Decision) -> Decision | None:
        """Two vehicles (commanded, or seen flying) closer than the minimum: failsafe hold."""
        p, fs = self.policy, self.policy.failsafe
        if fs.min_separation <= 0:
            return None
        seen = np.flatnonzero(c.commanded | self._visible(c.s, c.commanded))
        if len(seen) <= 1:
            return None
        d.separation, a, b = closest_pair(np.column_stack([c.ne[seen], c.up[seen]]))
        if d.separation >= fs.min_separation:
            return None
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
        return d

    def _finish(self, c: _Tick, d: Decision) -> Decision | None:
        """Send the velocities; then the landing layout's progress, or the step's phase,
        the formed notice and the orderly ends (done, max-time)."""
        p, s, idx = self.policy, c.s, c.idx
        d.targets = idx
        d.velocity = np.column_stack([c.v_ne, -c.v_up])
        if c.step is None:
            self._layout_progress(s, c.x[idx], d)
            return d
        d.phase = d.log_phase = Phase(c.step.phase)
        if c.step.reached and self.control.formed_at == s.t:
            d.notice("formed", f"formation reached at t = {s.t:.1f} s", formed_at=s.t)
        ending = None
        if c.step.done:
            ending = Outcome.DONE
        elif s.t > p.max_time:
            d.notice("max-time", f"formation control ran {p.max_time:g} s: ending", "warning")
            ending = Outcome.MAX_TIME
        if ending is not None and p.dim == 3 and p.launch is not None:
            # A 3D formation may stack vehicles in columns: land from the layout, where
            # none shares a column, whichever orderly end this is.
            self._start_layout(s, idx, c.x[idx], d, ending)
        else:
            d.outcome = ending
        return d

    def _start_layout(
        self, s: Snapshot, idx: np.ndarray, x: np.ndarray, d: Decision, ending: Outcome
    ) -> None:
        """The mission is done (or out of time): fly the 3D formation to its landing
        layout first; ``ending`` is the outcome once it is reached."""
        p = self.policy
        self.layout_ending = ending
        self.layout = landing_layout(
            s.t, idx, x, p.launch, p.altitudes, p.layout_speed, p.max_climb, p.tolerance
        )
        d.phase = Phase.TO_LANDING
        lay = self.layout
        d.notice(
            "landing-layout",
            f"{WHY_LAYOUT.get(ending, str(ending))}: flying to the "
            f"landing layout (each vehicle over a launch spot "
            f"at its layer, {lay.duration:.1f} s in step; straight-line clearance "
            f"{lay.clearance:.1f} m), then landing",
            goals=lay.goal.tolist(),
            duration=lay.duration,
            clearance=lay.clearance,
        )

    def _layout_progress(self, s: Snapshot, x: np.ndarray, d: Decision) -> None:
        lay = self.layout
        d.phase = d.log_phase = Phase.TO_LANDING
        if lay.reached(s.t, x):
            d.notice("landing-layout-reached", "landing layout reached: landing")
            d.outcome = self.layout_ending
        elif s.t > lay.deadline:
            d.notice(
                "landing-layout",
                f"landing layout not reached by t = {lay.deadline:.1f} s: holding, then "
                "landing in a safe order",
                "error",
            )
            d.log_phase = Phase.FAILSAFE_HOLD
            d.outcome = Outcome.FAILSAFE_HOLD

    def _visible(self, s: Snapshot, commanded: np.ndarray) -> np.ndarray:
        """Vehicles we see flying but do not command: obstacles, and in the separation check."""
        fs = self.policy.failsafe
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        return (
            ~commanded
            & (s.position_age < fs.link_timeout)
            & (s.heard_age < fs.link_timeout)
            & flying
        )

    def heard_again(self, s: Snapshot) -> tuple[list[int], list[Notice]]:
        """Lost vehicles heard again become "back": not re-used, but ours to land at the
        end. Also for the end itself, where a vehicle lost in a stall may be back.
        Returns those vehicles and the notices naming them."""
        d = Decision()
        return self.links.back(s, d), d.notices

    # --- the Roster the parts share (swarmctl.fly.snapshot.Roster) ------------------------
    @property
    def ending(self) -> bool:
        """Whether the end has begun: no rejoin or spare is started then."""
        return self.layout is not None or self.land_requested or self.requested is not None

    def frame(self, s: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's position and measured velocity in the controller's frame:
        [north, east] in 2D, [north, east, up] in 3D."""
        dim = self.policy.dim
        return controller_frame(s.ned, dim), controller_frame(s.measured_velocity(), dim)

    def retire(self, k: int, s: Snapshot, d: Decision, state: VehicleState) -> None:
        """``k`` is no longer commanded (now ``state``): off the landing layout and the
        controller, whose freed slot the healing keeps (:meth:`Healing.vacated`)."""
        j = self.commanded.index(k)
        x = self.frame(s)[0][self.commanded]
        if self.layout is not None:
            self.layout = self.layout.without(j)
        self.commanded.remove(k)
        self.states[k] = state
        d.retired.append(k)
        if self.commanded and self.control is not None:
            slot = self.control.retire(j, x)
            if slot is not None:
                self.healing.vacated(k, int(slot), s, state)

    # --- the healing: its bookkeeping is read as ``supervisor.healing.*`` ---------------
    def request_retire(self, k: int) -> None:
        """The operator's ``retire`` of vehicle ``k``, judged on the next tick."""
        self.healing.request_retire(k)
