"""MAVLink protocol behaviour shared by both flavours: addressing, services, streams, time.

Several vehicles behind one shared socket (as over a swarm radio) are told apart by
system id; every request that the MAVLink services define gets its answer.
"""

from __future__ import annotations

import asyncio
import itertools
import math

import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Harness, px4_mode, run_sitl

pytestmark = pytest.mark.integration

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
GPI = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


def run(coro) -> None:
    asyncio.run(coro)


async def ready(h: Harness, sysid: int = 1) -> None:
    await h.until(lambda: h.vehicle(sysid).ready(h.t), 10, "vehicle ready")


def rate_hz(msgs: list) -> float:
    t = [m.time_boot_ms for m in msgs]
    return (len(t) - 1) / ((t[-1] - t[0]) / 1000)


# --- addressing ---------------------------------------------------------------------------
def test_each_vehicle_has_its_sysid_and_ignores_other_targets() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", count=3, layout="shared") as h:
            for s in (1, 2, 3):
                hb = await h.heartbeat(sysid=s)
                assert hb.get_srcSystem() == s
            await ready(h, 1)
            k = h.mark()
            ack = await h.arm(sysid=2)
            assert ack.result == ACCEPTED and ack.get_srcSystem() == 2
            assert ack.target_system == 255
            await h.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, sysid=2)
            await h.sleep(1.5)
            acks = h.received("COMMAND_ACK", k)
            assert [a.get_srcSystem() for a in acks] == [2]
            assert [v.armed for v in h.sitl.vehicles] == [False, True, False]
            for s in (1, 3):
                hb = await h.heartbeat(sysid=s)
                assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            # A parameter set for vehicle 3 changes vehicle 3 only.
            echo = await h.set_param("MIS_TAKEOFF_ALT", 7.0, sysid=3)
            assert echo.get_srcSystem() == 3
            assert [v.param("MIS_TAKEOFF_ALT") for v in h.sitl.vehicles] == [2.5, 2.5, 7.0]
            # A system id nobody has: no answer, counted as not for us.
            before = h.sitl.counters()["not_for_us"]
            k = h.mark()
            h.send(M.MAVLink_command_long_message(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 1)
            await h.sleep(1.0)
            assert not h.received("COMMAND_ACK", k)
            assert h.sitl.counters()["not_for_us"] == before + 1

    run(scenario())


def test_broadcast_target_zero_is_answered_by_every_vehicle() -> None:
    async def scenario() -> None:
        async with run_sitl("ardupilot", count=3, layout="shared") as h:
            for s in (1, 2, 3):
                await h.heartbeat(sysid=s)
            k = h.mark()
            h.send(
                M.MAVLink_command_long_message(
                    0, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
                )
            )
            await h.sleep(1.0)
            acks = h.received("COMMAND_ACK", k)
            assert sorted(a.get_srcSystem() for a in acks) == [1, 2, 3]
            versions = h.received("AUTOPILOT_VERSION", k)
            assert sorted(m.get_srcSystem() for m in versions) == [1, 2, 3]
            assert len({m.uid for m in versions}) == 3

    run(scenario())


# --- services ----------------------------------------------------------------------------
def test_request_message_autopilot_version_after_ack() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            k = h.mark()
            ack = await h.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
            assert ack.result == ACCEPTED
            av = await h.wait("AUTOPILOT_VERSION", since=k)
            types = [m.get_type() for m in h.received(None, k)]
            assert types.index("COMMAND_ACK") < types.index("AUTOPILOT_VERSION")
            assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            assert av.flight_sw_version >> 24 == 1  # PX4 1.x

    run(scenario())


def test_request_message_home_position() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", count=2, layout="shared") as h:
            await ready(h, 2)
            k = h.mark()
            ack = await h.command(M.MAV_CMD_REQUEST_MESSAGE, 242, sysid=2)
            assert ack.result == ACCEPTED
            home = await h.wait("HOME_POSITION", since=k, sysid=2)
            lat, lon, alt = h.sitl.homes[1]
            assert abs(home.latitude / 1e7 - lat) < 2e-7
            assert abs(home.longitude / 1e7 - lon) < 2e-7
            assert abs(home.altitude / 1000 - alt) < 0.01

    run(scenario())


def test_set_message_interval_changes_the_rate_and_minus_one_stops_it() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.position()
            default = await h.collect("GLOBAL_POSITION_INT", 3.0)
            assert 9.0 < rate_hz(default) < 11.0  # position_rate 10 Hz
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 500_000)
            assert ack.result == ACCEPTED
            await h.sleep(0.6)
            slow = await h.collect("GLOBAL_POSITION_INT", 5.0)
            assert 1.7 < rate_hz(slow) < 2.3
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, -1)
            assert ack.result == ACCEPTED
            await h.sleep(0.3)
            assert not await h.collect("GLOBAL_POSITION_INT", 2.0)
            assert await h.collect("HEARTBEAT", 2.0)  # only that stream stopped
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 0)  # 0: default
            assert ack.result == ACCEPTED
            await h.position()
            again = await h.collect("GLOBAL_POSITION_INT", 3.0)
            assert 9.0 < rate_hz(again) < 11.0

    run(scenario())


def test_param_request_list_returns_every_parameter_once() -> None:
    async def scenario() -> None:
        for autopilot in ("px4", "ardupilot"):
            async with run_sitl(autopilot) as h:
                await h.heartbeat()
                names = h.vehicle().param_names()
                k = h.mark()
                h.send(M.MAVLink_param_request_list_message(1, 1))
                await h.sleep(1.0)
                values = h.received("PARAM_VALUE", k)
                assert len(values) == len(names)
                assert {m.param_count for m in values} == {len(names)}
                assert sorted(m.param_index for m in values) == list(range(len(names)))
                assert {m.param_id for m in values} == set(names)
                for m in values:
                    assert names[m.param_index] == m.param_id

    run(scenario())


def test_param_request_read_by_name_and_by_index() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            names = h.vehicle().param_names()
            k = h.mark()
            h.send(M.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
            pv = await h.wait("PARAM_VALUE", since=k)
            assert pv.param_id == "COM_OF_LOSS_T"
            assert pv.param_value == 1.0
            assert pv.param_type == M.MAV_PARAM_TYPE_REAL32
            assert pv.param_index == names.index("COM_OF_LOSS_T")
            k = h.mark()
            h.send(M.MAVLink_param_request_read_message(1, 1, b"", 2))
            pv = await h.wait("PARAM_VALUE", since=k)
            assert pv.param_id == names[2] and pv.param_index == 2

    run(scenario())


def test_mission_request_list_gets_an_empty_mission() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            k = h.mark()
            h.send(M.MAVLink_mission_request_list_message(1, 1, 0))
            mc = await h.wait("MISSION_COUNT", since=k)
            assert mc.count == 0
            assert (mc.target_system, mc.target_component) == (255, M.MAV_COMP_ID_MISSIONPLANNER)

    run(scenario())


def test_timesync_reply() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            await h.sleep(0.5)  # (at simulated time 0 the reply's tc1 would be 0)
            k = h.mark()
            h.send(M.MAVLink_timesync_message(0, 123_456_789))
            ts = await h.wait("TIMESYNC", since=k)
            assert ts.ts1 == 123_456_789
            assert ts.tc1 != 0
            assert abs(ts.tc1 / 1e9 - h.t) < 0.5  # the vehicle's (simulated) clock

    run(scenario())


def test_ping_reply() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            k = h.mark()
            h.send(M.MAVLink_ping_message(1_000_000, 7, 0, 0))
            pong = await h.wait("PING", since=k)
            assert pong.seq == 7
            assert (pong.target_system, pong.target_component) == (255, 190)

    run(scenario())


def test_unknown_command_is_unsupported() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await h.heartbeat()
            ack = await h.command(M.MAV_CMD_USER_1, 1, 2, 3)
            assert ack.result == M.MAV_RESULT_UNSUPPORTED

    run(scenario())


def test_command_int_do_set_mode() -> None:
    async def scenario() -> None:
        async with run_sitl("px4") as h:
            await ready(h)
            ack = await h.command_int(M.MAV_CMD_DO_SET_MODE, 1, 4, 3)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == px4_mode(4, 3))
        async with run_sitl("ardupilot") as h:
            await ready(h)
            ack = await h.command_int(M.MAV_CMD_DO_SET_MODE, 1, 4)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == 4)
            # Without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED ArduPilot does not take the mode.
            ack = await h.command_int(M.MAV_CMD_DO_SET_MODE, 0, 5)
            assert ack.result == M.MAV_RESULT_DENIED
            await h.sleep(1.5)
            assert (await h.heartbeat()).custom_mode == 4

    run(scenario())


# --- time and position ---------------------------------------------------------------------
def test_time_boot_ms_is_simulated_time() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", speedup=10.0) as h:
            await h.position()
            loop = asyncio.get_running_loop()  # the bridge's clock (simulated in tests)
            wall0, sim0 = loop.time(), h.t
            k = h.mark()
            samples = []
            while len(samples) < 30:
                gp = await h.wait("GLOBAL_POSITION_INT", since=k)
                k = h.mark()
                samples.append((gp.time_boot_ms / 1000, h.t))
            wall, sim = loop.time() - wall0, h.t - sim0
            # Stamps are the vehicle's simulated clock (sent at most one telemetry tick
            # late), 100 ms apart on average at 10 Hz.
            for boot, now in samples:
                assert 0 <= now - boot < 0.15
            gaps = [b[0] - a[0] for a, b in itertools.pairwise(samples)]
            assert all(g > 0 for g in gaps)
            assert abs(sum(gaps) / len(gaps) - 0.1) < 0.01
            stamped = samples[-1][0] - samples[0][0]
            assert abs(stamped - (samples[-1][1] - samples[0][1])) < 0.2
            # The stand-in's time runs at speedup × the loop's (to one physics step).
            assert sim == pytest.approx(10.0 * wall, abs=0.01)

    run(scenario())


def test_set_position_target_global_int_moves_towards_the_target() -> None:
    async def scenario() -> None:
        # About the message's meaning, not the response: the plant's exact velocity.
        async with run_sitl("ardupilot", dynamics_model="plant") as h:
            h.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))
            await ready(h)
            assert (await h.set_mode(4)).result == ACCEPTED
            assert (await h.arm()).result == ACCEPTED
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)
            assert ack.result == ACCEPTED
            f = h.sitl.fleet
            await h.until(lambda: f.takeoff_alt[0] == 0 and f.in_air[0], 12, "take-off")
            home = h.sitl.homes[0]
            lat, lon, _ = pymap3d.ned2geodetic(12.0, 9.0, 0.0, *home)
            target = M.MAVLink_set_position_target_global_int_message(
                0,
                1,
                1,
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                0x0DF8,
                round(lat * 1e7),
                round(lon * 1e7),
                6.0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
            h.send(target)
            dist = []
            for _ in range(8):
                await h.sleep(1.0)
                n, e, d = h.ned(await h.position())
                dist.append(math.dist((n, e, d), (12.0, 9.0, -6.0)))
            assert all(b < a for a, b in itertools.pairwise(dist) if a > 0.3)
            assert dist[-1] < 0.5

    run(scenario())


def test_homes_on_a_grid_spacing_apart() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", count=4, layout="shared", spacing=5.0) as h:
            await ready(h, 4)
            gp = {s: await h.position(sysid=s) for s in (1, 2, 3, 4)}

            def dist(a: int, b: int) -> float:
                n, e, _d = pymap3d.geodetic2ned(
                    gp[b].lat / 1e7,
                    gp[b].lon / 1e7,
                    gp[b].alt / 1000,
                    gp[a].lat / 1e7,
                    gp[a].lon / 1e7,
                    gp[a].alt / 1000,
                )
                return math.hypot(n, e)

            assert abs(dist(1, 2) - 5.0) < 0.1
            assert abs(dist(1, 3) - 5.0) < 0.1
            assert abs(dist(1, 4) - 5.0 * math.sqrt(2)) < 0.1
            assert abs(dist(2, 3) - 5.0 * math.sqrt(2)) < 0.1

    run(scenario())
