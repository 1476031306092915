"""Optimal slot assignment against scipy's Hungarian solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from swarmctl.control.assignment import (
    BRUTE_FORCE_MAX,
    assignment_cost,
    optimal_assignment,
    squared_costs,
)


def reference(x: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """scipy's assignment of agents to slots by squared distance, one instance."""
    costs = ((x[:, None, :] - slots[None, :, :]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(costs)
    out = np.empty(len(x), dtype=int)
    out[rows] = cols
    return out


def total(x: np.ndarray, slots: np.ndarray, a: np.ndarray) -> float:
    return float(((x - slots[a]) ** 2).sum())


@pytest.mark.parametrize("n", range(1, BRUTE_FORCE_MAX + 1))
@pytest.mark.parametrize("d", [2, 3])
def test_brute_force_path_matches_scipy(n: int, d: int) -> None:
    rng = np.random.default_rng(10 * n + d)
    for _ in range(20):
        x = rng.uniform(-5, 5, size=(n, d))
        slots = rng.uniform(-3, 3, size=(n, d))
        got = optimal_assignment(x, slots)
        assert got.shape == (n,)
        assert sorted(got.tolist()) == list(range(n))  # a permutation
        ref = reference(x, slots)
        assert total(x, slots, got) == pytest.approx(total(x, slots, ref), rel=1e-12)
        np.testing.assert_array_equal(got, ref)  # unique optimum for random data


def test_brute_force_path_batched() -> None:
    rng = np.random.default_rng(1)
    B, n = 50, 5
    x = rng.uniform(-5, 5, size=(B, n, 2))
    slots = rng.uniform(-3, 3, size=(n, 2))  # shared, broadcast over the batch
    got = optimal_assignment(x, slots)
    assert got.shape == (B, n)
    for b in range(B):
        np.testing.assert_array_equal(got[b], reference(x[b], slots))
    per_batch_slots = rng.uniform(-3, 3, size=(B, n, 2))
    got = optimal_assignment(x, per_batch_slots)
    for b in range(B):
        np.testing.assert_array_equal(got[b], reference(x[b], per_batch_slots[b]))


def test_two_leading_axes() -> None:
    rng = np.random.default_rng(2)
    x = rng.uniform(-5, 5, size=(3, 4, 4, 2))
    slots = rng.uniform(-3, 3, size=(4, 2))
    got = optimal_assignment(x, slots)
    assert got.shape == (3, 4, 4)
    for a in range(3):
        for b in range(4):
            np.testing.assert_array_equal(got[a, b], reference(x[a, b], slots))


@pytest.mark.parametrize("d", [2, 3])
def test_hungarian_path_matches_scipy(d: int) -> None:
    rng = np.random.default_rng(3 + d)
    B, n = 6, 10
    x = rng.uniform(-5, 5, size=(B, n, d))
    slots = rng.uniform(-3, 3, size=(n, d))
    got = optimal_assignment(x, slots)
    assert got.shape == (B, n)
    for b in range(B):
        assert sorted(got[b].tolist()) == list(range(n))
        np.testing.assert_array_equal(got[b], reference(x[b], slots))
    single = optimal_assignment(x[0], slots)
    assert single.shape == (n,)
    np.testing.assert_array_equal(single, got[0])


def test_more_slots_than_agents() -> None:
    rng = np.random.default_rng(7)
    x = rng.uniform(-5, 5, size=(4, 3, 2))
    slots = rng.uniform(-3, 3, size=(6, 2))
    got = optimal_assignment(x, slots)
    assert got.shape == (4, 3)
    for b in range(4):
        assert len(set(got[b].tolist())) == 3  # distinct slots
        np.testing.assert_array_equal(got[b], reference(x[b], slots))


def test_optimum_is_no_worse_than_nearest_slot_greedy() -> None:
    # Three agents crowd slot 0; the assignment must still use every slot once.
    slots = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = np.array([[0.1, 0.0], [-0.1, 0.0], [0.0, 0.2]])
    got = optimal_assignment(x, slots)
    assert sorted(got.tolist()) == [0, 1, 2]
    assert total(x, slots, got) == pytest.approx(total(x, slots, reference(x, slots)))


def test_squared_costs_and_assignment_cost() -> None:
    x = np.array([[0.0, 0.0], [1.0, 1.0]])
    slots = np.array([[1.0, 0.0], [3.0, 1.0], [0.0, 2.0]])
    costs = squared_costs(x, slots)
    np.testing.assert_allclose(costs, [[1.0, 10.0, 4.0], [1.0, 4.0, 2.0]])
    assert assignment_cost(costs, np.array([0, 2])) == pytest.approx(3.0)
    assert assignment_cost(costs, np.array([2, 0])) == pytest.approx(5.0)
    batched = np.stack([costs, 2 * costs])
    np.testing.assert_allclose(assignment_cost(batched, np.array([[0, 2], [1, 0]])), [3.0, 22.0])


def test_assignment_cost_of_optimum_is_minimal() -> None:
    rng = np.random.default_rng(9)
    x = rng.uniform(-5, 5, size=(30, 5, 2))
    slots = rng.uniform(-3, 3, size=(5, 2))
    costs = squared_costs(x, np.broadcast_to(slots, x.shape))
    best = assignment_cost(costs, optimal_assignment(x, slots))
    identity = assignment_cost(costs, np.broadcast_to(np.arange(5), (30, 5)))
    assert np.all(best <= identity + 1e-12)
    assert np.any(best < identity - 1e-6)
    for b in range(30):
        assert best[b] == pytest.approx(total(x[b], slots, reference(x[b], slots)))
