"""Milliseconds per simulated step of one large swarm (``swarmctl simulate``'s run).

One swarm of N agents (a 25 × 40 grid of spacing 4 for N = 1000, paper units, S_max 1)
is run through :func:`swarmctl.sim.engine.run` with ``record=True`` as ``swarmctl
simulate`` runs it, for a fixed number of steps (the stall rule off, so every method
runs them all), from two states:

* ``scattered``: random starts over a 300 × 300 box (at least 0.1 apart): Phase 1;
* ``near slots``: each agent 0.5 (σ) from its slot: the switch within a few steps,
  then Phase 2 (``mapf-assigned`` solves its assignment once, included).

``after`` is the engine as it is (a batch of one swarm above ``DENSE_MAX`` agents
stepped unbatched: neighbour lists, k-d trees); ``before`` the same run with that off
(``engine._unbatched`` patched to False), i.e. the ``(1, N, d)`` batch through the
all-pairs path, as every run was before issue 14.

    python benchmarks/bench_sim_large.py
    python benchmarks/bench_sim_large.py --sizes 1000 4000 --steps 100 --no-before
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np
import scipy

import swarmctl.sim.engine as engine
from swarmctl.control.methods import METHODS
from swarmctl.mission.load import parse_mission
from swarmctl.sim.scenario import Scenario, scenario_from_mission
from swarmctl.sim.starts import random_starts


def scenario(n: int, method: str, steps: int) -> Scenario:
    rows = max(r for r in range(1, math.isqrt(n) + 1) if n % r == 0)
    side = 300.0 * math.sqrt(n / 1000)
    return scenario_from_mission(
        parse_mission(
            {
                "name": f"grid{n}",
                "units": "paper",
                "formation": {"shape": "grid", "rows": rows, "cols": n // rows, "spacing": 4.0},
                "method": method,
                "limits": {"s_max": 1.0},
                "tolerance": 0.059,
                "start": {
                    "box": {"lower": [-side / 2] * 2, "upper": [side / 2] * 2},
                    "min_separation": 0.1,
                },
                "sim": {"dt": 0.05, "horizon": steps * 0.05},
            }
        )
    )


def start(sc: Scenario, state: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if state == "scattered":
        return random_starts(sc.start_box, 1, sc.formation.n, rng)
    slots = sc.formation.slots(np.zeros(2))
    return (slots + rng.normal(0.0, 0.5, slots.shape))[None]


def ms_per_step(sc: Scenario, x0: np.ndarray, dense: bool, repeat: int) -> dict:
    """Wall and CPU ms per step: the best of ``repeat`` runs (the machine is shared:
    the best is the least disturbed) and the median."""
    real = engine._unbatched
    if dense:
        engine._unbatched = lambda n, batch: False
    walls, cpus = [], []
    try:
        for _ in range(repeat):
            w0, c0 = time.perf_counter(), time.process_time()
            out = engine.run(sc, x0, record=True, stop_stalled=False)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            steps = len(out.history.t)
            walls.append(1000 * wall / steps)
            cpus.append(1000 * cpu / steps)
    finally:
        engine._unbatched = real
    return {
        "steps": steps,
        "wall_ms_best": min(walls),
        "wall_ms_median": float(np.median(walls)),
        "cpu_ms_best": min(cpus),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[1000])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--states", nargs="+", default=["scattered", "near slots"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-before", action="store_true", help="skip the all-pairs runs")
    p.add_argument("--repeat", type=int, default=3, help="runs of the neighbour path (best kept)")
    args = p.parse_args()

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}; "
        f"{args.steps} steps, record=True; ms per step, wall (best of {args.repeat} after, "
        "1 before) and CPU"
    )
    header = (
        f"{'N':>6} {'method':14s} {'state':11s} {'before':>8s} {'after':>7s} "
        f"{'median':>7s} {'CPU':>6s} {'speed-up':>9s}"
    )
    print(header)
    print("-" * len(header))
    results = []
    for n in args.sizes:
        for method in args.methods:
            sc = scenario(n, method, args.steps)
            for state in args.states:
                x0 = start(sc, state, args.seed)
                after = ms_per_step(sc, x0, False, args.repeat)
                before = None if args.no_before else ms_per_step(sc, x0, True, 1)
                b = f"{before['wall_ms_best']:8.2f}" if before else f"{'-':>8s}"
                ratio = (
                    f"{before['wall_ms_best'] / after['wall_ms_best']:8.1f}x"
                    if before
                    else f"{'-':>9s}"
                )
                print(
                    f"{n:6d} {method:14s} {state:11s} {b} {after['wall_ms_best']:7.2f} "
                    f"{after['wall_ms_median']:7.2f} {after['cpu_ms_best']:6.2f} {ratio}",
                    flush=True,
                )
                results.append(
                    {"n": n, "method": method, "state": state, "after": after, "before": before}
                )
    print(json.dumps({"bench": "sim_large", "results": results}))


if __name__ == "__main__":
    main()
