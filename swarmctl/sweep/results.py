"""A sweep's files: one result file per cell (what resuming reads), and the tables.

``DIR/cells/<cell id>.json`` holds one cell: its values, seed, trials, the sha256 of
its mission and the summary of each method (:func:`swarmctl.sim.study.summarise`);
``DIR/cells/<cell id>.yaml`` its mission, which ``swarmctl compare --seed <seed>``
reproduces. Files are written whole under a temporary name and renamed (atomic on
POSIX), so a killed sweep leaves only complete cells behind.

``DIR/sweep.csv`` and ``DIR/sweep.json`` hold one row per (cell, method); a flight
sweep (``--flight``) has one row per cell (:data:`FLIGHT_FIELDS`) and also
``DIR/flights.csv``, one row per flight (:func:`swarmctl.sweep.flights.flight_row`).
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from swarmctl.sweep.grid import Cell, mission_digest

FORMAT = 1

#: Row fields after the cell's values, from each method's summary (row name ← summary
#: name); the percentiles are over the successful trials (convergence) or all trials.
SUMMARY_FIELDS = (
    ("trials", "trials"),
    ("successes", "successes"),
    ("success_rate", "success_rate"),
    ("converge_time_p50", "converge_time_median"),
    ("converge_time_p95", "converge_time_p95"),
    ("switch_time_p50", "switch_time_median"),
    ("min_separation_min", "min_separation_min"),
    ("min_separation_p50", "min_separation_median"),
    ("failure_modes", "failure_modes"),
    ("wall_time_s", "wall_time_s"),
)


#: A flight cell's row fields after the cell's values (:func:`swarmctl.sweep.flights.aggregate`).
FLIGHT_FIELDS = (
    "flights",
    "successes",
    "success_rate",
    "failed_safe",
    "failed_unsafe",
    "separation_breaches",
    "min_separation_min",
    "detection_p50",
    "detection_max",
    "detected",
    "failure_reasons",
    "late_ticks",
    "wall_time_s",
)


class StaleCell(ValueError):
    """A cell file in the output folder belongs to another sweep (mission, trials, seed)."""


def cells_dir(out: Path) -> Path:
    return out / "cells"


def cell_path(out: Path, cell_id: str) -> Path:
    return cells_dir(out) / f"{cell_id}.json"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a reader (or a resumed sweep) sees the old
    file or the whole new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # one writer per process
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class Stamp:
    """What a cell's results depend on besides its values: checked on resume."""

    kind: str
    trials: int
    seed: int
    mission_sha256: str


def stamp_of(cell: Cell, trials: int, kind: str = "compare") -> Stamp:
    return Stamp(kind, trials, cell.seed, mission_digest(cell.mission))


def read_cell(out: Path, cell: Cell, stamp: Stamp) -> dict | None:
    """The stored results of ``cell``, None if it has none yet.

    Raises :class:`StaleCell` when the file was computed for another mission, trial
    count, seed or kind: its numbers would silently mix two studies."""
    path = cell_path(out, cell.id)
    if not path.exists():
        return None
    data = json.loads(path.read_text(encoding="utf-8"))
    have = Stamp(data["kind"], data["trials"], data["seed"], data["mission_sha256"])
    if have != stamp:
        diffs = [
            f"{name} {getattr(have, name)!r} (asked {getattr(stamp, name)!r})"
            for name in ("kind", "trials", "seed", "mission_sha256")
            if getattr(have, name) != getattr(stamp, name)
        ]
        raise StaleCell(
            f"{path}: holds another sweep's results for cell {cell.label}: "
            + ", ".join(diffs)
            + "; give another --out, or delete the folder to start again"
        )
    return data


def write_cell(out: Path, cell: Cell, stamp: Stamp, result: dict, old: dict | None) -> dict:
    """Store a cell's results (a :func:`~swarmctl.sweep.cells.run_cell` result, merged
    with the methods stored before), its mission alongside."""
    methods = result["methods"]
    merged = dict(old["methods"]) if old else {}
    merged.update(methods)
    key = ",".join(methods)  # the methods of the task: its times
    times = {}
    for name in ("task_wall_s", "task_cpu_s"):
        times[name] = dict(old.get(name, {})) if old else {}
        times[name][key] = round(result[name], 3)
    data = {
        "format": FORMAT,
        "cell_id": cell.id,
        "values": dict(cell.values),
        "kind": stamp.kind,
        "trials": stamp.trials,
        "seed": stamp.seed,
        "mission_sha256": stamp.mission_sha256,
        "methods": merged,
        **times,
    }
    yaml_path = cells_dir(out) / f"{cell.id}.yaml"
    if not yaml_path.exists():
        header = f"# sweep cell {cell.id}: {cell.label}; seed {cell.seed}\n"
        write_atomic(yaml_path, header + yaml.safe_dump(cell.mission, sort_keys=False))
    write_atomic(cell_path(out, cell.id), json.dumps(data, indent=1))
    return data


def rows(cells: Sequence[Cell], stored: dict[str, dict], methods: Sequence[str]) -> list[dict]:
    """One row per (cell, method), in grid order then method order."""
    out = []
    for cell in cells:
        data = stored.get(cell.id)
        if data is None:
            continue
        for m in methods:
            summary = data["methods"].get(m)
            if summary is None:
                continue
            row: dict[str, Any] = {"cell_id": cell.id, **dict(cell.values), "method": m}
            row["seed"] = data["seed"]
            row.update({name: summary.get(key) for name, key in SUMMARY_FIELDS})
            out.append(row)
    return out


def flight_rows(cells: Sequence[Cell], stored: dict[str, dict]) -> list[dict]:
    """One row per flight cell, in grid order: its values and its flights' figures."""
    out = []
    for cell in cells:
        data = stored.get(cell.id)
        figures = None if data is None else data["methods"].get("flight")
        if figures is None:
            continue
        row: dict[str, Any] = {"cell_id": cell.id, **dict(cell.values), "seed": data["seed"]}
        row.update({name: figures.get(name) for name in FLIGHT_FIELDS})
        out.append(row)
    return out


def each_flight(cells: Sequence[Cell], stored: dict[str, dict]) -> list[dict]:
    """One row per flight of every flight cell (the cell's id and values first)."""
    out = []
    for cell in cells:
        data = stored.get(cell.id)
        figures = None if data is None else data["methods"].get("flight")
        for r in (figures or {}).get("rows", []):
            out.append({"cell_id": cell.id, **dict(cell.values), **r})
    return out


def write_csv(path: Path, table: list[dict]) -> Path:
    """``table`` as CSV (lists as JSON, mappings as ``k: v; ...``); its keys, in order."""
    fields = list(dict.fromkeys(k for row in table for k in row)) or ["cell_id"]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for row in table:
            w.writerow({k: _csv_value(v) for k, v in row.items()})
    return path


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, dict):  # failure modes: "stalled: 3; shared slot: 1"
        return "; ".join(f"{k}: {v}" for k, v in value.items())
    if isinstance(value, list | bool):
        return json.dumps(value)
    return value


def write_tables(out: Path, table: list[dict], header: dict) -> list[Path]:
    """``sweep.csv`` (flat) and ``sweep.json`` (``header`` plus the rows)."""
    csv_path, json_path = out / "sweep.csv", out / "sweep.json"
    fields = list(table[0]) if table else ["cell_id", "method"]
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for row in table:
            w.writerow({k: _csv_value(v) for k, v in row.items()})
    write_atomic(json_path, json.dumps({**header, "rows": table}, indent=1))
    return [csv_path, json_path]
