"""Wall time of ``swarmctl sweep`` on a local Ray against the same cells run serially,
and Ray's own per-task overhead.

1. **Overhead**: a local Ray (``--cpus``, 127.0.0.1, no dashboard) is started and
   stopped (timed), and an empty task is timed: one at a time (submit, wait: the
   round trip a lone cell pays), and ``--noops`` submitted together (the throughput
   cost per task when the workers are busy).
2. **Sweep**: the cells of ``--param`` over ``--mission`` (default: the paper setup,
   2 × 2 over S_max and σ0), ``--trials`` trials of ``--methods`` each, run (a) one after
   the other in this process (:func:`swarmctl.sweep.run.execute_serial`) and (b) as Ray
   tasks on a Ray started for it (:func:`swarmctl.sweep.run.execute`, start and stop
   included), each into a fresh folder; the two must give the same numbers.

    python benchmarks/bench_sweep.py
    python benchmarks/bench_sweep.py --trials 200 --param limits.s_max=0.1,0.15,0.2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from swarmctl.control.methods import METHODS
from swarmctl.mission import load_mission
from swarmctl.sweep import run
from swarmctl.sweep.grid import build_grid, merge_params, parse_param
from swarmctl.sweep.results import rows

ROOT = Path(__file__).resolve().parent.parent


def _noop() -> None:
    return None


def overhead(cpus: int, noops: int, round_trips: int) -> dict:
    import ray

    t0 = time.perf_counter()
    run.init_local(ray, cpus)
    start_s = time.perf_counter() - t0
    try:
        task = ray.remote(num_cpus=1)(_noop)
        ray.get([task.remote() for _ in range(2 * cpus)])  # workers up and warm
        trips = []
        for _ in range(round_trips):
            t0 = time.perf_counter()
            ray.get(task.remote())
            trips.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ray.get([task.remote() for _ in range(noops)])
        batch_s = time.perf_counter() - t0
    finally:
        t0 = time.perf_counter()
        ray.shutdown()
        stop_s = time.perf_counter() - t0
    return {
        "ray_start_s": start_s,
        "ray_stop_s": stop_s,
        "round_trip_ms_p50": 1000 * statistics.median(trips),
        "round_trip_ms_p95": 1000 * float(np.percentile(trips, 95)),
        "per_task_ms_in_batch": 1000 * batch_s / noops,
    }


def sweep_times(args) -> dict:
    mission = load_mission(args.mission)
    params = merge_params([parse_param(p) for p in args.param])
    cells = build_grid(mission, params, args.seed, args.mission)
    out = {}
    tables = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("serial", "ray"):
            folder = Path(tmp) / mode
            work = run.plan(folder, cells, args.trials, args.methods, str(args.mission))
            t0, c0 = time.perf_counter(), time.process_time()
            if mode == "serial":
                done = run.execute_serial(work, folder)
            else:
                done = run.execute(work, folder, cpus=args.cpus)
            out[f"{mode}_wall_s"] = time.perf_counter() - t0
            out[f"{mode}_driver_cpu_s"] = time.process_time() - c0
            tables[mode] = [
                {k: v for k, v in r.items() if k != "wall_time_s"}
                for r in rows(cells, done.stored, args.methods)
            ]
            for name in ("task_wall_s", "task_cpu_s"):
                out[f"{mode}_{name}_sum"] = sum(sum(d[name].values()) for d in done.stored.values())
    if tables["serial"] != tables["ray"]:
        raise SystemExit("the Ray sweep and the serial one disagree")
    out["cells"] = len(cells)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--mission", default=str(ROOT / "configs" / "paper-rect4.yaml"))
    p.add_argument(
        "--param",
        action="append",
        help="as swarmctl sweep (default: limits.s_max=0.1,0.2 and switch.sigma0=0.01,0.05)",
    )
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--cpus", type=int, default=os.cpu_count() or 1)
    p.add_argument("--noops", type=int, default=1000)
    p.add_argument("--round-trips", type=int, default=100)
    args = p.parse_args()
    args.param = args.param or ["limits.s_max=0.1,0.2", "switch.sigma0=0.01,0.05"]

    import ray

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, ray {ray.__version__}; "
        f"{os.cpu_count()} cores, local Ray of {args.cpus} CPUs"
    )
    o = overhead(args.cpus, args.noops, args.round_trips)
    print("Ray overhead")
    print(f"  start / stop a local Ray        {o['ray_start_s']:8.2f} / {o['ray_stop_s']:.2f} s")
    print(
        f"  one empty task, round trip      {o['round_trip_ms_p50']:8.2f} ms p50, "
        f"{o['round_trip_ms_p95']:.2f} ms p95"
    )
    print(f"  {args.noops} empty tasks at once       {o['per_task_ms_in_batch']:8.3f} ms a task")
    s = sweep_times(args)
    print(
        f"Sweep: {s['cells']} cells ({' x '.join(args.param)}), {args.trials} trials, "
        f"{len(args.methods)} methods"
    )
    header = (
        f"  {'mode':26s}{'wall s':>8s}{'speed-up':>10s}{'tasks wall s':>14s}{'tasks CPU s':>13s}"
    )
    print(header)
    for mode, name in (
        ("serial", "serial (this process)"),
        ("ray", f"Ray, {args.cpus} CPUs (with start)"),
    ):
        print(
            f"  {name:26s}{s[f'{mode}_wall_s']:8.2f}{s['serial_wall_s'] / s[f'{mode}_wall_s']:9.2f}x"
            f"{s[f'{mode}_task_wall_s_sum']:14.2f}{s[f'{mode}_task_cpu_s_sum']:13.2f}"
        )
    print(
        "  (tasks: the cells' own time where they ran, summed; CPU below wall means the "
        "process waited for a core)"
    )
    print(
        json.dumps(
            {
                "bench": "sweep",
                "cpus": args.cpus,
                "trials": args.trials,
                "params": args.param,
                "methods": args.methods,
                **{k: round(v, 4) if isinstance(v, float) else v for k, v in {**o, **s}.items()},
            }
        )
    )


if __name__ == "__main__":
    main()
