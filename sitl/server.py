"""The SITL stand-in: N vehicles in one asyncio process over real UDP MAVLink 2.

One ticker serves every vehicle: each physics step (simulated time) is followed by the
telemetry that is due then and, at the logic rate, the autopilot rules, which costs
about a third of the CPU of one task per vehicle. At a speedup the ticker takes as
many steps per wake-up as simulated time has advanced, so every message still
carries its exact simulated time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl import rtk as rtk_rx
from swarmctl_sitl import telemetry as tm
from swarmctl_sitl.autopilots import ACCEPTED, AUTOPILOTS, DENIED, UNSUPPORTED
from swarmctl_sitl.battery import BatteryModel, BatteryReading
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.faults import apply_schedule, estimator_smoothing, gauss_markov
from swarmctl_sitl.fleet import Fleet
from swarmctl_sitl.link import Address, Link, TcpLink
from swarmctl_sitl.radio import Direction, Radio
from swarmctl_sitl.vehicle import Vehicle

M = mavlink
#: Wall-clock period of the tickers at most this often (substeps catch up at speedups).
MIN_WALL_PERIOD = 0.005
#: Receive buffer (bytes) of a UDP socket that serves several vehicles (shared layout).
SHARED_RCVBUF = 1 << 20


def _pack(sysid: int, msg: mavlink.MAVLink_message, link: Link) -> bytes:
    """``msg`` from ``sysid`` as one frame on ``link`` (``Sitl.send``'s packer)."""
    return link.pack(sysid, msg)


def grid_homes(cfg: SitlConfig, rng: np.random.Generator) -> np.ndarray:
    """Homes on a square grid ``spacing`` apart around the geodetic home, as ArduPilot's swarm launcher."""
    side = math.ceil(math.sqrt(cfg.count))
    k = np.arange(cfg.count)
    north = (k // side) * cfg.spacing
    east = (k % side) * cfg.spacing
    if cfg.home_offsets is not None:
        if len(cfg.home_offsets) != cfg.count:
            raise ValueError(f"{len(cfg.home_offsets)} home offsets for {cfg.count} vehicles")
        north, east = np.array(cfg.home_offsets, dtype=float).T
    north = north + rng.normal(0, cfg.home_noise, cfg.count) if cfg.home_noise else north
    east = east + rng.normal(0, cfg.home_noise, cfg.count) if cfg.home_noise else east
    lat, lon, alt = pymap3d.ned2geodetic(north, east, np.zeros(cfg.count), *cfg.home)
    alt = alt + np.array(cfg.home_altitude_offsets())  # ground that is not flat
    return np.column_stack([lat, lon, alt])


@dataclass(frozen=True)
class _FastClasses:
    """Which vehicles send the fast streams from arrays now (``Sitl._fast_classes``)."""

    #: Per fast stream: the vehicles whose frame is built from arrays, and those that
    #: send nothing of it now.
    by_stream: dict[int, tuple[np.ndarray, np.ndarray]]
    #: Vehicles with link faults: their frames, built from arrays too, go out through
    #: ``Sitl.send``'s faults, in the per-message path's order (the faults draw from
    #: the stand-in's random generator, and the frames' order is the tlog's).
    faulted: np.ndarray


class Sitl:
    """Start with ``async with Sitl(cfg) as sitl:`` (or ``await start()`` / ``await stop()``)."""

    def __init__(self, config: SitlConfig) -> None:
        self.cfg = config
        self.autopilot = AUTOPILOTS[config.autopilot]()
        self.fleet = Fleet(config.count, config.dynamics)
        self.fleet.rng = np.random.default_rng([config.seed, 0x7678])  # ReportBias draws
        rng = np.random.default_rng(config.seed)
        self.rng = random.Random(config.seed)
        #: The GPS position errors (see _gps_noise) and the simulated time they are of.
        self._gps_rng = np.random.default_rng([config.seed, 0x6770])
        self._gps_error: np.ndarray | None = None  # as reported (estimator_smoothing)
        self._gps_raw: np.ndarray | None = None  # the receiver's (gauss_markov)
        self._gps_error_t = 0.0
        self.homes = grid_homes(config, rng)
        defaults = self._default_intervals()
        self.realistic = config.boot == "realistic"
        self.vehicles = [self._make_vehicle(i, defaults) for i in range(config.count)]
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        self._set_up_vehicles()
        if len(self.by_sysid) != config.count:
            raise ValueError("system ids must be unique")
        if not all(1 <= s <= 255 for s in self.by_sysid):
            raise ValueError("MAVLink system ids are 1..255 (at most 255 vehicles)")
        self.links: list[Link] = []
        #: The TCP server link when ``tcp_port`` is set (its ``bind`` is where it listens).
        self.tcp: TcpLink | None = None
        self.links_of: dict[int, list[Link]] = {v.sysid: [] for v in self.vehicles}
        self._served_by: dict[int, tuple[Link, list[Vehicle], frozenset[int]]] = {}
        self.geo = tm.Geodetic(self.homes)
        self.sim_time = 0.0
        self._schedule_streams()
        self._make_radios()
        self._tasks: list[asyncio.Task] = []
        self._wall0 = 0.0
        #: Wall seconds the simulated world waited for each host stall beyond
        #: ``max_host_stall`` (``SitlConfig``), in order.
        self.host_stalls: list[float] = []
        self._next_logic = 0.0
        self.steps = 0
        self.telemetry_errors = 0
        self.last_error: Exception | None = None

    def _make_vehicle(self, i: int, defaults: dict[int, float]) -> Vehicle:
        """Vehicle ``i`` at its home, with its flavour's boot and streams."""
        cfg = self.cfg
        boot = self.autopilot.make_boot(
            cfg.boot or "realistic", cfg.ready_after or 2.0, float(self.homes[i, 2])
        )
        return Vehicle(i, cfg.sysid(i), self.autopilot, self.fleet, self.homes[i], boot, defaults)

    def _set_up_vehicles(self) -> None:
        """What the configuration sets per vehicle after they exist: power-on times, the
        take-off race, climb rates, the fault schedule and the RTK receivers."""
        config = self.cfg
        #: Each vehicle's power-on time (simulated s; ``SitlConfig.power_on``).
        self.power_on = np.array(config.power_on_times())
        for v, t_on in zip(self.vehicles, self.power_on.tolist(), strict=True):
            v.power_on = t_on
            v.takeoff_race = config.px4_takeoff_race
        if config.battery is not None:
            self.fleet.battery_model = BatteryModel(config.count, config.battery)
        if config.climb_spread:
            u = np.random.default_rng([config.seed, 0x636C]).random(config.count)
            self.fleet.climb_factor = 1.0 - config.climb_spread * u
        if config.faults:
            apply_schedule(self.vehicles, config.faults)
            for v in self.vehicles:
                v.faults.advance(0.0)  # what is due at the start is in force from it
        #: Each vehicle's RTK receiver (``GPS_RTCM_DATA`` in; fix type 6 while fresh).
        self.rtk = [rtk_rx.RtcmReceiver() for _ in self.vehicles]

    def _make_radios(self) -> None:
        """The SiK radios of ``SitlConfig.radio``: one for the network (``shared``) or
        one per vehicle; each carries its vehicles' first UDP link (the API, SERIAL0 or
        shared link; a PX4 GCS link and the TCP server bypass it)."""
        radio = self.cfg.radio
        self.radios: list[Radio] = []
        self.radio_of: dict[int, Radio] = {}
        if radio is None:
            return
        if radio.shared:
            self.radios = [Radio(radio, self.cfg.speedup)]
            self.radio_of = dict.fromkeys(self.by_sysid, self.radios[0])
        else:
            self.radios = [Radio(radio, self.cfg.speedup) for _ in self.vehicles]
            self.radio_of = {v.sysid: r for v, r in zip(self.vehicles, self.radios, strict=True)}

    def _schedule_streams(self) -> None:
        """Each vehicle's stream intervals and when each stream is next due."""
        n = self.cfg.count
        self.next_due = np.zeros((n, len(tm.STREAMED)))
        self.interval_table = np.array(
            [[v.intervals[m] for m in tm.STREAMED] for v in self.vehicles]
        )
        # Stagger the slow streams across vehicles so they do not all fall in one step.
        share = np.arange(n)[:, None] / max(n, 1)
        slow = np.isfinite(self.interval_table) & (self.interval_table >= 0.5)
        self.next_due[slow] = (share * np.where(slow, self.interval_table, 0.0))[slow]

    def _default_intervals(self) -> dict[int, float]:
        """Streams a fresh link gets: PX4 streams by itself; ArduCopter waits to be asked.

        PX4 with ``px4_streams="recorded"`` (the realistic boot's default) streams what
        the recorded firmware streamed unasked on its API link (``tm.PX4_RECORDED_RATES``);
        with "minimal" (the fast boot's), the few streams below. ``position_rate`` (if
        set) overrides the position and attitude rates.
        """
        off = math.inf
        intervals = {m: off for m in tm.STREAMED}
        intervals[M.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        if not self.autopilot.streams_unasked:
            return intervals  # ArduCopter waits to be asked
        position = (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        if self.cfg.px4_streams == "recorded":
            intervals.update({m: 1.0 / hz for m, hz in tm.PX4_RECORDED_RATES.items()})
            if self.cfg.position_rate is not None:
                for m in (*position, M.MAVLINK_MSG_ID_ATTITUDE):
                    intervals[m] = 1.0 / self.cfg.position_rate
            return intervals
        rate = 1.0 / (self.cfg.position_rate or 10.0)
        return intervals | {
            M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: rate,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: rate,
            M.MAVLINK_MSG_ID_ATTITUDE: rate,
            M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
        }

    # --- lifecycle ---------------------------------------------------------------------
    async def __aenter__(self) -> Sitl:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        await self._open_links(loop)
        self._wall0 = loop.time()
        self._tasks = [
            asyncio.create_task(self._physics_ticker(), name="sitl-physics"),
        ]
        for radio in self.radios:
            radio.start()

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for radio in self.radios:
            await radio.stop()
        for link in self.links:
            link.close()
        self._tasks = []

    async def _open(
        self,
        loop: asyncio.AbstractEventLoop,
        name: str,
        bind: int,
        remote: Address | None,
        sysids: Iterable[int],
    ) -> Link:
        link = Link(name, (self.cfg.host, bind), remote, self._on_message, self.cfg.signing_key)
        link.coalesce = self.cfg.coalesce
        await loop.create_datagram_endpoint(lambda: link, local_addr=(self.cfg.host, bind))
        link.bind = link.transport.get_extra_info("sockname")[:2]
        self.links.append(link)
        sysids = list(sysids)
        for s in sysids:
            self.links_of[s].append(link)
        sock = link.transport.get_extra_info("socket")
        if len(sysids) > 1 and sock is not None:
            # One socket for many vehicles: room for a bridge's burst of setpoints to all
            # of them (the default ~200 datagrams would drop the rest of a burst).
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SHARED_RCVBUF)
        return link

    async def _open_links(self, loop: asyncio.AbstractEventLoop) -> None:
        await self._open_udp_links(loop)
        cfg = self.cfg
        if cfg.tcp_port is not None:
            # One TCP server for every vehicle, besides the UDP links (ArduPilot's 5760);
            # last in links_of, so the UDP links keep their indices.
            tcp = TcpLink("tcp", (cfg.host, cfg.tcp_port), None, self._on_message, cfg.signing_key)
            tcp.coalesce = cfg.coalesce
            await tcp.start()
            self.tcp = tcp
            self.links.append(tcp)
            for s in self.by_sysid:
                self.links_of[s].append(tcp)

    async def _open_udp_links(self, loop: asyncio.AbstractEventLoop) -> None:
        cfg, host = self.cfg, self.cfg.host
        if cfg.layout == "shared":
            await self._open(
                loop, "shared", cfg.shared_bind, (host, cfg.shared_port), self.by_sysid
            )
            return
        for i, v in enumerate(self.vehicles):
            for name, bind, port in self.autopilot.udp_links(cfg, i):
                await self._open(loop, name, bind, (host, port), [v.sysid])

    # --- time ---------------------------------------------------------------------------
    def _wall_period(self, rate: float) -> float:
        return max(MIN_WALL_PERIOD, 1.0 / (rate * self.cfg.speedup))

    def _target_time(self, loop: asyncio.AbstractEventLoop) -> float:
        return (loop.time() - self._wall0) * self.cfg.speedup

    async def _physics_ticker(self) -> None:
        loop = asyncio.get_running_loop()
        dt = 1.0 / self.cfg.physics_rate
        period = self._wall_period(self.cfg.physics_rate)
        logic_dt = 1.0 / self.cfg.logic_rate
        away_since, asked = loop.time(), 0.0
        while True:
            self._wait_out_host_stall(loop.time() - away_since - asked)
            target = self._target_time(loop)
            budget = loop.time() + 0.02  # when overloaded, still read the sockets
            while self.sim_time + dt <= target and loop.time() < budget:
                self.step(dt)
                self.send_due_telemetry()
                if self.sim_time >= self._next_logic:
                    self._next_logic = self.sim_time + logic_dt
                    for v in self.vehicles:
                        if v.powered(self.sim_time):
                            v.periodic(v.clock(self.sim_time))
            behind = self.sim_time + dt <= self._target_time(loop)
            if behind:
                # asyncio reads one datagram per socket per turn, and this turn took the
                # whole budget: read what waits, as a firmware reads its link.
                for link in self.links:
                    link.drain()
            asked = 0.0 if behind else period  # behind: just let the sockets in
            away_since = loop.time()
            await asyncio.sleep(asked)

    def _wait_out_host_stall(self, late: float) -> None:
        """The ticker woke ``late`` wall seconds after it asked to: beyond
        ``max_host_stall`` the host, not the link, held the simulation up, so the world
        resumes where it stopped instead of leaping ``late x speedup`` seconds on.

        Only time away from the ticker counts (other callbacks, the scheduler); its own
        physics turns, slow when the fleet is large, catch up as before.
        """
        limit = self.cfg.max_host_stall
        if limit > 0 and late > limit:
            self._wall0 += late - limit
            self.host_stalls.append(late - limit)

    def host_stall_summary(self) -> str | None:
        """One line on the host stalls the world waited out (for logs and the CLI);
        None when there were none."""
        held = self.host_stalls
        if not held:
            return None
        limit_ms = self.cfg.max_host_stall * 1000
        return (
            f"the host held the simulation up {len(held)} time{'s' * (len(held) != 1)}"
            f" past {limit_ms:.0f} ms"
            f" (longest {max(held) * 1000 + limit_ms:.0f} ms); its world waited"
            f" {sum(held):.2f} s of wall for them"
        )

    def step(self, dt: float) -> None:
        """One physics step of the whole fleet (public so tests can run it without I/O)."""
        f = self.fleet
        # Each vehicle's own clock (they differ when powered on apart).
        own = self.sim_time - self.power_on if self.power_on.any() else self.sim_time
        v_sp = f.setpoints(own, self.autopilot.velocity_target_timeout)
        for v in self.vehicles:
            if v.faults.schedule:
                v.faults.advance(self.sim_time)
            if v.faults.battery_sets:
                percent = v.faults.battery_due(self.sim_time)
                if percent is not None:
                    f.battery[v.index] = percent / 100.0
            if v.faults.failure == "falls" and not f.falling[v.index] and f.in_air[v.index]:
                f.falling[v.index] = True
        touched = f.step(v_sp, dt)
        self.sim_time += dt
        self.steps += 1
        for i in touched:
            v = self.vehicles[i]
            v.on_touchdown(v.clock(self.sim_time))

    # --- telemetry ------------------------------------------------------------------------
    def _battery(self, i: int) -> BatteryReading | None:
        """Vehicle ``i``'s modelled pack as the firmware reports it (None: no model)."""
        model = self.fleet.battery_model
        return None if model is None else model.reading(i, float(self.fleet.battery[i]))

    #: Build the position streams (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE) of
    #: all due vehicles from the fleet's arrays at once (``tm.FastStream``) instead of one
    #: pymavlink message each; the frames are byte for byte the same. Only unsigned, and
    #: only for vehicles without link faults (the others take the per-message path).
    fast_telemetry: bool = True

    def send_due_telemetry(self) -> None:
        """Send every stream that is due at the current simulated time (and queued one-shots).

        A vehicle's due streams go out in the order of ``tm.STREAMED`` (one stream of
        every vehicle, then the next), so each vehicle's frames and sequence numbers are
        as when sent vehicle by vehicle.
        """
        t = self.sim_time
        intervals = self.interval_table
        due = (self.next_due <= t + 1e-9) & np.isfinite(intervals)
        for v in self.vehicles:
            if v.pending:
                out, v.pending = v.pending, []
                for m in out:
                    self.send(v, m)
        if not due.any():
            return
        self.next_due = np.where(due, np.maximum(self.next_due + intervals, t), self.next_due)
        noise = self._gps_noise()
        lla = self.geo.update(self.fleet, t, noise)
        fast = self.fast_telemetry and self.cfg.signing_key is None and tm.FAST_PACK
        classes = None
        for k in np.flatnonzero(due.any(axis=0)).tolist():
            rows = np.flatnonzero(due[:, k])
            msg_id = tm.STREAMED[k]
            if fast and msg_id in tm.FAST_STREAMS:
                if classes is None:
                    classes = self._fast_classes(t)
                rows, built = self._send_fast(msg_id, rows, classes, t, lla)
            else:
                built = {}
            for i in rows.tolist():
                v = self.vehicles[i]
                if not v.powered(t):
                    continue  # off: silent
                payload = built.get(i)
                if payload is not None:  # from arrays, through the vehicle's link faults
                    self._through_faults(v, partial(self._fast_frame, msg_id, payload, v.sysid))
                    continue
                try:
                    msg = self._build(v, msg_id, v.clock(t), lla)
                    if msg is not None:
                        self.send(v, msg)
                except (ValueError, OverflowError) as exc:  # one broken vehicle: not the rest
                    self.telemetry_errors += 1
                    self.last_error = exc

    def _fast_classes(self, t: float) -> _FastClasses:
        """Per fast stream, which vehicles send it from arrays and which send nothing now.

        A vehicle with ``gps_lost``, a fault schedule or before its boot initialised
        takes the per-message path (``_build`` decides); so does a vehicle whose
        GLOBAL_POSITION_INT is not the one with a fix (nothing before the fix on PX4,
        zeros on ArduCopter). A vehicle with link faults (loss, latency, ...) builds its
        frames from arrays too, but sends them through its faults (``_FastClasses``).
        """
        n = len(self.vehicles)
        quiet = np.zeros(n, bool)
        fix = np.zeros(n, bool)
        local = np.zeros(n, bool)
        faulted = np.zeros(n, bool)
        need_position = self.realistic and not self.autopilot.position_before_fix
        for i, v in enumerate(self.vehicles):
            fa, boot = v.faults, v.boot
            if v.power_on or fa.schedule or fa.gps_lost or not boot.initialised(t):
                continue  # (a clock of its own: the per-message path)
            quiet[i] = True
            fix[i] = boot.gps(t) and (boot.position(t) if need_position else True)
            local[i] = boot.local_position(t)
            faulted[i] = fa.active
        none = np.zeros(n, bool)
        by_stream = {
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (fix, none),
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (quiet & local, quiet & ~local),
            M.MAVLINK_MSG_ID_ATTITUDE: (quiet, none),
        }
        return _FastClasses(by_stream, faulted)

    def _send_fast(
        self,
        msg_id: int,
        rows: np.ndarray,
        classes: _FastClasses,
        t: float,
        lla: np.ndarray,
    ) -> tuple[np.ndarray, dict[int, bytes]]:
        """Send ``msg_id`` of the due vehicles ``rows`` from arrays; returns the rows left
        to the per-message path (see ``_fast_classes``; numbers out of range) and the
        payloads built for those of them with link faults, which the per-message loop
        sends through the faults where it would have sent their messages: the rows keep
        the order they had when a link fault meant the per-message path."""
        fast_mask, nothing = classes.by_stream[msg_id]
        faulted = classes.faulted
        ok = fast_mask[rows]
        through = ok & faulted[rows]
        slow = rows[(~ok & ~nothing[rows]) | through]
        idx = rows[ok]
        if not len(idx):
            return slow, {}
        stream = tm.FAST_STREAMS[msg_id]
        good = stream.valid(idx, self.fleet, lla)
        if not good.all():
            bad = idx[~good]  # the per-message path decides (the faulted ones are in slow)
            slow = np.concatenate([slow, bad[~faulted[bad]]])
            idx = idx[good]
        payloads = stream.payloads(idx, self.fleet, lla, self.homes, int(t * 1000))
        built = {}
        vehicles, links_of = self.vehicles, self.links_of
        for i, payload in zip(idx.tolist(), payloads, strict=True):
            if faulted[i]:
                built[i] = payload
                continue
            sysid = vehicles[i].sysid
            for link in links_of[sysid]:
                frame = stream.frame(payload, link.encoder(sysid))
                if self.radios:
                    self._transmit(sysid, link, frame)
                else:
                    link.send_bytes(frame)
        return slow, built

    def _fast_frame(self, msg_id: int, payload: bytes, sysid: int, link: Link) -> bytes:
        """One frame of a fast stream's ``payload`` from ``sysid`` on ``link`` (bumps its
        sequence number), as ``link.pack`` gives for the same message."""
        return tm.FAST_STREAMS[msg_id].frame(payload, link.encoder(sysid))

    def _gps_noise(self) -> np.ndarray:
        """Each vehicle's GPS position error (n, 3) now: ``faults.gps_noise`` as a
        Gauss–Markov process of correlation time ``faults.gps_noise_tau``
        (:func:`~swarmctl_sitl.faults.gauss_markov`) as the estimator reports it
        (:func:`~swarmctl_sitl.faults.estimator_smoothing`), advanced to the simulated
        time; the same error for every message of one instant. Horizontal only: both
        autopilots estimate height from the barometer by default (EKF2_HGT_REF,
        EK3_SRC1_POSZ), so the GPS's vertical error does not reach the reported
        altitude (with which they also fly their own take-off and hold). White noise
        (``gps_noise_tau`` 0) stays on all three axes, as before. An RTK fix: centimetre white
        noise instead (never more than the plain noise)."""
        sig = np.array([v.faults.gps_noise for v in self.vehicles])
        if not sig.any():
            self._gps_error = None
            return np.zeros((self.fleet.n, 3))
        t = self.sim_time
        if self._gps_error is None or self._gps_error_t != t:
            w = self._gps_rng.normal(size=(self.fleet.n, 3))
            tau = np.array([v.faults.gps_noise_tau for v in self.vehicles])
            if self._gps_error is None:  # from the stationary distribution
                raw = reported = sig[:, None] * w
            else:
                dt = t - self._gps_error_t
                raw = gauss_markov(self._gps_raw, dt, sig, tau, w)
                reported = estimator_smoothing(self._gps_error, raw, dt)
            white = tau <= 0  # white noise is what it says: a new draw, unsmoothed
            self._gps_raw = raw
            self._gps_error = np.where(white[:, None], raw, reported)
            self._gps_error[~white, 2] = 0.0  # the estimated height is the barometer's
            self._gps_error_t = t
        rtk = [r.fresh(t) for r in self.rtk]
        if not any(rtk):
            return self._gps_error
        cm = np.random.default_rng(self.steps).normal(size=(self.fleet.n, 3))
        cm *= np.minimum(sig, rtk_rx.RTK_NOISE)[:, None]
        return np.where(np.array(rtk)[:, None], cm, self._gps_error)

    def _build(
        self, v: Vehicle, msg_id: int, t: float, lla: np.ndarray
    ) -> mavlink.MAVLink_message | None:
        ms = int(t * 1000)
        i, f = v.index, self.fleet
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return v.heartbeat()
        if msg_id in tm.EXTRA:
            return self._build_extra(v, msg_id, t, lla, ms)
        if not v.boot.initialised(t):
            return None  # ArduCopter streams nothing but HEARTBEAT before "ArduPilot Ready"
        fix = v.gps_fix(t)
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            # PX4 sends no position before its fix (realistic: its EKF's global
            # position, recorded from 2.5 s); ArduCopter sends zeros.
            px4_ok = v.has_position(t) if self.realistic else fix
            if not self.autopilot.position_before_fix and not px4_ok:
                return None
            return tm.global_position(i, f, lla, ms, fix, float(self.homes[i, 2]))
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            ok = v.boot.local_position(t) and not v.faults.gps_lost
            return tm.local_position(i, f, ms) if ok else None
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            return tm.attitude(i, f, ms)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            return tm.sys_status(fix, v.ready(t), float(f.battery[i]), self._battery(i))
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            return tm.gps_raw(lla, i, f, int(t * 1e6), fix, self.rtk[i].fresh(self.sim_time))
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return tm.extended_sys_state(v.landed_state())
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            ok = v.boot.home(t) and not v.faults.gps_lost
            return tm.home_position(self.homes[i]) if ok else None
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            return tm.battery_status(float(f.battery[i]), self._battery(i))
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return tm.autopilot_version(v.sysid, self.autopilot.firmware_version)
        return None

    def _build_extra(
        self, v: Vehicle, msg_id: int, t: float, lla: np.ndarray, ms: int
    ) -> mavlink.MAVLink_message | None:
        """PX4's further streams (placeholders from the state) and ArduPilot's EKF report."""
        i, f = v.index, self.fleet
        usec = int(t * 1e6)
        if msg_id == tm.EKF_STATUS_REPORT:
            if not self.autopilot.ekf_status_report or not v.boot.initialised(t):
                return None
            flags = v.boot.ekf_flags(t)
            if flags is not None and v.faults.gps_lost:
                flags &= ~(16 | 8 | 512 | 256)  # no horizontal position without GPS
            return None if flags is None else tm.ekf_status_report(flags)
        if not self.autopilot.px4_streams:
            return None  # (ArduCopter sends these only in other dialect forms; not modelled)
        if msg_id == M.MAVLINK_MSG_ID_HIGHRES_IMU:
            return tm.highres_imu(i, f, usec, float(lla[i, 2]))
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return tm.attitude_quaternion(i, f, ms)
        if msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
            return tm.odometry(i, f, usec)
        if msg_id == M.MAVLINK_MSG_ID_TIMESYNC:
            return tm.timesync(t)
        if msg_id == M.MAVLINK_MSG_ID_ALTITUDE:
            return tm.altitude(i, f, usec, float(lla[i, 2]), float(self.homes[i, 2]))
        if msg_id == M.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            return tm.distance_sensor(i, f, ms)
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            return tm.attitude_target(i, f, ms, v.armed)
        if msg_id == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return tm.position_target_local(i, f, ms)
        if msg_id == M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            return tm.servo_output_raw(usec, v.armed)
        if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            return tm.vfr_hud(i, f, float(lla[i, 2]), v.armed)
        if msg_id == M.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            return tm.estimator_status(usec, v.has_position(t))
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return tm.system_time(ms, int(time.time() * 1e6))
        if msg_id == M.MAVLINK_MSG_ID_SCALED_PRESSURE:
            return tm.scaled_pressure(ms, float(lla[i, 2]))
        if msg_id == M.MAVLINK_MSG_ID_PING:
            return tm.ping(usec, int(t))
        if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return tm.mission_current()
        if msg_id == M.MAVLINK_MSG_ID_VIBRATION:
            return tm.vibration(usec)
        return None

    def send(self, v: Vehicle, msg: mavlink.MAVLink_message) -> None:
        """Send one message of vehicle ``v`` on each of its links, through its faults."""
        self._through_faults(v, partial(_pack, v.sysid, msg))

    def _through_faults(self, v: Vehicle, frame_on: Callable[[Link], bytes]) -> None:
        """Send vehicle ``v``'s frame on each of its links, through its faults:
        ``frame_on(link)`` packs it for a link (its sequence number moves on only for a
        frame that is not lost on the way out)."""
        fa = v.faults
        t = self.sim_time
        if t < v.power_on or fa.link_down(t):
            return  # not powered on yet, or its link is down
        for link in self.links_of[v.sysid]:
            if fa.drops(self.rng, t):
                link.counters.dropped_by_faults += 1
                continue
            buf = frame_on(link)
            copies = fa.copies(self.rng)
            delay = fa.delay(self.rng) / self.cfg.speedup if fa.active else 0.0
            out = partial(self._transmit, v.sysid, link) if self.radios else link.send_bytes
            for _ in range(copies):
                if delay > 0:
                    asyncio.get_running_loop().call_later(delay, out, buf)
                else:
                    out(buf)

    def _transmit(self, sysid: int, link: Link, buf: bytes) -> None:
        """Send ``buf`` of vehicle ``sysid`` on ``link``: through its radio's air (a
        window, the buffer, the budget) if the radio carries that link."""
        radio = self.radio_of.get(sysid)
        if radio is None or link is not self.links_of[sysid][0]:
            link.send_bytes(buf)
            return
        radio.send(Direction.DOWN, len(buf), partial(link.send_bytes, buf))

    # --- receiving -------------------------------------------------------------------------
    def _served(self, link: Link) -> tuple[list[Vehicle], frozenset[int]]:
        """The vehicles ``link`` serves and their sysids (cached: links are fixed once
        started; a shared link serves every vehicle, and a look-up per received message
        would cost as much as the message)."""
        key = id(link)
        hit = self._served_by.get(key)
        if hit is None or hit[0] is not link:
            served = [v for s, v in self.by_sysid.items() if link in self.links_of[s]]
            hit = (link, served, frozenset(v.sysid for v in served))
            self._served_by[key] = hit
        return hit[1], hit[2]

    def _on_message(self, link: Link, m: mavlink.MAVLink_message, addr: Address) -> None:
        target = getattr(m, "target_system", 0)
        served, sysids = self._served(link)
        if target == 0:
            recipients = served
        elif target in sysids:
            recipients = [self.by_sysid[target]]
        else:
            link.counters.not_for_us += 1
            return
        if self.radios:
            self._radio_receive(link, m, recipients)
        else:
            self._receive(link, m, recipients)

    def _radio_receive(
        self, link: Link, m: mavlink.MAVLink_message, recipients: list[Vehicle]
    ) -> None:
        """``m`` crosses each radio of ``recipients`` that carries ``link`` (once per
        radio) before they hear it; a HEARTBEAT makes the ground radio report."""
        by_radio: dict[int, tuple[Radio, list[Vehicle]]] = {}
        direct = []
        for v in recipients:
            radio = self.radio_of.get(v.sysid)
            if radio is None or link is not self.links_of[v.sysid][0]:
                direct.append(v)
            else:
                by_radio.setdefault(id(radio), (radio, []))[1].append(v)
        if direct:
            self._receive(link, m, direct)
        size = len(m.get_msgbuf())
        status_to = link.send_bytes if m.get_type() == "HEARTBEAT" else None
        for radio, group in by_radio.values():
            radio.send(Direction.UP, size, partial(self._receive, link, m, group), status_to)

    def _receive(self, link: Link, m: mavlink.MAVLink_message, recipients: list[Vehicle]) -> None:
        """``recipients`` hear ``m`` (each through its own link faults)."""
        for v in recipients:
            if not v.powered(self.sim_time):
                continue  # not powered on yet: nothing listens
            fa = v.faults
            if fa.link_down(self.sim_time) or fa.drops(self.rng, self.sim_time):
                link.counters.dropped_by_faults += 1
                continue
            if fa.latency or fa.jitter:
                delay = fa.delay(self.rng) / self.cfg.speedup
                asyncio.get_running_loop().call_later(delay, self.handle, v, m)
            else:
                self.handle(v, m)

    def handle(self, v: Vehicle, m: mavlink.MAVLink_message) -> None:
        """Act on one message addressed to vehicle ``v``."""
        t = v.clock(self.sim_time)  # the vehicle's own time
        kind = m.get_type()
        if kind == "HEARTBEAT":
            v.on_heartbeat(m, t)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if v.faults.cuts_after_target or v.faults.battery_after_target:
                v.faults.on_target(self.sim_time)  # timed from offboard control's start
            v.on_local_target(m, t)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            if v.faults.cuts_after_target or v.faults.battery_after_target:
                v.faults.on_target(self.sim_time)
            v.on_global_target(m, t)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(v, m, t)
        elif kind == "PARAM_REQUEST_LIST":
            for k, name in enumerate(v.param_names()):
                self.send(v, v.param_value(name, k))
        elif kind == "PARAM_REQUEST_READ":
            name = m.param_id if m.param_index < 0 else _nth(v.param_names(), m.param_index)
            if name in v.params:
                self.send(v, v.param_value(name, v.param_names().index(name)))
        elif kind == "PARAM_SET":
            name = m.param_id
            if name in v.params:
                v.params[name] = float(m.param_value)
                self.send(v, v.param_value(name, v.param_names().index(name)))
        elif kind == "REQUEST_DATA_STREAM":
            for msg_id in tm.DATA_STREAMS.get(m.req_stream_id, []):
                on = m.start_stop and m.req_message_rate > 0
                self.set_stream(v, msg_id, 1.0 / m.req_message_rate if on else math.inf)
        elif kind == "MISSION_REQUEST_LIST":
            self.send(
                v,
                M.MAVLink_mission_count_message(
                    m.get_srcSystem(), m.get_srcComponent(), 0, getattr(m, "mission_type", 0)
                ),
            )
        elif kind == "GPS_RTCM_DATA":
            self.rtk[v.index].on_message(m.flags, bytes(m.data[: m.len]), self.sim_time)
        elif kind == "TIMESYNC":
            if m.tc1 == 0:
                self.send(v, M.MAVLink_timesync_message(max(1, int(t * 1e9)), m.ts1))
        elif kind == "PING" and m.target_system == 0:
            self.send(
                v,
                M.MAVLink_ping_message(
                    int(t * 1e6), m.seq, m.get_srcSystem(), m.get_srcComponent()
                ),
            )

    def _command(self, v: Vehicle, m: mavlink.MAVLink_message, t: float) -> None:
        v.counters["commands"] += 1
        cmd = m.command
        p = [m.param1, m.param2, m.param3, m.param4]
        _p5, _p6, p7 = (
            (m.param5, m.param6, m.param7) if m.get_type() == "COMMAND_LONG" else (m.x, m.y, m.z)
        )
        after: mavlink.MAVLink_message | None = None
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = v.command_arm(p[0], p[1], t)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            result = v.command_set_mode(p[0], p[1], p[2], t)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            result = v.command_takeoff(p7, t)
        elif cmd == M.MAV_CMD_NAV_LAND:
            result = v.command_land(t)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = v.command_rtl(t)
        elif cmd in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE) and not (
            math.isfinite(p[0]) and (cmd == M.MAV_CMD_REQUEST_MESSAGE or math.isfinite(p[1]))
        ):
            result = DENIED
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(v, int(p[0]), p[1], t)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            lla = self.geo.update(self.fleet, self.sim_time, self._gps_noise())
            after = self._build(v, int(p[0]), t, lla)
            result = ACCEPTED if after is not None else UNSUPPORTED
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            after = self._build(v, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t, self.geo.lla)
            result = ACCEPTED
        else:
            result = UNSUPPORTED
        self.send(
            v,
            M.MAVLink_command_ack_message(
                cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            ),
        )
        if after is not None:
            self.send(v, after)

    def _set_interval(self, v: Vehicle, msg_id: int, interval_us: float, t: float) -> int:
        if msg_id not in tm.COLUMN:
            return UNSUPPORTED
        ap = self.autopilot
        if (msg_id == tm.EKF_STATUS_REPORT and not ap.ekf_status_report) or (
            msg_id in tm.PX4_ONLY and not ap.px4_streams
        ):
            return UNSUPPORTED  # EKF_STATUS_REPORT is ArduPilot's; the placeholders PX4's
        if interval_us < 0:
            seconds = math.inf
        elif interval_us == 0:
            seconds = v.default_intervals[msg_id]
        else:
            seconds = interval_us / 1e6
        self.set_stream(v, msg_id, seconds)
        return ACCEPTED

    def set_stream(self, v: Vehicle, msg_id: int, seconds: float) -> None:
        """Set one stream's interval (inf: off); the first message goes out at once."""
        k = tm.COLUMN[msg_id]
        v.intervals[msg_id] = seconds
        self.interval_table[v.index, k] = seconds
        self.next_due[v.index, k] = self.sim_time

    # --- introspection (tests, benchmarks) -----------------------------------------------
    def counters(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for link in self.links:
            for k, val in link.counters.__dict__.items():
                total[k] = total.get(k, 0) + val
        return total

    def ports(self) -> list[dict]:
        """Where each vehicle listens and sends: ``[{sysid, links: [(bind, remote)]}]``."""
        return [
            {
                "sysid": v.sysid,
                "links": [(link.bind, link.remote) for link in self.links_of[v.sysid]],
            }
            for v in self.vehicles
        ]


def _nth(names: list[str], k: int) -> str | None:
    return names[k] if 0 <= k < len(names) else None
