"""``swarmctl sweep --flight`` (issue 14, item 3): fault studies on the in-process SITL.

Fast tests: the ``sitl.faults`` section, how it reaches the stand-in, a flight's row and
a cell's figures on synthetic flights, the options a flight sweep refuses. One
integration test: a 2-cell fault sweep of rect4 on a local Ray of 2 CPUs (127.0.0.1),
one short flight per cell at speedup 10, and its resumption.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import pytest

from swarmctl.mission.faults import SitlFaultsSpec
from swarmctl.mission.load import MissionError, load_mission, parse_mission
from swarmctl.standin import fault_schedule, sitl_config
from swarmctl.sweep import cli as sweep_cli
from swarmctl.sweep import run as sweep_run
from swarmctl.sweep.flights import FlightFacts, aggregate, flight_mission, flight_row, flight_seed
from swarmctl.sweep.grid import mission_data
from swarmctl_sitl.faults import Faults
from swarmctl_sitl.server import Sitl

RECT4 = Path(__file__).resolve().parents[1] / "configs" / "rect4.yaml"


def rect4_with(**faults) -> dict:
    data = mission_data(load_mission(RECT4))
    data["sitl"]["faults"] = faults
    return data


def sweep(*argv: str) -> int:
    p = argparse.ArgumentParser(prog="swarmctl")
    sweep_cli.add_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["sweep", *argv])
    return args.func(args)


# --- the section ----------------------------------------------------------------------


def test_faults_default_to_a_healthy_stand_in() -> None:
    f = load_mission(RECT4).sitl.faults
    assert f == SitlFaultsSpec()
    assert not f.any and fault_schedule(f, 0, 4) == []


def test_faults_parse_with_units_of_the_stand_in() -> None:
    spec = rect4_with(
        loss=0.2,
        latency=0.3,
        jitter="50%",
        gps_noise=2,
        wind=[1, -2],
        cut=dict(vehicle=2, at=20, **{"for": 5}),
    )
    f = parse_mission(spec, "x.yaml").sitl.faults
    assert (f.loss, f.latency, f.jitter, f.gps_noise, f.wind) == (0.2, 0.3, 0.15, 2.0, [1.0, -2.0])
    assert (f.cut.vehicle, f.cut.at, f.cut.duration) == (2, 20.0, 5.0)
    # The validated mapping keeps YAML's spelling ("for") and the jitter in seconds.
    assert mission_data(parse_mission(spec, "x.yaml"))["sitl"]["faults"]["cut"]["for"] == 5.0


@pytest.mark.parametrize(
    ("faults", "says"),
    [
        ({"loss": 1.0}, "sitl.faults.loss"),
        ({"loss": 20}, "sitl.faults.loss"),  # percent, not a fraction
        ({"latency": 100}, "sitl.faults.latency"),  # milliseconds, not seconds
        ({"latency": 0.1, "jitter": "50"}, "a share of the latency like '50%'"),
        ({"latency": 0.1, "jitter": "150%"}, "between 0 % and 100 %"),
        ({"gps_noise": -1}, "sitl.faults.gps_noise"),
        ({"wind": [40, 0]}, "above 30 m/s"),
        ({"cut": {"vehicle": 5, "at": 1, "for": 1}}, "vehicle 5 of 4"),
        ({"cut": {"vehicle": 2, "at": 1}}, "sitl.faults.cut.for"),
        ({"cut": {"vehicle": 2, "at": 1, "for": 0}}, "sitl.faults.cut.for"),
        ({"drop": 0.1}, "sitl.faults.drop"),
        ({"burst": 1.0}, "set loss too"),
        ({"loss": 0.1, "burst": -1}, "sitl.faults.burst"),
    ],
)
def test_bad_faults_are_refused_naming_the_field(faults: dict, says: str) -> None:
    with pytest.raises(MissionError) as info:
        parse_mission(rect4_with(**faults), "x.yaml")
    assert says in str(info.value)


def test_faults_reach_every_vehicle_and_the_cut_its_one() -> None:
    m = parse_mission(
        rect4_with(
            loss=0.1,
            burst=0.5,
            latency=0.1,
            jitter=0.05,
            gps_noise=0.5,
            wind=[1, 2],
            cut={"vehicle": 3, "at": 10, "for": 4},
        ),
        "x.yaml",
    )
    cfg = sitl_config(m, 14550)
    assert cfg.dynamics.wind.tolist() == [1.0, 2.0]
    sitl = Sitl(cfg)  # builds the vehicles; opens nothing
    for k, v in enumerate(sitl.vehicles):
        f = v.faults
        assert (f.loss, f.burst, f.latency, f.jitter, f.gps_noise) == (0.1, 0.5, 0.1, 0.05, 0.5)
        assert f.cuts == [] and f.cuts_after_target == ([(10.0, 14.0)] if k == 2 else [])
    # Several networks: the cut goes to the stand-in holding that vehicle, indexed in it.
    assert fault_schedule(m.sitl.faults, first=2, count=2)[-1]["vehicle"] == 0
    assert all("cuts_after_target" not in e for e in fault_schedule(m.sitl.faults, 0, 2))


def test_a_cut_after_the_target_starts_at_the_first_setpoint() -> None:
    f = Faults()
    f.cuts_after_target = [(10.0, 14.0)]
    assert not f.link_down(30.0)  # no setpoint yet: no cut
    f.on_target(20.5)
    f.on_target(21.0)  # later setpoints do not move it
    assert f.cuts == [(30.5, 34.5)] and f.cuts_after_target == []
    assert [f.link_down(t) for t in (30.4, 30.5, 34.4, 34.5)] == [False, True, True, False]
    f.clear()
    assert f.cuts == [] and f.cuts_after_target == []


def test_each_flight_has_its_seed_and_lean_logs() -> None:
    seeds = {flight_seed(123, k) for k in range(50)}
    assert len(seeds) == 50 and all(0 <= s < 2**31 for s in seeds)
    assert flight_seed(123, 0) == flight_seed(123, 0) != flight_seed(124, 0)
    m = flight_mission(rect4_with(loss=0.1), 77, 10.0)
    assert m["sitl"]["seed"] == 77 and m["sitl"]["speedup"] == 10.0
    assert m["log"] == {"tlog": False, "plots": False}
    assert parse_mission(m, "x.yaml").sitl.faults.loss == 0.1


# --- a flight's row, a cell's figures -------------------------------------------------


def ev(kind: str, message: str = "", sysid=None) -> dict:
    return {"kind": kind, "message": message, "sysid": sysid, "t": 1.0}


def down(sysid: int) -> dict:
    return {"sysid": sysid, "state": "landed", "landed": True, "where": "on the ground"}


def facts(**over) -> FlightFacts:
    base = dict(
        outcome="done",
        formed=True,
        landed=True,
        events=[ev("formed"), ev("stale", "stale position", 2), ev("vehicle-lost", "no HB", 2)],
        vehicles=[down(k) for k in (1, 2, 3, 4)],
        min_separation=6.2,
        separation_limit=2.0,
        cut=(2, 35.0),
        lost_at={2: 37.6},
        control_at=15.0,
        wall_s=10.0,
    )
    base.update(over)
    return FlightFacts(**base)


def test_a_successful_flight_row() -> None:
    r = flight_row(facts())
    assert r["success"] and r["reason"] is None and r["failed_safe"] is None
    assert r["failsafes"] == ["stale", "vehicle-lost"]
    assert r["detection_s"] == pytest.approx(2.6)
    assert (r["min_separation"], r["separation_breach"], r["not_down"]) == (6.2, False, [])


def test_a_failure_held_in_the_air_failed_safe_with_its_reason() -> None:
    held = {"sysid": 3, "state": "holding", "landed": False, "where": "in the air"}
    r = flight_row(
        facts(
            outcome="failsafe-hold",
            landed=False,
            events=[ev("stale", "stale position from 3: holding", 3), ev("held", "held", 3)],
            vehicles=[down(1), down(2), held, down(4)],
            lost_at={},
        )
    )
    assert not r["success"] and r["failed_safe"] is True
    assert r["reason"] == "failsafe-hold: stale: stale position from 3: holding"
    assert r["detection_s"] is None  # the cut vehicle was never declared lost


def test_a_breach_or_a_vehicle_left_flying_is_an_unsafe_failure() -> None:
    flying = {"sysid": 4, "state": "lost", "landed": False, "where": "in the air"}
    r = flight_row(facts(outcome="abort", landed=False, vehicles=[down(1), flying]))
    assert r["failed_safe"] is False and r["not_down"] == [4]
    r = flight_row(facts(outcome="failsafe-hold", min_separation=1.5))
    assert r["separation_breach"] and r["failed_safe"] is False
    r = flight_row(facts(outcome="failsafe-hold", events=[ev("separation", "1.9 m")]))
    assert r["separation_breach"] and r["reason"] == "failsafe-hold: separation: 1.9 m"
    r = flight_row(
        facts(outcome="error", formed=False, events=[ev("error", "Timeout")], cut=(2, None))
    )
    assert r["reason"] == "error, formation not reached: error: Timeout" and r["failed_safe"]
    assert r["detection_s"] is None


def test_a_cells_figures() -> None:
    rows = [
        flight_row(facts(lost_at={2: 37.0})),
        flight_row(facts(lost_at={2: 38.0}, min_separation=5.0)),
        flight_row(facts(outcome="failsafe-hold", landed=False, events=[ev("stale", "x")])),
        flight_row(facts(outcome="failsafe-hold", events=[ev("stale", "y")], min_separation=1.0)),
    ]
    a = aggregate(rows)
    assert (a["flights"], a["successes"], a["success_rate"]) == (4, 2, 0.5)
    assert a["failure_reasons"] == {"failsafe-hold: stale": 2}
    assert (a["failed_safe"], a["failed_unsafe"], a["separation_breaches"]) == (1, 1, 1)
    assert a["min_separation_min"] == 1.0
    assert (a["detection_p50"], a["detection_max"], a["detected"]) == (2.6, 3.0, 4)
    assert aggregate([])["success_rate"] is None


# --- the command line -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--flight", "--methods", "mapf"], "--methods do not apply to --flight"),
        (["--flight", "--trials", "5"], "--trials do not apply to --flight"),
        (["--flights", "2"], "--flights apply to --flight only"),
        (["--speedup", "5"], "--speedup apply to --flight only"),
    ],
)
def test_options_of_the_other_sweep_are_refused(extra, says, tmp_path: Path, capsys) -> None:
    argv = ["--mission", str(RECT4), "--param", "sitl.faults.loss=0", "--out", str(tmp_path)]
    assert sweep(*argv, *extra, "--quiet") == sweep_cli.EXIT_BAD_INPUT
    assert says in capsys.readouterr().err


def test_a_misspelt_fault_path_is_refused_before_anything_flies(tmp_path: Path, capsys) -> None:
    argv = ["--mission", str(RECT4), "--param", "sitl.faults.los=0,0.1", "--flight"]
    assert sweep(*argv, "--out", str(tmp_path), "--quiet") == sweep_cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "sitl.faults has no field 'los'" in err and "loss" in err


# --- on Ray: flights ------------------------------------------------------------------

#: rect4 with a short route (20 m north) and vehicle 2 cut 3 s into formation control
#: for 5 s: a flight is about 50 s of vehicle time, 5 s of wall at speedup 10.
SHORT = {"waypoints": [[20, 0]]}
CUT = {"vehicle": 2, "at": 3.0, "for": 5.0}


@pytest.mark.integration
@pytest.mark.xdist_group("ray")
def test_a_two_cell_fault_sweep_of_rect4_runs_and_resumes(
    local_ray, tmp_path: Path, monkeypatch, capsys
) -> None:
    import yaml

    data = mission_data(load_mission(RECT4))
    data["leader"].update(SHORT)
    # The goal: every flight succeeds at 20 % loss with 100 ± 50 ms.
    data["sitl"]["faults"] = {"cut": CUT, "loss": 0.2, "jitter": "50%"}
    mission = tmp_path / "rect4-short.yaml"
    mission.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "faults"
    argv = [
        "--flight",
        "--mission",
        str(mission),
        "--param",
        "sitl.faults.latency=0,0.1",
        "--flights",
        "1",
        "--speedup",
        "10",
        "--seed",
        "3",
        "--out",
        str(out),
        "--quiet",
    ]
    assert sweep(*argv) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert report["kind"] == "flight" and report["submitted"] == 2
    rows = report["rows"]
    assert [r["sitl.faults.latency"] for r in rows] == [0.0, 0.1]
    timeout = load_mission(RECT4).failsafe.link_timeout
    for r in rows:
        assert r["flights"] == 1 and r["success_rate"] == 1.0, r
        assert r["failed_unsafe"] == 0 and r["min_separation_min"] > 2.0
        # Lost within the link timeout of its last message (HEARTBEATs at 1 Hz).
        assert timeout - 1.5 <= r["detection_max"] <= timeout + 1.0
    with open(out / "flights.csv", newline="") as f:
        flights = list(csv.DictReader(f))
    assert len(flights) == 2 and {f["success"] for f in flights} == {"true"}
    for r in rows:
        assert (out / "cells" / r["cell_id"] / "flight-0" / "flight.jsonl").exists()
        cell = json.loads((out / "cells" / f"{r['cell_id']}.json").read_text())
        (only,) = cell["methods"]["flight"]["rows"]
        assert "vehicle-lost" in only["failsafes"] and only["seed"] == flight_seed(r["seed"], 0)

    # Again: every cell is in, nothing flies.
    monkeypatch.setattr(sweep_run, "connect", lambda *a: pytest.fail("Ray was used"))
    capsys.readouterr()
    assert sweep(*argv) == 0
    assert "0 to run, 2 already in" in capsys.readouterr().out
    assert json.loads((out / "sweep.json").read_text())["rows"] == rows
