"""Spares (issue 24), flown end to end on the bundled stand-in (in-process, real UDP,
simulated time): a vehicle whose battery runs low leaves and lands, and the spare that
stood ready on the ground takes its slot."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_fly_heal import assert_done_safely, fly, rect4, ticks

pytestmark = pytest.mark.integration


def with_spare(**failsafe) -> dict:
    """rect4 (four slots) and vehicle 5 as its spare, standing beside the route."""
    data = rect4(**failsafe)
    data["vehicles"]["sysids"] = [1, 2, 3, 4]
    data["vehicles"]["spares"] = [5]
    data["sitl"]["spare_positions"] = [[40.0, -12.0]]
    # Vehicles that differ where it matters: the spare powers on last, homes not flat.
    data["sitl"]["power_on"] = [0.0, 0.4, 0.8, 0.2, 1.5]
    data["sitl"]["home_altitudes"] = [0.0, 0.3, -0.2, 0.1, 0.4]
    return data


def test_a_low_battery_lands_and_the_spare_takes_its_slot(tmp_path: Path) -> None:
    """Five stand-in vehicles, one spare; vehicle 3's battery set low 20 s into the
    route: vehicle 3 leaves and lands, the spare takes off, takes its slot (event), is
    within 1 m of it, and the flight ends done with all five landed."""
    data = with_spare(min_battery_flight=25.0)
    data["sitl"]["faults"] = {"battery": {"vehicle": 3, "at": 20, "percent": 15}}
    result, flight, truth = fly(data, tmp_path)
    assert_done_safely(result)
    battery = [e for e in result.events if e.kind == "battery"]
    assert [e.data["step"] for e in battery] == ["leave", "land"] and battery[0].sysid == 3
    spare = [e for e in result.events if e.kind == "spare"]
    assert all(e.sysid == 5 for e in spare)
    assert spare[0].data["step"] == "launch" and spare[-1].data["step"] == "joined", spare
    assert spare[0].t >= battery[0].t
    joined = spare[-1]
    # From then on flown in the slot: within 1 m of it (the controller's error).
    near = [r["t"] for r in ticks(tmp_path) if r["t"] > joined.t and (r["errors"][4] or 9) <= 1.0]
    assert near, joined
    assert sorted(flight.supervisor.commanded) == [0, 1, 3, 4]
    # The truth of the stand-in: all five down and disarmed; the summary says so.
    assert not truth["armed"].any() and not truth["in_air"].any()
    ends = {e.sysid: e for e in result.vehicles}
    assert sorted(ends) == [1, 2, 3, 4, 5] and all(e.landed for e in ends.values())
    assert ends[5].spare == "flew" and ends[3].spare is None
    assert result.summary()["vehicles"][4]["spare"] == "flew"
