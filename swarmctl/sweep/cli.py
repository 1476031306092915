"""``swarmctl sweep``: the Monte Carlo of ``swarmctl compare`` over a grid of mission
fields, each cell a Ray task (docs/sweep.md).

``add_parser(sub)`` registers the command on the ``swarmctl`` sub-parsers;
``cmd_sweep(args)`` runs it and returns the exit status.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarmctl.control.methods import METHODS
from swarmctl.mission import MissionError, load_mission
from swarmctl.sweep.grid import build_grid, merge_params, parse_param

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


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
    s.add_argument("--trials", type=_positive, default=1000, help="trials per cell (default 1000)")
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

    try:
        return _sweep(args)
    except MissionError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    except StaleCell as exc:
        print(f"swarmctl sweep: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _sweep(args: argparse.Namespace) -> int:
    from swarmctl.sweep import run
    from swarmctl.sweep.results import rows, write_tables
    from swarmctl.view import progress_bar

    mission = load_mission(args.mission)
    params = merge_params(args.param)
    seed = mission.sim.seed if args.seed is None else args.seed
    if seed < 0:
        raise MissionError(args.mission, [("sim.seed", f"a sweep needs a seed ≥ 0 (got {seed})")])
    cells = build_grid(mission, params, seed, args.mission)
    methods = list(args.methods or METHODS)
    out = Path(args.out) if args.out else Path("runs") / mission.name / "sweep"
    work = run.plan(out, cells, args.trials, methods, str(args.mission))
    shape = " × ".join(str(len(p.values)) for p in params)
    print(
        f"{len(cells)} cells ({shape}: {', '.join(p.path for p in params)}), "
        f"{len(methods)} methods, {args.trials} trials each, seed {seed}; "
        f"{len(work.tasks)} to run, {work.skipped} already in {out}"
    )
    if work.tasks:
        try:
            run.import_ray()
        except run.RayMissing as exc:
            print(f"swarmctl sweep: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    with progress_bar(8, args.quiet) as bar:
        task = bar.add_task("cells", total=len(cells), completed=len(cells) - len(work.tasks))
        outcome = run.execute(
            work, out, args.address, args.cpus, on_done=lambda cell, data: bar.advance(task)
        )
    table = rows(cells, outcome.stored, methods)
    header = {
        "mission": str(args.mission),
        "command": " ".join(["swarmctl", *sys.argv[1:]]) if sys.argv else "",
        "seed": seed,
        "trials": args.trials,
        "methods": methods,
        "params": {p.path: list(p.values) for p in params},
        "cells": len(cells),
        "submitted": outcome.submitted,
    }
    out.mkdir(parents=True, exist_ok=True)
    written = write_tables(out, table, header)
    _print_table(table, params)
    if not args.no_plots and table:
        try:
            from swarmctl.sweep.plots import plot_sweep

            written += plot_sweep(table, params, methods, out, mission.name)
        except ImportError as exc:  # matplotlib is an optional extra
            print(f"plots skipped: {exc} (pip install 'swarmctl[plots]')", file=sys.stderr)
    print("wrote " + ", ".join(str(p) for p in written))
    for message in outcome.failed.values():
        print(f"swarmctl sweep: cell failed: {message}", file=sys.stderr)
    return EXIT_FAILED if outcome.failed else 0


def _fmt(value: float | None, digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _print_table(table: list[dict], params) -> None:
    paths = [p.path for p in params]
    head = "".join(f"{p:>16}" for p in paths)
    print(f"{head}  {'method':<14}{'success':>9}{'p50':>8}{'p95':>8}{'min sep':>9}  failure modes")
    for r in table:
        cells = "".join(f"{r[p]!s:>16}" for p in paths)
        modes = ", ".join(f"{k} {v}" for k, v in (r["failure_modes"] or {}).items()) or "—"
        print(
            f"{cells}  {r['method']:<14}{100 * r['success_rate']:>8.1f}%"
            f"{_fmt(r['converge_time_p50'], 1):>8}{_fmt(r['converge_time_p95'], 1):>8}"
            f"{_fmt(r['min_separation_min'], 3):>9}  {modes}"
        )
