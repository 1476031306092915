"""Several MAVLink networks in one flight: the mission's ``vehicles.networks``, vehicles
named ``net:sysid``, and a flight over two in-process stand-ins that reuse system ids.
"""

from __future__ import annotations

import asyncio
import copy
import json
from typing import Any

import pytest

from swarmctl.fly.flight import Flight, Outcome
from swarmctl.mission.load import MissionError, load_mission, parse_mission
from swarmctl.standin import BundledStandIn

BASE: dict[str, Any] = {
    "name": "two-networks",
    "formation": {"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0, "spacing_y": 6.0},
    "method": "mapf-assigned",
    "limits": {"s_max": 4.0},
    "tolerance": 0.5,
    "plant": {"F": [0, 0], "G": [[1, 0], [0, 1]]},
    "leader": {"start": [0, 0], "waypoints": [[12, 0]], "speed": 2.0},
    "start": {"positions": [[-3, -3], [-3, 3], [3, -3], [3, 3]]},
    "vehicles": {
        "networks": [
            {"name": "a", "count": 2, "autopilot": "px4"},
            {"name": "b", "sysids": [1, 2], "autopilot": "px4"},
        ],
        "connect_timeout": 5.0,
        "ready_timeout": 20.0,
    },
    "flight": {"altitude": 5.0, "layer_step": 1.5, "hold_at_end": 1.0, "max_time": 120, "rate": 10},
    "failsafe": {"min_separation": 1.0, "hold_time": 1.0, "link_timeout": 5.0},
    "log": {"plots": False},
    "sitl": {"autopilot": "px4", "speedup": 8.0, "boot": "fast", "ready_after": 0.5},
}


def data(**vehicles: Any) -> dict:
    d = copy.deepcopy(BASE)
    if vehicles:
        d["vehicles"] = {**d["vehicles"], **vehicles}
    return d


def errors_of(d: dict) -> list[tuple[str, str]]:
    """The mission's problems as (field, message); [] when it parses."""
    try:
        parse_mission(d)
    except MissionError as exc:
        return exc.problems
    return []


# --- the schema ------------------------------------------------------------------------
def test_single_network_form_is_one_network_and_unchanged() -> None:
    d = data()
    d["vehicles"] = {"links": ["udpin:127.0.0.1:14550"], "sysids": [1, 2, 3, 4]}
    v = parse_mission(d).vehicles
    nets = v.network_list()
    assert len(nets) == 1 and not v.multi
    assert nets[0].links == ["udpin:127.0.0.1:14550"] and nets[0].sysids == [1, 2, 3, 4]
    assert errors_of(d) == []


def test_networks_fill_the_slots_and_are_named() -> None:
    d = data(networks=[{"count": 1}, {"name": "b", "count": 3}])
    v = parse_mission(d).vehicles
    assert [n.name for n in v.network_list()] == ["1", "b"] and v.multi
    assert errors_of(d) == []


def test_networks_must_add_up_to_the_slots() -> None:
    d = data(networks=[{"count": 2}, {"count": 3}])
    assert ("vehicles.networks", "2 + 3 = 5 vehicles for 4 slots") in errors_of(d)


def test_each_of_several_networks_says_how_many() -> None:
    d = data(networks=[{"count": 2}, {"links": ["udpin:127.0.0.1:14551"]}])
    errs = errors_of(d)
    assert errs and errs[0][0] == "vehicles.networks[1]" and "'sysids' or 'count'" in errs[0][1]


def test_a_sysid_twice_in_one_network_is_refused_but_reused_across_networks() -> None:
    errs = errors_of(data(networks=[{"sysids": [1, 1]}, {"sysids": [1, 2]}]))
    assert errs == [("vehicles.networks[0].sysids", "a system id is listed twice")]
    assert errors_of(data(networks=[{"sysids": [1, 2]}, {"sysids": [1, 2]}])) == []


def test_networks_and_top_level_links_together_are_refused(tmp_path) -> None:
    d = data(links=["udpin:127.0.0.1:14550"])
    path = tmp_path / "m.json"
    path.write_text(json.dumps(d))
    with pytest.raises(MissionError) as exc:
        load_mission(path)
    text = str(exc.value)
    assert str(path) in text and "vehicles" in text and "'networks' or 'links'" in text


def test_network_names_are_unique_and_plain() -> None:
    errs = errors_of(data(networks=[{"name": "a", "count": 2}, {"name": "a", "count": 2}]))
    assert errs == [("vehicles", "network name(s) a used twice")]
    errs = errors_of(data(networks=[{"name": "a:b", "count": 2}, {"count": 2}]))
    assert len(errs) == 1 and errs[0][0] == "vehicles.networks[0].name"


# --- a flight over two networks ---------------------------------------------------------
@pytest.mark.integration
def test_two_networks_reusing_sysids_fly_and_land(tmp_path) -> None:
    m = parse_mission(data())
    seen: dict = {}

    async def main():
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        task = asyncio.create_task(flight.run())
        while len(flight.sitls) < 2 or not flight.vehicles:
            await asyncio.sleep(0.01)
        seen["sitls"] = list(flight.sitls)
        result = await task
        return result, flight

    result, flight = asyncio.run(main())
    assert result.outcome is Outcome.DONE, result.error
    assert result.landed
    # Each network is its own stand-in with its own ids 1, 2: the vehicles are named
    # by network.
    assert [v.id for v in flight.vehicles] == ["a:1", "a:2", "b:1", "b:2"]
    assert [v.sysid for v in flight.vehicles] == [1, 2, 1, 2]
    a, b = seen["sitls"]
    assert [v.sysid for v in a.vehicles] == [1, 2] and [v.sysid for v in b.vehicles] == [1, 2]
    # Every stand-in vehicle flew and landed: each network's commands reached its own.
    for sitl in (a, b):
        assert all(v.counters["commands"] > 0 for v in sitl.vehicles)
        assert not sitl.fleet.armed.any() and not sitl.fleet.in_air.any()
    # The outputs name vehicles net:sysid: the summary, the log header and the events.
    summary = result.summary()
    assert sorted(e["sysid"] for e in summary["vehicles"]) == ["a:1", "a:2", "b:1", "b:2"]
    lines = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()]
    header = next(r for r in lines if r.get("type") == "header")
    assert header["sysids"] == ["a:1", "a:2", "b:1", "b:2"]
    assert header["networks"] == [
        {"name": "a", "vehicles": ["a:1", "a:2"]},
        {"name": "b", "vehicles": ["b:1", "b:2"]},
    ]
    airborne = {r["sysid"] for r in lines if r.get("type") == "event" and r["kind"] == "airborne"}
    assert airborne == {"a:1", "a:2", "b:1", "b:2"}
    assert [r.id for r in flight.status.vehicles] == ["a:1", "a:2", "b:1", "b:2"]
    # One tlog per network.
    assert (tmp_path / "flight-a.tlog").stat().st_size > 0
    assert (tmp_path / "flight-b.tlog").stat().st_size > 0
