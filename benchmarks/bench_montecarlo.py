"""Wall time of the paper's 4-agent Monte Carlo study through the batched simulator.

1000 random starts (uniform in [-10, 10]², at least 1 apart, seed 1) of the paper setup
(2 × 2 square of side 4, still leader at the origin, plant ẋ = F + G u) are run through
:func:`swarmctl.sim.engine.run` as one batch for each method.

    python benchmarks/bench_montecarlo.py
    python benchmarks/bench_montecarlo.py --trials 200 --methods mapf
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy

from swarmctl.control.formations import Formation
from swarmctl.control.leader import ConstantVelocity, LeaderParams
from swarmctl.control.methods import METHODS, ControlConfig
from swarmctl.control.setup import FormationSetup
from swarmctl.sim.engine import run
from swarmctl.sim.scenario import Plant, Scenario, StartBox
from swarmctl.sim.starts import random_starts


def paper_scenario() -> Scenario:
    form = Formation(np.array([[-2, -2], [-2, 2], [2, -2], [2, 2]], float))
    return Scenario(
        FormationSetup(
            formation=form,
            control=ControlConfig(),
            trajectory=ConstantVelocity(np.zeros(2), np.zeros(2)),
            leader=LeaderParams(),
        ),
        plant=Plant(np.array([2.0, 4.0]), 2 * np.eye(2)),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    args = p.parse_args()

    sc = paper_scenario()
    box = StartBox(np.array([-10, -10.0]), np.array([10, 10.0]), 1.0)
    starts = random_starts(box, args.trials, 4, np.random.default_rng(args.seed))
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}; "
        f"{args.trials} trials, seed {args.seed}"
    )
    header = f"{'method':14s} {'wall s':>8s} {'success':>8s} {'median t_c':>10s} {'p95 t_c':>8s}"
    print(header)
    print("-" * len(header))
    for method in args.methods:
        t0 = time.perf_counter()
        out = run(sc, starts, method)
        wall = time.perf_counter() - t0
        ok = out.success
        tc = out.converge_time[ok]
        med = f"{np.median(tc):10.2f}" if tc.size else f"{'-':>10s}"
        p95 = f"{np.percentile(tc, 95):8.2f}" if tc.size else f"{'-':>8s}"
        print(f"{method:14s} {wall:8.2f} {ok.mean():8.1%} {med} {p95}", flush=True)


if __name__ == "__main__":
    main()
