"""The MAVSDK peer of ``bench_bridge.py``: one MAVSDK instance flies N PX4 SITL vehicles.

It does what ``swarmctl fly`` does for the benchmark mission, with MAVSDK (4.x, the ctypes
binding of the C++ library, in this process) instead of the bridge's link layer:
telemetry position subscribed for every vehicle (at the mission's telemetry rate), arm,
take off, offboard, and at the control rate the same formation controller
(``swarmctl.fly.formation_control.FormationControl``, i.e. ``make_controller`` for the
mission's method plus the modified leader, unbatched positions ``(n, 2)``) on positions
in one shared NED frame (``pymap3d.geodetic2ned`` of every vehicle's position about the
first vehicle's home, as the bridge), then ``offboard.set_velocity_ned`` to each vehicle
with the same altitude hold as the bridge.

A tick's latency runs from reading the latest positions to the last
``set_velocity_ned`` awaited (asyncio API: all of them gathered) or returned (direct
API). The ticks are kept in memory and written to ``--out`` (JSON) on SIGINT, so the
measurement costs no I/O during the window; then every vehicle is told to land and the
process exits.

APIs (``--api``):

* ``asyncio``: ``mavsdk.asyncio`` as documented: ``async for`` over
  ``subscribe_position()`` per vehicle, ``await offboard.set_velocity_ned(...)`` (each
  call runs in the loop's default thread pool, as the wrapper does);
* ``direct``: the same C++ calls without the asyncio wrapper: position callbacks write
  straight into arrays, ``set_velocity_ned`` is called on the loop thread (it only
  queues a message, so it does not block). The lower bound of what MAVSDK costs.

Progress goes to stdout as JSON lines (``{"kind": "control", ...}`` once offboard control
runs), like ``swarmctl fly --json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pymap3d

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.plan import build_plan
from swarmctl.link.frames import SharedFrame
from swarmctl.mission.load import load_mission


def emit(kind: str, message: str = "", **data) -> None:
    print(json.dumps({"kind": kind, "message": message, "wall": time.time(), **data}), flush=True)


async def until(what: str, probe, timeout: float, period: float = 0.1):
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        value = await probe()
        if value:
            return value
        if loop.time() > deadline:
            raise TimeoutError(f"{what}: not within {timeout:g} s")
        await asyncio.sleep(period)


class Swarm:
    def __init__(self, systems: list, api: str) -> None:
        self.n = len(systems)
        self.api = api
        self.systems = systems
        self.tel = [TelemetryAsync(s) for s in systems]
        self.action = [ActionAsync(s) for s in systems]
        self.off = [OffboardAsync(s) for s in systems]
        # Latest position of every vehicle (written by the subscriptions).
        self.lat = np.full(self.n, np.nan)
        self.lon = np.full(self.n, np.nan)
        self.alt = np.full(self.n, np.nan)
        self.rel = np.full(self.n, np.nan)
        self.arrived = np.full(self.n, np.nan)  # wall time of each vehicle's last position
        self.updates = 0
        #: The first vehicle's clock: (time_boot_ms of its last GLOBAL_POSITION_INT in s,
        #: wall time it arrived); only to report whether the SITL kept up with wall time.
        self.clock = (math.nan, math.nan)
        self._tasks: list[asyncio.Task] = []

    def _store(self, k: int, p) -> None:
        self.lat[k] = p.latitude_deg
        self.lon[k] = p.longitude_deg
        self.alt[k] = p.absolute_altitude_m
        self.rel[k] = p.relative_altitude_m
        self.arrived[k] = time.time()
        self.updates += 1

    async def subscribe(self, rate: float) -> None:
        await asyncio.gather(*(t.set_rate_position(rate) for t in self.tel))
        if self.api == "asyncio":

            async def follow(k: int) -> None:
                async for p in self.tel[k].subscribe_position():
                    self._store(k, p)

            self._tasks = [asyncio.create_task(follow(k)) for k in range(self.n)]
        else:
            # MAVSDK's callback thread writes the arrays (under the GIL).
            for k, t in enumerate(self.tel):
                t._plugin.subscribe_position(lambda p, _ud, k=k: self._store(k, p))

        async def clock() -> None:
            raw = MavlinkDirectAsync(self.systems[0])
            async for m in raw.subscribe_message("GLOBAL_POSITION_INT"):
                self.clock = (json.loads(m.fields_json)["time_boot_ms"] / 1000.0, time.time())

        self._tasks.append(asyncio.create_task(clock()))

    def has_fix(self) -> bool:
        ok = ~np.isnan(self.lat) & (self.lat != 0.0)
        return bool(ok.all())

    async def send(self, v: np.ndarray) -> None:
        """v: (n, 3) NED velocities; returns once every set_velocity_ned has returned."""
        vs = [VelocityNedYaw(float(a), float(b), float(c), 0.0) for a, b, c in v]
        if self.api == "asyncio":
            await asyncio.gather(
                *(o.set_velocity_ned(x) for o, x in zip(self.off, vs, strict=True))
            )
        else:
            for o, x in zip(self.off, vs, strict=True):
                o._plugin.set_velocity_ned(x)


async def run(a: argparse.Namespace) -> None:
    mission = load_mission(a.mission)
    fl = mission.flight
    n = mission.formation.build().n
    gcs = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, stop.set)
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    mavsdk = Mavsdk(gcs)
    for url in a.urls:
        await mavsdk.add_any_connection(url)

    async def count() -> bool:
        return await mavsdk.system_count() >= n

    await until(f"{n} systems discovered", count, 60.0)
    found = {await s.get_system_id(): s for s in await mavsdk.get_systems()}
    sysids = sorted(found)[:n]
    sw = Swarm([found[s] for s in sysids], a.api)
    emit("connected", f"{n} systems on {len(a.urls)} connection(s)", sysids=sysids)

    rate = fl.telemetry_rate or fl.rate
    await sw.subscribe(rate * a.speedup)

    async def fix() -> bool:
        return sw.has_fix()

    await until("a position from every vehicle", fix, 60.0)

    async def armable() -> bool:
        hs = await asyncio.gather(*(t.health() for t in sw.tel))
        return all(h.is_armable and h.is_home_position_ok for h in hs)

    await until("every vehicle armable", armable, 90.0, period=0.5)
    home = await sw.tel[0].home()
    frame = SharedFrame(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)

    def positions() -> np.ndarray:
        n_, e_, d_ = pymap3d.geodetic2ned(
            sw.lat.copy(), sw.lon.copy(), sw.alt.copy(), frame.lat, frame.lon, frame.alt
        )
        return np.column_stack([n_, e_, d_])

    plan = build_plan(mission, frame, positions()[:, :2].mean(axis=0))
    emit("preflight", "every vehicle armable")

    # Take-off: MIS_TAKEOFF_ALT through MAVSDK, arm, take off, wait for the altitude.
    takeoff_alt = float(plan.altitudes.max())
    await asyncio.gather(*(x.set_takeoff_altitude(takeoff_alt) for x in sw.action))
    await asyncio.gather(*(x.arm() for x in sw.action))
    await asyncio.gather(*(x.takeoff() for x in sw.action))

    async def up() -> bool:
        return bool((sw.rel >= 0.9 * plan.altitudes).all())

    await until("every vehicle at its altitude", up, fl.takeoff_timeout)
    emit("airborne", f"{n} vehicles at {takeoff_alt:g} m")

    # Offboard: a setpoint first (MAVSDK then streams it at 20 Hz itself), then start.
    await sw.send(np.zeros((n, 3)))
    await asyncio.sleep(1.0 / a.speedup)
    await asyncio.gather(*(o.start() for o in sw.off))
    ctrl = FormationControl(plan.setup, fl.hold_at_end, max(mission.failsafe.min_separation, 1.0))
    emit("control", "OFFBOARD: formation control starts")

    ticks: list[tuple] = []  # wall, latency ms, phase, error, vehicle t, age ms
    period = 1.0 / (fl.rate * a.speedup)  # wall seconds
    t0 = time.monotonic()
    t_next = t0
    while not stop.is_set():
        now = time.monotonic()
        if now < t_next:
            await asyncio.sleep(t_next - now)
            continue
        t_next += period
        if t_next < now:
            t_next = now + period
        start = time.perf_counter()
        age = time.time() - sw.arrived.min()  # the oldest position used by this tick
        ned = positions()
        t = (now - t0) * a.speedup  # vehicle seconds since control start
        step = ctrl.step(t, ned[:, :2])
        up_ = -ned[:, 2]
        v_up = np.clip(fl.altitude_gain * (plan.altitudes - up_), -fl.max_climb, fl.max_climb)
        await sw.send(np.column_stack([step.v, -v_up]))
        latency = (time.perf_counter() - start) * 1000.0
        wall = time.time()
        vt = sw.clock[0] + (wall - sw.clock[1]) * a.speedup  # the vehicle's time now
        ticks.append((wall, latency, step.phase, step.formation_error, vt, age * 1000.0))

    Path(a.out).write_text(json.dumps({"ticks": ticks, "updates": sw.updates}))
    emit("stopped", f"{len(ticks)} ticks written to {a.out}")
    # Best effort: land everyone, then leave without tearing MAVSDK down (a MAVSDK call
    # still running when it is destroyed can hang the exit).
    with contextlib.suppress(Exception, TimeoutError):
        await asyncio.wait_for(asyncio.gather(*(x.land() for x in sw.action)), 10.0)
    emit("end", "land sent")
    sys.stdout.flush()
    os._exit(0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--mission", required=True, help="the benchmark mission (bench_bridge.py)")
    p.add_argument("--urls", nargs="+", required=True, help="MAVSDK connection URLs")
    p.add_argument("--speedup", type=float, default=1.0, help="the SITL's speedup")
    p.add_argument("--api", choices=["asyncio", "direct"], default="asyncio")
    p.add_argument("--out", required=True, help="JSON file for the ticks (written on SIGINT)")
    asyncio.run(run(p.parse_args()))


if __name__ == "__main__":
    main()
