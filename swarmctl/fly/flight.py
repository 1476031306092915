"""A whole flight, as a state machine for the swarm and for each vehicle.

connect and identify → pre-flight checks → arm and take off (layered) → setpoint stream
→ OFFBOARD / GUIDED → formation control (gather, form, trajectory, hold) → end action →
disarmed on the ground. One ticker runs the controller for every vehicle at once, on
vehicle time. Whatever ends the control loop (the mission is done, a failsafe, the
operator, an exception) goes through :meth:`Flight._end`, which stops every commanded
vehicle before anything else, so no vehicle is ever left flying on a stale velocity.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import time
import traceback
from collections.abc import Awaitable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.errors import (
    Aborted,
    FlightError,
    MissingVehicles,
    PreflightFailed,
    WrongAutopilot,
)
from swarmctl.fly.events import Event, EventBus, FlightStatus, Level, VehicleStatus
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.operator import OperatorCommands
from swarmctl.fly.outcomes import (
    ABORT,
    CONTROL_PHASES,
    DONE,
    FAILSAFE_HOLD,
    LAND_ALL,
    LATE_TICK,
    MAX_TIME,
    NO_VEHICLES,
    RTL_ALL,
)
from swarmctl.fly.plan import FlightPlan, build_plan, signing_key
from swarmctl.fly.preflight import not_ready, preflight_problems
from swarmctl.fly.recording import FlightRecording
from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.frames import SharedFrame, has_fix
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission


@dataclass
class FlightResult:
    outcome: str
    formed: bool
    formed_at: float | None
    landed: bool
    out_dir: Path | None
    events: list[Event] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return self.outcome == DONE and self.formed and self.landed


class Flight(OperatorCommands, FlightRecording):
    """``result = await Flight(mission).run()``; ``request_abort()`` from a signal handler."""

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
        self.link_urls = links or list(mission.vehicles.links)
        self.n = mission.formation.build().n
        self.status = FlightStatus(mission.name)
        self.clock = VehicleClock()
        self.streamer = SetpointStreamer()
        self.connections: list[Connection] = []
        self.vehicles: list[Vehicle] = []
        self.sitl: Any = None
        self.mqtt: Any = None
        self.plan: FlightPlan | None = None
        self.control: FormationControl | None = None
        self.log: Any = None
        self.tlog: Any = None
        #: Vehicle index → state (see VehicleStatus.state).
        self.state: list[str] = []
        self.commanded: list[int] = []  # vehicle indices the controller flies, in its order
        self._abort = asyncio.Event()
        self._abort_count = 0
        self._stale_since: float | None = None
        self._last_ref_msg: Any = None
        #: (wall time, position messages received per vehicle) at the last link-quality count.
        self._counts_at: tuple[float, list[int]] | None = None
        self._pending_events: list[Event] = []
        self.t0 = 0.0
        self.ticks = 0
        self.late_ticks = 0
        # Wall seconds between rebuilds of the per-vehicle status (view: 4 Hz, MQTT).
        mqtt_rate = mission.mqtt.telemetry_rate if mission.mqtt is not None else 0.0
        self.status_period = 1.0 / max(4.0, mqtt_rate)
        self._status_at = 0.0
        self._last_tick_wall = 0.0
        self._paused_at: float | None = None
        self._requested: str | None = None
        self._clock_task: asyncio.Task | None = None

    # --- events -------------------------------------------------------------------------
    def emit(
        self, kind: str, message: str, sysid: int | None = None, level: Level = "info", **data
    ) -> Event:
        t = self.mission_time() if self.control is not None else None
        ev = Event(kind, message, t, sysid, level, data=data)
        if self.log is not None:
            self.log.event(kind, message, t=t, sysid=sysid, level=level, **data)
        else:
            self._pending_events.append(ev)
        return self.bus.emit(ev)

    def mission_time(self, wall: float | None = None) -> float:
        """Vehicle seconds since formation control started."""
        return self.clock.now(wall) - self.t0

    async def _watch_clock(self) -> None:
        """Learn the vehicles' clock rate from connect on, so control starts on it."""
        k = 0
        while True:
            self._observe_clock()
            self.streamer.rate = self.clock.rate
            k += 1
            if k % 5 == 0 and self.status.phase not in CONTROL_PHASES:
                self._refresh_status()  # the control loop updates it itself
            await asyncio.sleep(0.05)

    def _phase(self, phase: str) -> None:
        if self.status.phase != phase:
            previous = self.status.phase
            self.status.phase = phase
            self.emit("phase", f"{previous} → {phase}", phase=phase, previous=previous)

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
        outcome = ABORT
        landed = False
        try:
            await self._open()
            await self._guard(self._connect())
            await self._guard(self._preflight())
            try:
                await self._guard(self._take_off())
                await self._guard(self._start_control())
                outcome = await self._control_loop()
            except Aborted:
                outcome = ABORT
            except Exception as exc:  # anything airborne must be brought down
                self.emit(
                    "error",
                    f"flight error: {exc!r}",
                    level="error",
                    traceback=traceback.format_exc(),
                )
                outcome = ABORT
            landed = await self._end(outcome)
        except Aborted:
            self.emit("end", "aborted before take-off: nothing was armed", level="warning")
        finally:
            await self._close(outcome, landed)
        formed_at = None if self.control is None else self.control.formed_at
        return FlightResult(
            outcome, formed_at is not None, formed_at, landed, self.out_dir, self.bus.history
        )

    async def _open(self) -> None:
        key = signing_key(self.mission, self.mission_path)
        if self.mission.mqtt is not None:
            from swarmctl.mqtt.interface import MqttInterface

            base = None if self.mission_path is None else self.mission_path.parent
            self.mqtt = MqttInterface(self, self.mission.mqtt, base)
            self.mqtt.start()
        tlog = None
        if self.out_dir is not None and self.mission.log.tlog:
            from swarmctl.link.tlog import Tlog

            self.out_dir.mkdir(parents=True, exist_ok=True)
            tlog = self.tlog = Tlog(self.out_dir / "flight.tlog")
        if self.use_sitl:
            from sitl.server import Sitl
            from swarmctl.fly.sitl_launch import sitl_config

            conn = Connection(Endpoint("udpin", "127.0.0.1", 0), signing_key=key, tlog=tlog)
            await conn.open()
            self.connections.append(conn)
            cfg = sitl_config(self.mission, conn.local_address[1])
            if key is not None:
                cfg.signing_key = key
            self.sitl = Sitl(cfg)
            await self.sitl.start()
            self.emit(
                "sitl",
                f"bundled SITL: {cfg.count} {cfg.autopilot} vehicles, speedup {cfg.speedup:g}",
            )
        else:
            for url in self.link_urls:
                conn = Connection(Endpoint.parse(url), signing_key=key, tlog=tlog)
                await conn.open()
                self.connections.append(conn)
                self.emit("link", f"listening on {url}" if url.startswith("udpin") else f"{url}")

    async def _close(self, outcome: str, landed: bool) -> None:
        if self._clock_task is not None:
            self._clock_task.cancel()
        with contextlib.suppress(Exception):
            self._refresh_status()  # the final states (landed) for every view
        if self.mqtt is not None:
            await self.mqtt.stop()
        await self.streamer.close()
        if self.log is not None:
            summary = {"outcome": outcome, "landed": landed, "ticks": self.ticks}
            if self.control is not None:
                summary["formed_at"] = self.control.formed_at
            self.log.close(summary)
        for conn in self.connections:
            await conn.close()
        if self.tlog is not None:
            self.tlog.close()
        if self.sitl is not None:
            await self.sitl.stop()

    # --- connect and identify -----------------------------------------------------------
    async def _connect(self) -> None:
        spec = self.mission.vehicles
        self._phase("connect")
        want = spec.sysids
        timeout = spec.connect_timeout
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            seen = {}
            for conn in self.connections:
                for sysid, ch in conn.channels.items():
                    seen.setdefault(sysid, ch)
            if want is not None and all(s in seen for s in want):
                channels = [seen[s] for s in want]
                break
            if want is None and len(seen) >= self.n:
                channels = [seen[s] for s in sorted(seen)[: self.n]]
                break
            if loop.time() > deadline:
                links = ", ".join(str(c.endpoint) for c in self.connections)
                heard = ", ".join(map(str, sorted(seen))) or "none"
                if want is not None:
                    missing = ", ".join(str(s) for s in want if s not in seen)
                    raise MissingVehicles(
                        f"vehicle(s) {missing} not heard within {timeout:g} s on {links} "
                        f"(heard: {heard}); nothing was commanded"
                    )
                raise MissingVehicles(
                    f"{len(seen)} of {self.n} vehicles heard within {timeout:g} s on {links} "
                    f"(heard: {heard}); nothing was commanded"
                )
            await asyncio.sleep(0.05)
        self.vehicles = [Vehicle(ch, self.streamer) for ch in channels]
        self.state = ["connected"] * self.n
        expect = spec.autopilot
        for v in self.vehicles:
            if expect != "auto" and v.dialect.name != expect:
                raise WrongAutopilot(
                    f"vehicle {v.sysid} is {v.dialect.name}, but vehicles.autopilot is {expect}"
                )
        self._clock_task = asyncio.create_task(self._watch_clock(), name="vehicle-clock")
        self.status.vehicles = [
            VehicleStatus(v.sysid, k, v.dialect.name) for k, v in enumerate(self.vehicles)
        ]
        self.emit(
            "connected",
            "vehicles " + ", ".join(f"{v.sysid} ({v.dialect.name})" for v in self.vehicles),
            sysids=[v.sysid for v in self.vehicles],
        )

    # --- pre-flight ---------------------------------------------------------------------
    async def _preflight(self) -> None:
        self._phase("preflight")
        rate = self.mission.flight.telemetry_rate or self.mission.flight.rate
        await asyncio.gather(*(v.request_streams(position_rate=rate) for v in self.vehicles))
        timeout = self.mission.vehicles.ready_timeout
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not self.clock.calibrated or not all(
            v.ready and v.ch.latest.get("GLOBAL_POSITION_INT") for v in self.vehicles
        ):
            if loop.time() > deadline:
                raise PreflightFailed(
                    [(v.sysid, not_ready(v)) for v in self.vehicles if not v.ready]
                )
            await asyncio.sleep(0.05)
        frame = self._frame()
        ned = self._positions(frame)[0]
        self.plan = build_plan(self.mission, frame, ned[:, :2].mean(axis=0))
        problems = preflight_problems(self.vehicles, ned, frame, self.plan, self.mission.failsafe)
        if problems:
            raise PreflightFailed(problems)
        self._open_log(frame)
        self.state = ["ready"] * self.n
        self.emit("preflight", "pre-flight checks passed")

    def _frame(self) -> SharedFrame:
        origin = self.mission.flight.origin
        if origin is None and self.use_sitl:
            origin = self.mission.sitl.home
        if origin is not None:
            return SharedFrame(*origin)
        return SharedFrame.at_home(self.vehicles[0].ch.latest["HOME_POSITION"])

    # --- take-off and control start -----------------------------------------------------
    async def _take_off(self) -> None:
        self._phase("takeoff")
        alts = self.plan.altitudes
        timeout = self.mission.flight.takeoff_timeout

        async def one(k: int, v: Vehicle) -> None:
            await v.takeoff(float(alts[k]), timeout)
            self.state[k] = "airborne"
            self.emit("airborne", f"vehicle {v.sysid} at {alts[k]:.1f} m", sysid=v.sysid)

        await _all(one(k, v) for k, v in enumerate(self.vehicles))

    async def _start_control(self) -> None:
        async def one(k: int, v: Vehicle) -> None:
            await v.start_velocity_control()
            self.state[k] = "controlled"

        await _all(one(k, v) for k, v in enumerate(self.vehicles))
        self.commanded = list(range(self.n))
        fs = self.mission.failsafe
        self.control = FormationControl(
            self.plan.scenario, self.mission.flight.hold_at_end, max(fs.min_separation, 1.0)
        )
        self.t0 = self.clock.now()
        self.emit("control", f"{self.vehicles[0].dialect.velocity_mode}: formation control starts")

    # --- the control loop ---------------------------------------------------------------
    async def _control_loop(self) -> str:
        # Everything built so far lives for the whole flight: keep it out of the garbage
        # collector's generations, so its passes stay short and rare (tick latency tail).
        gc.freeze()
        period = 1.0 / self.mission.flight.rate
        t_next = self.mission_time()
        while True:
            if self._abort.is_set():
                return ABORT
            now = self.mission_time()
            if now < t_next:
                await asyncio.sleep(self.clock.wall_seconds(t_next - now))
                continue
            t_next += period
            if t_next < now:
                t_next = now + period
            if self._requested is not None:
                return self._requested
            outcome = self.tick()
            if outcome is not None:
                return outcome

    def tick(self) -> str | None:
        """One control tick for the whole swarm; an outcome ends the loop."""
        wall = time.monotonic()
        self._observe_clock()
        t = self.mission_time(wall)
        fs = self.mission.failsafe
        rate = self.clock.rate
        ned, has_fix = self._positions(self.plan.frame)
        pos_age = np.array(
            [
                (wall - v.ch.received_at.get("GLOBAL_POSITION_INT", -np.inf)) * rate
                for v in self.vehicles
            ]
        )
        hb_age = np.array([(wall - v.ch.last_heartbeat_wall) * rate for v in self.vehicles])

        # Our own loop was late (a stalled process, a busy machine): what arrived meanwhile
        # may not be read yet, so ages say nothing about the links. Hold for this tick
        # and judge the links on the next one.
        late = self._last_tick_wall and wall - self._last_tick_wall > max(
            LATE_TICK, 5.0 / (self.mission.flight.rate * rate)
        )
        self._last_tick_wall = wall
        if late:
            self.late_ticks += 1
            self._stop(self.commanded)
            return None
        outcome = self._check_links(ned, pos_age, hb_age, fs)
        if outcome is not None:
            return outcome
        if not self.commanded:
            return NO_VEHICLES
        idx = np.array(self.commanded)
        commanded = np.zeros(self.n, dtype=bool)
        commanded[idx] = True
        ne, up = ned[:, :2], -ned[:, 2]

        stale = (pos_age[idx] > fs.stale_after) | ~has_fix[idx]
        if stale.any():
            if self._stale_since is None:
                self._stale_since = t
                old = [self.vehicles[k].sysid for k in idx[stale]]
                self.emit(
                    "stale", f"stale position from {old}: holding", level="warning", sysids=old
                )
            self._stop(idx)
            self._record(t, wall, None, idx, ned, "stale-hold")
            return None
        if self._stale_since is not None:
            self.emit("fresh", "positions fresh again: control resumes")
            self._stale_since = None

        v_up = self._altitude_hold(idx, up[idx])
        if self._paused_at is not None:
            for j, k in enumerate(idx):
                self.vehicles[k].send_velocity(0.0, 0.0, -v_up[j])
            self.control.t_prev = t
            self._phase("paused")
            self._record(t, wall, None, idx, ned, "paused")
            return None

        # Vehicles we see flying but do not command: obstacles, and in the separation check.
        visible = np.array(
            [not commanded[k] and self._visible(k, pos_age, hb_age) for k in range(self.n)]
        )
        foreign = np.flatnonzero(visible)
        step = self.control.step(t, ne[idx], ne[foreign] if len(foreign) else None)

        if self.plan.geofence is not None:
            breach = self.plan.geofence.predicted(ne[idx], up[idx], step.v, v_up)
            bad = [(self.vehicles[k].sysid, w) for k, w in zip(idx, breach, strict=True) if w]
            if bad:
                text = "; ".join(f"vehicle {s} would be {', '.join(w)}" for s, w in bad)
                self.emit(
                    "geofence",
                    f"predicted geofence breach: {text}",
                    level="error",
                    sysids=[s for s, _ in bad],
                )
                self._record(t, wall, step, idx, ned, "failsafe-hold")
                return FAILSAFE_HOLD
        separation = None
        if fs.min_separation > 0:
            seen = np.flatnonzero(commanded | visible)
            if len(seen) > 1:
                p = np.column_stack([ne[seen], up[seen]])
                d = np.linalg.norm(p[:, None] - p[None], axis=-1)
                d[np.diag_indices(len(seen))] = np.inf
                separation = float(d.min())
                if d.min() < fs.min_separation:
                    a, b = np.unravel_index(d.argmin(), d.shape)
                    pair = [self.vehicles[seen[a]].sysid, self.vehicles[seen[b]].sysid]
                    self.emit(
                        "separation",
                        f"vehicles {pair[0]} and {pair[1]} are {d.min():.2f} m "
                        f"apart (< {fs.min_separation:g} m)",
                        level="error",
                        sysids=pair,
                    )
                    self._record(t, wall, step, idx, ned, "failsafe-hold")
                    return FAILSAFE_HOLD

        for j, k in enumerate(idx):
            self.vehicles[k].send_velocity(step.v[j, 0], step.v[j, 1], -v_up[j])
        sent = time.monotonic()
        self._phase(step.phase)
        if step.reached and self.control.formed_at == t:
            self.emit("formed", f"formation reached at t = {t:.1f} s", formed_at=t)
        self._record(t, wall, step, idx, ned, step.phase, sent, separation)
        if step.done:
            return DONE
        max_time = self.mission.flight.max_time
        if t > max_time:
            self.emit("max-time", f"formation control ran {max_time:g} s: ending", level="warning")
            return MAX_TIME
        return None

    def _altitude_hold(self, idx: np.ndarray, up: np.ndarray) -> np.ndarray:
        """Climb rate (m/s, up) that brings each commanded vehicle to its layer."""
        fl = self.mission.flight
        error = self.plan.altitudes[idx] - up
        return np.clip(fl.altitude_gain * error, -fl.max_climb, fl.max_climb)

    def _stop(self, ks) -> None:
        """Zero velocity for these vehicles (they stay in OFFBOARD/GUIDED)."""
        for k in ks:
            self.vehicles[k].send_velocity(0.0, 0.0, 0.0)

    def _observe_clock(self) -> None:
        for k in self.commanded or range(len(self.vehicles)):
            m = self.vehicles[k].ch.latest.get("GLOBAL_POSITION_INT")
            if m is None:
                continue
            if m is not self._last_ref_msg:
                self._last_ref_msg = m
                self.clock.observe(
                    m.time_boot_ms / 1000.0, self.vehicles[k].ch.received_at["GLOBAL_POSITION_INT"]
                )
            return

    def _visible(self, k: int, pos_age: np.ndarray, hb_age: np.ndarray) -> bool:
        """A vehicle we do not command but still see flying (an obstacle to the others)."""
        fs = self.mission.failsafe
        v = self.vehicles[k]
        rel = v.relative_altitude
        return (
            pos_age[k] < fs.link_timeout
            and hb_age[k] < fs.link_timeout
            and rel is not None
            and rel > 0.5
        )

    def _check_links(self, ned, pos_age, hb_age, fs) -> str | None:
        for k, v in enumerate(self.vehicles):
            fresh = pos_age[k] < fs.stale_after and hb_age[k] < min(fs.link_timeout, 2.0)
            if self.state[k] == "lost" and fresh:
                self.state[k] = "back"
                self.emit(
                    "vehicle-back",
                    f"vehicle {v.sysid} is heard again; it is not re-used",
                    sysid=v.sysid,
                    level="warning",
                )
        for k in list(self.commanded):
            v = self.vehicles[k]
            if hb_age[k] > fs.link_timeout or pos_age[k] > fs.link_timeout:
                what = "heartbeat" if hb_age[k] > fs.link_timeout else "position"
                self._retire(k, ned, "lost")
                self.emit(
                    "vehicle-lost",
                    f"vehicle {v.sysid}: no {what} for {fs.link_timeout:g} s "
                    f"(policy: {fs.on_link_loss})",
                    sysid=v.sysid,
                    level="error",
                )
                if fs.on_link_loss == "hold":
                    return FAILSAFE_HOLD
                if fs.on_link_loss == "land":
                    return LAND_ALL
                continue
            if v.mode != v.dialect.velocity_mode or not v.armed:
                self._retire(k, ned, "taken-over")
                self.streamer.remove(v)
                self.emit(
                    "takeover",
                    f"vehicle {v.sysid} left {v.dialect.velocity_mode} "
                    f"(now {v.mode or 'unknown'}, {'armed' if v.armed else 'disarmed'}): "
                    "no longer commanded, avoided as an obstacle",
                    sysid=v.sysid,
                    level="warning",
                )
        return None

    def _retire(self, k: int, ned: np.ndarray, state: str) -> None:
        j = self.commanded.index(k)
        x = ned[self.commanded, :2]
        self.commanded.remove(k)
        self.state[k] = state
        self.streamer.remove(self.vehicles[k])
        if self.commanded:
            self.control.retire(j, x)

    def _positions(self, frame: SharedFrame) -> tuple[np.ndarray, np.ndarray]:
        """NED positions ``(n, 3)`` in the shared frame (NaN where unknown) and a has-fix mask."""
        lat = np.full(len(self.vehicles), np.nan)
        lon, alt = lat.copy(), lat.copy()
        for k, v in enumerate(self.vehicles):
            m = v.ch.latest.get("GLOBAL_POSITION_INT")
            if has_fix(m):
                lat[k], lon[k], alt[k] = m.lat / 1e7, m.lon / 1e7, m.alt / 1e3
        ok = ~np.isnan(lat)
        ned = np.full((len(self.vehicles), 3), np.nan)
        if ok.any():
            ned[ok] = frame.to_ned(lat[ok], lon[ok], alt[ok])
        return ned, ok

    # --- the end ------------------------------------------------------------------------
    async def _end(self, outcome: str) -> bool:
        """Stop every commanded vehicle, then the end action; True once all are down."""
        flying = [
            k
            for k in range(self.n)
            if self.state[k] in ("controlled", "airborne")
            or (self.state[k] in ("ready", "connected") and self.vehicles[k].armed)
        ]
        # A lost vehicle that came back was never re-used; now that the flight ends it
        # is landed with the others (its own failsafe had it holding or landing).
        flying += [k for k in range(self.n) if self.state[k] == "back" and self.vehicles[k].armed]
        fs = self.mission.failsafe
        if outcome in (FAILSAFE_HOLD, ABORT):
            self._phase("failsafe-hold" if outcome == FAILSAFE_HOLD else "abort-hold")
            for k in flying:
                self.state[k] = "holding"
            await self._each(flying, "hold", lambda v: v.hold())
            if outcome == FAILSAFE_HOLD:
                self.emit("hold", f"holding (after_hold: {fs.after_hold})", level="warning")
                wait = fs.hold_time if fs.after_hold == "land" else None
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._abort.wait(), wait)
        else:
            for k in flying:
                self.vehicles[k].send_velocity(0.0, 0.0, 0.0)
        action = self.mission.flight.end if outcome in (DONE, MAX_TIME, NO_VEHICLES) else "land"
        if outcome == RTL_ALL:
            action = "rtl"
        self._phase("landing" if action == "land" else "rtl")
        verb = (lambda v: v.land()) if action == "land" else (lambda v: v.return_to_launch())
        for k in flying:
            self.state[k] = "landing" if action == "land" else "returning"
        await self._each(flying, action, verb)
        for k in flying:
            await self.vehicles[k].stop_velocity_control()
        timeout = max(self.plan.altitudes.max() / 0.5 + 30.0, 60.0) if self.plan else 60.0
        down = await self._each(flying, "wait-disarmed", lambda v: v.wait_disarmed(timeout))
        for k in flying:
            if down.get(k):
                self.state[k] = "landed"
        self._phase("done")
        landed = all(down.get(k) for k in flying)
        level: Level = "info" if landed else "error"
        self.emit(
            "end",
            f"{outcome}: {len([k for k in flying if down.get(k)])} of {len(flying)} "
            f"vehicles down and disarmed",
            level=level,
            outcome=outcome,
            landed=landed,
        )
        return landed

    async def _each(self, ks: list[int], what: str, verb) -> dict[int, bool]:
        async def one(k: int) -> bool:
            v = self.vehicles[k]
            try:
                await verb(v)
                return True
            except Exception as exc:
                self.emit(
                    "command-failed",
                    f"vehicle {v.sysid}: {what} failed: {exc}",
                    sysid=v.sysid,
                    level="error",
                )
                return False

        results = await asyncio.gather(*(one(k) for k in ks))
        return dict(zip(ks, results, strict=True))


async def _all(coros) -> None:
    """Run all; if any fails, let the others finish, then raise the first failure."""
    results = await asyncio.gather(*coros, return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r


__all__ = ["Flight", "FlightError", "FlightResult"]
