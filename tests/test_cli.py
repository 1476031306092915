"""The command line, run as a user runs it: a real ``swarmctl`` process."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper-rect4.yaml"


def swarmctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "swarmctl", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def test_simulate_writes_csv_and_plots(tmp_path: Path) -> None:
    r = swarmctl("simulate", "--mission", str(PAPER), "--out", str(tmp_path), "--gif")
    assert r.returncode == 0, r.stderr
    assert "converged" in r.stdout and "NOT" not in r.stdout
    with (tmp_path / "run.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) > 100
    last = rows[-1]
    assert all(float(last[f"agent{i}_error"]) <= 0.059 for i in range(4))
    assert last["phase"] == "2" and rows[0]["phase"] == "1"
    for name in ("trajectories.png", "errors.png", "run.gif"):
        assert (tmp_path / name).stat().st_size > 1000


def test_simulate_reports_a_failed_run(tmp_path: Path) -> None:
    r = swarmctl(
        "simulate",
        "--mission",
        str(PAPER),
        "--method",
        "fpf",
        "--seed",
        "7",
        "--out",
        str(tmp_path),
        "--no-plots",
    )
    # Seed 7 puts two agents in one quadrant: FPF (model) ends with a shared slot.
    assert r.returncode == 1
    assert "NOT converged   shared slot" in r.stdout


def test_compare_writes_json_and_plot(tmp_path: Path) -> None:
    r = swarmctl(
        "compare",
        "--mission",
        str(PAPER),
        "--trials",
        "30",
        "--seed",
        "3",
        "--out",
        str(tmp_path),
        "--quiet",
    )
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "compare.json").read_text())
    assert report["trials"] == 30 and report["seed"] == 3
    methods = report["methods"]
    assert set(methods) == {"mapf", "fpf", "mapf-assigned"}
    for m in methods.values():
        assert m["successes"] + sum(m["failure_modes"].values()) == 30
        assert len(m["converge_times"]) == m["successes"]
    assert methods["mapf-assigned"]["success_rate"] > methods["fpf"]["success_rate"]
    assert "mapf-assigned" in r.stdout and "%" in r.stdout
    assert (tmp_path / "compare.png").stat().st_size > 1000


def test_validate_reports_bad_files_and_exits_2(tmp_path: Path) -> None:
    data = yaml.safe_load(PAPER.read_text())
    data["limits"]["s_max"] = -1
    data["formation"]["offsetz"] = 1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    r = swarmctl("validate", str(PAPER), str(bad))
    assert r.returncode == 2
    assert f"{PAPER}: ok" in r.stdout
    assert f"{bad}: limits.s_max: Input should be greater than 0" in r.stderr
    assert f"{bad}: formation.offsetz: unknown field" in r.stderr
    # simulate refuses the same file before doing anything.
    r = swarmctl("simulate", "--mission", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and "limits.s_max" in r.stderr
    assert not (tmp_path / "out").exists()
