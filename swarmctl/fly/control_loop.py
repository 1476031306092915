"""The control phase: formation control started, then one tick per control period on
vehicle time until the supervisor (or the operator) ends it.

Each tick reads the swarm (:class:`~swarmctl.fly.sensing.SwarmSensor`), asks the
:class:`~swarmctl.fly.supervisor.Supervisor` and applies its decision: setpoints out,
vehicles retired, notices as events, the phase, the tick's log line.
"""

from __future__ import annotations

import asyncio
from functools import partial
from typing import Any, Protocol

from swarmctl import timebase
from swarmctl.fly import setup
from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.events import FlightStatus
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.plan import FlightPlan
from swarmctl.fly.plan_view import geofence_of, obstacles_of, route_of
from swarmctl.fly.recording import FlightRecorder, TickRecord
from swarmctl.fly.sensing import SwarmSensor
from swarmctl.fly.states import Outcome, Phase
from swarmctl.fly.supervisor import Decision, Notice, Supervisor
from swarmctl.fly.takeoff import all_of, launch_spare
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission


class ControlCrew(Protocol):
    """What the control phase reads and drives of the flight."""

    mission: Mission
    vehicles: list[Vehicle]
    supervisor: Supervisor
    streamer: SetpointStreamer
    clock: VehicleClock
    sensor: SwarmSensor
    recorder: FlightRecorder
    status: FlightStatus
    plan: FlightPlan | None
    control: FormationControl | None
    t0: float
    #: Control ticks per vehicle second: ``flight.rate``, or what the link allows.
    setpoint_rate: float

    def emit(self, kind: str, message: str, *args: Any, **data: Any) -> Any: ...

    def set_phase(self, phase: Phase) -> None: ...

    def report(self, notices: list[Notice]) -> None: ...

    def mission_time(self, wall: float | None = None) -> float: ...


class ControlLoop:
    """``await loop.start()``, then ``outcome = await loop.run(abort)``."""

    def __init__(self, crew: ControlCrew) -> None:
        self.crew = crew
        self._last_tick_wall = 0.0
        self._tasks: set[asyncio.Task] = set()  # the heal's commands on their way

    async def start(self) -> None:
        """Every vehicle into its velocity mode, the controller built, mission time 0."""
        c = self.crew
        c.sensor.velocity_since = timebase.now()
        await all_of(v.start_velocity_control() for v in c.vehicles[: c.plan.n])  # no spare
        plan = c.plan
        c.control = ctl = FormationControl(
            plan.setup, c.mission.flight.hold_at_end, setup.column_radius(c.mission)
        )
        c.supervisor.start_control(ctl)
        c.status.geofence = geofence_of(plan.geofence)
        c.status.obstacles = obstacles_of(list(ctl.sc.obstacles), 0.0, plan.dim)
        self.map_status(0.0)
        c.recorder.on_rebuild = self.map_status
        c.t0 = c.clock.now()
        c.emit("control", f"{c.vehicles[0].dialect.velocity_mode}: formation control starts")

    def map_status(self, t: float) -> None:
        """The changing part of the plan view's map at mission time ``t``, with every
        rebuild of the status: the waypoints still ahead, and moving obstacles where they
        are (the fence and fixed obstacles are set once, as control starts)."""
        st, ctl = self.crew.status, self.crew.control
        tau = 0.0 if ctl.released_at is None else max(t - ctl.released_at, 0.0)
        st.route = route_of(ctl.leader.trajectory, tau)
        if any(o.velocity is not None for o in ctl.sc.obstacles):
            st.obstacles = obstacles_of(list(ctl.sc.obstacles), t, self.crew.plan.dim)

    async def run(self, abort: asyncio.Event) -> Outcome:
        """Tick once per control period of vehicle time until an outcome."""
        try:
            return await self._ticks(abort)
        finally:
            self.stop_heals()

    def stop_heals(self) -> None:
        """Control is over: a spare's launch still on its way stops where it is (the end
        holds and lands it: it is ours, ``joining``), so nothing switches it later."""
        for task in list(self._tasks):
            task.cancel()

    async def _ticks(self, abort: asyncio.Event) -> Outcome:
        c = self.crew
        t_next = c.mission_time()
        while True:
            if abort.is_set():
                return Outcome.ABORT
            now = c.mission_time()
            if now < t_next:
                await asyncio.sleep(c.clock.wall_seconds(t_next - now))
                continue
            period = 1.0 / c.setpoint_rate  # the link may change it in flight
            t_next += period
            if t_next < now:
                t_next = now + period
            outcome = self.tick()
            if outcome is not None:
                return outcome

    def heal(self, d: Decision) -> None:
        """Issue 24: vehicles reclaimed go back into the velocity mode (streaming first,
        :meth:`Vehicle.start_velocity_control`), vehicles on a low battery land; each in
        a task of its own, so the tick never waits for a vehicle's answer."""
        c = self.crew
        for k, verb, what in (
            [(k, "start_velocity_control", "rejoin") for k in d.reclaim]
            + [(k, "land", "land") for k in d.land]
            + [(k, "return_to_launch", "rtl") for k in d.rtl]
        ):
            v = c.vehicles[k]
            self._track(asyncio.ensure_future(getattr(v, verb)()), v, what)
        for k, altitude in d.launch:
            v = c.vehicles[k]
            self._track(
                asyncio.ensure_future(launch_spare(v, altitude, c.plan, c.mission)), v, "spare"
            )

    def _track(self, task: asyncio.Task, v: Vehicle, what: str) -> None:
        self._tasks.add(task)
        task.add_done_callback(partial(self._healed, v, what))

    def _healed(self, v: Vehicle, what: str, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self.crew.emit(
                "command-failed", f"vehicle {v.id}: {what}: {task.exception()}", v.id, "warning"
            )

    def tick(self) -> Outcome | None:
        """One control tick for the whole swarm; an outcome ends the loop."""
        c = self.crew
        sv = c.supervisor
        wall = timebase.now()
        c.sensor.observe_clock(sv.commanded)
        since = wall - self._last_tick_wall if self._last_tick_wall else 0.0
        self._last_tick_wall = wall
        snap = c.sensor.snapshot(wall, since)
        d = sv.decide(snap)
        for k in d.retired:
            c.streamer.remove(c.vehicles[k])
        if d.reclaim or d.land or d.rtl or d.launch:
            self.heal(d)
        if len(d.targets):
            c.streamer.send_many([c.vehicles[k] for k in d.targets], d.velocity)
        sent = timebase.now() if len(d.targets) else None
        c.report(d.notices)
        for k, times in sv.healing.rejoins.items():  # each vehicle's rejoins, for every view
            c.status.vehicles[k].rejoins = times
        if d.phase is not None:
            c.set_phase(d.phase)
        if d.log_phase is not None:
            c.recorder.tick(
                TickRecord(snap.t, wall, d.log_phase, c.vehicles, sv.states, sv.commanded,
                           snap.ned, d.step, sent, d.separation, snap.rate)
            )  # fmt: skip
        return d.outcome
