"""A whole flight: the conductor of its phases around the supervisor's decisions.

connect (:mod:`~swarmctl.fly.connect`) → pre-flight (:mod:`~swarmctl.fly.preflight`) →
arming (:mod:`~swarmctl.fly.arming`) → take-off (:mod:`~swarmctl.fly.takeoff`) →
control → end (:mod:`~swarmctl.fly.end_plan`, applied by :mod:`~swarmctl.fly.end`).
Each phase owns its state and waiting; this class only composes them, owns the clock
and the events, and runs the control loop: each tick it reads a typed
:class:`~swarmctl.fly.supervisor.Snapshot` (:mod:`~swarmctl.fly.sensing`), asks the
:class:`~swarmctl.fly.supervisor.Supervisor` what to do and applies the decision.

Whatever ends the control loop (the mission is done, a failsafe, the operator, an
exception) goes through the end, which stops every vehicle we fly before anything
else, so no vehicle is left flying on a stale velocity, and then tells the truth about
every vehicle that was armed during the flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import traceback
from collections.abc import Awaitable
from pathlib import Path
from typing import Any

from swarmctl.fly import setup
from swarmctl.fly.arming import Arming
from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.connect import Links, StandIn, tlog_opener
from swarmctl.fly.control_loop import ControlLoop
from swarmctl.fly.end import EndExecutor
from swarmctl.fly.errors import Aborted, FlightError, PreflightFailed
from swarmctl.fly.events import Event, EventBus, FlightStatus, Level
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.link_rates import LinkGovernor
from swarmctl.fly.plan import FlightPlan, build_plan, signing_keys
from swarmctl.fly.port import FlightPort, Interface
from swarmctl.fly.preflight import preflight_problems, wait_until_armable
from swarmctl.fly.recording import FlightRecorder
from swarmctl.fly.result import FlightResult
from swarmctl.fly.sensing import SwarmSensor, statustexts
from swarmctl.fly.states import CONTROL_PHASES, Outcome, Phase, VehicleState
from swarmctl.fly.supervisor import Notice, Supervisor, VehicleEnd
from swarmctl.fly.takeoff import take_off
from swarmctl.link.frames import SharedFrame
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission

#: On a link with a budget the setpoint re-sender fills gaps only: it re-sends what the
#: control ticks have not sent for this many tick periods (1.5 at the 4 Hz floor: 0.375
#: s, within PX4's 0.5 s OFFBOARD freshness and 1 s COM_OF_LOSS_T).
GAP_FILL = 1.5


class Flight:
    """``result = await Flight(mission).run()``; ``request_abort()`` from a signal handler.

    Interfaces (views, MQTT) see it through :attr:`port`; :meth:`plug` one to have it
    started and stopped with the flight. A ``standin`` (the CLI's plug-in, e.g.
    :class:`swarmctl.standin.BundledStandIn`) is started on the flight's own links.
    """

    def __init__(
        self,
        mission: Mission,
        mission_path: Path | None = None,
        *,
        standin: StandIn | None = None,
        out_dir: Path | None = None,
        bus: EventBus | None = None,
        links: list[str] | None = None,
    ) -> None:
        self.mission, self.mission_path, self.out_dir = mission, mission_path, out_dir
        self.standin = standin
        self.use_sitl = standin is not None
        self.bus = bus or EventBus()
        self.links = Links(mission, links)
        self.n = self.links.n
        self.status = FlightStatus(mission.name)
        self.port = FlightPort(self)
        self.clock = VehicleClock()
        # Re-sends at the control rate (at least 5 Hz, at most MAVSDK's 20 Hz): a faster
        # stream than the control would send every setpoint twice.
        self.streamer = SetpointStreamer(period=min(0.2, max(0.05, 1.0 / mission.flight.rate)))
        #: Control ticks (and setpoints) per vehicle second: the link's budget may lower it.
        self.setpoint_rate = mission.flight.rate
        self.link = LinkGovernor(self.emit, self.clock, self._link_rates)
        self.vehicles: list[Vehicle] = []
        self.interfaces: list[Interface] = []
        #: Telemetry streams the interfaces want besides the bridge's (id → Hz).
        self.extra_streams: dict[int, float] = {}
        self.plan: FlightPlan | None = None
        #: (n, 2) where each vehicle stood at pre-flight, [north, east] in the shared frame.
        self.launch = None
        self.control: FormationControl | None = None
        self.supervisor = Supervisor(self._policy())
        self.recorder = FlightRecorder(mission, self.status, out_dir)
        self.sensor = SwarmSensor(self.vehicles, self.clock, self.streamer, self.mission_time)
        self.arming = Arming(self.vehicles, self.status.vehicles, self.emit)
        self._abort = asyncio.Event()
        self.end = EndExecutor(self, setup.end_rules(mission), self._abort)
        self.controlling = ControlLoop(self)
        self.t0 = 0.0
        self._abort_count = 0
        self._clock_task: asyncio.Task | None = None

    # --- the port's side ----------------------------------------------------------------
    def plug(self, interface: Interface) -> None:
        """Start ``interface`` with the flight and stop it once the flight's end is known."""
        self.interfaces.append(interface)

    @property
    def aborting(self) -> bool:
        return self._abort.is_set()

    def request_abort(self) -> int:
        """First call: hold every vehicle, then land. Later calls are for a caller that
        exits now (a second Ctrl-C): one command each, without waiting for anything
        (:func:`~swarmctl.fly.end_plan.leave_now`). Returns how many aborts were asked."""
        self._abort_count += 1
        if self._abort_count == 1:
            self.emit("abort", "operator abort: holding, then landing", level="warning")
            self._abort.set()
            return 1
        self.end.leave_now(None if self.plan is None else lambda: self.positions()[0])
        return self._abort_count

    @property
    def sitls(self) -> list[Any]:
        """The stand-in's servers, one per network (empty without one): tests read their truth."""
        return [] if self.standin is None else list(self.standin.servers)

    @property
    def sitl(self) -> Any:
        """The stand-in's server of the first network (None without one)."""
        return self.sitls[0] if self.sitls else None

    # --- events, clock, the swarm's view ------------------------------------------------
    def emit(
        self, kind: str, message: str, sysid: int | str | None = None, level: Level = "info", **data
    ) -> Event:
        t = self.mission_time() if self.control is not None else None
        ev = Event(kind, message, t, sysid, level, data=data)
        self.recorder.event(ev)
        return self.bus.emit(ev)

    def report(self, notices: list[Notice]) -> None:
        """The supervisor's notices as the flight's events."""
        for note in notices:
            self.emit(note.kind, note.message, note.sysid, note.level, **note.data)

    def mission_time(self, wall: float | None = None) -> float:
        """Vehicle seconds since formation control started."""
        return self.clock.now(wall) - self.t0

    def set_phase(self, phase: Phase) -> None:
        if self.status.phase != phase:
            previous = self.status.phase
            self.status.phase = phase
            self.emit("phase", f"{previous} → {phase}", phase=phase, previous=previous)

    def positions(self, frame: SharedFrame | None = None, telemetry: list | None = None):
        return self.sensor.positions(frame, telemetry)

    def texts(self) -> None:
        """Every STATUSTEXT a vehicle sent becomes an event (severity → level)."""
        for v, severity, text, level in statustexts(self.vehicles):
            self.emit(
                "statustext", f"vehicle {v.id}: {text}", v.id, level, severity=severity, text=text
            )

    async def _watch_clock(self) -> None:
        """Learn the vehicles' clock rate from connect on, so control starts on it."""
        k = 0
        while True:
            self.sensor.observe_clock(self.supervisor.commanded)
            self.texts()
            self.streamer.rate = self.clock.rate
            k += 1
            if k % 5 == 0 and self.status.phase not in CONTROL_PHASES:
                self._refresh_status()  # the control loop updates it itself
            if k % 5 == 0 and self.link.limited:
                self.status.interfaces["link"] = self.link.status()
            await asyncio.sleep(0.05)

    # --- the whole flight ---------------------------------------------------------------
    async def run(self) -> FlightResult:
        outcome, landed, ends = Outcome.ABORT, True, []  # nothing armed yet
        try:
            await self._open()
            await until_abort(self._abort, self._connect())
            await until_abort(self._abort, self._preflight())
            try:
                # Arms every vehicle or none: whatever stops it (a refusal, an error, the
                # operator) disarms on the ground those that armed.
                await until_abort(self._abort, self._arm())
            except BaseException as exc:
                landed, ends = self.end.judge(Outcome.ABORT)
                if not isinstance(exc, Aborted):
                    raise
            else:
                outcome = await self._fly()
                landed, ends = await self.end.run(outcome)
        except Aborted:
            self.emit("end", "aborted before take-off: nothing was armed", level="warning")
        finally:
            result = await self._close(outcome, landed, ends)
        return result

    async def _fly(self) -> Outcome:
        """Take off, start control, fly until an outcome; anything airborne is then
        brought down by the end, whatever stopped this."""
        try:
            await until_abort(self._abort, self._take_off())
            await until_abort(self._abort, self.controlling.start())
            if self.link.watches and self.link.budgeted(
                self.mission, self.links.networks, self.use_sitl
            ):
                self.link.start()
            return await self.controlling.run(self._abort)
        except Aborted:
            return Outcome.ABORT
        except Exception as exc:
            self.emit(
                "error", f"flight error: {exc!r}", level="error", traceback=traceback.format_exc()
            )
            return Outcome.ABORT

    async def _open(self) -> None:
        self.links.signing_keys = keys = signing_keys(self.mission, self.mission_path)
        if self.link.budgeted(self.mission, self.links.networks, self.use_sitl):
            self.links.add_tap(self.link.tap)  # RADIO_STATUS, sequence gaps, the bytes
        for interface in self.interfaces:
            interface.start()
        tlog = tlog_opener(
            self.out_dir, self.mission.log.tlog, self.links.multi, self.recorder.tlogs
        )
        await self.links.open(keys, tlog, self.standin, self.emit)

    async def _close(self, outcome: Outcome, landed: bool, ends: list[VehicleEnd]) -> FlightResult:
        """Stop everything and write the summary; the result returned is the one the
        summary says (frames still arriving while the sockets close count in neither)."""
        if self._clock_task is not None:
            self._clock_task.cancel()
        await self.link.stop()
        with contextlib.suppress(Exception):
            self._refresh_status()  # the final states (landed) for every view
        for stalls in [] if self.standin is None else self.standin.stall_reports():
            self.emit("sitl", f"bundled SITL: {stalls}", level="warning")
        for interface in self.interfaces:
            await interface.stop()
        await self.streamer.close()
        formed_at = None if self.control is None else self.control.formed_at
        result = FlightResult(
            outcome, formed_at is not None, formed_at, landed, self.out_dir, self.bus.history,
            ends, self.supervisor.late_ticks, self.links.counters(), self.recorder.ticks,
            self.recorder.tracking,
            _rejoins(self.supervisor),
        )  # fmt: skip
        self.recorder.close(result.summary())
        await self.links.close()
        for tlog in self.recorder.tlogs:
            tlog.close()
        if self.standin is not None:
            await self.standin.stop()
        return result

    async def _connect(self) -> None:
        self.set_phase(Phase.CONNECT)
        await self.links.connect(self.streamer, self.vehicles, self.status.vehicles)
        # Before any command: a link that cannot carry the floors refuses the flight.
        self.link.plan(self.mission, self.links, self.vehicles, self.extra_streams, self.use_sitl)
        for message, row in self.link.plan_notes():
            self.emit("link-plan", message, **row)
        self.supervisor = Supervisor(self._policy())
        self.arming.skip = set(self.supervisor.policy.spares)  # armed only to take a slot
        for k in self.supervisor.policy.spares:
            self.status.vehicles[k].spare = True
        self.sensor.identified()
        self._clock_task = asyncio.create_task(self._watch_clock(), name="vehicle-clock")
        ids = [v.id for v in self.vehicles]
        self.emit("connected", "vehicles " + _vehicle_list(self.vehicles), sysids=ids)

    def _policy(self):
        return setup.policy(self.mission, self.vehicles, self.plan, self.launch, self.setpoint_rate)

    # --- the link's budget (swarmctl.fly.link_rates) -------------------------------------
    def _link_rates(self) -> None:
        """Apply the rates the link allows now: the control ticks and re-sends, the
        supervisor's late-tick limit, the expected position rate."""
        hz = self.setpoint_rate = self.link.setpoint_hz
        if self.link.limited:
            # Only what the ticks miss: a re-send period equal to the tick period would
            # send twice whenever its phase fell just before a tick's (2x the budget).
            self.streamer.period = GAP_FILL / hz
        self.recorder.position_rate = self.link.position_hz
        # Only the rate: whatever else the supervisor's policy holds by now stays.
        self.supervisor.policy = dataclasses.replace(self.supervisor.policy, rate=hz)

    async def _preflight(self) -> None:
        """Wait until every vehicle is armable, make the plan, then the checks."""
        self.set_phase(Phase.PREFLIGHT)
        quieted = await self.link.quiet()
        if quieted:
            self.emit("link", f"{quieted} unwanted streams turned off, unacknowledged, first")
        await wait_until_armable(
            self.vehicles, self.clock, self.arming, self.mission, self.extra_streams,
            self.link.streams_for(self.vehicles),
        )  # fmt: skip
        frame = self._frame()
        ned = self.positions(frame)[0]
        self.launch = ned[:, :2].copy()  # the launch spots: take-off order, landing layout
        loop = setup.velocity_loop(self.mission, self.vehicles, self.use_sitl, self.setpoint_rate)
        centre = ned[: self.n, :2].mean(axis=0)  # the slots' vehicles' (not the spares')
        self.plan = build_plan(self.mission, frame, centre, loop)
        self.sensor.frame = self.plan.frame
        self.supervisor.policy = self._policy()
        problems = preflight_problems(self.vehicles, ned, frame, self.plan, self.mission.failsafe)
        if problems:
            raise PreflightFailed(problems)
        networks = self.links.network_rows(self.status.vehicles)
        header = setup.log_header(self.mission, self.vehicles, self.plan, frame, networks)
        header.update(self.link.log_header(self.setpoint_rate))
        self.recorder.open_log(header)
        spares = set(self.supervisor.policy.spares)
        for k in range(len(self.vehicles)):
            self.supervisor.set_state(k, VehicleState.SPARE if k in spares else VehicleState.READY)
        self.emit("preflight", "pre-flight checks passed")

    async def _arm(self) -> None:
        self.set_phase(Phase.ARMING)
        await self.arming.arm_all()

    def _frame(self) -> SharedFrame:
        return setup.shared_frame(self.mission, self.vehicles, self.use_sitl)

    async def _take_off(self) -> None:
        self.set_phase(Phase.TAKEOFF)
        sv = self.supervisor
        launch = self.launch[: self.n]  # the slots' vehicles only: the spares stay
        await take_off(self.vehicles, self.plan, launch, self.mission, sv.set_state, self.emit)

    def _refresh_status(self) -> None:
        """Vehicle rows from the latest telemetry, outside the control loop."""
        if not self.status.vehicles:
            return
        frame = self.plan.frame if self.plan is not None else None
        if frame is None and (self.use_sitl or self.vehicles[0].telemetry.home is not None):
            frame = self._frame()
        ned = None if frame is None else self.positions(frame)[0]
        self.recorder.vehicle_rows(self.vehicles, self.supervisor.states, ned, rate=self.clock.rate)


async def until_abort(abort: asyncio.Event, awaitable: Awaitable):
    """Await, unless the operator aborts first (then :class:`Aborted`)."""
    task = asyncio.ensure_future(awaitable)
    stop = asyncio.ensure_future(abort.wait())
    try:
        done, _ = await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stop.cancel()
    if task in done:
        return task.result()
    task.cancel()
    with contextlib.suppress(BaseException):
        await task
    raise Aborted("aborted by the operator")


def _rejoins(sv: Supervisor) -> dict[str, int]:
    """Rejoins per vehicle name (issue 24), for the summary."""
    return {str(sv.policy.sysids[k]): n for k, n in sorted(sv.healing.rejoins.items())}


def _vehicle_list(vehicles: list[Vehicle], most: int = 40) -> str:
    """ "1 (px4), 2 (px4), …": every vehicle up to ``most``, then how many more."""
    shown = ", ".join(f"{v.id} ({v.dialect.name})" for v in vehicles[:most])
    if len(vehicles) > most:
        shown += f" and {len(vehicles) - most} more"
    return shown


__all__ = ["Flight", "FlightError", "FlightResult", "Outcome"]
