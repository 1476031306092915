"""Flying within a radio's budget (issue 25): ``configs/rect4.yaml`` through the
stand-in's SiK radio (``sitl.radio``, docs/sitl.md "A SiK radio"), on simulated time,
real UDP on 127.0.0.1. What the link carried is read from the radio itself (its byte
counters: the truth), not from the bridge's own accounting."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.cli import main as swarmctl_main
from swarmctl.fly.errors import LinkBudgetTooSmall
from swarmctl.fly.flight import Flight, FlightResult, Outcome
from swarmctl.link.budget import POSITION_ID, sik_budget
from swarmctl.link.dialects import Px4
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn
from swarmctl_sitl.radio import Direction

pytestmark = pytest.mark.integration

RECT4 = Path(__file__).parent.parent / "configs" / "rect4.yaml"
#: What would end or degrade a flight because the link failed it.
FAILSAFES = {"stream-gap", "vehicle-lost", "stale", "takeover", "error"}


def rect4(radio: dict[str, Any], **vehicles: Any) -> dict[str, Any]:
    data = yaml.safe_load(RECT4.read_text())
    data["sitl"]["radio"] = radio
    data["vehicles"].update(vehicles)
    data.setdefault("log", {})["plots"] = False
    return data


class RadioUse:
    """The radio's bytes each way from the start of formation control to its end."""

    def __init__(self) -> None:
        self.start: tuple[float, dict] | None = None
        self.end: tuple[float, dict] | None = None

    async def watch(self, flight: Flight) -> None:
        while flight.status.phase not in ("gather", "form", "trajectory"):
            await asyncio.sleep(0.01)
        self.start = (flight.mission_time(), self._bytes(flight))
        while flight.status.phase in ("gather", "form", "trajectory", "hold"):
            self.end = (flight.mission_time(), self._bytes(flight))
            await asyncio.sleep(0.01)

    @staticmethod
    def _bytes(flight: Flight) -> dict:
        radio = flight.sitl.radios[0]
        return {
            d: (radio.ends[d].counters.bytes, radio.ends[d].counters.dropped) for d in Direction
        }

    def bps(self, d: Direction) -> float:
        (t0, b0), (t1, b1) = self.start, self.end
        return 8 * (b1[d][0] - b0[d][0]) / (t1 - t0)

    def dropped(self, d: Direction) -> int:
        return self.end[1][d][1] - self.start[1][d][1]


def fly(data: dict, out: Path, during=None) -> tuple[FlightResult, Flight]:
    m = parse_mission(data)

    async def main() -> tuple[FlightResult, Flight]:
        flight = Flight(m, out_dir=out, standin=BundledStandIn.of(m))
        extra = asyncio.create_task(during(flight)) if during else None
        try:
            return await flight.run(), flight
        finally:
            if extra is not None:
                extra.cancel()

    return asyncio.run(main())


def kinds(result: FlightResult) -> list[str]:
    return [e.kind for e in result.events]


def all_down(flight: Flight) -> bool:
    fleet = flight.sitl.fleet
    return not fleet.armed.any() and not fleet.in_air.any()


def test_rect4_flies_through_a_shared_64_kbps_sik_with_ecc_within_its_budget(tmp_path) -> None:
    radio = {"air_kbps": 64, "ecc": True, "shared": True}
    use = RadioUse()
    result, flight = fly(rect4(radio), tmp_path, use.watch)
    assert result.outcome == Outcome.DONE and result.landed, kinds(result)
    assert all_down(flight)  # the stand-in's truth: all four on the ground, disarmed
    assert not FAILSAFES & set(kinds(result)), [e.message for e in result.events]

    # The rates chosen are in the flight log: 20 Hz did not fit, the floors did.
    lines = [json.loads(line) for line in (tmp_path / "flight.jsonl").open()]
    link = lines[0]["link"]
    (conn,) = link["connections"]
    assert conn["budget_from"] == "sitl.radio" and conn["budget_kbps"] == [14.4, 14.4]
    assert 4 <= link["setpoint_hz"] < 20 and conn["setpoint_hz"] == link["setpoint_hz"]
    assert 2 <= conn["streams"][str(POSITION_ID)] < 20
    ticks = [x["t"] for x in lines if x.get("type") == "tick" and x["phase"] == "trajectory"]
    assert len(ticks) > 20
    mean_period = (ticks[-1] - ticks[0]) / (len(ticks) - 1)
    assert mean_period == pytest.approx(1 / link["setpoint_hz"], rel=0.05)

    # The tracking law was told the rate: half of the longer hold is delay it predicts.
    hold = 0.5 / link["setpoint_hz"] - 0.5 / 20
    gains = flight.plan.setup.control.tracking
    assert gains.lookahead == pytest.approx(Px4.velocity_loop.delay + hold)

    # What the radio carried while formation control ran: within 80 % of the budget
    # each way, and nothing dropped by its buffers.
    budget = sik_budget(64, ecc=True)
    assert use.bps(Direction.UP) <= 0.8 * budget.up_bps
    assert use.bps(Direction.DOWN) <= 0.8 * budget.down_bps
    assert use.bps(Direction.UP) > 0.3 * budget.up_bps  # it did carry the setpoints
    assert use.dropped(Direction.UP) == 0 and use.dropped(Direction.DOWN) == 0


def test_a_budget_below_the_floors_is_refused_before_any_command(tmp_path) -> None:
    # Four vehicles at 4 Hz setpoints need 8.5 kbit/s up, 12.1 kbit/s of budget at 70 %.
    data = rect4({"air_kbps": 64, "ecc": True}, link_budget=8)
    commands: list[int] = []

    async def count(flight: Flight) -> None:
        while True:
            if flight.sitl is not None:
                commands[:] = [sum(v.counters["commands"] for v in flight.sitl.vehicles)]
            await asyncio.sleep(0.01)

    with pytest.raises(LinkBudgetTooSmall) as err:
        fly(data, tmp_path, count)
    text = str(err.value)
    assert "vehicles.link_budget" in text and "budget of 8 kbit/s up" in text
    assert "at least 12.1 kbit/s up" in text and "nothing was commanded" in text
    assert commands == [0]


def test_swarmctl_fly_exits_2_naming_the_budget_and_the_need(tmp_path, capsys) -> None:
    path = tmp_path / "rect4-slow.yaml"
    path.write_text(yaml.safe_dump(rect4({"air_kbps": 64, "ecc": True}, link_budget=[8, 20])))
    code = swarmctl_main(
        ["fly", "--mission", str(path), "--simulated-time", "--json", "--out", str(tmp_path)]
    )
    err = capsys.readouterr().err
    assert code == 2, err
    assert "8 kbit/s up and 20 kbit/s down" in err and "at least 12.1 kbit/s up" in err


def test_a_burst_that_fills_the_radio_s_buffer_backs_off_and_recovers(tmp_path) -> None:
    """A ground station's parameter reads (400 requests up in ten bursts, their answers
    down) fill the ground radio's buffer: its RADIO_STATUS txbuf falls, the bridge
    lowers its rates, and raises them again once the buffer has drained."""
    radio = {"air_kbps": 64, "ecc": False, "shared": True}
    seen: dict[str, Any] = {}

    async def burst(flight: Flight) -> None:
        while flight.status.phase != "trajectory":
            await asyncio.sleep(0.01)
        conn = flight.links.connections[0]
        seen["txbuf_low"] = 100
        for _batch in range(10):  # a ground station reading parameters 40 at a time
            for k in range(40):
                conn.send(M.MAVLink_param_request_read_message(1 + k % 4, 1, b"SYSID_MYGCS", -1))
            for _ in range(20):
                await asyncio.sleep(flight.clock.wall_seconds(0.01))
                free = flight.sitl.radios[0].ends[Direction.UP].free_percent()
                seen["txbuf_low"] = min(seen["txbuf_low"], free)

    # At the wall's pace (speedup 1), as a radio flies: the radio reports once per
    # ground-station HEARTBEAT, 1 Hz of the bridge's clock (4 s of the vehicles' at 4x).
    data = rect4(radio)
    data["sitl"]["speedup"] = 1
    result, flight = fly(data, tmp_path, burst)
    assert result.outcome == Outcome.DONE and result.landed, kinds(result)
    assert all_down(flight)
    assert not FAILSAFES & set(kinds(result)), [e.message for e in result.events]
    assert seen["txbuf_low"] < 50  # the burst did fill the buffer

    planned = flight.link.watches["1"].planned
    changes = [e for e in result.events if e.kind == "link-rate"]
    assert changes, "no link-rate event"
    first, last = changes[0], changes[-1]
    assert "txbuf" in first.data["reason"]
    assert first.data["setpoint_hz"] < planned.setpoint_hz
    assert first.data["position_hz"] < planned.position_hz
    # Recovered: back to the planned rates, and never below the floors on the way.
    assert (last.data["setpoint_hz"], last.data["position_hz"]) == (
        planned.setpoint_hz,
        planned.position_hz,
    )
    assert all(e.data["setpoint_hz"] >= 4 and e.data["position_hz"] >= 2 for e in changes)
    assert flight.setpoint_rate == planned.setpoint_hz
    # The live view's link row (MQTT and the dashboard show the same dict).
    row = flight.status.interfaces["link"]
    assert row["setpoint_hz"] == planned.setpoint_hz and row["budget_kbps"] == "28.8/28.8"
    # The log has every change.
    logged = [json.loads(x) for x in (tmp_path / "flight.jsonl").open()]
    assert sum(x.get("kind") == "link-rate" for x in logged) == len(changes)
