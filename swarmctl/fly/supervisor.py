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
2. **links**: a vehicle whose position is silent for ``failsafe.link_timeout`` is lost (policy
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
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.control.assignment import optimal_assignment
from swarmctl.control.frames import controller_frame, up
from swarmctl.fly.events import Level
from swarmctl.fly.geofence import Geofence
from swarmctl.fly.heal import (
    RECLAIM_TIMEOUT,
    SPARE_AFTER_LOSS,
    SPARE_LAUNCH_TIMEOUT,
    Approach,
    Departure,
    RejoinStep,
    Vacancy,
    approach_command,
    column_clear,
    departure_command,
    free_layer,
    layer_is_free,
    nearest_spare,
    push_away,
)
from swarmctl.fly.states import OURS, Outcome, Phase, VehicleState
from swarmctl.mission.flight import FailsafeSpec

#: Wall seconds between two ticks beyond which our own loop was late.
LATE_TICK = 0.25
#: A setpoint gap of at least this share of the autopilot's setpoint timeout explains a
#: vehicle leaving the velocity mode (measured gaps are a tick or two short of the
#: vehicle's own view of them).
GAP_SHARE = 0.5
#: A silence of the vehicle's link (no position) of at least this share of its
#: setpoint timeout explains it leaving the velocity mode: our setpoints did not reach
#: it either (a cut link), so the autopilot's own failsafe took it, not a pilot.
SILENCE_SHARE = 0.9
#: What the swarm does when a vehicle is lost to its link (``failsafe.on_link_loss``);
#: "continue" and "rejoin" are absent: the others fly on.
LINK_LOSS_OUTCOME = {"hold": Outcome.FAILSAFE_HOLD, "land": Outcome.LAND_ALL}
#: Vehicle seconds within which two vehicles leaving the velocity mode count as together.
TOGETHER = 3.0
#: Vehicle seconds of setpoint history the snapshot's ``stream_gap`` covers (a vehicle's
#: HEARTBEAT showing it left the velocity mode arrives up to a second or two after the
#: gap; :mod:`~swarmctl.fly.sensing`). So for this long after a vehicle (re)joined the
#: formation a gap in its setpoints is not ours: it may be time it was deliberately not
#: streamed (lost, or a spare on the ground); a stall of ours shows on the others too.
GAP_LOOKBACK = 5.0
#: A vehicle above this (m above home) is in the air.
AIRBORNE_ABOVE = 0.5


@dataclass(frozen=True)
class Notice:
    """An event the shell reports (to the log, the views, MQTT)."""

    kind: str
    message: str
    level: Level = "info"
    sysid: int | str | None = None  # the vehicle's name (Policy.sysids)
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
    #: Vehicle seconds since its newest HEARTBEAT or position, whichever is newer.
    heard_age: np.ndarray  # (n,)
    armed: np.ndarray  # (n,) bool
    in_velocity_mode: np.ndarray  # (n,) bool
    mode: tuple[str, ...]
    relative_altitude: np.ndarray  # (n,) m above home; NaN when unknown
    #: Longest gap between two setpoints sent to each vehicle, recently (vehicle s).
    stream_gap: np.ndarray  # (n,)
    #: (n, 3) measured velocity, north, east, down (m/s, ``Telemetry.velocity``); NaN
    #: when unknown (None: unknown for every vehicle).
    velocity: np.ndarray | None = None
    #: Longest recent silence of each vehicle's link, no position (vehicle s); None:
    #: unknown for every vehicle.
    silence: np.ndarray | None = None
    #: (n,) each vehicle's battery (percent, NaN unknown); None: unknown for all.
    battery: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.ned)

    def measured_velocity(self) -> np.ndarray:
        """``velocity`` as an (n, 3) NED array, NaN where unknown."""
        if self.velocity is None:
            return np.full((self.n, 3), np.nan)
        return np.asarray(self.velocity, dtype=float)


@dataclass(frozen=True)
class Policy:
    """What the mission says the supervisor should do, and what each vehicle tolerates."""

    failsafe: FailsafeSpec
    #: Each vehicle's name in notices and reports: its system id, or "net:sysid" when the
    #: flight spans several MAVLink networks.
    sysids: tuple[int | str, ...]
    #: Per vehicle: the mode that follows our setpoints, and how long it does so without one.
    velocity_mode: tuple[str, ...]
    setpoint_timeout: np.ndarray  # (n,) vehicle seconds
    altitudes: np.ndarray  # (n,) target altitude of each vehicle (m above the origin)
    rate: float = 10.0  # control ticks per vehicle second
    max_time: float = np.inf
    altitude_gain: float = 1.0
    max_climb: float = 1.0
    geofence: Geofence | None = None
    #: The controller's frame: 2, [north, east] with each vehicle holding its altitude
    #: layer (``altitudes``); 3, [north, east, up] with the vertical from the formation.
    dim: int = 2
    #: (n, 2) where each vehicle (slot order) took off, [north, east] in the shared frame:
    #: a 3D formation flies there (at the ``altitudes``) before it lands.
    launch: np.ndarray | None = None
    #: Speed (m/s) of the synchronised flight to the landing layout, and how close to its
    #: place every vehicle must come (m).
    layout_speed: float = 1.0
    tolerance: float = 0.5
    #: Per vehicle: its autopilot's hold mode (a vehicle lost to its link is reclaimed
    #: only from it or the velocity mode); empty: not known, any mode but a pilot's.
    hold_mode: tuple[str, ...] = ()
    #: Horizontal distance within which one vehicle is above another (landing order).
    column_radius: float = 1.0
    #: Fastest a rejoining or departing vehicle is flown (m/s): the controller's S_max.
    approach_speed: float = 2.0
    #: The spares (vehicle indices, after the slots' vehicles): ready on the ground, not
    #: flown until one takes a vacated slot (``vehicles.spares``).
    spares: tuple[int, ...] = ()

    def late_after(self, clock_rate: float) -> float:
        """Wall seconds between ticks beyond which a tick is late."""
        return max(LATE_TICK, 5.0 / (self.rate * clock_rate))


class Controller(Protocol):
    """What the supervisor needs of the formation controller (FormationControl)."""

    formed_at: float | None

    def step(
        self,
        t: float,
        x: np.ndarray,
        foreign: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
        age: np.ndarray | None = None,
    ) -> Any: ...

    def hold(self, t: float) -> None:
        """Time up to ``t`` is not the controller's to integrate (a pause)."""

    def retire(self, index: int, x: np.ndarray) -> int | None: ...

    # Vehicles coming back (issue 24); FormationControl has them.
    def free_slots(self) -> np.ndarray: ...

    def slot_position(self, slot: int) -> np.ndarray: ...

    def slot_velocity(self) -> np.ndarray: ...

    def admit(self, slot: int, x: np.ndarray) -> None: ...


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


@dataclass
class Decision:
    """What one tick does. ``targets[j]`` gets ``velocity[j]`` (NED m/s)."""

    targets: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: Vehicles no longer commanded from now on (they leave the setpoint stream).
    retired: list[int] = field(default_factory=list)
    #: Vehicles to put back into the velocity mode (streaming first): they rejoin.
    reclaim: list[int] = field(default_factory=list)
    #: Vehicles to land now, one by one (a low battery), out of the setpoint stream.
    land: list[int] = field(default_factory=list)
    #: Vehicles to send home now (RTL), likewise.
    rtl: list[int] = field(default_factory=list)
    #: Spares to launch now: (vehicle, altitude above the origin): arm, take off
    #: vertically there, then into the velocity mode (streaming first).
    launch: list[tuple[int, float]] = field(default_factory=list)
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
        #: (n, d) where each vehicle holds while paused (NaN: not fixed yet).
        self._held: np.ndarray | None = None
        self.requested: Outcome | None = None
        #: An operator's land of a 3D formation, to fly via the landing layout.
        self.land_requested = False
        self._stale_since: float | None = None
        #: (vehicle, mission time) of recent single takeovers, and whether each one's
        #: link was silent as it left (:meth:`_link_explains`).
        self._takeovers: list[tuple[int, float]] = []
        self._silent_takeovers: dict[int, bool] = {}
        #: A 3D formation's flight to its landing layout, once the mission is done.
        self.layout: LandingLayout | None = None
        #: The outcome once the landing layout is reached (done, or max-time).
        self.layout_ending = Outcome.DONE
        #: Vehicles on their way back into the formation, and leaving it (issue 24).
        self.approaches: dict[int, Approach] = {}
        self.departures: dict[int, Departure] = {}
        #: Each vehicle's slot when it left the formation, and its rejoins so far.
        self.left_slot: dict[int, int] = {}
        self.rejoins: dict[int, int] = {}
        self._given_up: dict[int, float] = {}  # when a reclaim last failed, per vehicle
        #: Slots left for good, waiting for a spare; the layer each launched spare
        #: flies (the vacated one); the slot each spare took; the operator's retires.
        self.vacancies: list[Vacancy] = []
        self.spare_layers: dict[int, float] = {}
        self.joined: dict[int, int] = {}
        self.retiring: list[int] = []
        self._joined_at: dict[int, float] = {}  # when each vehicle last (re)joined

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
        alt = np.asarray(self.policy.altitudes, dtype=float)
        if not self.spare_layers:
            return alt
        alt = alt.copy()
        for k, layer in self.spare_layers.items():
            alt[k] = layer
        return alt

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
        self._judge_healing(s, d)
        if not self.commanded:
            d.outcome = Outcome.NO_VEHICLES
            return d
        self._control(s, d)
        if d.outcome is None:
            self._fly_healing(s, d)
        return d

    def _control(self, s: Snapshot, d: Decision) -> None:
        """The control path as a chain of guards: each may end the tick (it returns the
        decision), or passes on (None) what it added to ``d`` and the tick's values."""
        c = _Tick.of(s, np.array(self.commanded), *self._frame(s))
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
        coming[list(self.approaches)] = True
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

    def _frame(self, s: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's position and measured velocity in the controller's frame:
        [north, east] in 2D, [north, east, up] in 3D."""
        dim = self.policy.dim
        return controller_frame(s.ned, dim), controller_frame(s.measured_velocity(), dim)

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
        return self._back(s, d), d.notices

    def _back(self, s: Snapshot, d: Decision) -> list[int]:
        p, fs = self.policy, self.policy.failsafe
        back = []
        if VehicleState.LOST not in self.states:
            return back
        lost = [k for k, st in enumerate(self.states[: s.n]) if st == VehicleState.LOST]
        fresh = (np.asarray(s.position_age) < fs.stale_after) & (
            np.asarray(s.heard_age) < min(fs.link_timeout, 2.0)
        )
        for k in lost:
            if fresh[k]:
                self.states[k] = VehicleState.BACK
                back.append(k)
                d.notice(
                    "vehicle-back",
                    f"vehicle {p.sysids[k]} is heard again"
                    + ("" if fs.on_link_loss == "rejoin" else "; it is not re-used"),
                    "warning",
                    sysid=p.sysids[k],
                )
        return back

    def _judge_links(self, s: Snapshot, d: Decision) -> Outcome | None:
        p, fs = self.policy, self.policy.failsafe
        self._back(s, d)
        # Lost: no position for the link timeout (nothing heard at all, or only its
        # HEARTBEATs: a vehicle whose position does not arrive cannot be flown). Its
        # HEARTBEAT alone is no sign of life or death: at 1 Hz, a link that loses 20 %
        # of the frames loses three in a row every 20 s of four vehicles' flight.
        silent = np.asarray(s.position_age) > fs.link_timeout
        # Judged on the snapshot, each silent vehicle in commanded order (as it is met).
        lost = [k for k in self.commanded if silent[k]] if silent.any() else []
        for k in lost:
            what = "nothing heard" if s.heard_age[k] > fs.link_timeout else "no position"
            self._retire(k, s, d, VehicleState.LOST)
            d.notice(
                "vehicle-lost",
                f"vehicle {p.sysids[k]}: {what} for {fs.link_timeout:g} s "
                f"(policy: {fs.on_link_loss})",
                "error",
                sysid=p.sysids[k],
            )
            if fs.on_link_loss in LINK_LOSS_OUTCOME:
                return LINK_LOSS_OUTCOME[fs.on_link_loss]
        return self._judge_modes(s, d)

    def _judge_modes(self, s: Snapshot, d: Decision) -> Outcome | None:
        """Vehicles that left the velocity mode: our own failure, or a pilot's takeover."""
        p = self.policy
        flying = np.asarray(s.in_velocity_mode, dtype=bool) & np.asarray(s.armed, dtype=bool)
        left = [k for k in self.commanded if not flying[k]] if not flying.all() else []
        if not left:
            return None
        self._takeovers = [(k, t) for k, t in self._takeovers if s.t - t <= TOGETHER]
        ours = [
            k
            for k in left
            if s.stream_gap[k] >= GAP_SHARE * p.setpoint_timeout[k]
            and s.t - self._joined_at.get(k, -np.inf) > GAP_LOOKBACK
        ]
        if s.silence is not None and not ours:
            cut = [k for k in left if s.silence[k] >= SILENCE_SHARE * p.setpoint_timeout[k]]
            if cut:
                return self._cut_off(cut, s, d)
        together = len(left) + len(self._takeovers) >= 2
        if together and not ours:
            silent = [k for k in left if self._link_explains(s, k)]
            if silent:  # several left together, but their links fell silent: the link's
                self._reread_silent_takeovers(s, d)
                return self._cut_off(silent, s, d)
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
        self._silent_takeovers[k] = self._link_explains(s, k)
        d.notice(
            "takeover",
            f"vehicle {p.sysids[k]} left {p.velocity_mode[k]} "
            f"(now {s.mode[k] or 'unknown'}, {'armed' if s.armed[k] else 'disarmed'}): "
            "no longer commanded, avoided as an obstacle",
            "warning",
            sysid=p.sysids[k],
        )
        return None

    def _link_explains(self, s: Snapshot, k: int) -> bool:
        """Whether vehicle ``k``'s link fell silent long enough to explain it leaving the
        velocity mode alongside others: as long as a stream gap that would
        (:data:`GAP_SHARE` of its setpoint timeout) and longer than our own stream's gap.
        Under bursty loss several vehicles leave within :data:`TOGETHER` of each other
        from fades of their own, positions silent too; a stall of ours leaves a gap in
        our stream (measured where we send), not only silent links."""
        if s.silence is None:
            return False
        limit = GAP_SHARE * self.policy.setpoint_timeout[k]
        return bool(s.silence[k] >= limit and s.silence[k] > s.stream_gap[k])

    def _reread_silent_takeovers(self, s: Snapshot, d: Decision) -> None:
        """Recent single takeovers whose links were silent as they left: with others now
        leaving on silent links too, the link's (ours to land, "back"), not a pilot's."""
        p = self.policy
        for k, _ in [(k, t) for k, t in self._takeovers if self._silent_takeovers.get(k)]:
            self._takeovers = [(j, t) for j, t in self._takeovers if j != k]
            self.states[k] = VehicleState.BACK
            d.notice(
                "vehicle-lost",
                f"vehicle {p.sysids[k]}: re-read as lost to its link (others left on silent "
                "links too), not a pilot's; landed with the others",
                "error",
                sysid=p.sysids[k],
            )

    def _cut_off(self, cut: list[int], s: Snapshot, d: Decision) -> Outcome | None:
        """Vehicles that left the velocity mode after their link fell silent: lost to
        the link, as a silent one is (policy ``on_link_loss``), and heard again, so
        ours to land at the end ("back"), never a pilot's to leave in the air."""
        p, fs = self.policy, self.policy.failsafe
        for k in cut:
            self._retire(k, s, d, VehicleState.BACK)
            d.notice(
                "vehicle-lost",
                f"vehicle {p.sysids[k]} left {p.velocity_mode[k]} (now {s.mode[k] or 'unknown'}) "
                f"after {s.silence[k]:.1f} s without a position: its link, not a pilot; not "
                f"re-used, landed with the others (policy: {fs.on_link_loss})",
                "error",
                sysid=p.sysids[k],
            )
        return LINK_LOSS_OUTCOME.get(fs.on_link_loss)

    def _retire(self, k: int, s: Snapshot, d: Decision, state: VehicleState) -> None:
        j = self.commanded.index(k)
        x = self._frame(s)[0][self.commanded]
        if self.layout is not None:
            self.layout = self.layout.without(j)
        self.commanded.remove(k)
        self.states[k] = state
        d.retired.append(k)
        if self.commanded and self.control is not None:
            slot = self.control.retire(j, x)
            if slot is not None:
                self.left_slot[k] = int(slot)
                self._vacate(k, int(slot), s, state)

    def _vacate(self, k: int, slot: int, s: Snapshot, state: VehicleState) -> None:
        """Vehicle ``k`` left ``slot``: with spares, a vacancy. For good at once after a
        low battery or a retire; a pilot's takeover after :data:`TOGETHER` (a second
        vehicle leaving may yet make it our own failsafe); a vehicle lost to its link
        under ``rejoin`` after :data:`SPARE_AFTER_LOSS` (it may come back to it)."""
        if not self.policy.spares:
            return
        wait = 0.0
        if state == VehicleState.TAKEN_OVER:
            wait = TOGETHER
        elif state in (VehicleState.LOST, VehicleState.BACK):
            wait = SPARE_AFTER_LOSS if self.policy.failsafe.on_link_loss == "rejoin" else 0.0
        layer = float(self.altitudes[k])
        self.vacancies.append(Vacancy(slot, layer, s.t + wait, str(state)))

    # --- a swarm that heals (issue 24; the paths flown: swarmctl.fly.heal) --------------
    def _judge_healing(self, s: Snapshot, d: Decision) -> None:
        """Vehicles on their way back or out judged again (silent, out of the velocity
        mode), batteries below ``min_battery_flight``, and vehicles to reclaim."""
        for k in list(self.approaches):
            self._judge_approach(k, s, d)
        for k in list(self.departures):
            if not (s.in_velocity_mode[k] and s.armed[k]):
                del self.departures[k]
                self.states[k] = self._left_mode_state(s, k)
                d.retired.append(k)
        self._judge_landed(s)
        self._judge_batteries(s, d)
        self._judge_retirements(s, d)
        self._reclaim(s, d)
        self._call_spares(s, d)

    def _judge_landed(self, s: Snapshot) -> None:
        """A vehicle that left the formation and was sent down mid-flight (a low battery,
        a retire) is landed once heard disarmed: the end has nothing left to send it."""
        fs = self.policy.failsafe
        for k, st in enumerate(self.states):
            down = st in (VehicleState.LANDING, VehicleState.RETURNING) and not s.armed[k]
            if down and s.heard_age[k] < fs.link_timeout:
                self.states[k] = VehicleState.LANDED

    def _left_mode_state(self, s: Snapshot, k: int) -> VehicleState:
        """A vehicle out of the velocity mode we did not command it out of: lost to its
        link (silent for long enough, :data:`SILENCE_SHARE`) or a pilot's."""
        limit = SILENCE_SHARE * self.policy.setpoint_timeout[k]
        if s.silence is not None and s.silence[k] >= limit:
            return VehicleState.BACK
        return VehicleState.TAKEN_OVER

    def _judge_approach(self, k: int, s: Snapshot, d: Decision) -> None:
        p, ap = self.policy, self.approaches[k]
        if s.position_age[k] > p.failsafe.link_timeout:
            self._end_approach(k, d, VehicleState.LOST, RejoinStep.LOST, "its link is silent")
        elif s.in_velocity_mode[k] and s.armed[k]:
            ap.in_mode = True
        elif ap.in_mode:
            state = self._left_mode_state(s, k)
            why = f"it left {p.velocity_mode[k]} (now {s.mode[k] or 'unknown'}): {state}"
            self._end_approach(k, d, state, RejoinStep.LOST, why)
        elif s.t - ap.since > ap.timeout:
            what = "launched" if ap.spare else "reclaimed"
            why = f"not in {p.velocity_mode[k]} {ap.timeout:g} s after it was {what}"
            on_ground = ap.spare and not s.armed[k]
            state = VehicleState.SPARE if on_ground else VehicleState.BACK
            self._end_approach(k, d, state, RejoinStep.FAILED, why)
            self._given_up[k] = s.t  # tried again only a reclaim's wait later

    def _end_approach(
        self, k: int, d: Decision, state: VehicleState, step: RejoinStep, why: str
    ) -> None:
        """``k`` does not come (back) into the formation; a spare's slot is vacant again."""
        ap = self.approaches.pop(k)
        self.states[k] = state
        d.retired.append(k)
        sid = self.policy.sysids[k]
        kind = "spare" if ap.spare else "rejoin"
        d.notice(kind, f"vehicle {sid} does not join: {why}", "warning", sysid=sid, step=str(step))
        if ap.spare:
            self.spare_layers.pop(k, None)
            self.vacancies.append(Vacancy(ap.slot, ap.layer, 0.0, f"spare {sid}: {step}"))

    def _judge_batteries(self, s: Snapshot, d: Decision) -> None:
        """A flown vehicle below ``min_battery_flight`` leaves: off the controller (its
        slot is dropped), up to a free layer, then it lands in the landing's order."""
        p, fs = self.policy, self.policy.failsafe
        if fs.min_battery_flight <= 0 or s.battery is None:
            return
        with np.errstate(invalid="ignore"):
            low = [k for k in self.commanded if s.battery[k] < fs.min_battery_flight]
        for k in low:
            action = fs.min_battery_action
            layer = self._leave(k, s, d, action, "battery")
            sid, verb = p.sysids[k], "lands" if action == "land" else "returns to launch"
            d.notice(
                "battery",
                f"vehicle {sid}: battery {s.battery[k]:.0f} % < {fs.min_battery_flight:g} %: "
                f"leaves the formation, climbs to {layer:.1f} m, {verb} when nothing is "
                "below it",
                "warning",
                sysid=sid,
                step="leave",
                battery=float(s.battery[k]),
            )

    def _leave(self, k: int, s: Snapshot, d: Decision, action: str, kind: str) -> float:
        """Vehicle ``k`` leaves the formation: off the controller (a vacancy), still
        streamed to climb over where it is to a free layer; returns that layer."""
        self._retire(k, s, d, VehicleState.LEAVING)
        d.retired.remove(k)  # still streamed: it climbs before it lands
        layer = free_layer(self._flown_altitudes(s, k), self._layer_gap())
        self.departures[k] = Departure(s.ned[k, :2].copy(), layer, action, kind)
        return layer

    def request_retire(self, k: int) -> None:
        """The operator's ``retire`` of vehicle ``k`` (a commanded one; the port checks),
        judged on the next tick (:meth:`_judge_retirements`)."""
        if k not in self.retiring:
            self.retiring.append(k)

    def _judge_retirements(self, s: Snapshot, d: Decision) -> None:
        """Each vehicle the operator retired leaves as a low battery does, and lands (a
        spare takes its slot); one no longer flown by then is left as it is."""
        retiring, self.retiring = self.retiring, []
        for k in retiring:
            sid = self.policy.sysids[k]
            if k not in self.commanded:
                d.notice("retire", f"vehicle {sid} is no longer flown: not retired", "warning",
                         sysid=sid, step="refused")  # fmt: skip
                continue
            layer = self._leave(k, s, d, "land", "retire")
            d.notice(
                "retire",
                f"operator: vehicle {sid} retires: leaves the formation, climbs to "
                f"{layer:.1f} m, lands when nothing is below it",
                "warning",
                sysid=sid,
                step="leave",
            )

    def _layer_gap(self) -> float:
        """How far above the others a free layer is: twice the separation (at least 2 m)."""
        return max(2.0 * self.policy.failsafe.min_separation, 2.0)

    def _flown_altitudes(self, s: Snapshot, exclude: int) -> np.ndarray:
        """The altitudes others fly at: the layers of the flown vehicles, the layers the
        ones coming back or leaving cross at, and where any other airborne one is."""
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        ours = set(self.commanded) | set(self.approaches) | set(self.departures)
        seen = [j for j in range(s.n) if j != exclude and flying[j] and j not in ours]
        alt = self.altitudes
        layers = [float(alt[j]) for j in self.commanded if j != exclude]
        layers += [a.cross_at for j, a in self.approaches.items() if j != exclude]
        layers += [dep.layer for j, dep in self.departures.items() if j != exclude]
        return np.concatenate([-s.ned[seen, 2], np.asarray(layers, dtype=float)])

    def _reclaimable(self, s: Snapshot, k: int) -> bool:
        """Heard again, fresh, armed in the air, in the velocity or the hold mode (not a
        pilot's mode, not landing or returning by its own failsafe), battery enough."""
        p, fs = self.policy, self.policy.failsafe
        fresh = s.position_age[k] < fs.stale_after and bool(s.has_fix[k])
        airborne = bool(s.armed[k]) and s.relative_altitude[k] > AIRBORNE_ABOVE
        modes = (p.velocity_mode[k], p.hold_mode[k]) if p.hold_mode else None
        mode_ok = modes is None or s.mode[k] in modes
        battery_ok = not (
            fs.min_battery_flight > 0
            and s.battery is not None
            and s.battery[k] < fs.min_battery_flight
        )
        rested = s.t - self._given_up.get(k, -np.inf) >= RECLAIM_TIMEOUT
        return fresh and airborne and mode_ok and battery_ok and rested

    def _reclaim(self, s: Snapshot, d: Decision) -> None:
        """``on_link_loss: rejoin``: each vehicle lost to its link and heard again that
        can be (:meth:`_reclaimable`) is put back into the velocity mode and given its
        old slot, or the free slot nearest it; never during the end."""
        p, fs = self.policy, self.policy.failsafe
        if fs.on_link_loss != "rejoin" or p.dim != 2 or self.control is None:
            return
        if self.layout is not None or self.land_requested or self.requested is not None:
            return
        for k in [k for k, st in enumerate(self.states) if st == VehicleState.BACK]:
            if not self._reclaimable(s, k):
                continue
            slot = self._free_slot_for(k, s)
            if slot is None:
                return
            layer = float(self.altitudes[k])
            others = self._flown_altitudes(s, k)
            free = layer_is_free(layer, others, fs.min_separation)
            cross = layer if free else free_layer(others, self._layer_gap())
            hold = s.ned[k, :2].copy()
            self.approaches[k] = Approach(slot, s.t, RejoinStep.RECLAIM, cross, layer, hold=hold)
            self.states[k] = VehicleState.REJOINING
            d.reclaim.append(k)
            d.notice(
                "rejoin",
                f"vehicle {p.sysids[k]} is heard again: back into {p.velocity_mode[k]}, to "
                f"slot {slot}, crossing at {cross:.1f} m",
                sysid=p.sysids[k],
                step=str(RejoinStep.RECLAIM),
                slot=slot,
            )

    def _free_slot_for(self, k: int, s: Snapshot) -> int | None:
        """The slot ``k`` left if still free, else the free slot nearest it (none taken
        by another vehicle on its way back)."""
        taken = {a.slot for a in self.approaches.values()}
        free = [int(f) for f in self.control.free_slots() if int(f) not in taken]
        if not free:
            return None
        if self.left_slot.get(k) in free:
            return self.left_slot[k]
        where = np.array([self.control.slot_position(f)[:2] for f in free])
        return free[int(np.argmin(np.linalg.norm(where - s.ned[k, :2], axis=1)))]

    # --- spares (issue 24) ----------------------------------------------------------------
    def _call_spares(self, s: Snapshot, d: Decision) -> None:
        """Each vacancy that is due and still empty gets the ready spare nearest it
        (:meth:`_spare_ready`; none ready now: next tick); with no spare left, the slot
        stays empty and the formation flies without it. Never during the end."""
        if not self.vacancies or self.policy.dim != 2 or self.control is None:
            return
        if self.layout is not None or self.land_requested or self.requested is not None:
            return
        coming = {a.slot for a in self.approaches.values()}
        free = {int(f) for f in self.control.free_slots()}
        # A slot flown again (its vehicle rejoined) is no longer vacant.
        self.vacancies = [v for v in self.vacancies if v.slot in free]
        ready = [k for k in self.policy.spares if self._spare_ready(s, k)]
        for vac in list(self.vacancies):
            if vac.due > s.t or vac.slot in coming:
                continue
            if VehicleState.SPARE not in self.states:
                self.vacancies.remove(vac)
                d.notice("spare", f"no spare left: slot {vac.slot} stays empty", "warning",
                         step="none", slot=vac.slot)  # fmt: skip
                continue
            goal = self.control.slot_position(vac.slot)
            k = nearest_spare(ready, s.ned, goal)
            if k is None:
                continue
            ready.remove(k)
            self.vacancies.remove(vac)
            coming.add(vac.slot)
            self._launch(k, vac, s, d)

    def _spare_ready(self, s: Snapshot, k: int) -> bool:
        """A spare that can launch now: ready on the ground (heard, a fresh fix,
        disarmed), not given up on recently, its battery enough, nothing flying over it."""
        p, fs = self.policy, self.policy.failsafe
        if self.states[k] != VehicleState.SPARE or bool(s.armed[k]):
            return False
        fresh = s.position_age[k] < fs.stale_after and bool(s.has_fix[k])
        rested = s.t - self._given_up.get(k, -np.inf) >= RECLAIM_TIMEOUT
        floor = max(fs.min_battery, fs.min_battery_flight)
        battery_ok = s.battery is None or not (s.battery[k] < floor)
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        clear = column_clear(s.ned, k, flying, p.column_radius)
        return bool(fresh and rested and battery_ok and clear)

    def _launch(self, k: int, vac: Vacancy, s: Snapshot, d: Decision) -> None:
        """Spare ``k`` takes off for ``vac``: vertically to the vacated layer (or a free
        layer above the others when that one is not free), then, once in the velocity
        mode, flown to the slot as a rejoining vehicle is."""
        p, fs = self.policy, self.policy.failsafe
        others = self._flown_altitudes(s, k)
        free = layer_is_free(vac.layer, others, fs.min_separation)
        cross = vac.layer if free else free_layer(others, self._layer_gap())
        self.approaches[k] = Approach(
            vac.slot, s.t, RejoinStep.RECLAIM, cross, vac.layer,
            hold=s.ned[k, :2].copy(), spare=True, timeout=SPARE_LAUNCH_TIMEOUT,
        )  # fmt: skip
        self.states[k] = VehicleState.JOINING
        self.spare_layers[k] = vac.layer
        d.launch.append((k, cross))
        d.notice(
            "spare",
            f"spare {p.sysids[k]} takes off to {cross:.1f} m for slot {vac.slot} (its "
            f"vehicle: {vac.why}), to fly it at {vac.layer:.1f} m",
            sysid=p.sysids[k],
            step="launch",
            slot=vac.slot,
            layer=vac.layer,
            cross_at=cross,
        )

    def _fly_healing(self, s: Snapshot, d: Decision) -> None:
        """The velocities of the vehicles coming back or leaving, after the controller's."""
        if not self.approaches and not self.departures:
            return
        rows: list[tuple[int, np.ndarray]] = []
        for k in list(self.approaches):
            v = self._approach(k, s, d)
            if v is not None:
                rows.append((k, v))
        for k in list(self.departures):
            v = self._depart(k, s, d)
            if v is not None:
                rows.append((k, v))
        if rows:
            d.targets = np.concatenate([d.targets, [k for k, _ in rows]]).astype(int)
            d.velocity = np.vstack([d.velocity.reshape(-1, 3), [v for _, v in rows]])

    def _others_ne(self, s: Snapshot, k: int) -> np.ndarray:
        """[north, east] of every other vehicle we fly or see flying."""
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        near = [j for j in range(s.n) if j != k and (flying[j] or j in self.commanded)]
        return s.ned[near, :2]

    def _approach(self, k: int, s: Snapshot, d: Decision) -> np.ndarray | None:
        """One tick of vehicle ``k`` on its way back (NED velocity); it joins on arrival.
        A spare is not streamed (None) before it shows the velocity mode: its take-off
        flies it, and the shell streams it as it switches."""
        p, ap = self.policy, self.approaches[k]
        if not ap.in_mode:
            return None if ap.spare else np.zeros(3)  # streaming zero while the mode change goes
        radius = 2.0 * max(p.failsafe.min_separation, 1.0)
        ne, up = s.ned[k, :2], -float(s.ned[k, 2])
        push = push_away(ne, self._others_ne(s, k), radius, p.approach_speed)
        goal = self.control.slot_position(ap.slot)[:2]
        v, v_up, step = approach_command(
            ap, ne, up, goal, self.control.slot_velocity()[:2], push,
            p.approach_speed, p.max_climb,
        )  # fmt: skip
        if step == RejoinStep.JOINED:
            self._admit(k, s, d)
        elif step != ap.step:
            ap.step = step
            d.notice(
                "spare" if ap.spare else "rejoin",
                f"vehicle {p.sysids[k]}: {step} (to slot {ap.slot})",
                sysid=p.sysids[k],
                step=str(step),
                slot=ap.slot,
            )
        return np.array([v[0], v[1], -v_up])

    def _admit(self, k: int, s: Snapshot, d: Decision) -> None:
        """Vehicle ``k`` is at its slot: the controller flies it again."""
        ap = self.approaches.pop(k)
        self.commanded.append(k)
        self.control.admit(ap.slot, self._frame(s)[0][self.commanded])
        self.states[k] = VehicleState.CONTROLLED
        self.left_slot.pop(k, None)
        self._joined_at[k] = s.t
        if ap.spare:  # a spare took a vacated slot: not a rejoin
            self.joined[k] = ap.slot
            kind, what = "spare", f"spare {self.policy.sysids[k]} joined"
            since = "its launch"
        else:
            self.rejoins[k] = self.rejoins.get(k, 0) + 1
            kind, what = "rejoin", f"vehicle {self.policy.sysids[k]} rejoined"
            since = "it was heard again"
        d.notice(
            kind,
            f"{what} the formation in slot {ap.slot}, {s.t - ap.since:.1f} s after {since}",
            sysid=self.policy.sysids[k],
            step=str(RejoinStep.JOINED),
            slot=ap.slot,
            took=round(s.t - ap.since, 3),
        )

    def _depart(self, k: int, s: Snapshot, d: Decision) -> np.ndarray | None:
        """One tick of vehicle ``k`` leaving: its NED velocity, or None once it lands."""
        p, dep = self.policy, self.departures[k]
        ne, up = s.ned[k, :2], -float(s.ned[k, 2])
        v, v_up, up_there = departure_command(dep, ne, up, p.approach_speed, p.max_climb)
        if up_there and not clear_to_land(s.ned, [k], p.column_radius)[1]:
            del self.departures[k]
            land = dep.action == "land"
            self.states[k] = VehicleState.LANDING if land else VehicleState.RETURNING
            (d.land if land else d.rtl).append(k)
            d.retired.append(k)
            d.notice(
                dep.kind,
                f"vehicle {p.sysids[k]} {'lands' if land else 'returns to launch'} from "
                f"{dep.layer:.1f} m (nothing below it)",
                sysid=p.sysids[k],
                step="land" if land else "rtl",
            )
            return None
        return np.array([v[0], v[1], -v_up])


#: Above this many points :func:`closest_pair` finds its candidates with a k-d tree.
CLOSEST_PAIR_DENSE_MAX = 64
#: Relative margin of the k-d tree's closest distance within which every pair is a
#: candidate, its distance then computed exactly as the dense matrix computes it.
NEAR_TIE = 1e-9


def _pair_distances(pts: np.ndarray) -> np.ndarray:
    """The dense ``(m, m)`` distance matrix, the diagonal infinite."""
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    dist[np.diag_indices(len(pts))] = np.inf
    return dist


def closest_pair(pts: np.ndarray) -> tuple[float, int, int]:
    """``(distance, a, b)`` of the two closest of ``pts`` ``(m, 3)``, ``m ≥ 2``.

    The dense matrix's values exactly: the distance is its ``min()`` and ``(a, b)`` the
    first cell holding it (row-major: the smallest ``a``, then the smallest ``b > a``).
    For many points a k-d tree finds the pairs within a hair (:data:`NEAR_TIE`) of the
    closest distance and only their distances are computed, as the matrix does, so no
    ``(m, m)`` matrix is built; non-finite coordinates take the dense way.
    """
    pts = np.asarray(pts, dtype=float)
    m = len(pts)
    if m <= CLOSEST_PAIR_DENSE_MAX or not np.isfinite(pts).all():
        dist = _pair_distances(pts)
        a, b = np.unravel_index(dist.argmin(), dist.shape)
        return float(dist.min()), int(a), int(b)
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    near, _ = tree.query(pts, k=2)
    closest = float(near[:, 1].min())
    scale = 1.0 + float(np.abs(pts).max())
    radius = closest + NEAR_TIE * (closest + scale)
    pairs = tree.query_pairs(radius, output_type="ndarray")  # i < j
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(pts[i] - pts[j], axis=-1)
    best = dist.min()
    tied = np.flatnonzero(dist == best)
    k = tied[np.lexsort((j[tied], i[tied]))[0]]
    return float(best), int(i[k]), int(j[k])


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


def hold_at(point: np.ndarray, x: np.ndarray, gain: float, cap: float) -> np.ndarray:
    """Velocities ``(m, d)`` that bring each vehicle to its ``point`` (P, each capped at
    ``cap`` m/s in norm)."""
    v = gain * (np.asarray(point, float) - np.asarray(x, float))
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(speed > cap, v * (cap / np.maximum(speed, 1e-12)), v)


def altitude_hold(target: np.ndarray, up: np.ndarray, gain: float, max_climb: float) -> np.ndarray:
    """Climb rate (m/s, up) that brings each vehicle to its layer (P, saturated)."""
    return np.clip(gain * (target - up), -max_climb, max_climb)


def climb_limited(v: np.ndarray, max_climb: float) -> np.ndarray:
    """3D velocities [north, east, up] ``(m, 3)`` whose verticals are within ``max_climb``:
    all scaled by one factor, so every direction is kept and the swarm stays in step
    (the controller's synchronised straight lines to assigned slots keep clear of one
    another only when flown in step: Turpin et al., CAPT); only slower."""
    v = np.asarray(v, dtype=float)
    vz = float(np.abs(v[:, 2]).max()) if len(v) else 0.0
    return v * (max_climb / vz) if vz > max_climb else v


# --- a 3D formation's take-off and landing order ------------------------------------------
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


# --- the end ------------------------------------------------------------------------------
def to_bring_down(states: Sequence[VehicleState], armed: np.ndarray) -> list[int]:
    """The vehicles the end action lands (or returns): those we fly, and any other we
    have that is armed (not yet commanded, or lost and heard again). A pilot's vehicle
    (taken over) and a vehicle not heard (lost) are not ours to command."""
    waiting = (VehicleState.CONNECTED, VehicleState.READY, VehicleState.BACK, VehicleState.SPARE)
    # A spare whose launch the end cut short before it armed stands where it was.
    grounded = VehicleState.JOINING
    return [
        k
        for k, st in enumerate(states)
        if (st in OURS and not (st == grounded and not armed[k]))
        or (st in waiting and bool(armed[k]))
    ]


@dataclass(frozen=True)
class VehicleEnd:
    """One vehicle at the end of a flight: the bridge's state and the telemetry's truth."""

    sysid: int | str  # its name: the system id, or "net:sysid"
    state: VehicleState
    landed: bool  # on the ground and disarmed
    #: "on the ground", "in the air", "armed on the ground" or "unknown" (not heard).
    where: str
    armed: bool
    relative_altitude: float | None
    heard: bool  # heard within failsafe.link_timeout
    #: A spare's part: "never flew" or "flew" (None: not a spare; left out of the dict,
    #: so a flight without spares reports as before).
    spare: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {
            "sysid": self.sysid,
            "state": str(self.state),
            "landed": self.landed,
            "where": self.where,
            "armed": self.armed,
            "relative_altitude": self.relative_altitude,
            "heard": self.heard,
        }
        if self.spare is not None:
            out["spare"] = self.spare
        return out


def judged_at_end(states: Sequence[VehicleState], ever_armed: np.ndarray) -> np.ndarray:
    """The vehicles the end judges: every one armed during the flight or still ours, and
    the spares (one that never flew is reported on the ground, as it is)."""
    return np.array(
        [
            bool(ever_armed[k]) or st in OURS or st == VehicleState.SPARE
            for k, st in enumerate(states)
        ]
    )


def end_report(
    sysids: Sequence[int | str],
    states: Sequence[VehicleState],
    ever_armed: np.ndarray,
    armed: np.ndarray,
    relative_altitude: np.ndarray,
    heard_age: np.ndarray,
    link_timeout: float,
    spares: Sequence[int] = (),
) -> tuple[bool, list[VehicleEnd], list[Notice]]:
    """Whether every vehicle armed during the flight is down and disarmed, each one's
    end, and a warning naming each that is not (in the air, armed, or not heard).

    ``states`` are the bridge's; the truth is the telemetry: a vehicle the bridge
    stopped commanding (taken over, lost and back) is judged like any other.
    """
    ends: list[VehicleEnd] = []
    notices: list[Notice] = []
    judged = judged_at_end(states, ever_armed) | np.isin(np.arange(len(states)), list(spares))
    for k, sid in enumerate(sysids):
        st = states[k]
        if not judged[k]:
            continue
        heard = bool(heard_age[k] < link_timeout)
        alt = None if np.isnan(relative_altitude[k]) else float(relative_altitude[k])
        is_armed = bool(armed[k])
        spare = None if k not in spares else ("flew" if ever_armed[k] else "never flew")
        # A spare never armed is on the ground where it stood, even if silent now.
        if (heard and not is_armed) or spare == "never flew":
            ends.append(VehicleEnd(sid, st, True, "on the ground", False, alt, heard, spare))
            continue
        if not heard:
            where = "unknown"
            what = f"vehicle {sid} ({st}) not heard for {heard_age[k]:.1f} s: state unknown"
        elif alt is not None and alt > AIRBORNE_ABOVE:
            where = "in the air"
            what = f"vehicle {sid} ({st}) is armed and in the air at {alt:.1f} m"
        else:
            where = "armed on the ground"
            what = f"vehicle {sid} ({st}) is still armed on the ground"
        ends.append(VehicleEnd(sid, st, False, where, is_armed, alt, heard, spare))
        notices.append(Notice("not-landed", what, "warning", sid, {"where": where}))
    return all(e.landed for e in ends), ends, notices
