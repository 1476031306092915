"""Monte Carlo comparison of the methods on the same random starts."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from swarmctl.control.methods import METHODS
from swarmctl.sim.engine import BatchResult, run
from swarmctl.sim.scenario import Scenario, StartBox
from swarmctl.sim.starts import random_starts


def _stat(values: np.ndarray, q: float) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if values.size else None


def summarise(outcome: BatchResult, wall_time: float) -> dict:
    """The figures ``swarmctl compare`` prints and writes for one method."""
    ok = outcome.success
    times = outcome.converge_time[ok]
    failures = Counter(f for f in outcome.failure if f)
    return {
        "method": outcome.method,
        "trials": int(ok.size),
        "successes": int(ok.sum()),
        "success_rate": float(ok.mean()),
        "converge_time_median": _stat(times, 50),
        "converge_time_p95": _stat(times, 95),
        "switch_time_median": _stat(outcome.switch_time, 50),
        "min_separation_min": _stat(outcome.min_separation, 0),
        "min_separation_median": _stat(outcome.min_separation, 50),
        "failure_modes": dict(failures.most_common()),
        "wall_time_s": round(wall_time, 2),
        "converge_times": [round(float(t), 3) for t in times],
    }


def compare(
    scenario: Scenario,
    trials: int,
    seed: int,
    methods: Sequence[str] = tuple(METHODS),
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Run every method on the same ``trials`` random starts; one summary per method."""
    box = scenario.start_box
    if box is None:
        d = scenario.dim
        box = StartBox(-10 * np.ones(d), 10 * np.ones(d))
    starts = random_starts(box, trials, scenario.formation.n, np.random.default_rng(seed))
    results = {}
    for method in methods:
        t0 = time.perf_counter()
        progress = None
        if on_progress is not None:
            progress = lambda done, total, m=method: on_progress(m, done, total)  # noqa: E731
        outcome = run(scenario, starts, method, on_step=progress)
        results[method] = summarise(outcome, time.perf_counter() - t0)
    return {
        "trials": trials,
        "seed": seed,
        "start_box": {
            "lower": box.lower.tolist(),
            "upper": box.upper.tolist(),
            "min_separation": box.min_separation,
        },
        "horizon": scenario.horizon,
        "dt": scenario.dt,
        "tolerance": scenario.tolerance,
        "methods": results,
    }
