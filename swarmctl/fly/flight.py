"""A whole flight: the async shell around the supervisor's decisions.

connect and identify → pre-flight checks → arm and take off (layered) → setpoint stream
→ OFFBOARD / GUIDED → formation control (gather, form, trajectory, hold) → end action →
disarmed on the ground. One ticker runs on vehicle time: each tick it gathers a typed
:class:`~swarmctl.fly.supervisor.Snapshot` of the swarm, asks the
:class:`~swarmctl.fly.supervisor.Supervisor` what to do and applies the decision. The
judgement lives there; this module owns the clock, the links and the waiting.

Whatever ends the control loop (the mission is done, a failsafe, the operator, an
exception) goes through :meth:`Flight._end`, which stops every vehicle we fly before
anything else, so no vehicle is left flying on a stale velocity, and then tells the
truth about every vehicle that was armed during the flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import math
import traceback
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl import timebase
from swarmctl.control.tracking import VelocityLoop
from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.errors import (
    Aborted,
    FlightError,
    MissingVehicles,
    PreflightFailed,
    WrongAutopilot,
)
from swarmctl.fly.events import (
    Event,
    EventBus,
    FlightStatus,
    Level,
    VehicleStatus,
    vehicle_id,
)
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.plan import FlightPlan, build_plan, signing_keys
from swarmctl.fly.plan_view import geofence_of, obstacles_of, route_of
from swarmctl.fly.port import FlightPort, Interface
from swarmctl.fly.preflight import home_height, preflight_problems
from swarmctl.fly.recording import FlightRecorder
from swarmctl.fly.states import (
    CONTROL_PHASES,
    HOLD_FIRST,
    MISSION_END,
    Outcome,
    Phase,
    VehicleState,
)
from swarmctl.fly.supervisor import (
    AIRBORNE_ABOVE,
    Notice,
    Policy,
    Snapshot,
    Supervisor,
    VehicleEnd,
    clear_to_land,
    end_report,
    judged_at_end,
    takeoff_waves,
    to_bring_down,
)
from swarmctl.fly.tracking_figures import TrackingFigures
from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import CommandRejected, CommandTimeout, ModeTimeout
from swarmctl.link.frames import SharedFrame
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.telemetry import USED_MESSAGES
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission

#: Wall seconds between two tries of an arm the autopilot refused as "not yet".
ARM_RETRY = 1.5
#: The COMMAND_ACK results of an arm that mean "not yet" (its checks are not done).
NOT_YET = (M.MAV_RESULT_FAILED, M.MAV_RESULT_TEMPORARILY_REJECTED)
#: Vehicle seconds of setpoint history the supervisor sees (a vehicle's HEARTBEAT
#: showing it left the velocity mode arrives up to a second or two after the gap).
GAP_LOOKBACK = 5.0
#: Silences of a link fewer than this many setpoint periods apart are judged as one
#: (``Telemetry.silence_since``): a fade that lets a position through in a blip may let
#: no setpoint through (found by the bursty-loss study, docs/reliability.md).
SILENCE_MERGE_PERIODS = 2.0
#: Link timeouts the end waits at most for a vehicle armed during the flight that is not
#: heard, before judging it (``Flight._hear_the_silent``).
END_LISTEN = 2.0
#: Metres below its target a take-off may stop for the vehicle to count as there (at
#: most 10 % of the climb): a quarter of a 1.5 m layer step with some margin.
TAKEOFF_WITHIN = 0.3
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


@dataclass
class FlightResult:
    outcome: Outcome
    formed: bool
    formed_at: float | None
    #: Every vehicle armed during the flight is on the ground and disarmed.
    landed: bool
    out_dir: Path | None
    events: list[Event] = field(default_factory=list)
    #: Each vehicle armed during the flight, at the end.
    vehicles: list[VehicleEnd] = field(default_factory=list)
    late_ticks: int = 0
    #: Link counters summed over the flight's connections (frames, garbage, signing).
    link: dict[str, int] = field(default_factory=dict)
    ticks: int = 0
    #: Per-phase tracking error (each commanded vehicle's distance to its slot).
    tracking: TrackingFigures = field(default_factory=TrackingFigures)

    @property
    def success(self) -> bool:
        return self.outcome == Outcome.DONE and self.formed and self.landed

    def summary(self) -> dict[str, Any]:
        """What the flight log's last line and ``--json``'s summary both say."""
        return {
            "outcome": self.outcome,
            "formed": self.formed,
            "formed_at": self.formed_at,
            "landed": self.landed,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "vehicles": [e.to_dict() for e in self.vehicles],
            "link": self.link,
            "tracking": self.tracking.summary(),
        }


class Flight:
    """``result = await Flight(mission).run()``; ``request_abort()`` from a signal handler.

    Interfaces (views, MQTT) see it through :attr:`port`; :meth:`plug` one to have it
    started and stopped with the flight.
    """

    def __init__(
        self,
        mission: Mission,
        mission_path: Path | None = None,
        *,
        use_sitl: bool = True,
        out_dir: Path | None = None,
        bus: EventBus | None = None,
        links: list[str] | None = None,
    ) -> None:
        self.mission = mission
        self.mission_path = mission_path
        self.use_sitl = use_sitl and mission.sitl is not None
        self.out_dir = out_dir
        self.bus = bus or EventBus()
        #: The MAVLink networks (one unless ``vehicles.networks`` lists several); ``links``
        #: (the command line's ``--link``) replaces the links of a single network.
        self.networks = mission.vehicles.network_list()
        if links:
            if len(self.networks) > 1:
                raise ValueError(
                    "--link replaces the links of one network; the mission has several"
                )
            self.networks = [self.networks[0].model_copy(update={"links": list(links)})]
        self.multi_network = len(self.networks) > 1
        self.n = mission.formation.build().n
        self.status = FlightStatus(mission.name)
        self.port = FlightPort(self)
        self.clock = VehicleClock()
        # Re-sends at the control rate (at least 5 Hz, at most MAVSDK's 20 Hz): a faster
        # stream than the control would send every setpoint twice.
        self.streamer = SetpointStreamer(period=min(0.2, max(0.05, 1.0 / mission.flight.rate)))
        self.connections: list[Connection] = []
        #: The connections of each network, in network order.
        self.network_connections: list[list[Connection]] = []
        self.vehicles: list[Vehicle] = []
        self.interfaces: list[Interface] = []
        #: ``tap(network, frame)`` on every connection (:meth:`FlightPort.tap`).
        self.frame_taps: list[Callable[[str, bytes], None]] = []
        #: Telemetry streams the interfaces want besides the bridge's (id → Hz).
        self.extra_streams: dict[int, float] = {}
        #: Each network's signing key (None: unsigned), once the links are open.
        self.signing_keys: list[bytes | None] = []
        #: The bundled stand-in: one ``Sitl`` per network, in this process.
        self.sitls: list[Any] = []
        self.plan: FlightPlan | None = None
        #: (n, 2) where each vehicle stood at pre-flight, [north, east] in the shared frame.
        self.launch: np.ndarray | None = None
        self.control: FormationControl | None = None
        self.supervisor = Supervisor(self._policy())
        self.recorder = FlightRecorder(mission, self.status, out_dir)
        self.t0 = 0.0
        #: Wall time the vehicles were sent into the velocity mode (_start_control).
        self._velocity_since: float | None = None
        self._abort = asyncio.Event()
        self._abort_count = 0
        self._last_tick_wall = 0.0
        self._ready_by = 0.0  # loop time by which every vehicle must be armable
        #: Vehicles an arm command was sent to while arming (disarmed if it stops early).
        self._arm_sent: set[int] = set()
        self._ref: tuple[int, int] | None = None  # (vehicle, position count) of the clock
        self._clock_task: asyncio.Task | None = None
        self._velocity_modes = np.array([], dtype=object)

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
        (:meth:`_leave_now`): a landing under way is never interrupted, the others land
        where they are, or hold if a vehicle is below them. Returns how many aborts
        were asked for."""
        self._abort_count += 1
        if self._abort_count == 1:
            self.emit("abort", "operator abort: holding, then landing", level="warning")
            self._abort.set()
        else:
            landing, land, hold = self._leave_now()
            self.emit(
                "abort",
                "second abort, exiting now: "
                f"landing on: {_ids(self.vehicles, landing)}; "
                f"LAND sent: {_ids(self.vehicles, land)}; "
                f"held (a vehicle below): {_ids(self.vehicles, hold)}",
                level="error",
                landing=[self.vehicles[k].id for k in landing],
                land=[self.vehicles[k].id for k in land],
                hold=[self.vehicles[k].id for k in hold],
            )
        return self._abort_count

    def _leave_now(self) -> tuple[list[int], list[int], list[int]]:
        """What a second abort does, one command per vehicle and no wait: a vehicle
        already landing or returning (its HEARTBEAT shows LAND or RTL, or we sent it
        one) is left to it; every other armed vehicle is sent LAND where it is, unless
        a vehicle is below it within the column radius (it would descend onto it):
        that one is sent a hold. Disarmed vehicles get nothing. Returns (landing on,
        LAND sent, hold sent), as vehicle indices."""
        down_states = (VehicleState.LANDING, VehicleState.RETURNING)
        armed = [k for k, v in enumerate(self.vehicles) if v.armed]
        landing = [
            k
            for k in armed
            if self.vehicles[k].mode in ("LAND", "RTL") or self.supervisor.states[k] in down_states
        ]
        rest = [k for k in armed if k not in landing]
        land, hold = rest, []
        if rest and self.plan is not None:
            try:
                ned = self.positions()[0]
                land, blocked = clear_to_land(ned, rest, self._column_radius)
                hold = list(blocked)
            except Exception:  # best effort on the way out: hold what cannot be judged
                land, hold = [], rest
        for k in land:
            self.vehicles[k].land_now()
        for k in hold:
            self.vehicles[k].hold_now()
        for k in landing:
            self.streamer.remove(self.vehicles[k])
        return landing, land, hold

    @property
    def leader_speed_cap(self) -> float:
        return self.plan.setup.leader.speed_cap

    @property
    def late_ticks(self) -> int:
        return self.supervisor.late_ticks

    @property
    def ticks(self) -> int:
        return self.recorder.ticks

    # --- events -------------------------------------------------------------------------
    def emit(
        self, kind: str, message: str, sysid: int | str | None = None, level: Level = "info", **data
    ) -> Event:
        t = self.mission_time() if self.control is not None else None
        ev = Event(kind, message, t, sysid, level, data=data)
        self.recorder.event(ev)
        return self.bus.emit(ev)

    def mission_time(self, wall: float | None = None) -> float:
        """Vehicle seconds since formation control started."""
        return self.clock.now(wall) - self.t0

    def _phase(self, phase: Phase) -> None:
        if self.status.phase != phase:
            previous = self.status.phase
            self.status.phase = phase
            self.emit("phase", f"{previous} → {phase}", phase=phase, previous=previous)

    async def _watch_clock(self) -> None:
        """Learn the vehicles' clock rate from connect on, so control starts on it."""
        k = 0
        while True:
            self._observe_clock()
            self._texts()
            self.streamer.rate = self.clock.rate
            k += 1
            if k % 5 == 0 and self.status.phase not in CONTROL_PHASES:
                self._refresh_status()  # the control loop updates it itself
            await asyncio.sleep(0.05)

    def _texts(self) -> None:
        """Every STATUSTEXT a vehicle sent becomes an event (severity → level)."""
        for v in self.vehicles:
            texts = v.telemetry.texts
            while texts:
                severity, text, _wall = texts.popleft()
                level: Level = (
                    "error"
                    if severity <= M.MAV_SEVERITY_ERROR
                    else "warning"
                    if severity == M.MAV_SEVERITY_WARNING
                    else "info"
                )
                self.emit(
                    "statustext",
                    f"vehicle {v.id}: {text}",
                    v.id,
                    level,
                    severity=severity,
                    text=text,
                )

    def _observe_clock(self) -> None:
        """Feed the clock each new position timestamp of the reference vehicle."""
        for k in self.supervisor.commanded or range(len(self.vehicles)):
            tel = self.vehicles[k].telemetry
            if tel.position_at is None:
                continue
            if self._ref != (k, tel.positions):
                self._ref = (k, tel.positions)
                self.clock.observe(tel.boot_time, tel.position_at, source=k)
            return

    async def _guard(self, awaitable: Awaitable):
        """Await, unless the operator aborts first (then :class:`Aborted`)."""
        task = asyncio.ensure_future(awaitable)
        stop = asyncio.ensure_future(self._abort.wait())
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

    # --- the whole flight ---------------------------------------------------------------
    async def run(self) -> FlightResult:
        outcome = Outcome.ABORT
        landed = True  # nothing armed yet
        ends: list[VehicleEnd] = []
        try:
            await self._open()
            await self._guard(self._connect())
            await self._guard(self._preflight())
            aborted_arming = False
            try:
                # _arm_all arms every vehicle or none: whatever stops it (a refusal, an
                # error, the operator) disarms on the ground those that armed.
                await self._guard(self._arm_all())
            except Aborted:
                aborted_arming = True
                landed, ends = self._judge_end(Outcome.ABORT)
            except BaseException:
                landed, ends = self._judge_end(Outcome.ABORT)
                raise
            if not aborted_arming:
                try:
                    await self._guard(self._take_off())
                    await self._guard(self._start_control())
                    outcome = await self._control_loop()
                except Aborted:
                    outcome = Outcome.ABORT
                except Exception as exc:  # anything airborne must be brought down
                    self.emit(
                        "error",
                        f"flight error: {exc!r}",
                        level="error",
                        traceback=traceback.format_exc(),
                    )
                    outcome = Outcome.ABORT
                landed, ends = await self._end(outcome)
        except Aborted:
            self.emit("end", "aborted before take-off: nothing was armed", level="warning")
        finally:
            result = await self._close(outcome, landed, ends)
        return result

    def _result(self, outcome: Outcome, landed: bool, ends: list[VehicleEnd]) -> FlightResult:
        formed_at = None if self.control is None else self.control.formed_at
        return FlightResult(
            outcome,
            formed_at is not None,
            formed_at,
            landed,
            self.out_dir,
            self.bus.history,
            ends,
            self.late_ticks,
            self.link_counters(),
            self.ticks,
            self.recorder.tracking,
        )

    def link_counters(self) -> dict[str, int]:
        """Each link counter summed over the flight's connections."""
        total: dict[str, int] = {}
        for conn in self.connections:
            for name, value in dataclasses.asdict(conn.counters).items():
                total[name] = total.get(name, 0) + value
        return total

    async def _open(self) -> None:
        keys = self.signing_keys = signing_keys(self.mission, self.mission_path)
        for interface in self.interfaces:
            interface.start()
        first = 0
        for net, key in zip(self.networks, keys, strict=True):
            tlog = self._tlog(net.name)
            conns: list[Connection] = []
            if self.use_sitl:
                conn = self._connection(Endpoint("udpin", "127.0.0.1", 0), key, tlog, net.name)
                await conn.open()
                conns.append(conn)
                size = net.size if self.multi_network else self.n
                # One network: the stand-in's ids are 1..n, whatever the mission expects
                # (a test of a missing vehicle relies on it).
                ids = net.sysids if self.multi_network else None
                await self._start_sitl(conn.local_address[1], key, first, size, ids)
                first += size
            else:
                for url in net.links:
                    conn = self._connection(Endpoint.parse(url), key, tlog, net.name)
                    await conn.open(must_connect=True)
                    conns.append(conn)
                    where = f"listening on {url}" if url.startswith("udpin") else url
                    self.emit("link", where if not self.multi_network else f"{net.name}: {where}")
            self.connections += conns
            self.network_connections.append(conns)

    def _connection(
        self, endpoint: Endpoint, key: bytes | None, tlog: Any, network: str
    ) -> Connection:
        """A connection on the bridge's hot path: frames of ids the bridge does not read
        are dropped by their header, positions skip pymavlink (docs/link.md); the
        interfaces' frame taps are on it."""
        conn = Connection(
            endpoint, signing_key=key, tlog=tlog, accept=USED_MESSAGES, fast_positions=True
        )
        conn.taps = [functools.partial(tap, network) for tap in self.frame_taps]
        return conn

    def _tlog(self, network: str) -> Any:
        """The tlog of one network (``flight.tlog``; ``flight-<net>.tlog`` with several)."""
        if self.out_dir is None or not self.mission.log.tlog:
            return None
        from swarmctl.link.tlog import Tlog

        self.out_dir.mkdir(parents=True, exist_ok=True)
        name = f"flight-{network}.tlog" if self.multi_network else "flight.tlog"
        tlog = Tlog(self.out_dir / name)
        self.recorder.tlogs.append(tlog)
        return tlog

    async def _start_sitl(
        self, port: int, key: bytes | None, first: int, count: int, sysids: list[int] | None
    ) -> None:
        """The bundled SITL of one network (slots ``first`` .. ``first + count - 1``) in
        this process; it is imported only for a flight that uses it."""
        from swarmctl.fly.sitl_launch import sitl_config
        from swarmctl_sitl.server import Sitl

        cfg = sitl_config(self.mission, port, first, count, sysids)
        if key is not None:
            cfg.signing_key = key
        sitl = Sitl(cfg)
        self.sitls.append(sitl)
        await sitl.start()
        self.emit(
            "sitl", f"bundled SITL: {cfg.count} {cfg.autopilot} vehicles, speedup {cfg.speedup:g}"
        )

    @property
    def sitl(self) -> Any:
        """The bundled stand-in of the first network (None without one)."""
        return self.sitls[0] if self.sitls else None

    async def _close(self, outcome: Outcome, landed: bool, ends: list[VehicleEnd]) -> FlightResult:
        """Stop everything and write the summary; the result returned is the one the
        summary says (frames still arriving while the sockets close count in neither)."""
        if self._clock_task is not None:
            self._clock_task.cancel()
        with contextlib.suppress(Exception):
            self._refresh_status()  # the final states (landed) for every view
        for sitl in self.sitls:
            if (stalls := sitl.host_stall_summary()) is not None:
                self.emit("sitl", f"bundled SITL: {stalls}", level="warning")
        for interface in self.interfaces:
            await interface.stop()
        await self.streamer.close()
        result = self._result(outcome, landed, ends)
        self.recorder.close(result.summary())
        for conn in self.connections:
            await conn.close()
        for tlog in self.recorder.tlogs:
            tlog.close()
        for sitl in self.sitls:
            await sitl.stop()
        return result

    # --- connect and identify -----------------------------------------------------------
    async def _connect(self) -> None:
        """Wait for every network's vehicles; slots are filled network by network."""
        spec = self.mission.vehicles
        self._phase(Phase.CONNECT)
        timeout = spec.connect_timeout
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        sizes = [net.size if self.multi_network else self.n for net in self.networks]
        while True:
            found = [
                self._channels(conns, net.sysids, size)
                for net, conns, size in zip(
                    self.networks, self.network_connections, sizes, strict=True
                )
            ]
            if all(channels is not None for channels, _seen in found):
                break
            if loop.time() > deadline:
                raise MissingVehicles(self._missing(found, sizes, timeout))
            await asyncio.sleep(0.05)
        self.vehicles = []
        self.status.vehicles = []
        for net, (channels, _seen) in zip(self.networks, found, strict=True):
            owner = net.name if self.multi_network else None
            for ch in channels:
                v = Vehicle(ch, self.streamer)
                v.id = vehicle_id(owner, v.sysid)
                v.poll = Vehicle.poll_for(self.n)
                expect = net.autopilot
                if expect != "auto" and v.dialect.name != expect:
                    field = (
                        "vehicles.autopilot" if spec.networks is None else "its network's autopilot"
                    )
                    raise WrongAutopilot(
                        f"vehicle {v.id} is {v.dialect.name}, but {field} is {expect}"
                    )
                slot = len(self.vehicles)
                self.vehicles.append(v)
                self.status.vehicles.append(
                    VehicleStatus(v.sysid, slot, v.dialect.name, network=owner)
                )
        self.supervisor = Supervisor(self._policy())
        #: Each vehicle's velocity mode (OFFBOARD, GUIDED), to compare its mode with.
        self._velocity_modes = np.array(
            [v.dialect.velocity_mode for v in self.vehicles], dtype=object
        )
        self._clock_task = asyncio.create_task(self._watch_clock(), name="vehicle-clock")
        self.emit(
            "connected",
            "vehicles " + _vehicle_list(self.vehicles),
            sysids=[v.id for v in self.vehicles],
        )

    @staticmethod
    def _channels(
        conns: list[Connection], want: list[int] | None, size: int
    ) -> tuple[list | None, dict]:
        """The channels of one network's expected vehicles once all are heard (else
        None), and every vehicle heard on it so far."""
        seen: dict[int, Any] = {}
        for conn in conns:
            for sysid, ch in conn.channels.items():
                seen.setdefault(sysid, ch)
        if want is not None:
            return ([seen[s] for s in want] if all(s in seen for s in want) else None), seen
        return ([seen[s] for s in sorted(seen)[:size]] if len(seen) >= size else None), seen

    def _missing(
        self, found: list[tuple[list | None, dict]], sizes: list[int], timeout: float
    ) -> str:
        parts = []
        for net, conns, (channels, seen), size in zip(
            self.networks, self.network_connections, found, sizes, strict=True
        ):
            if channels is not None:
                continue
            links = ", ".join(str(c.endpoint) for c in conns)
            heard = ", ".join(map(str, sorted(seen))) or "none"
            where = f"network {net.name}: " if self.multi_network else ""
            if net.sysids is not None:
                missing = ", ".join(str(s) for s in net.sysids if s not in seen)
                parts.append(
                    f"{where}vehicle(s) {missing} not heard within {timeout:g} s on {links} "
                    f"(heard: {heard})"
                )
            else:
                parts.append(
                    f"{where}{len(seen)} of {size} vehicles heard within {timeout:g} s on "
                    f"{links} (heard: {heard})"
                )
        return "; ".join(parts) + "; nothing was commanded"

    def _policy(self) -> Policy:
        """The supervisor's policy for the vehicles known so far (and the plan, once made)."""
        m, fl = self.mission, self.mission.flight
        vs = self.vehicles
        plan = self.plan
        return Policy(
            failsafe=m.failsafe,
            sysids=tuple(v.id for v in vs),
            velocity_mode=tuple(v.dialect.velocity_mode for v in vs),
            setpoint_timeout=np.array([v.dialect.setpoint_timeout for v in vs], dtype=float),
            altitudes=np.zeros(len(vs)) if plan is None else plan.altitudes,
            rate=fl.rate,
            max_time=fl.max_time,
            altitude_gain=fl.altitude_gain,
            max_climb=fl.max_climb,
            geofence=None if plan is None else plan.geofence,
            dim=2 if plan is None else plan.dim,
            launch=self.launch,
            layout_speed=self._layout_speed(),
            tolerance=m.tolerance,
        )

    def _layout_speed(self) -> float:
        """A 3D formation flies to its landing layout at the leader's speed (within its cap)."""
        if self.plan is None:
            return 1.0
        cap = self.plan.setup.leader.speed_cap
        return min(self.mission.leader.speed or cap, cap)

    # --- pre-flight ---------------------------------------------------------------------
    async def _preflight(self) -> None:
        """Wait, as a pilot would, until every vehicle is armable; then the checks.

        Readiness is judged per dialect in the mode the vehicle will be armed in
        (ArduCopter: GUIDED, whose pre-arm checks need the EKF's absolute position,
        ~40 s after power-on on real firmware). Meanwhile each vehicle shows
        "waiting: <why>" (its autopilot's own latest reason where it gave one).
        """
        self._phase(Phase.PREFLIGHT)
        rate = self.mission.flight.telemetry_rate or self.mission.flight.rate
        extra = self.extra_streams
        await asyncio.gather(
            *(v.request_streams(position_rate=rate, extra=extra) for v in self.vehicles)
        )
        loop = asyncio.get_running_loop()
        self._ready_by = deadline = loop.time() + self.mission.vehicles.ready_timeout
        mode_tried: dict[int, float] = {}
        while not self.clock.calibrated or not all(v.ready for v in self.vehicles):
            await self._into_arm_mode(mode_tried)
            self._show_waiting()
            if loop.time() > deadline:
                problems = [(v.id, v.not_ready) for v in self.vehicles if not v.ready]
                if not self.clock.calibrated:
                    problems.append(
                        (self.vehicles[0].id, "no position timestamps to learn its clock from")
                    )
                raise PreflightFailed(problems)
            await asyncio.sleep(0.05)
        self._show_waiting()
        frame = self._frame()
        ned = self.positions(frame)[0]
        self.launch = ned[:, :2].copy()  # the launch spots: take-off order, landing layout
        self.plan = build_plan(self.mission, frame, ned[:, :2].mean(axis=0), self._velocity_loop())
        self.supervisor.policy = self._policy()
        problems = preflight_problems(self.vehicles, ned, frame, self.plan, self.mission.failsafe)
        if problems:
            raise PreflightFailed(problems)
        self.recorder.open_log(self._log_header(frame))
        for k in range(self.n):
            self.supervisor.set_state(k, VehicleState.READY)
        self.emit("preflight", "pre-flight checks passed")

    async def _into_arm_mode(self, tried: dict[int, float]) -> None:
        """Put each vehicle in the mode it is armed in (ArduCopter: GUIDED); a refusal
        is "not yet" like a refused arm, tried again every ARM_RETRY s."""
        now = asyncio.get_running_loop().time()
        want = [
            (k, v)
            for k, v in enumerate(self.vehicles)
            if v.dialect.arm_mode is not None
            and v.mode != v.dialect.arm_mode
            and now - tried.get(k, -np.inf) >= ARM_RETRY
        ]

        async def one(k: int, v: Vehicle) -> None:
            tried[k] = now
            with contextlib.suppress(CommandRejected, ModeTimeout):
                await v.set_mode(v.dialect.arm_mode)

        await asyncio.gather(*(one(k, v) for k, v in want))

    def _show_waiting(self, reasons: dict[int, str | None] | None = None) -> None:
        """Each vehicle's "waiting: <why>" in its status row, and an event when it changes."""
        for k, v in enumerate(self.vehicles):
            why = v.not_ready if reasons is None else reasons.get(k)
            row = self.status.vehicles[k]
            if why != row.waiting:
                row.waiting = why
                if why is not None:
                    self.emit("waiting", f"vehicle {v.id} waiting: {why}", v.id, reason=why)

    async def _arm_all(self) -> None:
        """Arm every vehicle, or none: a refused arm is "not yet" until ready_timeout.

        Retried every ARM_RETRY s while the autopilot refuses (result FAILED or
        TEMPORARILY_REJECTED: its checks are not done). Past the deadline, or when one
        vehicle's arm fails otherwise (a CommandTimeout, a ModeTimeout: the others stop
        trying), the flight ends naming each vehicle's problem (PreflightFailed). Whatever
        ends the arming early (that, the operator's abort, which cancels it, or an error)
        disarms on the ground every vehicle an arm was sent to first
        (:meth:`_disarm_on_the_ground`).
        """
        self._phase(Phase.ARMING)
        try:
            problems = await self._arm_each()
        except BaseException:
            # Cancelled (the operator aborted) or an error: none may stay armed.
            with contextlib.suppress(Exception):
                await self._disarm_on_the_ground()
            raise
        if not problems:
            return
        problems += await self._disarm_on_the_ground()
        raise PreflightFailed(problems)

    async def _arm_each(self) -> list[tuple[int | str, str]]:
        """Try to arm each vehicle until armed, refused for good, or another one failed;
        the problems, one per vehicle not armed."""
        loop = asyncio.get_running_loop()
        reasons: dict[int, str | None] = {}
        failed: list[int | str] = []

        async def one(k: int, v: Vehicle) -> str | None:
            while True:
                self._arm_sent.add(k)
                try:
                    await v.arm()
                    reasons[k] = None
                    self._show_waiting(reasons)
                    return None
                except CommandRejected as exc:
                    why = v.telemetry.arm_reason or v.not_ready or f"arm refused ({exc})"
                    reasons[k] = why
                    self._show_waiting(reasons)
                    if exc.result not in NOT_YET or loop.time() > self._ready_by:
                        return f"arm refused: {why}"
                except (CommandTimeout, ModeTimeout) as exc:
                    failed.append(v.id)
                    return f"arm failed: {exc}"
                await asyncio.sleep(ARM_RETRY)
                if failed:
                    return f"not armed: arming stopped (vehicle {failed[0]}'s arm failed)"

        results = await asyncio.gather(*(one(k, v) for k, v in enumerate(self.vehicles)))
        return [(v.id, why) for v, why in zip(self.vehicles, results, strict=True) if why]

    async def _disarm_on_the_ground(self) -> list[tuple[int | str, str]]:
        """Disarm every vehicle an arm was sent to, and look again: an arm still on its
        way when the arming stopped arms a vehicle after the look that found it
        disarmed (both autopilots accept a disarm of a disarmed vehicle, and one link
        keeps the order of our commands). The problems: each vehicle still armed."""
        problems: list[tuple[int | str, str]] = []
        told: set[int] = set()
        ks = sorted(self._arm_sent | {k for k, v in enumerate(self.vehicles) if v.armed})
        for _ in range(3):
            if not ks:
                break
            for k in ks:
                v = self.vehicles[k]
                if v.armed and k not in told:
                    told.add(k)
                    self.emit(
                        "disarm",
                        f"vehicle {v.id}: disarmed on the ground (no partial swarm)",
                        v.id,
                        "warning",
                    )
            results = await asyncio.gather(
                *(self.vehicles[k].disarm() for k in ks), return_exceptions=True
            )
            problems = [
                (self.vehicles[k].id, f"disarm failed: {r}; it is still armed")
                for k, r in zip(ks, results, strict=True)
                if isinstance(r, BaseException)
            ]
            # One command wait more for an arm that was on its way.
            await asyncio.sleep(max(v.ack_wait() for v in self.vehicles))
            ks = [k for k, v in enumerate(self.vehicles) if v.armed]
        self._arm_sent.clear()
        named = {sid for sid, _ in problems}
        problems += [
            (self.vehicles[k].id, "disarmed, but armed again: it is still armed")
            for k in ks
            if self.vehicles[k].id not in named
        ]
        return problems

    def _log_header(self, frame: SharedFrame) -> dict[str, Any]:
        m = self.mission
        return {
            "mission": m.name,
            "method": m.method,
            "units": m.units,
            "sysids": [v.id for v in self.vehicles],
            "networks": self._network_rows(),
            "autopilots": [v.dialect.name for v in self.vehicles],
            "offsets": self.plan.setup.formation.offsets.tolist(),
            "tolerance": m.tolerance,
            "origin": [frame.lat, frame.lon, frame.alt],
            "obstacles": [o.model_dump() for o in m.obstacles],
            "rate": m.flight.rate,
        }

    def _network_rows(self) -> list[dict[str, Any]]:
        """Each network's name and vehicles (in slot order), for the log header."""
        only = None if self.multi_network else self.networks[0].name
        return [
            {
                "name": net.name,
                "vehicles": [r.id for r in self.status.vehicles if (r.network or only) == net.name],
            }
            for net in self.networks
        ]

    def _velocity_loop(self) -> VelocityLoop:
        """The vehicles' velocity loop, for the tracking law: their autopilot's (the
        slowest if they differ), or ideal for the stand-in flying the paper's plant."""
        sitl = self.mission.sitl
        if self.use_sitl and sitl is not None and sitl.dynamics == "plant":
            return VelocityLoop(source="the stand-in's plant (an ideal velocity loop)")
        loops = [v.dialect.velocity_loop for v in self.vehicles]
        return max(loops, key=lambda lp: lp.delay + lp.lag)

    def _frame(self) -> SharedFrame:
        origin = self.mission.flight.origin
        if origin is None and self.use_sitl:
            origin = self.mission.sitl.home
        if origin is not None:
            return SharedFrame(*origin)
        return SharedFrame.at_home(self.vehicles[0].telemetry.home)

    # --- take-off and control start -----------------------------------------------------
    async def _take_off(self) -> None:
        """Vertical climbs over the launch spots to the layers, in waves that never climb
        through an occupied layer (:func:`~swarmctl.fly.supervisor.takeoff_waves`).

        One altitude reference: a layer is above the origin, for the take-off as for the
        altitude hold, so each vehicle climbs its layer's height less its home's height
        above the origin (ground that is not flat), and is there within
        TAKEOFF_WITHIN m (so neighbouring layers never start control mixed up)."""
        self._phase(Phase.TAKEOFF)
        alts = self.plan.altitudes
        timeout = self.mission.flight.takeoff_timeout
        waves = takeoff_waves(self.launch, alts, self._column_radius)
        if len(waves) > 1:
            order = "; then ".join(", ".join(str(self.vehicles[k].id) for k in w) for w in waves)
            self.emit(
                "takeoff-order",
                f"launch spots closer than {self._column_radius:g} m: the higher layers climb "
                f"first: {order}",
                waves=[[self.vehicles[k].id for k in w] for w in waves],
            )

        frame = self.plan.frame

        async def one(k: int, v: Vehicle) -> None:
            # Straight to its layer in the shared frame: the take-off's altitude is above
            # the vehicle's own home, which stands home_height above the origin.
            climb = float(alts[k]) - home_height(v.telemetry.home, frame)
            await v.takeoff(climb, timeout, within=min(0.1 * climb, TAKEOFF_WITHIN))
            self.supervisor.set_state(k, VehicleState.AIRBORNE)
            self.emit(
                "airborne",
                f"vehicle {v.id} at {alts[k]:.1f} m (climbed {climb:.1f} m)",
                sysid=v.id,
                climb=climb,
            )

        for wave in waves:
            await _all(one(k, self.vehicles[k]) for k in wave)

    @property
    def _column_radius(self) -> float:
        """Horizontal distance within which one vehicle is above another (take-off, landing)."""
        return max(self.mission.failsafe.min_separation, 1.0)

    async def _start_control(self) -> None:
        self._velocity_since = timebase.now()
        await _all(v.start_velocity_control() for v in self.vehicles)
        fs = self.mission.failsafe
        self.control = FormationControl(
            self.plan.setup, self.mission.flight.hold_at_end, max(fs.min_separation, 1.0)
        )
        self.supervisor.start_control(self.control)
        st, c = self.status, self.control
        st.geofence = geofence_of(self.plan.geofence)
        st.obstacles = obstacles_of(list(c.sc.obstacles), 0.0, self.plan.dim)
        self._map_status(0.0)
        self.recorder.on_rebuild = self._map_status
        self.t0 = self.clock.now()
        self.emit("control", f"{self.vehicles[0].dialect.velocity_mode}: formation control starts")

    def _map_status(self, t: float) -> None:
        """The changing part of the plan view's map at mission time ``t``, with every
        rebuild of the status: the waypoints still ahead, and moving obstacles where they
        are (the fence and fixed obstacles are set once, as control starts)."""
        st, c = self.status, self.control
        tau = 0.0 if c.released_at is None else max(t - c.released_at, 0.0)
        st.route = route_of(c.leader.trajectory, tau)
        if any(o.velocity is not None for o in c.sc.obstacles):
            st.obstacles = obstacles_of(list(c.sc.obstacles), t, self.plan.dim)

    # --- the control loop ---------------------------------------------------------------
    async def _control_loop(self) -> Outcome:
        period = 1.0 / self.mission.flight.rate
        t_next = self.mission_time()
        while True:
            if self._abort.is_set():
                return Outcome.ABORT
            now = self.mission_time()
            if now < t_next:
                await asyncio.sleep(self.clock.wall_seconds(t_next - now))
                continue
            t_next += period
            if t_next < now:
                t_next = now + period
            outcome = self.tick()
            if outcome is not None:
                return outcome

    def tick(self) -> Outcome | None:
        """One control tick for the whole swarm; an outcome ends the loop."""
        wall = timebase.now()
        self._observe_clock()
        since = wall - self._last_tick_wall if self._last_tick_wall else 0.0
        self._last_tick_wall = wall
        snap = self.snapshot(wall, since)
        d = self.supervisor.decide(snap)
        for k in d.retired:
            self.streamer.remove(self.vehicles[k])
        if len(d.targets):
            self.streamer.send_many([self.vehicles[k] for k in d.targets], d.velocity)
        sent = timebase.now() if len(d.targets) else None
        self._report(d.notices)
        if d.phase is not None:
            self._phase(d.phase)
        if d.log_phase is not None:
            self.recorder.tick(
                snap.t,
                wall,
                d.log_phase,
                self.vehicles,
                self.supervisor.states,
                self.supervisor.commanded,
                snap.ned,
                d.step,
                sent,
                d.separation,
                snap.rate,
            )
        return d.outcome

    def snapshot(self, wall: float | None = None, since_last_tick: float = 0.0) -> Snapshot:
        """The swarm now, for the supervisor (ages and gaps in vehicle seconds).

        One pass over the vehicles' typed telemetry into arrays (a thousand vehicles
        are read ten or twenty times a second); everything else is array arithmetic.
        """
        wall = timebase.now() if wall is None else wall
        rate = self.clock.rate
        tels = [v.telemetry for v in self.vehicles]
        n = len(tels)
        ned, has_fix = self.positions(telemetry=tels)
        rows = np.array(
            [
                (
                    _NAN if t.position_at is None else t.position_at,
                    t.heartbeat_at,
                    t.armed,
                    _NAN if t.relative_altitude is None else t.relative_altitude,
                    *(_NAN3 if t.velocity is None else t.velocity),
                )
                for t in tels
            ],
            dtype=float,
        ).reshape(n, 7)
        position_age = (wall - rows[:, 0]) * rate
        position_age[np.isnan(position_age)] = np.inf
        mode = tuple(t.mode for t in tels)
        lookback = wall - GAP_LOOKBACK / rate
        quiet_since = self._silence_since(lookback)
        # Silences closer than two setpoint periods are one: no setpoint need have got
        # through between them, so the autopilot's timeout saw them as one.
        merge = SILENCE_MERGE_PERIODS * self.streamer.period / rate
        return Snapshot(
            t=self.mission_time(wall),
            since_last_tick=since_last_tick,
            rate=rate,
            ned=ned,
            has_fix=has_fix,
            position_age=position_age,
            heard_age=(wall - np.fmax(rows[:, 0], rows[:, 1])) * rate,
            armed=rows[:, 2].astype(bool),
            in_velocity_mode=np.array(mode, dtype=object) == self._velocity_modes,
            mode=mode,
            relative_altitude=rows[:, 3].copy(),
            stream_gap=np.array([v.stream_gap(lookback, wall) * rate for v in self.vehicles]),
            silence=np.array([t.silence_since(quiet_since, wall, merge) for t in tels]) * rate,
            velocity=rows[:, 4:7].copy(),
        )

    def _silence_since(self, lookback: float) -> float:
        """Wall time from which a link's silence explains a vehicle leaving the velocity
        mode: the lookback, but in the first GAP_LOOKBACK s of control from when the
        vehicles entered it (a cut while the others still did is seen at the start)."""
        began = self._velocity_since
        if began is None or self.mission_time() > GAP_LOOKBACK:
            return lookback
        return min(lookback, began)

    def positions(
        self, frame: SharedFrame | None = None, telemetry: list | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """NED positions ``(n, 3)`` in the shared frame (NaN where unknown) and a has-fix
        mask: every vehicle's geodetic position converted in one array operation."""
        frame = frame or self.plan.frame
        tels = telemetry if telemetry is not None else [v.telemetry for v in self.vehicles]
        lla = np.array([_NAN3 if t.geodetic is None else t.geodetic for t in tels], dtype=float)
        lla = lla.reshape(len(tels), 3)
        ok = ~np.isnan(lla[:, 0])
        ned = np.full((len(tels), 3), np.nan)
        if ok.all():
            ned[:] = frame.to_ned(lla[:, 0], lla[:, 1], lla[:, 2])
        elif ok.any():
            ned[ok] = frame.to_ned(lla[ok, 0], lla[ok, 1], lla[ok, 2])
        return ned, ok

    def _refresh_status(self) -> None:
        """Vehicle rows from the latest telemetry, outside the control loop."""
        if not self.status.vehicles:
            return
        frame = self.plan.frame if self.plan is not None else None
        if frame is None and (self.use_sitl or self.vehicles[0].telemetry.home is not None):
            frame = self._frame()
        ned = None if frame is None else self.positions(frame)[0]
        self.recorder.vehicle_rows(self.vehicles, self.supervisor.states, ned, rate=self.clock.rate)

    # --- the end ------------------------------------------------------------------------
    async def _end(self, outcome: Outcome) -> tuple[bool, list[VehicleEnd]]:
        """Stop every vehicle we fly, then the end action; judge every vehicle armed.

        A vehicle lost during the flight (a stall, a radio gap) that is heard again
        before or while the others come down is brought down with them.
        """
        self._reclaim_lost()
        armed = np.array([v.armed for v in self.vehicles], dtype=bool)
        flying = to_bring_down(self.supervisor.states, armed)
        fs = self.mission.failsafe
        if outcome in HOLD_FIRST:
            self._phase(Phase.ABORT_HOLD if outcome == Outcome.ABORT else Phase.FAILSAFE_HOLD)
            await self._hold(flying)
            if outcome != Outcome.ABORT:
                self.emit("hold", f"holding (after_hold: {fs.after_hold})", level="warning")
                wait = self.clock.wall_seconds(fs.hold_time) if fs.after_hold == "land" else None
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._abort.wait(), wait)
        else:
            for k in flying:
                self.vehicles[k].send_velocity(0.0, 0.0, 0.0)
        action = self.mission.flight.end if outcome in MISSION_END else "land"
        if outcome == Outcome.RTL_ALL:
            action = "rtl"
        self._phase(Phase.LANDING if action == "land" else Phase.RTL)
        # LAND and RTL alike in the safe order: a vehicle comes down only when no
        # vehicle is below it within the column radius.
        await self._land_in_order(flying, action)
        # Lost vehicles heard again meanwhile, or while the end listens for the silent
        # ones: hold, then land them too.
        await self._hear_the_silent()
        late = [k for k in self._reclaim_lost() if self.vehicles[k].armed]
        if late:
            await self._hold(late)
            await self._land_in_order(late)
        self._phase(Phase.DONE)
        return self._judge_end(outcome)

    async def _hear_the_silent(self) -> None:
        """Before the end is judged, wait up to END_LISTEN link timeouts (vehicle time)
        for every vehicle armed during the flight that is not heard now: one in a radio
        fade as the last vehicle lands would otherwise end "state unknown" although it
        is down (the bursty-loss study, docs/reliability.md)."""
        timeout = self.mission.failsafe.link_timeout
        ever_armed = np.array([v.telemetry.ever_armed for v in self.vehicles], dtype=bool)
        judged = judged_at_end(self.supervisor.states, ever_armed)

        def silent() -> list[int]:
            return np.flatnonzero(judged & (self.snapshot().heard_age >= timeout)).tolist()

        waiting = silent()
        if not waiting:
            return
        wait = END_LISTEN * timeout
        ids = [self.vehicles[k].id for k in waiting]
        self.emit("end-listen", f"waiting up to {wait:g} s to hear vehicles {ids} before the end")
        loop = asyncio.get_running_loop()
        until = loop.time() + self.clock.wall_seconds(wait)
        while silent() and loop.time() < until:
            await asyncio.sleep(0.05)

    def _reclaim_lost(self) -> list[int]:
        """Lost vehicles heard again: now "back" (reported), so the end brings them down."""
        back, notices = self.supervisor.heard_again(self.snapshot())
        self._report(notices)
        return back

    def _report(self, notices: list[Notice]) -> None:
        """The supervisor's notices as the flight's events."""
        for note in notices:
            self.emit(note.kind, note.message, note.sysid, note.level, **note.data)

    async def _hold(self, ks: list[int]) -> None:
        for k in ks:
            self.supervisor.set_state(k, VehicleState.HOLDING)
        await self._each(ks, "hold", lambda v: v.hold())

    async def _land_in_order(self, ks: list[int], action: str = "land") -> None:
        """LAND (or RTL, ``action``) ``ks`` in waves: a vehicle lands only when no vehicle is below it within
        the column radius (:func:`~swarmctl.fly.supervisor.clear_to_land`), so no descent
        passes through an occupied layer or ends on a vehicle already down. One whose
        column stays occupied (by a vehicle landed there, a pilot's, or one not heard)
        is held, and says why."""
        remaining = list(ks)
        told: set[tuple[int, int]] = set()
        while remaining:
            snap = self.snapshot()
            clear, blocked = clear_to_land(snap.ned, remaining, self._column_radius)
            for k, j in blocked.items():
                if (k, j) in told or not clear:
                    continue
                told.add((k, j))
                sid, below = self.vehicles[k].id, self.vehicles[j].id
                self.emit(
                    "landing-order",
                    f"vehicle {sid} waits: vehicle {below} is below it",
                    sid,
                    below=below,
                )
            if not clear:
                with np.errstate(invalid="ignore"):
                    down = snap.relative_altitude <= AIRBORNE_ABOVE
                for k, j in blocked.items():
                    sid, below = self.vehicles[k].id, self.vehicles[j].id
                    why = (
                        "is down below it: landing would put it on top"
                        if down[j]
                        else f"({self.supervisor.states[j]}) is below it and is not landing"
                    )
                    self.emit(
                        "held",
                        f"vehicle {sid} held in the air, not landed: vehicle {below} "
                        f"{why} (within {self._column_radius:g} m)",
                        sid,
                        "warning",
                        below=below,
                    )
                await self._hold([k for k in blocked if self.vehicles[k].armed])
                return
            await self._bring_down(clear, action)
            remaining = [k for k in remaining if k not in clear]

    async def _bring_down(self, ks: list[int], action: str) -> None:
        """LAND or RTL each, stop its setpoint stream, wait until it is disarmed."""
        verb = (lambda v: v.land()) if action == "land" else (lambda v: v.return_to_launch())
        state = VehicleState.LANDING if action == "land" else VehicleState.RETURNING
        for k in ks:
            self.supervisor.set_state(k, state)
        done = await self._each(ks, action, verb)
        for _ in range(BRING_DOWN_ROUNDS - 1):
            # A command that went unanswered through all its tries (a long radio fade)
            # leaves an armed vehicle in the air: ask again, a few whole rounds.
            again = [k for k, ok in done.items() if not ok and self.vehicles[k].armed]
            if not again:
                break
            done |= await self._each(again, action, verb)
        for k in ks:
            await self.vehicles[k].stop_velocity_control()
        down = await self._each(ks, "wait-disarmed", self._until_down)
        for k in ks:
            if down.get(k):
                self.supervisor.set_state(k, VehicleState.LANDED)

    async def _until_down(self, v: Vehicle) -> None:
        """Wait until ``v`` is disarmed, for as long as it is on its way: a landing, or an
        RTL's climb, return and descent, of any length. It is given up on (TimeoutError)
        after END_NO_PROGRESS vehicle seconds in which it moved (height and horizontal
        distance together) by less than END_PROGRESS metres."""
        tel = v.telemetry
        ref_alt, ref_at = tel.relative_altitude or 0.0, tel.geodetic
        last = self.clock.now()
        while v.armed:
            alt = tel.relative_altitude or 0.0
            moved = abs(alt - ref_alt) + _home_distance(tel.geodetic, ref_at)
            if moved >= END_PROGRESS or (ref_at is None and tel.geodetic is not None):
                ref_alt, ref_at, last = alt, tel.geodetic, self.clock.now()
            if self.clock.now() - last > END_NO_PROGRESS:
                raise TimeoutError(
                    f"vehicle {v.id} still armed, and has not moved for {END_NO_PROGRESS:g} s"
                )
            v.ch.check()
            await asyncio.sleep(v.poll)

    def _judge_end(self, outcome: Outcome) -> tuple[bool, list[VehicleEnd]]:
        """The truth about every vehicle armed during the flight, from its telemetry.

        Its ``end`` event is the flight's last: the vehicles' last words come before it.
        """
        self._texts()
        snap = self.snapshot()
        tels = [v.telemetry for v in self.vehicles]
        landed, ends, notices = end_report(
            self.supervisor.policy.sysids,
            self.supervisor.states,
            # Armed during the flight: as its HEARTBEAT showed, or as its arm's ACK said
            # (an abort can fall between the two).
            np.array(
                [t.ever_armed or v.arm_accepted for t, v in zip(tels, self.vehicles, strict=True)],
                dtype=bool,
            ),
            snap.armed,
            snap.relative_altitude,
            snap.heard_age,
            self.mission.failsafe.link_timeout,
        )
        self._report(notices)
        down = sum(e.landed for e in ends)
        text = f"{outcome}: {down} of {len(ends)} armed vehicles down and disarmed"
        up = [e.sysid for e in ends if not e.landed]
        if up:
            text += f"; NOT down: {', '.join(map(str, up))}"
        level: Level = "info" if landed else "error"
        self.emit("end", text, level=level, outcome=outcome, landed=landed, not_landed=up)
        return landed, ends

    async def _each(self, ks: list[int], what: str, verb) -> dict[int, bool]:
        async def one(k: int) -> bool:
            v = self.vehicles[k]
            try:
                await verb(v)
                return True
            except Exception as exc:
                self.emit(
                    "command-failed",
                    f"vehicle {v.id}: {what} failed: {exc}",
                    sysid=v.id,
                    level="error",
                )
                return False

        results = await asyncio.gather(*(one(k) for k in ks))
        return dict(zip(ks, results, strict=True))


_NAN = float("nan")
_NAN3 = (_NAN, _NAN, _NAN)


def _home_distance(geodetic, home) -> float:
    """Horizontal metres from ``home`` (lat, lon, ...) to ``geodetic`` (0 where either is
    unknown): a flat-earth figure, enough to see a vehicle move."""
    if geodetic is None or home is None or math.isnan(geodetic[0]):
        return 0.0
    dn = (geodetic[0] - home[0]) * 111_320.0
    de = (geodetic[1] - home[1]) * 111_320.0 * math.cos(math.radians(home[0]))
    return math.hypot(dn, de)


def _ids(vehicles: list[Vehicle], ks: list[int]) -> str:
    """ "1, 3" (or "none"): the names of the vehicles ``ks``."""
    return ", ".join(str(vehicles[k].id) for k in ks) or "none"


def _vehicle_list(vehicles: list[Vehicle], most: int = 40) -> str:
    """ "1 (px4), 2 (px4), …": every vehicle up to ``most``, then how many more."""
    shown = ", ".join(f"{v.id} ({v.dialect.name})" for v in vehicles[:most])
    if len(vehicles) > most:
        shown += f" and {len(vehicles) - most} more"
    return shown


async def _all(coros) -> None:
    """Run all; if any fails, let the others finish, then raise the first failure."""
    results = await asyncio.gather(*coros, return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r


__all__ = ["Flight", "FlightError", "FlightResult", "Outcome"]
