"""A swarm that heals (issue 24), flown end to end on the bundled stand-in (in-process,
real UDP, simulated time): a vehicle lost to its link rejoins its slot once heard again.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from swarmctl.fly.flight import Flight, FlightResult, Outcome
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn

pytestmark = pytest.mark.integration

RECT4 = Path(__file__).resolve().parent.parent / "configs" / "rect4.yaml"


def rect4(**failsafe: Any) -> dict:
    data = yaml.safe_load(RECT4.read_text())
    data["failsafe"].update(failsafe)
    data["log"] = {"plots": False}
    return data


def fly(data: dict, tmp_path: Path) -> tuple[FlightResult, Flight, dict]:
    """Fly the mission; returns the result, the flight and the stand-in's last truth."""
    m = parse_mission(data)

    async def main() -> tuple[FlightResult, Flight, dict]:
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        result = await flight.run()
        f = flight.sitl.fleet
        return result, flight, {"armed": f.armed.copy(), "in_air": f.in_air.copy()}

    return asyncio.run(main())


def ticks(tmp_path: Path) -> list[dict]:
    lines = (tmp_path / "flight.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["type"] == "tick"]


def assert_done_safely(result: FlightResult) -> None:
    """The flight ended done, every vehicle landed, no separation or stream-gap failsafe."""
    kinds = [e.kind for e in result.events]
    assert result.outcome == Outcome.DONE and result.landed, kinds
    assert "separation" not in kinds and "stream-gap" not in kinds


def test_rect4_vehicle_cut_for_8_s_rejoins_its_slot_and_the_flight_ends_done(tmp_path) -> None:
    """rect4, vehicle 2's link cut for 8 s from 20 s after control starts, ``on_link_loss:
    rejoin``: lost, heard again, reclaimed, back within 1 m of its slot within 15 s of
    being heard; the flight ends done with all four landed and no separation failsafe."""
    data = rect4(on_link_loss="rejoin")
    data["sitl"]["faults"] = {"cut": {"vehicle": 2, "at": 20, "for": 8}}
    result, flight, truth = fly(data, tmp_path)
    assert_done_safely(result)
    lost = [e for e in result.events if e.kind == "vehicle-lost"]
    assert [e.sysid for e in lost] == [2]
    heard = next(e for e in result.events if e.kind == "vehicle-back" and e.sysid == 2)
    steps = [e.data["step"] for e in result.events if e.kind == "rejoin"]
    assert steps[0] == "reclaim" and steps[-1] == "joined", steps
    assert result.summary()["rejoins"] == {"2": 1}
    # Back within 1 m of its slot (the controller's error) within 15 s of being heard.
    near = [r["t"] for r in ticks(tmp_path) if r["t"] > heard.t and (r["errors"][1] or 9) <= 1.0]
    assert near and near[0] - heard.t <= 15.0, (heard.t, near[:1])
    # Flown in formation again from then on: every vehicle commanded at the end of the route.
    assert sorted(flight.supervisor.commanded) == [0, 1, 2, 3]
    assert not truth["armed"].any() and not truth["in_air"].any()
    assert all(e.landed for e in result.vehicles) and len(result.vehicles) == 4
    assert np.isfinite(heard.t)
