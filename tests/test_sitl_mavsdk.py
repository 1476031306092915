"""Conformance: MAVSDK 4.x (the native libmavsdk binding) flies PX4-flavoured SITL vehicles.

MAVSDK is an independent client with its own connection logic, so this checks the SITL
against what a real ground station needs, over real UDP on 127.0.0.1: discovery,
telemetry, health, arming, parameters, take-off, offboard velocity control and landing,
with several vehicles connected to one MAVSDK instance and flown at the same time.

Time: the SITL runs at ``SPEEDUP`` × real time, MAVSDK's own clocks (heartbeat timeout,
command retries, the 20 Hz offboard stream) are wall-clock. Durations in the physics are
in simulated seconds (``sitl.sim_time``); every wait has a wall-clock timeout derived
from them with a wide margin, and fails saying what it waited for.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pymap3d
import pytest

pytest.importorskip("mavsdk", minversion="4.0")

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import (
    MavlinkDirectAsync,
    MavlinkMessage,
)
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    OffboardError,
    OffboardResult,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from udp_ports import free_udp_base

from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.fleet import PX4_SIH
from swarmctl_sitl.modes import Mode
from swarmctl_sitl.server import Sitl

# Real time: an outside client or a process of its own keeps the wall's clock.
pytestmark = [pytest.mark.integration, pytest.mark.realtime]

COUNT = 3
SPEEDUP = 5.0
READY_AFTER = 1.0  # simulated seconds until the vehicles are armable
#: Take-off altitude per system id (different, so each vehicle's parameter is its own).
TAKEOFF_ALT = {1: 4.0, 2: 5.0, 3: 6.0}
NORTH_SPEED = 2.0  # m/s, offboard velocity setpoint
OFFBOARD_SIM_S = 4.0  # simulated seconds flown north
LAND_SPEED = 0.7  # m/s, the SITL's (and PX4's MPC_LAND_SPEED default) descent rate
REL = 0.25  # relative tolerance of physics-derived expectations
#: PX4 SIH as recorded: it truly flies 0.77 of a command of 1.8 m/s or more (the ground
#: truth of /work/shared/real-firmware/px4-sih-formation, as the stand-in now does) and
#: reaches 63 % of a 2 m/s step in 1.18 s (px4-sih-boot-and-steps' [2,0,0] step).
PX4_TRUE_RATIO, PX4_T63 = 0.773, 1.18

MAV_CMD_DO_SET_MODE = 176
MAV_RESULT_TEMPORARILY_REJECTED = 1
PX4_MAIN_MODE_OFFBOARD = 6


# --- helpers ---------------------------------------------------------------------------


def wall(sim_s: float) -> float:
    """Wall-clock timeout for something that takes ``sim_s`` simulated seconds."""
    return 5.0 + 3.0 * sim_s / SPEEDUP


async def eventually(
    what: str,
    probe: Callable[[], Awaitable[Any]],
    ok: Callable[[Any], bool],
    timeout: float,
    period: float = 0.02,
) -> Any:
    """Poll ``probe`` until ``ok(value)``; fail clearly after ``timeout`` wall seconds."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        value = await probe()
        if ok(value):
            return value
        if loop.time() > deadline:
            raise AssertionError(f"{what}: not within {timeout:.1f} s wall (last: {value!r})")
        await asyncio.sleep(period)


async def sim_sleep(sitl: Sitl, sim_s: float) -> None:
    """Sleep until ``sim_s`` simulated seconds have passed."""
    end = sitl.sim_time + sim_s

    async def now() -> float:
        return sitl.sim_time

    await eventually(f"{sim_s} simulated s to pass", now, lambda t: t >= end, wall(sim_s))


async def all_of(*coros: Awaitable[Any]) -> list[Any]:
    """Run concurrently; on the first failure cancel the others, wait for them, re-raise."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        return await asyncio.gather(*tasks)
    except BaseException:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        raise


def ned(lat: float, lon: float, alt: float, origin: np.ndarray) -> np.ndarray:
    return np.array(pymap3d.geodetic2ned(lat, lon, alt, *origin))


async def collect(stream: Any, into: list) -> None:
    async for item in stream:
        into.append(item)


class Drone:
    """One MAVSDK system and its plugins, with the SITL vehicle behind it."""

    def __init__(self, sitl: Sitl, system: Any, sysid: int) -> None:
        self.sitl = sitl
        self.system = system
        self.sysid = sysid
        self.v = sitl.by_sysid[sysid]
        self.i = self.v.index
        self.home = sitl.homes[self.i]  # lat, lon, alt AMSL: the origin of fleet.pos[i]
        self.tel = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.param = ParamAsync(system)
        self.raw = MavlinkDirectAsync(system)
        self.texts: list = []
        self.modes: list = []
        self._tasks = [
            asyncio.create_task(collect(self.tel.subscribe_status_text(), self.texts)),
            asyncio.create_task(collect(self.tel.subscribe_flight_mode(), self.modes)),
        ]

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def text_seen(self, part: str) -> bool:
        return any(part in t.text for t in self.texts)

    def truth(self) -> np.ndarray:
        """Ground truth: the SITL's local NED position (origin: this vehicle's home)."""
        return self.sitl.fleet.pos[self.i].copy()

    async def tel_ned(self) -> np.ndarray:
        p = await self.tel.position()
        return ned(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, self.home)

    def __repr__(self) -> str:
        return f"sysid {self.sysid}"


# --- the checks of one vehicle ---------------------------------------------------------
async def check_connected(d: Drone, cfg: SitlConfig) -> np.ndarray:
    """Connected, an autopilot of type PX4; position near its grid home; healthy."""
    # A system is counted on its first HEARTBEAT, connected a moment later.
    await eventually(f"{d}: is_connected()", d.system.is_connected, bool, 5.0)
    assert await d.system.has_autopilot(), d
    assert await d.system.autopilot_type() == Autopilot.PX4, d

    # Before its GPS fix the SITL sends GLOBAL_POSITION_INT of zeros (ArduCopter does so;
    # PX4 sends nothing), which MAVSDK reports as a position at 0°, 0°: wait for the fix.
    pos = await eventually(
        f"{d}: telemetry position with a fix",
        d.tel.position,
        lambda p: not math.isnan(p.latitude_deg) and p.latitude_deg != 0.0,
        wall(READY_AFTER),
    )
    lla = (pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m)
    from_grid_home = ned(*lla, cfg.home)
    assert np.linalg.norm(from_grid_home[:2]) < 2 * cfg.spacing * COUNT, (d, lla)
    assert np.abs(ned(*lla, d.home)).max() < 0.2, (d, lla, d.home)  # its own grid home
    assert abs(pos.relative_altitude_m) < 0.2, (d, pos.relative_altitude_m)

    health = await eventually(
        f"{d}: health (global position, home, armable)",
        d.tel.health,
        lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
        wall(READY_AFTER),
    )
    assert health.is_local_position_ok, (d, vars(health))
    home = await d.tel.home()
    assert abs(home.latitude_deg - d.home[0]) < 1e-6, (d, home)
    assert abs(home.longitude_deg - d.home[1]) < 1e-6, (d, home)
    assert abs(home.absolute_altitude_m - d.home[2]) < 0.1, (d, home)
    return from_grid_home


async def check_offboard_needs_setpoints(d: Drone) -> None:
    """Offboard start without setpoints fails: MAVSDK refuses it itself, and so does the SITL."""
    commands = d.v.counters["commands"]
    with pytest.raises(OffboardError) as err:
        await d.offboard.start()
    assert err.value.result == OffboardResult.NO_SETPOINT_SET, (d, err.value)
    await sim_sleep(d.sitl, 1.0)
    # MAVSDK's own guard: no DO_SET_MODE reached the vehicle (it would have refused it).
    assert d.v.counters["commands"] == commands, d
    assert not d.text_seen("Offboard"), (d, d.texts)

    # The same request sent raw: the SITL refuses it as PX4 does, and stays where it was.
    command = MavlinkMessage(
        message_name="COMMAND_LONG",
        target_system_id=d.sysid,
        target_component_id=1,
        fields_json=json.dumps(
            {
                "target_system": d.sysid,
                "target_component": 1,
                "command": MAV_CMD_DO_SET_MODE,
                "confirmation": 0,
                "param1": 1,  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                "param2": PX4_MAIN_MODE_OFFBOARD,
                "param3": 0,
                "param4": 0,
                "param5": 0,
                "param6": 0,
                "param7": 0,
            }
        ),
    )
    ack = json.loads((await d.raw.send_command(command)).fields_json)
    assert ack["command"] == MAV_CMD_DO_SET_MODE, (d, ack)
    assert ack["result"] == MAV_RESULT_TEMPORARILY_REJECTED, (d, ack)
    assert d.v.mode != Mode.OFFBOARD, d

    async def seen() -> bool:
        return d.text_seen("Offboard")

    await eventually(f"{d}: STATUSTEXT about the refused offboard", seen, bool, wall(1.0))
    assert await d.tel.flight_mode() != FlightMode.OFFBOARD, d


async def check_flight(d: Drone) -> dict:
    """Arm, take off to MIS_TAKEOFF_ALT, fly north in offboard, land and disarm."""
    sitl, alt = d.sitl, TAKEOFF_ALT[d.sysid]

    # MAVSDK's offboard stream is 20 Hz wall, i.e. 20/SPEEDUP Hz simulated: keep PX4's
    # setpoint-loss timeout at its 1 s default in wall time (it is simulated time here).
    await d.param.set_param_float("COM_OF_LOSS_T", 1.0 * SPEEDUP)
    assert d.v.param("COM_OF_LOSS_T") == pytest.approx(SPEEDUP), d

    # Take-off altitude through MAVSDK, which writes the PX4 parameter MIS_TAKEOFF_ALT.
    await d.action.set_takeoff_altitude(alt)
    assert await d.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(alt), d
    assert d.v.param("MIS_TAKEOFF_ALT") == pytest.approx(alt), d
    assert await d.action.get_takeoff_altitude() == pytest.approx(alt), d

    # Arm: MAVSDK reads armed from HEARTBEAT.base_mode, which lags the COMMAND_ACK.
    await d.action.arm()
    assert d.v.armed, d
    await eventually(f"{d}: armed()", d.tel.armed, bool, wall(2.0))
    assert not await d.tel.in_air(), d

    # Take-off: climb to alt (in AUTO.TAKEOFF), then AUTO.LOITER (MAVSDK: HOLD).
    await d.action.takeoff()
    await eventually(f"{d}: in_air()", d.tel.in_air, bool, wall(2.0))
    climb_sim = alt + 5.0  # climbs at ≤ 3 m/s, slowing near alt (position gain 1/s)
    pos = await eventually(
        f"{d}: climbed to {alt} m",
        d.tel.position,
        lambda p: p.relative_altitude_m > (1 - REL) * alt,
        wall(climb_sim),
    )
    await eventually(
        f"{d}: HOLD after take-off",
        d.tel.flight_mode,
        lambda m: m == FlightMode.HOLD,
        wall(climb_sim),
    )
    await sim_sleep(sitl, 0.5)  # a few position messages at the settled altitude
    pos = await d.tel.position()
    assert pos.relative_altitude_m == pytest.approx(alt, rel=REL), (d, pos)
    assert -d.truth()[2] == pytest.approx(pos.relative_altitude_m, abs=0.2), (d, pos, d.truth())
    assert FlightMode.TAKEOFF in d.modes, (d, d.modes)
    assert await d.tel.in_air(), d

    # Offboard: a setpoint first, then start; MAVSDK streams it at 20 Hz (wall).
    tel_before, truth_before = await d.tel_ned(), d.truth()
    setpoints = d.v.counters["setpoints"]
    await d.offboard.set_velocity_ned(VelocityNedYaw(NORTH_SPEED, 0.0, 0.0, 0.0))
    # Let the stream run a simulated second first (PX4's docs ask for that; the SITL
    # wants two setpoints in the last second, which MAVSDK's set + start alone, 50 ms
    # apart in wall time, do not always give at a speed-up).
    await sim_sleep(sitl, 1.0)
    await d.offboard.start()
    t_start = sitl.sim_time
    assert d.v.mode == Mode.OFFBOARD, d
    await eventually(
        f"{d}: OFFBOARD reported",
        d.tel.flight_mode,
        lambda m: m == FlightMode.OFFBOARD,
        wall(2.0),
    )
    assert await d.offboard.is_active(), d
    await sim_sleep(sitl, OFFBOARD_SIM_S / 2)
    vel = await d.tel.velocity_ned()
    assert vel.north_m_s == pytest.approx(NORTH_SPEED, rel=REL), (d, vel)
    assert abs(vel.east_m_s) < 0.3 and abs(vel.down_m_s) < 0.3, (d, vel)
    await sim_sleep(sitl, OFFBOARD_SIM_S / 2)
    assert d.v.mode == Mode.OFFBOARD, (d, d.texts)  # no setpoint-loss failsafe
    await d.offboard.stop()
    t_stop = sitl.sim_time
    assert d.v.counters["setpoints"] > setpoints, d
    assert not d.text_seen("Failsafe"), (d, d.texts)
    await eventually(
        f"{d}: HOLD after offboard stop",
        d.tel.flight_mode,
        lambda m: m == FlightMode.HOLD,
        wall(2.0),
    )
    assert not await d.offboard.is_active(), d
    await sim_sleep(sitl, 0.5)  # hovering again: telemetry catches up with the truth

    moved_truth = d.truth() - truth_before
    moved_tel = await d.tel_ned() - tel_before
    # What the recorded firmware truly flies from rest: its true ratio, after its rise,
    # give or take the wander of its velocity estimate's error (σ 0.215 m/s per axis,
    # correlated over 3.05 s: px4-sih-formation's truth, docs/sitl.md), three of that
    # wander's standard deviations over the leg, σ √(2 τ T).
    expected = PX4_TRUE_RATIO * NORTH_SPEED * (t_stop - t_start - PX4_T63)
    err = PX4_SIH.report  # the stand-in's fit of that error, not a copy of its numbers
    wander = 3 * err.sigma * math.sqrt(2 * err.corr_time * (t_stop - t_start))
    off = max(REL * expected, wander)
    assert abs(moved_truth[0] - expected) < off, (d, moved_truth, expected, off)
    assert abs(moved_tel[0] - expected) < off, (d, moved_tel, expected, off)
    # Sideways it wanders alike.
    assert abs(moved_truth[1]) < wander and abs(moved_truth[2]) < 0.5, (d, moved_truth, wander)
    np.testing.assert_allclose(moved_tel, moved_truth, atol=0.3, err_msg=str(d))

    # Land: descends at the land speed, touches down, disarms by itself.
    before_land = d.truth()
    await d.action.land()
    land_sim = alt / LAND_SPEED + 3.0
    await eventually(
        f"{d}: LAND reported", d.tel.flight_mode, lambda m: m == FlightMode.LAND, wall(2.0)
    )
    await eventually(f"{d}: landed (in_air false)", d.tel.in_air, lambda a: not a, wall(land_sim))
    assert abs(d.truth()[2]) < 0.1, (d, d.truth())
    assert np.linalg.norm(d.truth()[:2] - before_land[:2]) < 0.5, (d, d.truth(), before_land)
    # COM_DISARM_LAND (2 s) after touch-down.
    await eventually(f"{d}: disarmed after landing", d.tel.armed, lambda a: not a, wall(5.0))
    assert not d.v.armed, d
    pos = await d.tel.position()
    assert abs(pos.relative_altitude_m) < 0.2, (d, pos)
    return {"north": moved_truth[0], "expected": expected}


# --- the tests ---------------------------------------------------------------------------
@contextlib.asynccontextmanager
async def mavsdk_fleet(count: int, **config: Any) -> AsyncIterator[tuple[Sitl, list[Drone]]]:
    """``count`` SITL vehicles (PX4 layout) and one MAVSDK ground station connected to all."""
    loop = asyncio.get_running_loop()
    # MAVSDK's asyncio calls block a thread each (run_in_executor): room for all vehicles.
    executor = ThreadPoolExecutor(max_workers=8 * count, thread_name_prefix="mavsdk-call")
    loop.set_default_executor(executor)
    base = free_udp_base(count)
    cfg = SitlConfig(
        count=count,
        autopilot="px4",
        api_port=base,
        api_bind=0,
        gcs_port=0,
        speedup=SPEEDUP,
        ready_after=READY_AFTER,
        **config,
    )
    async with Sitl(cfg) as sitl:
        gcs = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(gcs) as mavsdk:
            # Vehicle i sends to base + i (PX4's 14540 + i); MAVSDK listens on each.
            for k in range(count):
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{base + k}")
            await eventually(
                "all systems discovered", mavsdk.system_count, lambda n: n == count, 10.0
            )
            systems = {await s.get_system_id(): s for s in await mavsdk.get_systems()}
            assert sorted(systems) == sorted(cfg.sysid(k) for k in range(count))
            drones = [Drone(sitl, systems[s], s) for s in sorted(systems)]
            try:
                yield sitl, drones
            finally:
                for d in drones:
                    await d.close()
                # A MAVSDK call still running when Mavsdk is destroyed never returns (and
                # asyncio.run would wait for it forever): let them end, the SITL running.
                drain = threading.Thread(target=executor.shutdown, daemon=True)
                drain.start()
                while drain.is_alive():
                    await asyncio.sleep(0.05)


async def _fly_fleet() -> None:
    async with mavsdk_fleet(COUNT) as (sitl, drones):
        grid = await all_of(*(check_connected(d, sitl.cfg) for d in drones))
        # Distinct positions, on the 3 m grid of homes.
        for a, b in itertools.combinations(range(COUNT), 2):
            gap = np.linalg.norm(grid[a][:2] - grid[b][:2])
            assert gap > 0.9 * sitl.cfg.spacing, (drones[a], drones[b], gap)
        await all_of(*(check_offboard_needs_setpoints(d) for d in drones))
        results = await all_of(*(check_flight(d) for d in drones))
        assert all(r["north"] > 0 for r in results)


def test_mavsdk_flies_px4_sitl_vehicles_concurrently() -> None:
    """All vehicles at once: connect, telemetry, health, arm, take off, offboard, land."""
    asyncio.run(_fly_fleet())


async def _params() -> None:
    async with mavsdk_fleet(2, sysids=[7, 12]) as (_, drones):
        for d in drones:
            await eventually(f"{d}: is_connected()", d.system.is_connected, bool, 5.0)
            # PX4 puts integer parameters bytewise into PARAM_VALUE's float; MAVSDK,
            # seeing a PX4 autopilot, decodes them so.
            assert await d.param.get_param_int("MAV_SYS_ID") == d.sysid, d
            assert await d.param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0), d
        first, second = drones
        await first.param.set_param_int("COM_OBL_RC_ACT", 4)
        assert first.v.param("COM_OBL_RC_ACT") == 4, first.v.param("COM_OBL_RC_ACT")
        assert await first.param.get_param_int("COM_OBL_RC_ACT") == 4
        await first.param.set_param_float("MIS_TAKEOFF_ALT", 7.5)
        assert first.v.param("MIS_TAKEOFF_ALT") == pytest.approx(7.5)
        every = await first.param.get_all_params()
        ints = {p.name: p.value for p in every.int_params}
        floats = {p.name: p.value for p in every.float_params}
        assert ints.get("MAV_SYS_ID") == first.sysid, ints
        assert ints.get("COM_OBL_RC_ACT") == 4, ints
        assert floats.get("MIS_TAKEOFF_ALT") == pytest.approx(7.5), floats
        assert set(ints) | set(floats) == set(first.v.params), (ints, floats)
        # The other vehicle's parameters are its own.
        assert await second.param.get_param_int("COM_OBL_RC_ACT") == 0
        assert second.v.param("COM_OBL_RC_ACT") == 0
        assert second.v.param("MIS_TAKEOFF_ALT") != pytest.approx(7.5)


def test_mavsdk_reads_and_writes_px4_parameters() -> None:
    """MAVSDK's Param plugin against PX4 parameters, integers (bytewise) and floats."""
    asyncio.run(_params())
