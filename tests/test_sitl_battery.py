"""The stand-in's battery (``SitlConfig.battery``): drained by flight time and load,
set by a fault, and reported as the firmware reports it, seen over real UDP.

Off by default: SYS_STATUS and BATTERY_STATUS then keep the bytes they always had.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Harness, px4_mode, run_sitl, velocity_ned

from swarmctl_sitl.battery import NO_CELL, BatteryConfig

pytestmark = pytest.mark.integration

M = mavlink
NAN = math.nan
LOITER = px4_mode(4, 3)


async def take_off(h: Harness, alt: float = 5.0) -> None:
    await h.until(lambda: h.vehicle(1).ready(h.t), 10, "vehicle ready")
    assert (await h.arm()).result == M.MAV_RESULT_ACCEPTED
    amsl = float(h.sitl.homes[0, 2]) + alt
    ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, amsl)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    await h.heartbeat(lambda m: m.custom_mode == LOITER, timeout=alt + 10)


def test_default_battery_reports_as_before() -> None:
    """No battery model: full pack 16.8 V, 10 A, 100 %, BATTERY_STATUS without mAh."""

    async def scenario() -> None:
        async with run_sitl("px4") as h:
            st = await h.wait("SYS_STATUS", timeout=5)
            assert (st.voltage_battery, st.current_battery) == (16800, 1000)
            assert st.battery_remaining == 100
            bs = await h.wait("BATTERY_STATUS", timeout=5)
            assert bs.voltages[:5] == [4200, 4200, 4200, 4200, NO_CELL]
            assert (bs.current_battery, bs.current_consumed) == (1000, -1)

    asyncio.run(scenario())


def test_battery_drains_with_flight_time_and_reports_like_px4() -> None:
    """100 s of hover capacity: 20 s of flight is about a fifth of it; the pack's
    voltage is the resting cell voltage less the sag under the hover current."""
    cfg = BatteryConfig(capacity_s=100.0)

    async def scenario() -> None:
        async with run_sitl("px4", battery={"capacity_s": 100.0}) as h:
            idle = await h.wait("SYS_STATUS", timeout=5)
            assert idle.battery_remaining == 100 and idle.current_battery == 0
            await take_off(h)
            t0 = h.t
            first = await h.wait("SYS_STATUS", timeout=5)
            await h.sleep(20.0)
            st = await h.wait("SYS_STATUS", timeout=5)
            used = first.battery_remaining - st.battery_remaining
            assert 17 <= used <= 25, (used, h.t - t0)
            hover_ca = round(cfg.hover_current * 100)
            # Hovering: the hover current, and the loiter's wander (< 0.5 m/s) of load.
            assert hover_ca <= st.current_battery < hover_ca * (1 + 0.5 * cfg.load)
            charge = st.battery_remaining / 100
            cell = cfg.v_empty + (cfg.v_charged - cfg.v_empty) * charge
            cell -= st.current_battery / 100 * cfg.r_internal  # the sag of the current
            # Within the rounding of the reported % (half a %) and of the cells' mV.
            slack = 4 * (0.005 * (cfg.v_charged - cfg.v_empty) * 1000 + 0.5)
            assert abs(st.voltage_battery - 4 * cell * 1000) <= slack
            bs = await h.wait("BATTERY_STATUS", timeout=5)
            assert (
                bs.voltages[4:] == [NO_CELL] * 6
                and abs(bs.voltages[0] * 4 - st.voltage_battery) < 40
            )
            assert bs.current_consumed > 0.15 * cfg.capacity_mah
            assert abs(bs.battery_remaining - st.battery_remaining) <= 1

    asyncio.run(scenario())


def test_load_drains_faster_than_hover() -> None:
    """Flying at 5 m/s with load 0.2 draws twice the hover current."""

    async def scenario() -> None:
        async with run_sitl("px4", battery={"capacity_s": 300.0, "load": 0.2}) as h:
            await take_off(h)
            task = h.stream(velocity_ned(5.0, 0.0, 0.0), 10.0)
            await h.sleep(1.0)
            assert (await h.set_mode(6)).result == M.MAV_RESULT_ACCEPTED
            await h.sleep(6.0)
            st = await h.wait("SYS_STATUS", timeout=5)
            task.cancel()
            hover = BatteryConfig(capacity_s=300.0).hover_current * 100
            assert st.current_battery > 1.8 * hover, (st.current_battery, hover)

    asyncio.run(scenario())


def test_battery_fault_sets_the_charge_after_offboard_starts() -> None:
    """``battery_after_target`` (the mission's ``sitl.faults.battery``): 3 s after the
    first setpoint the pack reads 15 %, not before."""

    async def scenario() -> None:
        fault = {"t": 0.0, "vehicle": 0, "battery_after_target": [[3.0, 15.0]]}
        async with run_sitl("px4", battery={"capacity_s": 1000.0}, faults=[fault]) as h:
            await take_off(h)
            await h.sleep(5.0)
            assert (await h.wait("SYS_STATUS", timeout=5)).battery_remaining >= 97
            task = h.stream(velocity_ned(0.0, 0.0, 0.0), 10.0)
            t0 = h.t
            await h.sleep(2.0)
            assert (await h.wait("SYS_STATUS", timeout=5)).battery_remaining >= 97
            low = await h.wait("SYS_STATUS", lambda m: m.battery_remaining <= 15, timeout=5)
            task.cancel()
            assert low.battery_remaining >= 14
            assert 3.0 <= h.t - t0 <= 5.0

    asyncio.run(scenario())


def test_mission_battery_and_its_fault_reach_the_stand_in() -> None:
    """``sitl.battery`` and ``sitl.faults.battery`` become the stand-in's battery model
    and vehicle 3's (index 2) battery fault; a fault naming vehicle 9 of 4 is refused."""
    import yaml

    from swarmctl.mission.load import MissionError, parse_mission
    from swarmctl.standin import sitl_config
    from swarmctl_sitl.server import Sitl

    text = Path("configs/rect4.yaml").read_text()
    data = yaml.safe_load(text)
    data["sitl"]["battery"] = {"capacity_s": 600, "load": 0.1}
    data["sitl"]["faults"] = {"battery": {"vehicle": 3, "at": 20, "percent": 12}}
    cfg = sitl_config(parse_mission(data, "x.yaml"), 14550)
    assert cfg.battery == BatteryConfig(capacity_s=600.0, load=0.1)
    sitl = Sitl(cfg)  # builds the vehicles; opens nothing
    assert sitl.fleet.battery_model is not None
    assert [v.faults.battery_after_target for v in sitl.vehicles] == [[], [], [(20.0, 12.0)], []]
    plain = yaml.safe_load(text)
    assert sitl_config(parse_mission(plain, "x.yaml"), 14550).battery is None
    data["sitl"]["faults"]["battery"]["vehicle"] = 9
    with pytest.raises(MissionError, match=r"sitl\.faults\.battery\.vehicle"):
        parse_mission(data, "x.yaml")
