"""The formation controller of a flight: controller, modified leader and slots (no I/O).

One :meth:`FormationControl.step` per control tick for all the vehicles it commands.
When a vehicle drops out (lost link, pilot took over), :meth:`retire` rebuilds the
controller over the remaining vehicles: they keep the slots an optimal assignment
gives them, the formation keeps its shape minus the freed slots (re-centred on the
trajectory, eq. 2) and the phase is kept, so a formed swarm does not gather again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from swarmctl.control.assignment import optimal_assignment
from swarmctl.control.formations import Formation
from swarmctl.control.leader import ModifiedLeader
from swarmctl.control.methods import FormationController, make_controller
from swarmctl.control.metrics import formation_status
from swarmctl.control.obstacles import Ball, Obstacle
from swarmctl.control.pacing import RoutePace
from swarmctl.control.progress import MissionProgress
from swarmctl.control.reference import SmoothedTrajectory, smooth
from swarmctl.control.setup import FormationSetup
from swarmctl.control.tasks import Array
from swarmctl.control.velocity_estimator import VelocityEstimator

#: Builds of a new route at most, to start its reference where the one flown is.
ROUTE_FITS = 4
#: The flight's one swarm, as :class:`MissionProgress` addresses it.
_SWARM = np.zeros(1, dtype=np.int64)


@dataclass(frozen=True)
class Step:
    v: Array  # (m, d) commanded velocities of the commanded vehicles: (m, 2) horizontal in a planar flight, (m, 3) in 3D
    errors: Array  # (m,) distance of each to its (nearest) slot
    formation_error: float
    reached: bool
    phase: str  # gather, form, trajectory, hold
    ctrl_phase: int
    leader: Array
    nominal: Array
    done: bool
    #: (m, d) where each commanded vehicle's slot is (at this tick's leader position).
    slots: Array | None = None
    #: The route clock's rate (formation feedback, 1: the asked speed) and the route's
    #: nominal and flown time so far (s; None: no finite route, or not paced).
    route_rate: float = 1.0
    route_time: dict | None = None


class FormationControl:
    def __init__(self, setup: FormationSetup, hold_at_end: float, foreign_radius: float) -> None:
        self.sc = setup
        self.hold_at_end = hold_at_end
        self.foreign_radius = foreign_radius
        self.slots = np.arange(setup.formation.n)  # slots still in the formation
        self.formation = setup.formation
        self.ctrl: FormationController = make_controller(
            setup.method, self.formation, setup.control
        )
        self.leader = ModifiedLeader(
            smooth(setup.trajectory, setup.reference),
            list(setup.obstacles),
            setup.leader,
            self.ctrl.lam,
        )
        #: Formed → released → trajectory over, as the simulator keeps it (one swarm).
        self.progress = MissionProgress.start(1, setup.leader_start == "start")
        self.held_since: float | None = None
        self.t_prev: float | None = None
        #: The vehicles' velocity estimate (eqs. V1-V5) and the route's pace (P1-P5).
        self.estimator = VelocityEstimator() if setup.velocity_filter else None
        self.pace = RoutePace(setup.pacing) if setup.pacing is not None else None
        self._errors: np.ndarray | None = None  # the last tick's slot errors

    @property
    def released_at(self) -> float | None:
        """Vehicle time at which the route started (moved later by a pause and by the
        pace), None while it waits for the formation."""
        t = float(self.progress.released_at[0])
        return None if t == math.inf else t

    @released_at.setter
    def released_at(self, t: float | None) -> None:
        self.progress.released_at[0] = math.inf if t is None else t

    @property
    def formed_at(self) -> float | None:
        """Vehicle time at which the formation was first reached (None: not yet)."""
        t = float(self.progress.formed_at[0])
        return None if math.isnan(t) else t

    def _fly_slots(self, slots: np.ndarray, lam: float | None, phase2: bool) -> None:
        """Fly the formation's ``slots`` (indices into ``sc.formation``) with a new controller."""
        self.slots = slots
        self.formation = Formation(self.sc.formation.offsets[slots])
        control = self.sc.control if lam is None else replace(self.sc.control, lam=lam)
        self.ctrl = make_controller(self.sc.method, self.formation, control)
        if phase2:
            self.ctrl.phase = np.full((), 2, dtype=np.int8)

    def retire(self, index: int, x: Array) -> int | None:
        """Drop the ``index``-th commanded vehicle; ``x`` are all commanded positions now.
        Returns the slot dropped (None: the last vehicle left)."""
        keep = np.delete(np.arange(len(x)), index)
        if self.estimator is not None:
            mask = np.zeros(len(x), dtype=bool)
            mask[keep] = True
            self.estimator.keep(mask)
        self._errors = None
        if len(keep) == 0:
            self.slots = self.slots[:0]
            return None
        old = self.slots
        chosen = optimal_assignment(x[keep], self.formation.slots(self.leader.position))
        # λ stays the full formation's: a subset (one slot, at worst) may have none.
        phase2 = int(self.ctrl.phase) == 2 and len(keep) > 1
        self._fly_slots(self.slots[np.sort(chosen)], self.ctrl.lam, phase2)
        dropped = np.setdiff1d(old, self.slots)
        return int(dropped[0]) if len(dropped) == 1 else None

    # --- vehicles coming back (issue 24: rejoin, spares) ----------------------------------
    def free_slots(self) -> np.ndarray:
        """The formation's slots no vehicle flies (dropped when their vehicles left)."""
        return np.setdiff1d(np.arange(self.sc.formation.n), self.slots)

    def slot_position(self, slot: int) -> np.ndarray:
        """Where free ``slot`` is now, in the formation it would make once flown again
        (the formation re-centres on the leader with every slot it gains or loses)."""
        slots = np.union1d(self.slots, [slot])
        offsets = Formation(self.sc.formation.offsets[slots]).offsets
        return self.leader.position + offsets[int(np.searchsorted(slots, slot))]

    def slot_velocity(self) -> np.ndarray:
        """How fast every slot moves now: the leader's velocity."""
        return np.asarray(self.leader.velocity, dtype=float).copy()

    def admit(self, slot: int, x: Array) -> None:
        """Fly ``slot`` again, by a vehicle appended to the commanded ones; ``x`` are all
        commanded positions now (the new vehicle last). As :meth:`retire`, a new
        controller in the same phase, whose first step assigns the slots anew."""
        self._errors = None
        if self.estimator is not None:
            self.estimator.reset()
        phase2 = int(self.ctrl.phase) == 2 or len(self.slots) == 0
        self._fly_slots(np.union1d(self.slots, [slot]), self.ctrl.lam, phase2)

    # --- operator commands ---------------------------------------------------------------
    def hold(self, t: float) -> None:
        """The time up to ``t`` is not integrated (a pause: the next step's dt starts here)."""
        self.t_prev = t

    def pause_for(self, duration: float) -> None:
        """After a pause: the route resumes where it was (its clock skips the pause)."""
        if self.released_at is not None:
            self.released_at += duration
        self.held_since = None

    def set_route(
        self,
        t: float,
        waypoints: Array | None,
        velocity: Array | None,
        speed: float,
        moving: bool = True,
    ) -> None:
        """A new route for the leader from time ``t``, taking over from the one flown.

        While the formation flies a smoothed route (``moving``, released), the new
        reference starts where the one flown is now, at its velocity, and turns onto the
        new route within its acceleration and jerk limits, as at one of the route's own
        corners (eq. R4), instead of stopping dead and starting from rest; otherwise
        (paused, still forming, or no smoothing) the route starts from rest where the
        formation centre is.
        """
        from swarmctl.control.leader import ConstantVelocity, Waypoints

        def route(start: Array, entry: Array | None):
            if waypoints is not None:
                nominal = Waypoints(np.vstack([start, np.asarray(waypoints, float)]), speed)
            else:
                nominal = ConstantVelocity(start, np.asarray(velocity, float))
            return smooth(nominal, self.sc.reference, entry)

        old = self.leader.trajectory
        released = self.released_at is not None and t >= self.released_at
        if moving and released and isinstance(old, SmoothedTrajectory):
            # The reference flown now, position and velocity. The new nominal runs ahead
            # of its reference by the new windows' lag (eq. R4), and the windows depend
            # a little on where the nominal starts: a few builds find the start.
            tau = t - self.released_at
            here, entry = np.asarray(old.position(tau), float), old.velocity_at(tau)
            start = here
            new = route(start, entry)
            for _ in range(ROUTE_FITS):
                miss = here - new.position(0.0)
                if np.linalg.norm(miss) < 1e-6:
                    break
                start = start + miss
                new = route(start, entry)
        else:
            new = route(self.leader.position.copy(), None)
        self.leader.trajectory = new
        self.released_at = t
        self.held_since = None
        if self.pace is not None:
            self.pace.delay = 0.0  # the new route's own time (its pace carries on)

    def set_formation(self, formation: Formation, x: Array) -> None:
        """A new formation of as many slots; the commanded vehicles are assigned to it."""
        self.sc = replace(self.sc, formation=formation)
        if len(x) < formation.n:  # some vehicles were lost: fly the slots nearest the rest
            slots = np.sort(optimal_assignment(x, formation.slots(self.leader.position)))
        else:
            slots = np.arange(formation.n)
        self._fly_slots(slots, None, phase2=True)  # reassign and go: no new gathering
        self.leader.lam = self.ctrl.lam
        self.held_since = None

    def step(
        self,
        t: float,
        x: Array,
        foreign: Array | None = None,
        velocity: Array | None = None,
        age: Array | None = None,
    ) -> Step:
        """One tick at vehicle time ``t`` for commanded positions ``x`` ``(m, d)``.

        ``foreign`` are vehicles we see but no longer command: obstacles for the leader.
        ``velocity``: the vehicles' measured velocities, shaped like ``x`` (None: unknown),
        for the tracking law's prediction of where they will be; ``age``: how old each
        position is (s).
        """
        dt = 0.0 if self.t_prev is None else max(t - self.t_prev, 0.0)
        self.t_prev = t
        self._see_foreign(foreign)
        released = bool(self.progress.released(t, _SWARM)[0])
        rate, rate_dot = self._pace_route(t, dt, released)
        tau = 0.0 if self.released_at is None else t - self.released_at
        xr = self.leader.position.copy()
        if dt > 0:
            vr = self.leader.step(tau, t, dt, released, rate, rate_dot)
        else:
            vr = self.leader.velocity
        if self.estimator is not None and velocity is not None:
            velocity = self.estimator.update(dt, x, velocity, 0.0 if age is None else age)
        v = self.ctrl.velocity(x, xr, vr, t, self.leader.acceleration, velocity, age, dt)
        errors, reached, slots = self._slot_errors(x, xr, vr, age)
        trajectory_over, done = self._progress_at(t, reached)
        nominal = self.leader.nominal(max(tau, 0.0) if released else 0.0)
        return Step(
            v=np.asarray(v),
            errors=np.asarray(errors),
            formation_error=float(errors.sum()),
            reached=reached,
            phase=self._phase(reached, trajectory_over),
            ctrl_phase=int(self.ctrl.phase),
            leader=self.leader.position.copy(),
            nominal=np.asarray(nominal),
            done=done,
            slots=slots,
            route_rate=rate,
            route_time=self._route_time(),
        )

    def _see_foreign(self, foreign: Array | None) -> None:
        """The leader's obstacles this tick: the mission's and each foreign vehicle."""
        obstacles: list[Obstacle] = list(self.sc.obstacles)
        if foreign is not None:
            obstacles += [Ball(np.asarray(p, float), self.foreign_radius) for p in foreign]
        self.leader.obstacles = obstacles

    def _pace_route(self, t: float, dt: float, released: bool) -> tuple[float, float]:
        """The route clock's rate and its derivative (eqs. P1-P5; 1 and 0 unpaced). A
        released, formed route is slowed while the vehicles cannot follow: its release
        time moves later by what its clock lost (σ̇ = r, eq. P5)."""
        if self.pace is None or not released or self.formed_at is None:
            return 1.0, 0.0
        route = self.leader.trajectory
        sigma = t - dt - self.released_at  # the route time at the last tick
        if sigma < route.duration and dt > 0:
            speed = float(np.linalg.norm(route.velocity_at(max(sigma, 0.0))))
            errors = np.zeros(0) if self._errors is None else self._errors
            rate = self.pace.update(dt, self._cannot_follow(errors), speed)
            self.released_at += (1.0 - rate) * dt
        return self.pace.rate, self.pace.rate_dot

    def _slot_errors(
        self, x: Array, xr: Array, vr: Array, age: Array | None
    ) -> tuple[np.ndarray, bool, Array]:
        """Each vehicle's distance to its slot, whether all are in (in Phase 2), and the
        slots. Errors at the instant of each position: the slots where they were then,
        i.e. the position carried forward by the leader's motion over its age (and
        compared with the slots of this tick's leader, not of the one just stepped
        ahead)."""
        x_now = x if age is None else x + np.asarray(age, float)[:, None] * vr
        slots = self.formation.slots(xr)
        errors, reached = formation_status(x_now, slots, self.sc.tolerance)
        self._errors = np.asarray(errors, float)
        return errors, bool(reached) and int(self.ctrl.phase) == 2, slots

    def _progress_at(self, t: float, reached: bool) -> tuple[bool, bool]:
        """Formed → released → trajectory over (:class:`MissionProgress`), then the hold
        at the end: whether the route is over, and whether the formation has held on
        its end for ``hold_at_end`` (the mission is done)."""
        self.progress.formed(np.array([reached]), t, _SWARM)
        speed = np.array([np.linalg.norm(self.leader.velocity)])
        over = bool(
            self.progress.trajectory_over(
                t, _SWARM, self.leader.trajectory.duration, speed, self.sc.control.s_max
            )[0]
        )
        if reached and over:
            self.held_since = t if self.held_since is None else self.held_since
        else:
            self.held_since = None
        done = self.held_since is not None and t - self.held_since >= self.hold_at_end
        return over, done

    def _phase(self, reached: bool, trajectory_over: bool) -> str:
        """The phase the flight shows: gather, form, trajectory or hold."""
        if int(self.ctrl.phase) == 1:
            return "gather"
        if self.released_at is None or (not reached and self.formed_at is None):
            return "form"
        return "hold" if trajectory_over else "trajectory"

    def _cannot_follow(self, errors: np.ndarray) -> np.ndarray:
        """The errors of eq. P1 that count: of the vehicles that cannot follow, whose
        last command was at S_max or whose integral is at its clamp. A steady error of
        vehicles with authority to spare (a neighbour's repulsion, a slot re-centred
        after a retirement) is theirs to remove: slowing the route would not help."""
        c = self.ctrl
        g = getattr(c.config, "tracking", None)
        sat = getattr(c, "saturated", None)
        if g is None or sat is None or np.shape(sat) != np.shape(errors):
            return errors
        clamped = g.k_i * np.linalg.norm(c.integral, axis=-1) >= 0.95 * g.integral_limit
        return np.where(np.asarray(sat) | clamped, errors, 0.0)

    def _route_time(self) -> dict | None:
        """The route's nominal time and the time it is taking (nominal + the time its
        clock lost, eq. P5), once it is released and while it is finite."""
        duration = float(self.leader.trajectory.duration)
        if self.released_at is None or not np.isfinite(duration) or duration <= 0:
            return None
        lost = 0.0 if self.pace is None else self.pace.delay
        return {
            "nominal_s": round(duration, 3),
            "flown_s": round(duration + lost, 3),
            "ratio": round((duration + lost) / duration, 4),
        }
