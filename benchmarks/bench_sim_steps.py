"""CPU cost of one step of the batch simulator on the small swarms the tests fly.

The test suite's simulations are small (4 to 8 agents, a batch of 1 to 100 swarms), so a
step's cost is almost all NumPy call overhead, not arithmetic. Each case below runs
:func:`swarmctl.sim.engine.run` once and reports the CPU time (``time.process_time``)
per step (steps: the longest swarm's ``end_time / dt``):

* ``moving-obstacle``: 4 agents (2 × 2 square of side 4), one swarm, a waypoint route
  and a ball drifting across it, recorded (tests/test_simulation.py);
* ``paper-batch``: the paper setup (configs/paper-rect4.yaml), 100 random starts in one
  batch (the Monte Carlo test);
* ``cube-3d``: a cube of 8 in 3D, one swarm, still leader (tests/test_plots.py).

    python benchmarks/bench_sim_steps.py
    python benchmarks/bench_sim_steps.py --repeat 3 --cases moving-obstacle

The last line is a JSON object ``{case: µs per step}`` (the best of ``--repeat`` runs).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from swarmctl.control import formations as fm
from swarmctl.control.leader import ConstantVelocity, LeaderParams, Waypoints
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Ball
from swarmctl.control.setup import FormationSetup
from swarmctl.mission.load import load_mission
from swarmctl.sim.engine import run
from swarmctl.sim.scenario import Plant, Scenario, scenario_from_mission
from swarmctl.sim.starts import random_starts

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
START4 = np.array([[[-6.0, -5.0], [5.0, -6.0], [6.0, 4.0], [-5.0, 6.0]]])
CUBE_STARTS = np.array(
    [
        [[-8, -6, -5], [7, -3, 4], [5, 8, -6], [-6, 6, 7], [9, 9, 0], [-9, 2, -8], [0, -9, 8]]
        + [[3, 0, -9]]
    ],
    float,
)


Case = tuple[Scenario, np.ndarray, str, bool]  # scenario, starts, method, record


def moving_obstacle() -> Case:
    sc = Scenario(
        FormationSetup(
            formation=fm.rectangle(2, 2, 4.0),
            control=ControlConfig(),
            trajectory=Waypoints(np.array([[0.0, 0.0], [0.0, 30.0]]), speed=0.05),
            leader=LeaderParams(k_c=1.0, speed_cap=0.09),
            obstacles=[Ball(np.array([8.0, 20.0]), 1.5, velocity=np.array([-0.02, 0.0]))],
        ),
        plant=Plant(np.array([2.0, 4.0]), 2 * np.eye(2)),
        horizon=300.0,
    )
    return sc, START4, "mapf", True


def paper_batch() -> Case:
    sc = scenario_from_mission(load_mission(CONFIGS / "paper-rect4.yaml"))
    starts = random_starts(sc.start_box, 100, 4, np.random.default_rng(2024))
    return sc, starts, "mapf-assigned", False


def cube_3d() -> Case:
    sc = Scenario(
        FormationSetup(
            formation=fm.cube(2, 4.0),
            control=ControlConfig(),
            trajectory=ConstantVelocity(np.zeros(3), np.zeros(3)),
            leader=LeaderParams(),
        ),
        plant=Plant(np.array([2.0, 4.0, 1.0]), 2 * np.eye(3)),
        horizon=200.0,
    )
    return sc, CUBE_STARTS, "mapf-assigned", True


CASES: dict[str, Callable[[], Case]] = {
    "moving-obstacle": moving_obstacle,
    "paper-batch": paper_batch,
    "cube-3d": cube_3d,
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = p.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'case':16s} {'steps':>7s} {'cpu s':>7s} {'µs/step':>8s}")
    best: dict[str, float] = {}
    for name in args.cases:
        sc, starts, method, record = CASES[name]()
        for _ in range(args.repeat):
            t0 = time.process_time()
            out = run(sc, starts, method, record=record)
            cpu = time.process_time() - t0
            steps = round(float(np.nanmax(out.end_time)) / sc.dt)
            us = 1e6 * cpu / steps
            best[name] = min(best.get(name, us), us)
            print(f"{name:16s} {steps:7d} {cpu:7.2f} {us:8.1f}", flush=True)
    print(json.dumps({k: round(v, 1) for k, v in best.items()}))


if __name__ == "__main__":
    main()
