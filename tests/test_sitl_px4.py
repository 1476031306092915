"""The SITL's PX4 flavour as a MAVLink client sees it: real UDP, pymavlink, simulated time.

Each test starts the SITL in-process (``asyncio.run``) and flies it as MAVSDK or a PX4
offboard script would. Physics is asserted with generous bounds in simulated time.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import re
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import (
    Harness,
    decode_param,
    position_ned,
    px4_mode,
    run_sitl,
    velocity_ned,
)

from swarmctl_sitl.modes import Mode

pytestmark = pytest.mark.integration

#: The most px4-sih-boot-and-steps' reported position moved in AUTO_LOITER over 3 s and
#: 2 s (/work/shared/real-firmware; LOCAL_POSITION_NED, both of its loiters).
RECORDED_LOITER_WANDER_3S, RECORDED_LOITER_WANDER_2S = 0.71, 0.60

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
NAN = math.nan

TAKEOFF = px4_mode(4, 2)
LOITER = px4_mode(4, 3)
RTL = px4_mode(4, 5)
LAND = px4_mode(4, 6)
OFFBOARD = px4_mode(6)


def run(coro) -> None:
    asyncio.run(coro)


async def ready(h: Harness, sysid: int = 1) -> None:
    await h.until(lambda: h.vehicle(sysid).ready(h.t), 10, "vehicle ready")


async def takeoff(h: Harness, alt: float = 3.0) -> None:
    """Arm, NAV_TAKEOFF to ``alt`` m above home (p7 AMSL) and wait for AUTO.LOITER."""
    await ready(h)
    assert (await h.arm()).result == ACCEPTED
    amsl = float(h.sitl.homes[0, 2]) + alt
    ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, amsl)
    assert ack.result == ACCEPTED
    await h.heartbeat(lambda m: m.custom_mode == LOITER, timeout=alt + 10)


async def start_offboard(h: Harness, make) -> asyncio.Task:
    """Stream setpoints at 10 Hz (simulated), then switch to OFFBOARD.

    One more setpoint goes just before the mode command, as MAVSDK's ``offboard.start()``
    sends one: the two datagrams are read in one turn. The stream alone is paced in
    simulated time by a task that shares the loop with the stand-in; after a stall of
    the process the stand-in catches up in one burst of steps (the first 50 ms of the
    stall, 0.5 s of simulated time at speedup 10, are not waited out), and the newest
    streamed setpoint can then be older than the 0.5 s PX4's OFFBOARD check asks for.
    """
    task = h.stream(make, 10.0)
    await h.sleep(1.0)
    h.send(make())
    ack = await h.set_mode(6)
    assert ack.result == ACCEPTED
    return task


def horizontal(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


# --- HEARTBEAT and modes -------------------------------------------------------------------
def test_heartbeat_fields_and_armed_bit() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            hb = await h.heartbeat()
            assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
            assert hb.autopilot == M.MAV_AUTOPILOT_PX4 == 12
            assert hb.type == M.MAV_TYPE_QUADROTOR
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == M.MAV_STATE_STANDBY
            await ready(h)
            assert (await h.arm()).result == ACCEPTED
            hb = await h.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.system_status == M.MAV_STATE_ACTIVE
            assert (await h.disarm()).result == ACCEPTED
            await h.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    run(scenario())


def test_custom_mode_encoding_through_a_flight() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            assert (await h.arm()).result == ACCEPTED
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == TAKEOFF == 0x02040000)
            await h.heartbeat(lambda m: m.custom_mode == LOITER == 0x03040000, timeout=10)
            await start_offboard(h, velocity_ned(0, 0, 0))
            await h.heartbeat(lambda m: m.custom_mode == OFFBOARD == 0x00060000)
            assert (await h.set_mode(4, 5)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == RTL == 0x05040000)
            assert (await h.command(M.MAV_CMD_NAV_LAND)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == LAND == 0x06040000)
            assert h.vehicle().mode == Mode.LAND

    run(scenario())


# --- arming ----------------------------------------------------------------------------------
def test_arm_refused_before_ready_then_accepted() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", ready_after=5.0) as h:
            await h.heartbeat()
            assert h.t < 4.0
            ack = await h.arm()
            assert ack.result == TEMPORARILY_REJECTED
            assert not h.vehicle().armed
            await h.until(lambda: h.t > 5.1, 10)
            assert (await h.arm()).result == ACCEPTED
            await h.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    run(scenario())


def test_force_arm_before_ready() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", ready_after=20.0) as h:
            await h.heartbeat()
            assert (await h.arm()).result != ACCEPTED
            assert (await h.arm(force=True)).result == ACCEPTED
            await h.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            assert h.t < 20.0

    run(scenario())


def test_disarm_in_air_refused_without_force() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 4.0)
            ack = await h.disarm()
            assert ack.result == TEMPORARILY_REJECTED
            await h.sleep(1.0)
            assert h.vehicle().armed
            hb = await h.heartbeat()
            assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert (await h.disarm(force=True)).result == ACCEPTED
            await h.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            # Motors off in the air: it falls.
            f = h.sitl.fleet
            await h.until(lambda: not f.in_air[0], 5, "fell to the ground")

    run(scenario())


def test_armed_on_the_ground_auto_disarms_after_com_disarm_prflt() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            echo = await h.set_param("COM_DISARM_PRFLT", 3.0)
            assert echo.param_value == 3.0 and echo.param_type == M.MAV_PARAM_TYPE_REAL32
            assert (await h.arm()).result == ACCEPTED
            v = h.vehicle()
            disarmed_at = await h.until(lambda: not v.armed, 8, "auto-disarm")
            assert 2.5 < disarmed_at - v.armed_at < 4.0
            await h.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    run(scenario())


def test_com_disarm_prflt_negative_disables_auto_disarm() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            await h.set_param("COM_DISARM_PRFLT", -1.0)
            assert (await h.arm()).result == ACCEPTED
            await h.sleep(12.0)
            assert h.vehicle().armed

    run(scenario())


# --- take-off --------------------------------------------------------------------------------
def test_takeoff_to_amsl_altitude_then_loiter() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 6.0)
            gp = await h.position()
            assert abs(gp.relative_alt / 1000 - 6.0) < 0.4
            assert abs(gp.alt / 1000 - (float(h.sitl.homes[0, 2]) + 6.0)) < 0.4
            # It hovers there in AUTO.LOITER, wandering as the recorded firmware does: its
            # velocity estimate errs (docs/sitl.md, "True motion and reported velocity"),
            # and px4-sih-boot-and-steps' reported positions in AUTO_LOITER moved 0.57 m
            # (median) and 0.71 m (most) over 3 s.
            await h.sleep(3.0)
            gp2 = await h.position()
            assert abs(gp2.relative_alt - gp.relative_alt) < 200
            assert horizontal(h.ned(gp), h.ned(gp2)) < RECORDED_LOITER_WANDER_3S
            ext = await h.wait("EXTENDED_SYS_STATE")
            assert ext.landed_state == M.MAV_LANDED_STATE_IN_AIR

    run(scenario())


def test_takeoff_nan_altitude_uses_mis_takeoff_alt() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            echo = await h.set_param("MIS_TAKEOFF_ALT", 4.5)
            assert echo.param_value == 4.5
            assert (await h.arm()).result == ACCEPTED
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == TAKEOFF)
            ext = await h.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state != 1)
            assert ext.landed_state in (M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_IN_AIR)
            await h.heartbeat(lambda m: m.custom_mode == LOITER, timeout=12)
            gp = await h.position()
            assert abs(gp.relative_alt / 1000 - 4.5) < 0.4

    run(scenario())


def test_takeoff_accepted_disarmed_climbs_once_armed() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == TAKEOFF)
            await h.sleep(1.0)
            assert not h.sitl.fleet.in_air[0]
            assert (await h.arm()).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == LOITER, timeout=10)
            gp = await h.position()
            assert abs(gp.relative_alt / 1000 - 2.5) < 0.4  # MIS_TAKEOFF_ALT default

    run(scenario())


# --- OFFBOARD --------------------------------------------------------------------------------
def test_offboard_refused_without_fresh_setpoints_accepted_with_a_stream() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            ack = await h.set_mode(6)
            assert ack.result != ACCEPTED
            assert ack.result == TEMPORARILY_REJECTED
            # A setpoint older than a > 2 Hz stream allows is not a stream either.
            h.send(velocity_ned(0, 0, 0)())
            await h.sleep(0.8)
            assert (await h.set_mode(6)).result != ACCEPTED
            hb = await h.heartbeat()
            assert hb.custom_mode == LOITER
            task = h.stream(velocity_ned(0, 0, 0), 10.0)
            await h.sleep(1.0)
            h.send(velocity_ned(0, 0, 0)())  # as in start_offboard
            assert (await h.set_mode(6)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == OFFBOARD)
            task.cancel()

    run(scenario())


def test_offboard_velocity_setpoint_moves_as_commanded() -> None:
    async def scenario() -> None:
        # The offboard path, not the dynamics: plant (calibrated PX4 SIH settles 10-20 % short).
        async with run_sitl("px4", dynamics_model="plant") as h:
            await takeoff(h, 3.0)
            v = (2.0, -1.0, 0.0)
            task = await start_offboard(h, velocity_ned(*v))
            await h.sleep(0.5)
            a = await h.position()
            await h.sleep(4.0)
            b = await h.position()
            task.cancel()
            dt = (b.time_boot_ms - a.time_boot_ms) / 1000
            pa, pb = h.ned(a), h.ned(b)
            assert dt > 3.5
            assert abs((pb[0] - pa[0]) - v[0] * dt) < 0.1 * abs(v[0]) * dt
            assert abs((pb[1] - pa[1]) - v[1] * dt) < 0.1 * abs(v[1]) * dt
            assert abs(b.relative_alt - a.relative_alt) < 300
            # Reported velocity (cm/s) matches too.
            assert abs(b.vx - 200) < 20 and abs(b.vy + 100) < 20

    run(scenario())


def test_offboard_position_setpoint_reaches_the_point() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            goal = (8.0, -6.0, -5.0)
            task = await start_offboard(h, position_ned(*goal))
            await h.until(
                lambda: math.dist(h.sitl.fleet.pos[0], goal) < 0.3, 15, "reached the setpoint"
            )
            gp = await h.position()
            n, e, d = h.ned(gp)
            assert abs(n - goal[0]) < 0.5 and abs(e - goal[1]) < 0.5 and abs(d - goal[2]) < 0.5
            task.cancel()

    run(scenario())


def test_body_ned_velocity_turns_with_the_heading() -> None:
    async def scenario() -> None:
        # The body frame's rotation, not the dynamics: plant (exact velocity; PX4 SIH's lags).
        async with run_sitl("px4", dynamics_model="plant") as h:
            await takeoff(h, 3.0)
            f = h.sitl.fleet
            # Face east (yaw setpoint), holding position, before flying in the body frame.
            here = tuple(float(x) for x in f.pos[0])
            task = await start_offboard(h, position_ned(*here, yaw=math.pi / 2))
            await h.sleep(3.0)  # turns at up to 60 °/s
            task.cancel()
            task = h.stream(velocity_ned(1.5, 0, 0, frame=M.MAV_FRAME_BODY_NED), 10.0)
            await h.sleep(0.5)
            a = h.ned(await h.position())
            await h.sleep(3.0)
            b = h.ned(await h.position())
            task.cancel()
            assert 3.5 < b[1] - a[1] < 5.5  # forward is east
            assert abs(b[0] - a[0]) < 0.5
            # To the right of a vehicle facing east is south; it keeps going that way.
            task = h.stream(velocity_ned(0, 1.5, 0, frame=M.MAV_FRAME_BODY_NED), 10.0)
            await h.sleep(0.5)
            a = h.ned(await h.position())
            await h.sleep(4.0)
            b = h.ned(await h.position())
            task.cancel()
            assert 5.0 < a[0] - b[0] < 7.0
            assert abs(b[1] - a[1]) < 0.5
            assert abs(f.yaw[0] - math.pi / 2) < 0.05  # PX4 holds its heading

    run(scenario())


def test_setpoint_loss_holds_after_com_of_loss_t() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            echo = await h.set_param("COM_OF_LOSS_T", 2.0)
            assert echo.param_value == 2.0
            task = await start_offboard(h, velocity_ned(1.0, 0, 0))
            await h.sleep(1.0)
            task.cancel()
            await h.sleep(0.01)
            v = h.vehicle()
            stopped = v.setpoint_times[-1]
            await h.sleep(1.2)
            assert v.mode == Mode.OFFBOARD  # not yet: COM_OF_LOSS_T is 2 s
            left = await h.until(lambda: v.mode != Mode.OFFBOARD, 5, "offboard loss")
            assert 1.8 < left - stopped < 2.6
            await h.heartbeat(lambda m: m.custom_mode == LOITER)
            assert v.armed
            # Hold: it stops where it is, wandering no more than the recorded firmware in
            # AUTO_LOITER over 2 s (0.39 m median, 0.60 m most).
            a = h.ned(await h.position())
            await h.sleep(2.0)
            b = h.ned(await h.position())
            assert horizontal(a, b) < RECORDED_LOITER_WANDER_2S

    run(scenario())


@pytest.mark.realtime
@pytest.mark.parametrize("max_host_stall", [0.05, 0.0])
def test_a_host_stall_is_waited_out_not_leapt(max_host_stall: float) -> None:
    """The process stops for 0.3 s of wall mid-stream at speedup 10 (real time: this is
    about the wall). Leapt (0: off), the world's clock jumps 3 s of vehicle time, past
    COM_OF_LOSS_T (1 s). Waited out (the default), the world resumes 0.05 s on, PX4
    stays in OFFBOARD and flies on.

    The take-off and the start of the stream run with the default wait: only the
    deliberate stall is judged. (Leapt from the start, a loaded machine's own stalls
    leapt the take-off too and it was not seen to end.) What the leapt world then does
    to the vehicle depends on how fast this machine catches up (its setpoints are read
    between catch-up turns), so the leapt case asserts the leap itself; a busy machine
    may add host stalls of its own, so the waited case judges the longest since the
    deliberate one began."""

    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            task = await start_offboard(h, velocity_ned(1.0, 0, 0))
            await h.sleep(1.0)
            v = h.vehicle()
            loop = asyncio.get_running_loop()
            h.sitl.cfg.max_host_stall = max_host_stall
            seen = len(h.sitl.host_stalls)
            before = h.sitl._target_time(loop)
            time.sleep(0.3)  # the host holds the whole process up
            if max_host_stall:
                await h.sleep(0.5)
                task.cancel()
                assert v.mode == Mode.OFFBOARD
                assert 0.24 < max(h.sitl.host_stalls[seen:]) < 0.3
                assert h.t - before < 1.5  # 0.05 s of the stall, then 0.5 s of sleep
                assert re.search(r"up \d+ times? past 50 ms", h.sitl.host_stall_summary())
            else:
                h.sitl._wait_out_host_stall(0.3)  # what the ticker does on waking: nothing
                leapt = h.sitl._target_time(loop) - before
                task.cancel()
                assert h.sitl.host_stalls[seen:] == []
                assert leapt > 3.0

    run(scenario())


def test_setpoint_loss_lands_with_com_obl_rc_act_4() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            # COM_OBL_RC_ACT is INT32: PX4 carries it bytewise in the float field.
            echo = await h.set_param("COM_OBL_RC_ACT", 4, M.MAV_PARAM_TYPE_INT32)
            assert echo.param_type == M.MAV_PARAM_TYPE_INT32
            assert decode_param(echo.param_value, echo.param_type, bytewise=True) == 4
            assert h.vehicle().param("COM_OBL_RC_ACT") == 4
            task = await start_offboard(h, velocity_ned(0, 0, 0))
            await h.sleep(1.0)
            task.cancel()
            await h.heartbeat(lambda m: m.custom_mode == LAND, timeout=4)
            alt0 = (await h.position()).relative_alt
            await h.sleep(2.0)
            assert (await h.position()).relative_alt < alt0 - 500  # descending

    run(scenario())


# --- LAND and RTL -----------------------------------------------------------------------------
def test_land_lands_and_auto_disarms() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 3.0)
            assert (await h.command(M.MAV_CMD_NAV_LAND)).result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == LAND)
            ext = await h.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 4)
            assert ext.landed_state == M.MAV_LANDED_STATE_LANDING
            v, f = h.vehicle(), h.sitl.fleet
            await h.until(lambda: not f.in_air[0], 10, "touchdown")
            disarmed = await h.until(lambda: not v.armed, 5, "auto-disarm")
            assert 1.5 < disarmed - v.landed_at < 3.0  # COM_DISARM_LAND = 2 s
            await h.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            gp = await h.position()
            assert abs(gp.relative_alt) < 100
            await h.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 1)

    run(scenario())


def test_rtl_climbs_flies_home_lands_and_disarms() -> None:
    async def scenario() -> None:
        # The RTL rules, not the dynamics: plant (PX4 SIH's slow integral overshoots home).
        async with run_sitl("px4", dynamics_model="plant") as h:
            await takeoff(h, 4.0)
            echo = await h.set_param("RTL_RETURN_ALT", 8.0)
            assert echo.param_value == 8.0
            task = await start_offboard(h, position_ned(15.0, 10.0, -4.0))
            f = h.sitl.fleet
            await h.until(lambda: math.hypot(*f.pos[0, :2]) > 17.0, 15, "flew away")
            assert (await h.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)).result == ACCEPTED
            task.cancel()
            await h.heartbeat(lambda m: m.custom_mode == RTL)
            samples = []
            v = h.vehicle()
            while v.armed and h.t < 60:
                gp = await h.position()
                samples.append((h.ned(gp), gp.relative_alt / 1000))
            assert not v.armed, "landed and disarmed"
            dist = [math.hypot(p[0], p[1]) for p, _ in samples]
            assert dist[-1] < 1.5
            # The distance to home shrinks (never grows by more than noise).
            assert all(b <= a + 0.05 for a, b in itertools.pairwise(dist))
            assert max(alt for _, alt in samples) > 7.5  # climbed to RTL_RETURN_ALT
            assert max(alt for _, alt in samples) < 8.6
            assert abs(samples[-1][1]) < 0.2

    run(scenario())


def test_rtl_above_return_altitude_keeps_its_altitude() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await takeoff(h, 10.0)
            await h.set_param("RTL_RETURN_ALT", 5.0)
            task = await start_offboard(h, position_ned(12.0, 0.0, -10.0))
            f = h.sitl.fleet
            await h.until(lambda: f.pos[0, 0] > 11.5, 15, "flew away")
            assert (await h.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)).result == ACCEPTED
            task.cancel()
            await h.until(lambda: math.hypot(*f.pos[0, :2]) < 1.5, 15, "back over home")
            assert -f.pos[0, 2] > 9.5  # returned at 10 m, not at RTL_RETURN_ALT

    run(scenario())
