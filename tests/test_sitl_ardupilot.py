"""The SITL's ArduCopter flavour, flown with the sequence a real ArduCopter SITL needs.

Streams off until requested, GUIDED (custom_mode 4), arm once the EKF is ready,
NAV_TAKEOFF with a relative altitude, velocity targets renewed at 10 Hz (they expire
after 3 s), LAND (mode 9), the GCS failsafe and the auto-disarm on the ground.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Harness, run_sitl, velocity_ned

from swarmctl_sitl.modes import Mode

pytestmark = pytest.mark.integration

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
FAILED = M.MAV_RESULT_FAILED
GUIDED, RTL, LAND, STABILIZE = 4, 6, 9, 0


def run(coro) -> None:
    asyncio.run(coro)


async def ready(h: Harness) -> None:
    await h.until(lambda: h.vehicle().ready(h.t), 15, "EKF ready")


def request_streams(h: Harness, stream: int, rate: int, on: bool = True) -> None:
    h.send(M.MAVLink_request_data_stream_message(1, 1, stream, rate, int(on)))


async def guided_takeoff(h: Harness, alt: float = 5.0) -> None:
    request_streams(h, M.MAV_DATA_STREAM_ALL, 10)
    await ready(h)
    assert (await h.set_mode(GUIDED)).result == ACCEPTED
    assert (await h.arm()).result == ACCEPTED
    ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
    assert ack.result == ACCEPTED
    f = h.sitl.fleet
    await h.until(lambda: -f.pos[0, 2] > alt - 0.15, alt + 10, "take-off altitude")
    await h.until(lambda: f.takeoff_alt[0] == 0, 3, "take-off complete")


def rate_hz(msgs: list) -> float:
    """Messages per simulated second, from their time_boot_ms."""
    t = [m.time_boot_ms for m in msgs]
    return (len(t) - 1) / ((t[-1] - t[0]) / 1000)


def test_only_heartbeat_until_streams_are_requested_then_at_the_rate() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot", ready_after=2.0) as h:
            await h.heartbeat()
            before = await h.collect(None, 3.0)
            assert before, "heartbeats arrive"
            assert {m.get_type() for m in before} <= {"HEARTBEAT", "STATUSTEXT"}
            hb = [m for m in before if m.get_type() == "HEARTBEAT"]
            assert hb[0].autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb[0].type == M.MAV_TYPE_QUADROTOR
            request_streams(h, M.MAV_DATA_STREAM_POSITION, 4)
            await h.position()
            pos = await h.collect("GLOBAL_POSITION_INT", 5.0)
            assert 3.3 < rate_hz(pos) < 4.7
            # SET_MESSAGE_INTERVAL works as well (and other streams stay off).
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 100_000)
            assert ack.result == ACCEPTED
            await h.sleep(0.5)
            pos = await h.collect("GLOBAL_POSITION_INT", 3.0)
            assert 8.5 < rate_hz(pos) < 11.5
            assert not await h.collect("BATTERY_STATUS", 2.0)

    run(scenario())


def test_global_position_is_zero_before_gps_fix() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot", ready_after=10.0) as h:
            await h.heartbeat()
            request_streams(h, M.MAV_DATA_STREAM_POSITION, 5)
            early = await h.position()
            assert h.t < 5.0
            assert (early.lat, early.lon, early.alt, early.relative_alt) == (0, 0, 0, 0)
            await h.until(lambda: h.t > 5.2, 10)
            fixed = await h.position()
            home = h.sitl.homes[0]
            assert abs(fixed.lat / 1e7 - home[0]) < 1e-6
            assert abs(fixed.lon / 1e7 - home[1]) < 1e-6
            assert abs(fixed.alt / 1000 - home[2]) < 0.1

    run(scenario())


def test_arming_refused_until_ready_then_accepted_guided_taken_early() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot", ready_after=4.0) as h:
            hb = await h.heartbeat()
            assert hb.custom_mode == STABILIZE
            assert (await h.arm()).result == FAILED
            # GUIDED is accepted on the ground while disarmed, before the vehicle is
            # ready (the ArduCopter recording: GUIDED at 1.8 s); arming still is not.
            assert (await h.set_mode(GUIDED)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == GUIDED)
            assert (await h.arm()).result == FAILED
            assert not h.vehicle().armed
            await h.until(lambda: h.t > 4.1, 10)
            assert (await h.arm()).result == ACCEPTED
            hb = await h.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            assert hb.custom_mode == GUIDED
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    run(scenario())


def test_takeoff_needs_guided_and_armed() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            request_streams(h, M.MAV_DATA_STREAM_POSITION, 5)
            await ready(h)
            takeoff = (M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
            # Armed in STABILIZE: refused.
            assert (await h.arm()).result == ACCEPTED
            assert (await h.command(*takeoff)).result == FAILED
            assert (await h.disarm()).result == ACCEPTED
            # GUIDED but disarmed: refused.
            assert (await h.set_mode(GUIDED)).result == ACCEPTED
            assert (await h.command(*takeoff)).result == FAILED
            assert not h.sitl.fleet.in_air[0]
            # GUIDED and armed: climbs to 5 m above home.
            assert (await h.arm()).result == ACCEPTED
            assert (await h.command(*takeoff)).result == ACCEPTED
            f = h.sitl.fleet
            await h.until(lambda: -f.pos[0, 2] > 4.85, 15, "take-off altitude")
            await h.sleep(2.0)
            gp = await h.position()
            assert abs(gp.relative_alt / 1000 - 5.0) < 0.3
            hb = await h.heartbeat()
            assert hb.custom_mode == GUIDED

    run(scenario())


def test_velocity_targets_at_10_hz_move_it_as_commanded() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            await guided_takeoff(h, 4.0)
            v = (1.5, 2.0, 0.0)
            task = h.stream(velocity_ned(*v), 10.0)
            await h.sleep(0.5)
            a = await h.position()
            await h.sleep(5.0)
            b = await h.position()
            task.cancel()
            dt = (b.time_boot_ms - a.time_boot_ms) / 1000
            pa, pb = h.ned(a), h.ned(b)
            assert abs((pb[0] - pa[0]) - v[0] * dt) < 0.1 * v[0] * dt
            assert abs((pb[1] - pa[1]) - v[1] * dt) < 0.1 * v[1] * dt
            assert abs(b.relative_alt - a.relative_alt) < 300

    run(scenario())


def test_velocity_target_not_renewed_stops_after_3_s() -> None:
    async def scenario() -> None:
        # The 3 s GUIDED timeout, not the dynamics: plant (an exact stop; calibrated brakes over ~2 s).
        async with run_sitl("ardupilot", dynamics_model="plant") as h:
            await guided_takeoff(h, 4.0)
            task = h.stream(velocity_ned(2.0, 0, 0), 10.0)
            await h.sleep(1.0)
            task.cancel()
            await h.sleep(0.01)
            f = h.sitl.fleet
            last = float(f.target_time[0])
            await h.sleep(2.0)
            assert f.vel[0, 0] > 1.8, "still flying the last target"
            stopped = await h.until(lambda: abs(f.vel[0, 0]) < 0.05, 5, "stopped")
            assert 2.7 < stopped - last < 3.5
            a = h.ned(await h.position())
            await h.sleep(2.0)
            b = h.ned(await h.position())
            assert math.dist(a, b) < 0.2
            assert h.vehicle().mode == Mode.GUIDED

    run(scenario())


def test_zero_velocity_holds_position() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            await guided_takeoff(h, 4.0)
            task = h.stream(velocity_ned(0, 0, 0), 10.0)
            await h.sleep(0.5)
            a = h.ned(await h.position())
            await h.sleep(5.0)
            b = h.ned(await h.position())
            task.cancel()
            assert math.dist(a, b) < 0.2  # despite the plant's drift F

    run(scenario())


def test_land_mode_lands_and_disarms() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            await guided_takeoff(h, 3.0)
            assert (await h.set_mode(LAND)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == LAND)
            v, f = h.vehicle(), h.sitl.fleet
            await h.until(lambda: not f.in_air[0], 10, "touchdown")
            disarmed = await h.until(lambda: not v.armed, 5, "disarmed")
            assert disarmed - v.landed_at < 2.0
            hb = await h.heartbeat()
            assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.custom_mode == LAND  # ArduCopter stays in LAND
            assert abs((await h.position()).relative_alt) < 100

    run(scenario())


def test_gcs_failsafe_rtl_after_fs_gcs_timeout() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            echo = await h.set_param("FS_GCS_ENABLE", 1, M.MAV_PARAM_TYPE_INT32)
            assert echo.param_value == 1.0  # ArduPilot casts integers to float
            await guided_takeoff(h, 4.0)
            v = h.vehicle()
            # No GCS heartbeat ever: ArduCopter's GCS failsafe stays quiet.
            await h.sleep(7.0)
            assert v.mode == Mode.GUIDED

            def gcs_heartbeat():
                return M.MAVLink_heartbeat_message(
                    M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
                )

            beats = h.stream(gcs_heartbeat, 1.0)
            await h.sleep(4.0)
            beats.cancel()
            last = v.last_gcs_heartbeat
            assert v.mode == Mode.GUIDED
            fired = await h.until(lambda: v.mode != Mode.GUIDED, 10, "GCS failsafe")
            assert 4.8 < fired - last < 5.6  # FS_GCS_TIMEOUT = 5 s
            await h.heartbeat(lambda m: m.custom_mode == RTL)

    run(scenario())


def test_armed_on_the_ground_disarms_after_disarm_delay() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot") as h:
            await ready(h)
            assert (await h.set_mode(GUIDED)).result == ACCEPTED
            assert (await h.arm()).result == ACCEPTED
            v = h.vehicle()
            disarmed = await h.until(lambda: not v.armed, 15, "auto-disarm")
            assert 9.5 < disarmed - v.armed_at < 11.0  # DISARM_DELAY = 10 s
            await h.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    run(scenario())
