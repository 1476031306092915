"""Stand-in vehicles that differ, as a real swarm does (docs/sitl.md, "Vehicles that differ").

Power-on times, home altitudes, take-off climb rates, PX4's take-off end racing a mode
change, a refused arm although ready, and a fault schedule that names vehicles by system
id. The integration tests talk to the in-process stand-in over real UDP on 127.0.0.1
(``sitl_client``); every bound is in simulated time or the vehicle's own timestamps.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Harness, px4_mode, run_sitl, velocity_ned
from udp_ports import free_udp_base

from swarmctl.mission.flight import SitlSpec
from swarmctl_sitl.cli import add_arguments, config_from_args
from swarmctl_sitl.cli import main as sitl_main
from swarmctl_sitl.config import SitlConfig, per_vehicle
from swarmctl_sitl.faults import UnknownVehicle, apply_schedule
from swarmctl_sitl.server import Sitl

M = mavlink
NAN = math.nan
ACCEPTED = M.MAV_RESULT_ACCEPTED
TAKEOFF = px4_mode(4, 2)
LOITER = px4_mode(4, 3)
OFFBOARD = px4_mode(6)
GPI = "GLOBAL_POSITION_INT"

integration = pytest.mark.integration
ROOT = Path(__file__).resolve().parent.parent


def run(coro) -> None:
    asyncio.run(coro)


# --- configuration (fast) --------------------------------------------------------------


def test_per_vehicle_values_one_for_all_or_one_each():
    assert per_vehicle("power_on", None, 3) == [0.0, 0.0, 0.0]
    assert per_vehicle("power_on", 5, 3) == [5.0, 5.0, 5.0]
    assert per_vehicle("power_on", [5], 3) == [5.0, 5.0, 5.0]
    assert per_vehicle("home_altitudes", [0, 3, -3], 3) == [0.0, 3.0, -3.0]
    with pytest.raises(ValueError, match="power_on has 2 values for 3 vehicles"):
        SitlConfig(count=3, power_on=[0, 1])
    with pytest.raises(ValueError, match="power_on is simulated seconds >= 0"):
        SitlConfig(count=2, power_on=[0, -1])
    with pytest.raises(ValueError, match="home_altitudes"):
        SitlConfig(count=2, home_altitudes=[0, math.nan])
    with pytest.raises(ValueError, match="climb_spread"):
        SitlConfig(climb_spread=0.9)
    with pytest.raises(ValueError, match="px4_takeoff_race"):
        SitlConfig(px4_takeoff_race=-1)


def test_defaults_change_nothing():
    sitl = Sitl(SitlConfig(count=3))
    assert not sitl.power_on.any()
    assert sitl.fleet.climb_factor is None
    assert all(v.power_on == 0 and v.takeoff_race == 0 for v in sitl.vehicles)
    flat = Sitl(SitlConfig(count=3, home_altitudes=[0, 0, 0]))
    assert (flat.homes == sitl.homes).all()


def test_climb_spread_is_seeded_and_slight():
    a = Sitl(SitlConfig(count=8, climb_spread=0.05, seed=3)).fleet.climb_factor
    b = Sitl(SitlConfig(count=8, climb_spread=0.05, seed=3)).fleet.climb_factor
    c = Sitl(SitlConfig(count=8, climb_spread=0.05, seed=4)).fleet.climb_factor
    assert (a == b).all() and not (a == c).all()
    assert ((a > 0.95) & (a <= 1.0)).all()
    assert len(set(a.tolist())) == 8  # every vehicle its own rate


def test_cli_options_reach_the_config():
    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(
        [
            "--count",
            "3",
            "--power-on",
            "0,20,40",
            "--home-altitudes",
            "0,3,-3",
            "--climb-spread",
            "0.04",
            "--px4-takeoff-race",
            "0.2",
        ]
    )
    cfg = config_from_args(a)
    assert cfg.power_on_times() == [0.0, 20.0, 40.0]
    assert cfg.home_altitude_offsets() == [0.0, 3.0, -3.0]
    assert (cfg.climb_spread, cfg.px4_takeoff_race) == (0.04, 0.2)
    one = config_from_args(p.parse_args(["--count", "3", "--power-on", "7"]))
    assert one.power_on_times() == [7.0, 7.0, 7.0]


def test_mission_fields_and_their_stand_in_options():
    spec = SitlSpec(power_on=[60, 40, 20, 0], home_altitudes=[0, 3, -3, 1.5], climb_spread=0.03)
    assert spec.vehicle_list_errors(4) == []
    assert spec.vehicle_list_errors(3) == [
        ("sitl.power_on", "4 values for 3 vehicles"),
        ("sitl.home_altitudes", "4 values for 3 vehicles"),
    ]
    opts = spec.standin_options(first=2, count=2)  # the second network of two vehicles
    assert opts["power_on"] == [20, 0] and opts["home_altitudes"] == [-3, 1.5]
    cfg = SitlConfig(count=2, **opts)
    assert cfg.power_on_times() == [20.0, 0.0]
    assert SitlSpec(power_on=5).standin_options(1, 2)["power_on"] == 5
    defaults = SitlSpec().standin_options()
    assert SitlConfig(count=2, **defaults).power_on_times() == [0.0, 0.0]


# --- the fault schedule names vehicles by system id --------------------------------------


def test_schedule_by_sysid():
    sitl = Sitl(
        SitlConfig(count=3, sysids=[11, 12, 13], faults=[{"t": 0, "sysid": 12, "loss": 0.25}])
    )
    assert [v.faults.loss for v in sitl.vehicles] == [0.0, 0.25, 0.0]
    apply_schedule(sitl.vehicles, [{"t": 5, "sysid": [11, 13], "arm_refused_for": 4}])
    assert [len(v.faults.schedule) for v in sitl.vehicles] == [1, 0, 1]
    apply_schedule(sitl.vehicles, [{"t": 6, "sysid": "all", "latency": 0.1}])
    assert [len(v.faults.schedule) for v in sitl.vehicles] == [2, 1, 2]


@pytest.mark.parametrize(
    ("event", "field", "value"),
    [
        ({"t": 0, "sysid": 5, "loss": 0.1}, "sysid", 5),
        ({"t": 0, "sysid": [1, 9], "loss": 0.1}, "sysid", 9),
        ({"t": 0, "vehicle": 4, "loss": 0.1}, "vehicle", 4),  # the IndexError
        ({"t": 0, "vehicle": -1, "loss": 0.1}, "vehicle", -1),
        ({"t": 0, "sysid": "2", "loss": 0.1}, "sysid", "2"),
    ],
)
def test_unknown_vehicle_in_a_schedule_is_a_named_error(event, field, value):
    with pytest.raises(UnknownVehicle) as err:
        Sitl(SitlConfig(count=4, faults=[event]))
    assert isinstance(err.value, ValueError)
    assert (err.value.field, err.value.value) == (field, value)
    assert f"{field} {value!r}: no such vehicle" in str(err.value)


def test_schedule_names_vehicles_one_way_only():
    with pytest.raises(ValueError, match="by sysid or by vehicle, not both"):
        Sitl(SitlConfig(count=2, faults=[{"t": 0, "sysid": 1, "vehicle": 0, "loss": 0.1}]))


def test_cli_refuses_an_unknown_sysid_without_a_traceback(tmp_path):
    schedule = tmp_path / "faults.yaml"
    schedule.write_text("- {t: 0, sysid: 9, failure: silent}\n")
    with pytest.raises(SystemExit, match=r"--faults .*faults.yaml: .*sysid 9: no such vehicle"):
        sitl_main(["--count", "2", "--faults", str(schedule), "--gcs-port", "0"])


# --- power-on times -----------------------------------------------------------------------


@integration
def test_power_on_silent_before_and_its_clock_and_boot_start_there():
    async def go() -> None:
        async with run_sitl(
            count=2, speedup=5.0, ready_after=3.0, power_on=[0, 3], layout="shared"
        ) as h:
            # Vehicle 2 hears nothing and says nothing before its power-on at 3 s.
            await h.sleep(1.0)
            k = h.mark()
            h.send(
                M.MAVLink_command_long_message(
                    2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ),
                2,
            )
            await h.until(lambda: h.t >= 2.8, 5, "sim 2.8 s")
            assert h.received(sysid=2) == []
            assert h.received(sysid=1, since=k)  # vehicle 1 talks all along
            assert h.vehicle(2).counters["commands"] == 0  # the arm was never heard
            first = await h.wait("ATTITUDE", sysid=2, timeout=3.0)
            assert h.t >= 3.0
            assert first.time_boot_ms <= 600  # its clock starts at its power-on
            # Both clocks side by side: vehicle 1's leads by the 3 s between power-ons.
            k = h.mark()
            await h.sleep(1.0)
            t1 = [m.time_boot_ms for m in h.received("ATTITUDE", k, sysid=1)]
            t2 = [m.time_boot_ms for m in h.received("ATTITUDE", k, sysid=2)]
            assert abs((t1[-1] - t2[-1]) - 3000) <= 150
            # Its boot starts at its power-on too: armable 3 s (its ready_after) later.
            assert h.vehicle(2).clock(h.t) < 3.0
            assert (await h.arm(sysid=2)).result != ACCEPTED
            await h.until(lambda: h.t >= 6.3, 5, "vehicle 2's own 3.3 s")
            assert (await h.arm(sysid=2)).result == ACCEPTED

    run(go())


# --- home altitudes -------------------------------------------------------------------------


@integration
def test_home_altitudes_offset_alt_and_home_keep_relative_alt_above_own_home():
    async def go() -> None:
        async with run_sitl(count=3, speedup=5.0, home_altitudes=[0, 3, -3], layout="shared") as h:
            gps = {s: await h.position(sysid=s) for s in (1, 2, 3)}
            homes = {}
            for s in (1, 2, 3):
                homes[s] = await h.wait("HOME_POSITION", sysid=s, timeout=5.0)
            alt = {s: gps[s].alt / 1000 for s in gps}
            assert alt[2] - alt[1] == pytest.approx(3.0, abs=0.02)
            assert alt[3] - alt[1] == pytest.approx(-3.0, abs=0.02)
            for s in (1, 2, 3):
                assert abs(gps[s].relative_alt) <= 20  # mm: on its own ground
            assert (homes[2].altitude - homes[1].altitude) / 1000 == pytest.approx(3.0, abs=0.02)
            assert (homes[3].altitude - homes[1].altitude) / 1000 == pytest.approx(-3.0, abs=0.02)
            # It truly stands there: a take-off to 4 m above its own home (PX4's param 7
            # is AMSL) climbs 4 m, and the AMSL altitude says home + 3 + 4.
            await h.until(lambda: h.vehicle(2).ready(h.t), 10, "vehicle 2 ready")
            assert (await h.arm(sysid=2)).result == ACCEPTED
            p7 = homes[2].altitude / 1000 + 4.0
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, p7, sysid=2)
            assert ack.result == ACCEPTED
            await h.heartbeat(lambda m: m.custom_mode == LOITER, sysid=2, timeout=15)
            top = await h.position(sysid=2)
            assert top.relative_alt / 1000 == pytest.approx(4.0, abs=0.3)
            assert top.alt / 1000 - alt[1] == pytest.approx(7.0, abs=0.3)

    run(go())


# --- PX4's take-off end races a mode change --------------------------------------------------


async def _climbing(h: Harness, alt: float) -> asyncio.Task:
    """Arm vehicle 1, NAV_TAKEOFF to ``alt`` m above home, stream zero velocity setpoints."""
    await h.until(lambda: h.vehicle(1).ready(h.t), 10, "ready")
    assert (await h.arm()).result == ACCEPTED
    amsl = float(h.sitl.homes[0, 2]) + alt
    ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, amsl)
    assert ack.result == ACCEPTED
    return h.stream(velocity_ned(0, 0, 0), 10)


def _modes_since(h: Harness, k: int) -> list[int]:
    return [m.custom_mode for m in h.received("HEARTBEAT", k, sysid=1)]


@integration
def test_px4_offboard_accepted_near_the_takeoff_end_is_lost_to_loiter():
    """As vehicle 2 of px4-sih-offboard-after-takeoff: OFFBOARD acknowledged (result 0)
    in AUTO_TAKEOFF just before the take-off completes; the HEARTBEAT then shows
    AUTO_LOITER and never OFFBOARD, and it loiters at its take-off altitude."""

    async def go() -> None:
        async with run_sitl(speedup=5.0, px4_takeoff_race=3.0) as h:
            stream = await _climbing(h, 10.0)
            try:
                await h.wait(GPI, lambda m: m.relative_alt >= 7000, timeout=15)
                assert h.vehicle(1).mode.name == "TAKEOFF"
                k = h.mark()
                ack = await h.set_mode(6)
                assert ack.result == ACCEPTED
                await h.heartbeat(lambda m: m.custom_mode == LOITER, timeout=6)
                await h.sleep(4.0)  # past the 3 s window: the change is lost for good
                modes = _modes_since(h, k)
                assert OFFBOARD not in modes and modes[-1] == LOITER
                assert set(modes) <= {TAKEOFF, LOITER}
                top = await h.position()
                assert top.relative_alt / 1000 == pytest.approx(10.0, abs=0.3)
            finally:
                stream.cancel()

    run(go())


@integration
def test_px4_offboard_accepted_early_in_the_takeoff_is_kept():
    """As vehicles 3 and 4 of the recording: OFFBOARD asked for well below the take-off
    altitude enters OFFBOARD (after the commander's update) and the climb stops."""

    async def go() -> None:
        async with run_sitl(speedup=5.0, px4_takeoff_race=0.3) as h:
            stream = await _climbing(h, 15.0)
            try:
                await h.wait(GPI, lambda m: m.relative_alt >= 2000, timeout=15)
                k = h.mark()
                assert (await h.set_mode(6)).result == ACCEPTED
                await h.heartbeat(lambda m: m.custom_mode == OFFBOARD, timeout=4)
                assert LOITER not in _modes_since(h, k)
                await h.sleep(2.0)
                assert (await h.position()).relative_alt / 1000 < 10.0  # it stopped climbing
            finally:
                stream.cancel()

    run(go())


@integration
def test_takeoff_climb_rates_differ_by_the_seeded_spread():
    async def go() -> None:
        async with run_sitl(count=3, speedup=5.0, climb_spread=0.1, seed=1, layout="shared") as h:
            factors = h.sitl.fleet.climb_factor.tolist()
            for s in (1, 2, 3):
                await h.until(lambda s=s: h.vehicle(s).ready(h.t), 10, "ready")
                assert (await h.arm(sysid=s)).result == ACCEPTED
            k = h.mark()
            for s in (1, 2, 3):
                amsl = float(h.sitl.homes[s - 1, 2]) + 20.0
                ack = await h.command(
                    M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, amsl, sysid=s
                )
                assert ack.result == ACCEPTED
            await h.sleep(4.0)  # full climb speed, well below 20 m
            climb = {s: max(-m.vz for m in h.received(GPI, k, sysid=s)) / 100 for s in (1, 2, 3)}
            top = h.sitl.cfg.dynamics.max_climb
            for s in (1, 2, 3):
                assert climb[s] == pytest.approx(top * factors[s - 1], abs=0.06)
            assert max(climb.values()) - min(climb.values()) >= 0.05

    run(go())


# --- arming refused for a while although ready -------------------------------------------------


@integration
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_arm_refused_for_a_while_although_ready(autopilot):
    refused = {"px4": M.MAV_RESULT_TEMPORARILY_REJECTED, "ardupilot": M.MAV_RESULT_FAILED}

    async def go() -> None:
        faults = [{"t": 0, "sysid": 1, "arm_refused_for": 3.0}]
        async with run_sitl(autopilot, speedup=5.0, faults=faults) as h:
            if autopilot == "ardupilot":
                ack = await h.command(
                    M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYS_STATUS, 200_000
                )
                assert ack.result == ACCEPTED
            prearm = M.MAV_SYS_STATUS_PREARM_CHECK
            await h.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & prearm, 10)
            k = h.mark()
            first = h.t
            ack = await h.arm()
            assert ack.result == refused[autopilot]
            # It still reports ready all through the refusal.
            status = await h.wait("SYS_STATUS", timeout=3)
            assert status.onboard_control_sensors_health & prearm
            texts = [m.text for m in h.received("STATUSTEXT", k)]
            if autopilot == "ardupilot":
                assert "Arm: Need Position Estimate" in texts  # as recorded
            else:
                assert texts == []  # the recorded PX4 refusal had no text
            while True:
                ack = await h.arm()
                if ack.result == ACCEPTED:
                    break
                assert ack.result == refused[autopilot]
                assert h.t < first + 6.0, "still refused well after the 3 s"
                await h.sleep(0.5)
            assert h.t - first >= 3.0
            assert h.vehicle(1).armed

    run(go())


# --- the same from the command line, in a process of its own -----------------------------------


@integration
def test_cli_power_on_and_home_altitudes_in_their_own_process():
    """``swarmctl sitl --power-on 0,3 --home-altitudes 0,3``, judged by the vehicles' own
    timestamps only: vehicle 2's first message carries a clock near 0 while vehicle 1's
    reads 3 s or more, and its AMSL altitude is 3 m higher with relative_alt about 0."""
    port = free_udp_base(1)
    args = [sys.executable, "-m", "swarmctl", "sitl", "--count", "2", "--layout", "shared"]
    args += ["--shared-port", str(port), "--speedup", "4", "--boot", "fast"]
    args += ["--ready-after", "1", "--power-on", "0,3", "--home-altitudes", "0,3"]
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    latest: dict[int, int] = {}  # sysid → its latest time_boot_ms
    first2: tuple[int, int] | None = None  # (vehicle 2's first time_boot_ms, vehicle 1's then)
    alts: dict[int, tuple[int, int]] = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        sock.settimeout(0.2)
        proc = subprocess.Popen(
            args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        try:
            end = time.monotonic() + 15
            while time.monotonic() < end and not (first2 and len(alts) == 2):
                with contextlib.suppress(TimeoutError):
                    data, _ = sock.recvfrom(65536)
                    for m in parser.parse_buffer(data) or []:
                        if not hasattr(m, "time_boot_ms"):
                            continue
                        s = m.get_srcSystem()
                        if s == 2 and first2 is None:
                            first2 = (m.time_boot_ms, latest.get(1, 0))
                        latest[s] = m.time_boot_ms
                        if m.get_type() == GPI and m.time_boot_ms >= 1000:
                            alts[s] = (m.alt, m.relative_alt)
        finally:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=20)
    assert first2 is not None, out
    assert first2[0] <= 600 and first2[1] >= 2500, (first2, out)
    assert len(alts) == 2, out
    assert (alts[2][0] - alts[1][0]) / 1000 == pytest.approx(3.0, abs=0.05)
    assert abs(alts[1][1]) <= 50 and abs(alts[2][1]) <= 50
