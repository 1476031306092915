"""One large swarm in the simulator takes the neighbour-list path, with the all-pairs
path's results (issue 14, item 4).

``engine.run`` passes a batch of one swarm of more than ``DENSE_MAX`` agents to the
controller and the metrics unbatched, which is what selects their neighbour lists and
k-d trees. The all-pairs reference is the same run with that switch off
(``engine._unbatched`` patched), i.e. the ``(1, n, d)`` batch as before.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import swarmctl.control.methods as methods
import swarmctl.sim.engine as engine
from swarmctl.mission.load import parse_mission
from swarmctl.sim.scenario import Scenario, scenario_from_mission
from swarmctl.sim.starts import random_starts

N_ROWS = N_COLS = 10  # 100 agents: above DENSE_MAX = 64


def scenario(method: str, horizon: float) -> Scenario:
    return scenario_from_mission(
        parse_mission(
            {
                "name": "grid100",
                "units": "paper",
                "formation": {"shape": "grid", "rows": N_ROWS, "cols": N_COLS, "spacing": 4.0},
                "method": method,
                "limits": {"s_max": 1.0},
                "tolerance": 0.059,
                "start": {"box": {"lower": [-22, -22], "upper": [22, 22]}, "min_separation": 1.0},
                "sim": {"dt": 0.05, "horizon": horizon},
            }
        )
    )


def starts(sc: Scenario) -> np.ndarray:
    return random_starts(sc.start_box, 1, sc.formation.n, np.random.default_rng(3))


def both_paths(sc: Scenario, monkeypatch) -> tuple[engine.BatchResult, engine.BatchResult, int]:
    """(neighbour-list run, all-pairs run, agent_pairs calls of the first)."""
    calls = 0
    real = methods.agent_pairs

    def counting(x, radius):
        nonlocal calls
        calls += 1
        return real(x, radius)

    x0 = starts(sc)
    with monkeypatch.context() as m:
        m.setattr(methods, "agent_pairs", counting)
        sparse = engine.run(sc, x0, record=True)
    seen = calls
    with monkeypatch.context() as m:
        m.setattr(engine, "_unbatched", lambda n, batch: False)
        m.setattr(methods, "agent_pairs", counting)
        dense = engine.run(sc, x0, record=True)
    assert calls == seen, "the batched run must be the all-pairs path"
    return sparse, dense, seen


def same_outcome(a: engine.BatchResult, b: engine.BatchResult) -> None:
    assert a.failure == b.failure
    np.testing.assert_array_equal(a.converged, b.converged)
    np.testing.assert_array_equal(a.converge_time, b.converge_time)
    np.testing.assert_array_equal(a.switch_time, b.switch_time)
    np.testing.assert_array_equal(a.end_time, b.end_time)
    np.testing.assert_array_equal(a.history.arrays()["phase"], b.history.arrays()["phase"])


def test_a_batch_of_one_large_swarm_is_stepped_unbatched() -> None:
    assert engine._unbatched(methods.DENSE_MAX + 1, 1)
    assert not engine._unbatched(methods.DENSE_MAX, 1)  # small: dense, as before
    assert not engine._unbatched(1000, 2)  # a Monte Carlo batch: dense, batched


def test_mapf_assigned_large_swarm_is_the_all_pairs_run_to_rounding(monkeypatch) -> None:
    # Its repulsion is truncated inside the neighbour radius: the pair lists hold every
    # non-zero term, so only the order of the sums differs.
    sc = scenario("mapf-assigned", horizon=20.0)
    sparse, dense, calls = both_paths(sc, monkeypatch)
    steps = len(sparse.history.t)
    assert calls >= steps > 200
    same_outcome(sparse, dense)
    assert sparse.success[0]  # formed: the run crossed Phase 1, the switch and Phase 2
    np.testing.assert_allclose(sparse.history.x, dense.history.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sparse.min_separation, dense.min_separation, rtol=1e-12)
    np.testing.assert_allclose(sparse.final_errors, dense.final_errors, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("method", "atol"), [("mapf", 1e-9), ("fpf", 4e-4)])
def test_untruncated_methods_with_a_covering_radius_are_the_all_pairs_run(
    monkeypatch, method: str, atol: float
) -> None:
    """``mapf``/``fpf`` repel over every distance (1/r³): at the default radius the
    neighbour path drops the tail (docs/performance.md, "Cut-off error", ~0.02 of
    force at an edge). With ``neighbour_radius`` covering every pair what is left is
    the local wells' cut-off at 5.3 (exp(-r²/2) < 1e-6, ≲ 2e-5 of force a tick in
    ``fpf``'s Phase 2); summed over 200 ticks of dt = 0.05 without amplification that is
    ≤ 2e-4 of position, asserted with a factor 2 (measured: 2e-12 and 5e-5)."""
    sc = scenario(method, horizon=10.0)
    sc = replace(sc, setup=replace(sc.setup, control=replace(sc.control, neighbour_radius=1e4)))
    sparse, dense, calls = both_paths(sc, monkeypatch)
    assert calls >= len(sparse.history.t) == 200
    same_outcome(sparse, dense)
    np.testing.assert_allclose(sparse.history.x, dense.history.x, rtol=0, atol=atol)
