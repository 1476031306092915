"""``swarmctl sweep``: the Monte Carlo of ``swarmctl compare`` over a grid of mission
fields, each cell a Ray task (docs/sweep.md); with ``--flight``, K flights of the
mission on the in-process SITL per cell instead (a fault study, "Fault studies").

``add_parser(sub)`` registers the command on the ``swarmctl`` sub-parsers;
``cmd_sweep(args)`` runs it and returns the exit status.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from swarmctl.control.methods import METHODS
from swarmctl.mission import MissionError, load_mission
from swarmctl.sweep.flights import DEFAULT_FLIGHTS, DEFAULT_SPEEDUP
from swarmctl.sweep.grid import build_grid, merge_params, parse_param

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
DEFAULT_TRIALS = 1000


def _param(text: str):
    try:
        return parse_param(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more (got {value})")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be above 0 (got {value})")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be 1 or more (got {value})")
    return value


def add_parser(sub) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``swarmctl`` sub-parsers ``sub``."""
    s = sub.add_parser(
        "sweep",
        help="Monte Carlo of the methods over a grid of mission fields, on Ray",
        description="Run `swarmctl compare` on every cell of the Cartesian grid of the "
        "--param values, each cell a Ray task with its own seed; resumes from the cells "
        "already in --out.",
    )
    s.add_argument("--mission", required=True)
    s.add_argument(
        "--param",
        action="append",
        required=True,
        type=_param,
        metavar="PATH=V1,V2,...",
        help="a mission field (dotted, as in the YAML: limits.s_max, formation.rows, "
        "obstacles[0].radius) and its values (YAML scalars); repeat for more dimensions",
    )
    s.add_argument("--methods", nargs="+", choices=list(METHODS))
    s.add_argument("--trials", type=_positive, help=f"trials per cell (default {DEFAULT_TRIALS})")
    s.add_argument(
        "--flight",
        action="store_true",
        help="each cell is --flights flights of the mission on the in-process SITL (its "
        "sitl.faults.* fields sweepable), not the Monte Carlo of the methods",
    )
    s.add_argument(
        "--flights",
        type=_positive,
        help=f"--flight: flights per cell (default {DEFAULT_FLIGHTS})",
    )
    s.add_argument(
        "--speedup",
        type=_positive_float,
        help=f"--flight: the SITL's speedup, replacing sitl.speedup (default {DEFAULT_SPEEDUP:g})",
    )
    s.add_argument(
        "--task-cpus",
        type=_positive_float,
        help="CPUs Ray reserves per cell (default 1; a flight cell's flights are timed "
        "on the wall: more keeps fewer at once on a node)",
    )
    s.add_argument(
        "--seed",
        type=_non_negative,
        help="the sweep's seed; each cell's is derived from it and the cell (default: the mission's)",
    )
    s.add_argument("--out", help="output folder (default: runs/<mission name>/sweep)")
    s.add_argument(
        "--address",
        help="a running Ray cluster: auto, HOST:PORT of the head, or ray://HOST:10001 "
        "(default: start a local Ray on this machine's cores)",
    )
    s.add_argument("--cpus", type=_positive, help="CPUs of the local Ray (default: all cores)")
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sweep)
    return s


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep ``args`` describes; 0 when every cell is in, 1 if some failed."""
    from swarmctl.sweep.results import StaleCell

    problem = _misused(args)
    if problem:
        print(f"swarmctl sweep: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _sweep_flights(args) if args.flight else _sweep(args)
    except MissionError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    except StaleCell as exc:
        print(f"swarmctl sweep: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _misused(args: argparse.Namespace) -> str | None:
    """Options of the other kind of sweep: refused, not silently ignored."""
    if args.flight:
        given = [o for o, v in (("--methods", args.methods), ("--trials", args.trials)) if v]
        if given:
            return (
                f"{' and '.join(given)} do not apply to --flight (a flight cell flies the "
                "mission's method --flights times)"
            )
        return None
    given = [o for o, v in (("--flights", args.flights), ("--speedup", args.speedup)) if v]
    if given:
        return f"{' and '.join(given)} apply to --flight only"
    return None


def _seed(args: argparse.Namespace, mission) -> int:
    """The sweep's seed (``--seed``, else the mission's); a negative one is refused."""
    seed = mission.sim.seed if args.seed is None else args.seed
    if seed < 0:
        raise MissionError(args.mission, [("sim.seed", f"a sweep needs a seed ≥ 0 (got {seed})")])
    return seed


def _run_cells(args: argparse.Namespace, work, cells: list, out: Path, summary: str):
    """Print what is to run, then run it on Ray with a progress bar over the cells; the
    outcome, or None when Ray is missing and there is something to run (said why)."""
    from swarmctl.sweep import run
    from swarmctl.view import progress_bar

    print(f"{summary}; {len(work.tasks)} to run, {work.skipped} already in {out}")
    if work.tasks:
        try:
            run.import_ray()
        except run.RayMissing as exc:
            print(f"swarmctl sweep: {exc}", file=sys.stderr)
            return None
    with progress_bar(8, args.quiet) as bar:
        task = bar.add_task("cells", total=len(cells), completed=len(cells) - len(work.tasks))
        return run.execute(
            work,
            out,
            args.address,
            args.cpus,
            on_done=lambda cell, data: bar.advance(task),
            num_cpus=args.task_cpus or 1,
        )


def _header(args: argparse.Namespace, params, cells: list, outcome, **fields) -> dict:
    """The results' header: what was run, by which command, and how much was submitted."""
    return {
        "mission": str(args.mission),
        "command": " ".join(["swarmctl", *sys.argv[1:]]) if sys.argv else "",
        **fields,
        "params": {p.path: list(p.values) for p in params},
        "cells": len(cells),
        "submitted": outcome.submitted,
    }


def _grid_text(cells: list, params) -> str:
    shape = " × ".join(str(len(p.values)) for p in params)
    return f"{len(cells)} cells ({shape}: {', '.join(p.path for p in params)})"


def _finish(outcome, written: list) -> int:
    print("wrote " + ", ".join(str(p) for p in written))
    for message in outcome.failed.values():
        print(f"swarmctl sweep: cell failed: {message}", file=sys.stderr)
    return EXIT_FAILED if outcome.failed else 0


def _sweep(args: argparse.Namespace) -> int:
    from swarmctl.sweep import run
    from swarmctl.sweep.results import rows, write_tables

    args.trials = args.trials or DEFAULT_TRIALS
    mission = load_mission(args.mission)
    params = merge_params(args.param)
    seed = _seed(args, mission)
    cells = build_grid(mission, params, seed, args.mission)
    methods = list(args.methods or METHODS)
    out = Path(args.out) if args.out else Path("runs") / mission.name / "sweep"
    work = run.plan(out, cells, args.trials, methods, str(args.mission))
    summary = f"{_grid_text(cells, params)}, {len(methods)} methods, {args.trials} trials each, seed {seed}"
    outcome = _run_cells(args, work, cells, out, summary)
    if outcome is None:
        return EXIT_BAD_INPUT
    table = rows(cells, outcome.stored, methods)
    header = _header(args, params, cells, outcome, seed=seed, trials=args.trials, methods=methods)
    out.mkdir(parents=True, exist_ok=True)
    written = write_tables(out, table, header)
    _print_table(table, params)
    if not args.no_plots and table:
        try:
            from swarmctl.sweep.plots import plot_sweep

            written += plot_sweep(table, params, methods, out, mission.name)
        except ImportError as exc:  # matplotlib is an optional extra
            print(f"plots skipped: {exc} (pip install 'swarmctl[plots]')", file=sys.stderr)
    return _finish(outcome, written)


def _fmt(value: float | None, digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _param_columns(table: list[dict], params, least: int) -> tuple[str, Callable[[dict], str]]:
    """The header of the swept fields' columns and the cells of a row: each column as
    wide as its path and its widest value (a ``cut`` mapping is wide), at least ``least``."""
    paths = [p.path for p in params]
    widths = [max([least - 1, len(p)] + [len(str(r[p])) for r in table]) + 1 for p in paths]
    head = "".join(f"{p:>{w}}" for p, w in zip(paths, widths, strict=True))

    def cells(r: dict) -> str:
        return "".join(f"{r[p]!s:>{w}}" for p, w in zip(paths, widths, strict=True))

    return head, cells


def _print_table(table: list[dict], params) -> None:
    head, row_cells = _param_columns(table, params, 16)
    print(f"{head}  {'method':<14}{'success':>9}{'p50':>8}{'p95':>8}{'min sep':>9}  failure modes")
    for r in table:
        cells = row_cells(r)
        modes = ", ".join(f"{k} {v}" for k, v in (r["failure_modes"] or {}).items()) or "—"
        print(
            f"{cells}  {r['method']:<14}{100 * r['success_rate']:>8.1f}%"
            f"{_fmt(r['converge_time_p50'], 1):>8}{_fmt(r['converge_time_p95'], 1):>8}"
            f"{_fmt(r['min_separation_min'], 3):>9}  {modes}"
        )


def _flight_base(args: argparse.Namespace):
    """The mission with the sweep's speedup in its ``sitl`` section (so the cells' files
    and digests carry it), and the speedup."""
    from swarmctl.mission.load import parse_mission
    from swarmctl.sweep.grid import mission_data

    mission = load_mission(args.mission)
    if mission.sitl is None:
        raise MissionError(
            args.mission, [("sitl", "--flight flies the in-process SITL: give a 'sitl' section")]
        )
    speedup = args.speedup or DEFAULT_SPEEDUP
    data = mission_data(mission)
    data["sitl"]["speedup"] = speedup
    return parse_mission(data, args.mission), speedup


def _sweep_flights(args: argparse.Namespace) -> int:
    """``--flight``: K flights per cell; one row per cell, one per flight in flights.csv."""
    from swarmctl.fly.plan import prepare_flight
    from swarmctl.sweep import run
    from swarmctl.sweep.cells import FLIGHT
    from swarmctl.sweep.results import cells_dir, each_flight, flight_rows, write_csv, write_tables

    mission, speedup = _flight_base(args)
    params = merge_params(args.param)
    seed = _seed(args, mission)
    cells = build_grid(
        mission, params, seed, args.mission, lambda m: prepare_flight(m, Path(args.mission))
    )
    flights = args.flights or DEFAULT_FLIGHTS
    out = Path(args.out) if args.out else Path("runs") / mission.name / "sweep-flight"
    logs = cells_dir(out).resolve()
    work = run.plan(
        out,
        cells,
        flights,
        [FLIGHT],
        str(args.mission),
        kind="flight",
        options=lambda cell: {"out": str(logs / cell.id)},
    )
    summary = (
        f"{_grid_text(cells, params)}, {flights} flights each at speedup {speedup:g}, seed {seed}"
    )
    outcome = _run_cells(args, work, cells, out, summary)
    if outcome is None:
        return EXIT_BAD_INPUT
    table = flight_rows(cells, outcome.stored)
    header = _header(
        args, params, cells, outcome, kind="flight", seed=seed, flights=flights, speedup=speedup
    )
    out.mkdir(parents=True, exist_ok=True)
    written = write_tables(out, table, header)
    written.append(write_csv(out / "flights.csv", each_flight(cells, outcome.stored)))
    _print_flight_table(table, params)
    return _finish(outcome, written)


def _print_flight_table(table: list[dict], params) -> None:
    head, row_cells = _param_columns(table, params, 12)
    print(
        f"{head}{'flights':>8}{'success':>9}{'unsafe':>7}{'min sep':>9}"
        f"{'detect p50':>11}{'max':>7}  failure reasons"
    )
    for r in table:
        cells = row_cells(r)
        why = ", ".join(f"{k} {v}" for k, v in (r["failure_reasons"] or {}).items()) or "—"
        print(
            f"{cells}{r['flights']:>8}{100 * r['success_rate']:>8.1f}%{r['failed_unsafe']:>7}"
            f"{_fmt(r['min_separation_min'], 2):>9}{_fmt(r['detection_p50'], 2):>11}"
            f"{_fmt(r['detection_max'], 2):>7}  {why}"
        )
