"""``swarmctl sweep`` (issue 14, items 1-2): the grid, its seeds, Ray tasks, resuming.

The Ray test uses the suite's one local Ray of 2 CPUs on 127.0.0.1 (``local_ray`` in
``tests/conftest.py``); the sweep uses it as it is (``swarmctl.sweep.run.connect`` joins
a Ray already started in the process).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import pytest

from swarmctl import cli as swarmctl_cli
from swarmctl.mission.load import MissionError, load_mission
from swarmctl.sweep import cli as sweep_cli
from swarmctl.sweep import grid
from swarmctl.sweep import run as sweep_run

pytestmark = pytest.mark.integration

ray = pytest.importorskip("ray")

TRIALS = 20
SEED = 11
METHODS = ["mapf", "mapf-assigned"]

# The paper's four agents, made quicker: the swept S_max is 2-3x the paper's.
MISSION = """\
name: sweep4
units: paper
formation:
  offsets: [[-2, -2], [-2, 2], [2, -2], [2, 2]]
method: mapf
limits: {{s_max: {s_max}}}
switch: {{sigma0: {sigma0}}}
tolerance: 0.059
plant: {{F: [2, 4], G: [[2, 0], [0, 2]]}}
leader: {{start: [0, 0]}}
start:
  box: {{lower: [-10, -10], upper: [10, 10]}}
  min_separation: 1.0
sim: {{dt: 0.05, horizon: 400, seed: 7}}
"""
S_MAX = (0.2, 0.3)
SIGMA0 = (0.01, 0.05)
PARAMS = ["limits.s_max=0.2,0.3", "switch.sigma0=0.01,0.05"]


@pytest.fixture
def mission_file(tmp_path: Path) -> Path:
    path = tmp_path / "sweep4.yaml"
    path.write_text(MISSION.format(s_max=0.1, sigma0=0.01))
    return path


def sweep(*argv: str) -> int:
    p = argparse.ArgumentParser(prog="swarmctl")
    sweep_cli.add_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["sweep", *argv])
    return args.func(args)


def sweep_args(mission: Path, out: Path, methods=METHODS) -> list[str]:
    argv = ["--mission", str(mission), "--trials", str(TRIALS), "--seed", str(SEED)]
    for p in PARAMS:
        argv += ["--param", p]
    return [*argv, "--methods", *methods, "--out", str(out), "--no-plots", "--quiet"]


def without_wall(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "wall_time_s"}


def cell_files(out: Path) -> dict[str, tuple[int, bytes]]:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "cells").iterdir()}


# --- the grid (no Ray) ------------------------------------------------------------------


def test_params_parse_as_yaml_scalars_and_lists() -> None:
    p = grid.parse_param("leader.start=[0, 0],[1, 2]")
    assert p == grid.Param("leader.start", ([0, 0], [1, 2]))
    assert grid.parse_param("a.b=1,0.5,true,mapf").values == (1, 0.5, True, "mapf")
    with pytest.raises(ValueError, match="PATH=V1"):
        grid.parse_param("limits.s_max")


def test_cell_ids_and_seeds_depend_on_the_cell_only(mission_file: Path) -> None:
    m = load_mission(mission_file)
    a = grid.build_grid(m, [grid.parse_param(p) for p in PARAMS], SEED, mission_file)
    # Reordered options, more values, 1 written for 1.0: the common cells are the same.
    b = grid.build_grid(
        m,
        [grid.parse_param("switch.sigma0=0.05,0.01,0.1"), grid.parse_param("limits.s_max=0.3,0.2")],
        SEED,
        mission_file,
    )
    by_values = {c.values: (c.id, c.seed) for c in b}
    assert len(b) == 6
    for c in a:
        assert by_values[c.values] == (c.id, c.seed)
    assert len({c.seed for c in a}) == len(a)
    # Another sweep seed gives other cell seeds.
    other = grid.build_grid(m, [grid.parse_param(p) for p in PARAMS], SEED + 1, mission_file)
    assert {c.seed for c in other}.isdisjoint({c.seed for c in a})


def test_a_bad_param_path_is_refused_naming_it_and_the_fields(
    mission_file: Path, tmp_path: Path, capsys
) -> None:
    argv = ["--mission", str(mission_file), "--param", "limits.s_mx=0.1,0.2"]
    argv += ["--param", "nonsense.x=1", "--out", str(tmp_path / "out"), "--quiet"]
    assert sweep(*argv) == sweep_cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{mission_file}: limits.s_mx: limits has no field 's_mx'; its fields: " in err
    assert "leader_speed_cap, s_max" in err
    assert f"{mission_file}: nonsense.x: the mission has no field 'nonsense'" in err
    assert "formation, gains" in err  # the mission's own fields are listed
    assert not (tmp_path / "out").exists()  # refused before anything ran
    # A path into a value, an index past a list, a bad value: all named.
    m = load_mission(mission_file)
    assert "limits.s_max is a value, not a section" in grid.check_path(m, "limits.s_max.x")[0][1]
    assert "obstacles has 0 items" in grid.check_path(m, "obstacles[0].radius")[0][1]
    with pytest.raises(MissionError) as exc:
        grid.build_grid(m, [grid.parse_param("limits.s_max=0.2,-1")], SEED, mission_file)
    assert exc.value.problems == [
        (
            "limits.s_max",
            "Input should be greater than 0 (got -1) (in the sweep cell limits.s_max=-1)",
        )
    ]


def test_without_ray_the_command_says_how_to_install_it(
    mission_file: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    def missing():
        raise sweep_run.RayMissing(sweep_run.INSTALL_HINT)

    monkeypatch.setattr(sweep_run, "import_ray", missing)
    argv = ["--mission", str(mission_file), "--param", "limits.s_max=0.2", "--trials", "2"]
    assert sweep(*argv, "--out", str(tmp_path / "out"), "--quiet") == sweep_cli.EXIT_BAD_INPUT
    assert "pip install -e '.[cluster]'" in capsys.readouterr().err


# --- on Ray -----------------------------------------------------------------------------


@pytest.mark.xdist_group("ray")
def test_the_local_ray_s_workers_run_at_the_driver_s_priority(local_ray) -> None:
    """Ray's default worker niceness (15) let any busy process on the machine starve a
    sweep (a 6 s flight sweep took 347 s beside two); ``init_local`` starts them at 0."""
    import os

    @local_ray.remote
    def niceness() -> int:
        return os.nice(0)

    assert local_ray.get(niceness.remote()) == os.nice(0) == 0


@pytest.mark.xdist_group("ray")
def test_sweep_is_compare_per_cell_and_resumes_without_recomputing(
    local_ray, mission_file: Path, tmp_path: Path, monkeypatch
) -> None:
    out = tmp_path / "sweep"
    # 1. One method over the 2 × 2 grid: four tasks.
    assert sweep(*sweep_args(mission_file, out, methods=["mapf"])) == 0
    first = cell_files(out)
    assert len(first) == 8  # a result and a mission file per cell
    assert json.loads((out / "sweep.json").read_text())["submitted"] == 4

    # 2. The second method: four tasks again, for that method only; the stored mapf
    # results are kept (a cell's methods share its starts, so they do not depend on
    # which ran together).
    assert sweep(*sweep_args(mission_file, out)) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert report["submitted"] == 4
    rows = report["rows"]
    assert len(rows) == 4 * len(METHODS)

    # 3. The same sweep again: nothing to do, Ray is not even asked, no file touched.
    second = cell_files(out)
    monkeypatch.setattr(sweep_run, "connect", lambda *a: pytest.fail("Ray was used"))
    assert sweep(*sweep_args(mission_file, out)) == 0
    assert json.loads((out / "sweep.json").read_text())["submitted"] == 0
    assert cell_files(out) == second
    assert json.loads((out / "sweep.json").read_text())["rows"] == rows
    monkeypatch.undo()

    # The numbers are those of four `swarmctl compare` runs with the cells' seeds.
    with open(out / "sweep.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows)
    for s_max in S_MAX:
        for sigma0 in SIGMA0:
            values = (("limits.s_max", s_max), ("switch.sigma0", sigma0))
            seed = grid.cell_seed(SEED, values)
            mine = [r for r in rows if r["limits.s_max"] == s_max and r["switch.sigma0"] == sigma0]
            assert {r["seed"] for r in mine} == {seed}
            cell_mission = tmp_path / f"cell-{s_max}-{sigma0}.yaml"
            cell_mission.write_text(MISSION.format(s_max=s_max, sigma0=sigma0))
            dest = tmp_path / f"compare-{s_max}-{sigma0}"
            argv = ["compare", "--mission", str(cell_mission), "--trials", str(TRIALS)]
            argv += ["--seed", str(seed), "--methods", *METHODS, "--out", str(dest)]
            assert swarmctl_cli.main([*argv, "--no-plots", "--quiet"]) == 0
            expected = json.loads((dest / "compare.json").read_text())["methods"]
            stored = json.loads((out / "cells" / f"{grid.cell_id(values)}.json").read_text())
            for row in mine:
                want = expected[row["method"]]
                assert row["success_rate"] == want["success_rate"]
                assert row["successes"] == want["successes"]
                assert row["converge_time_p50"] == want["converge_time_median"]
                assert row["converge_time_p95"] == want["converge_time_p95"]
                assert row["switch_time_p50"] == want["switch_time_median"]
                assert row["min_separation_min"] == want["min_separation_min"]
                assert row["min_separation_p50"] == want["min_separation_median"]
                assert row["failure_modes"] == want["failure_modes"]
                got = stored["methods"][row["method"]]["converge_times"]
                assert got == want["converge_times"]

    # 4. A killed sweep (a cell file lost) recomputes that cell only; a different
    # trial count in the same folder is refused before anything runs.
    lost = grid.cell_id((("limits.s_max", 0.3), ("switch.sigma0", 0.05)))
    (out / "cells" / f"{lost}.json").unlink()
    before = cell_files(out)
    assert sweep(*sweep_args(mission_file, out)) == 0
    assert json.loads((out / "sweep.json").read_text())["submitted"] == 1
    after = cell_files(out)
    assert {k for k in after if after[k] != before.get(k)} == {f"{lost}.json"}
    again = json.loads((out / "sweep.json").read_text())["rows"]
    assert [without_wall(r) for r in again] == [without_wall(r) for r in rows]
    argv = sweep_args(mission_file, out)
    argv[argv.index("--trials") + 1] = str(TRIALS + 1)
    assert sweep(*argv) == sweep_cli.EXIT_BAD_INPUT
    assert cell_files(out) == after
