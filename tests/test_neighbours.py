"""Neighbour lists and the sparse force path against brute force and the dense path."""

from __future__ import annotations

import numpy as np
import pytest

import swarmctl.control.methods as methods
from swarmctl.control.forces import (
    force_agent_repulsion,
    force_local_attraction,
    force_nearest_slot,
    force_phase1,
    force_phase2,
)
from swarmctl.control.formations import cube, line, rectangle, ring
from swarmctl.control.methods import LOCAL_WELL_RANGE, ControlConfig, make_controller
from swarmctl.control.neighbours import (
    NeighbourCache,
    SymmetricPairs,
    agent_pairs,
    agent_slot_pairs,
    nearest_neighbour_distance,
    scatter_sum,
)
from swarmctl.control.tasks import pair_quadratic_form, quadratic_form

K_A2, K_R2 = 0.99, 2.30
N = 200


def swarm(rng: np.random.Generator, n: int = N, d: int = 2, side: float = 40.0) -> np.ndarray:
    return rng.uniform(-side / 2, side / 2, size=(n, d))


def metric(kind: str, d: int = 2) -> np.ndarray | None:
    if kind == "identity":
        return None
    a = np.random.default_rng(5).normal(size=(d, d))
    return a @ a.T + 0.5 * np.eye(d)


def brute_pairs(a: np.ndarray, b: np.ndarray, radius: float) -> set[tuple[int, int]]:
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1)
    i, j = np.nonzero(d2 <= radius * radius)
    return set(zip(i.tolist(), j.tolist(), strict=True))


def as_set(i: np.ndarray, j: np.ndarray) -> set[tuple[int, int]]:
    out = set(zip(i.tolist(), j.tolist(), strict=True))
    assert len(out) == i.size, "duplicate pairs"
    return out


# --- pair lists against brute force ------------------------------------------------


@pytest.mark.parametrize("radius", [0.5, 3.0, 12.0])
@pytest.mark.parametrize("d", [2, 3])
def test_agent_pairs_match_brute_force(radius: float, d: int) -> None:
    x = swarm(np.random.default_rng(1), d=d)
    pairs = agent_pairs(x, radius)
    expected = {(a, b) for a, b in brute_pairs(x, x, radius) if a != b}
    i, j = pairs  # unpacks as ordered pairs in both orders
    assert as_set(i, j) == expected
    assert len(pairs) == 2
    np.testing.assert_array_equal(pairs[0], i)
    # The half list holds each unordered pair once, i < j.
    assert isinstance(pairs, SymmetricPairs)
    assert np.all(pairs.i < pairs.j)
    assert as_set(pairs.i, pairs.j) == {(a, b) for a, b in expected if a < b}


def test_agent_pairs_follow_the_positions_not_the_array() -> None:
    """The tree cache is keyed on content: mutating x in place gives fresh pairs."""
    rng = np.random.default_rng(2)
    cache = NeighbourCache()
    x = swarm(rng)
    before = as_set(*agent_pairs(x, 4.0, cache))
    x[:] = swarm(rng)
    after = as_set(*agent_pairs(x, 4.0, cache))
    assert after == {(a, b) for a, b in brute_pairs(x, x, 4.0) if a != b}
    assert after != before


@pytest.mark.parametrize(
    "form",
    [rectangle(12, 15, 4.0), ring(60, 40.0), line(80, 60.0), cube(5, 3.0)],
    ids=["grid", "ring", "sparse-line", "cube"],
)
@pytest.mark.parametrize("radius", [2.0, LOCAL_WELL_RANGE, 12.0])
def test_agent_slot_pairs_match_brute_force(form, radius: float) -> None:
    rng = np.random.default_rng(3)
    # The slot grid is built once and reused while the leader moves: check several
    # leader positions with the same formation, and agents far outside it.
    cache = NeighbourCache()
    for _ in range(4):
        leader = rng.normal(size=form.dim) * 50
        slots = form.slots(leader)
        x = slots + rng.normal(size=slots.shape) * 2.0
        x[:5] = leader + rng.normal(size=(5, form.dim)) * 1e4
        i, j = agent_slot_pairs(x, slots, radius, cache)
        assert as_set(i, j) == brute_pairs(x, slots, radius)
    assert len(cache.slot_grids) == 1  # one grid served every leader position


def test_agent_slot_pairs_for_a_new_formation_of_the_same_size() -> None:
    rng = np.random.default_rng(4)
    a, b = rectangle(10, 10, 4.0).slots(np.zeros(2)), ring(100, 30.0).slots(np.zeros(2))
    x = a + rng.normal(size=a.shape)
    assert as_set(*agent_slot_pairs(x, a, 5.3)) == brute_pairs(x, a, 5.3)
    assert as_set(*agent_slot_pairs(x, b, 5.3)) == brute_pairs(x, b, 5.3)


def test_nearest_neighbour_distance_large_swarm() -> None:
    rng = np.random.default_rng(6)
    x = swarm(rng, n=300)
    x[0] = [500.0, 500.0]  # far from everyone: no neighbour within any list radius
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    expected = d.min(axis=1)
    # From a k-d tree query, and from the pair list of the same tick.
    cache = NeighbourCache()
    np.testing.assert_allclose(nearest_neighbour_distance(x, cache), expected, rtol=1e-14)
    agent_pairs(x, 3.0, cache)
    np.testing.assert_allclose(nearest_neighbour_distance(x, cache), expected, rtol=1e-14)
    # And without a cache (a tree of its own, nothing kept).
    np.testing.assert_allclose(nearest_neighbour_distance(x), expected, rtol=1e-14)


def test_dense_nearest_neighbour_distance_is_bitwise_the_plain_formula() -> None:
    x = np.random.default_rng(7).uniform(-10, 10, size=(50, 4, 2))
    diff = x[..., :, None, :] - x[..., None, :, :]
    dist = np.sqrt(np.einsum("...i,...i->...", diff, diff))
    idx = np.arange(4)
    dist[..., idx, idx] = np.inf
    np.testing.assert_array_equal(nearest_neighbour_distance(x), dist.min(axis=-1))


@pytest.mark.parametrize("d", [2, 3])
def test_pair_quadratic_form_is_bitwise_the_einsum(d: int) -> None:
    rng = np.random.default_rng(8)
    x, s = rng.normal(size=(20, 6, d)) * 7, rng.normal(size=(20, 5, d)) * 7
    expected = quadratic_form(x[..., :, None, :] - s[..., None, :, :], None)
    np.testing.assert_array_equal(pair_quadratic_form(x, s), expected)


# --- sparse forces against dense ---------------------------------------------------


@pytest.mark.parametrize("kind", ["identity", "spd"])
def test_truncated_repulsion_sparse_equals_dense(kind: str) -> None:
    """Truncated eq. 8 vanishes beyond q_cut: a list covering it loses nothing."""
    K = metric(kind)
    x = swarm(np.random.default_rng(9))
    q_cut = 9.0
    # eᵀKe < q_cut needs |e| < sqrt(q_cut / smallest eigenvalue of K).
    lam_min = 1.0 if K is None else float(np.linalg.eigvalsh(K).min())
    radius = np.sqrt(q_cut / lam_min) * 1.01
    pairs = agent_pairs(x, radius)
    dense = force_agent_repulsion(x, K_R2, K, q_cut=q_cut)
    assert np.count_nonzero(np.linalg.norm(dense, axis=1)) > N // 4  # not vacuous
    scale = np.abs(dense).max()
    for p in (pairs, tuple(pairs)):  # half list and plain ordered pairs
        sparse = force_agent_repulsion(x, K_R2, K, p, q_cut)
        np.testing.assert_allclose(sparse, dense, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(
        force_phase1(x, np.zeros(2), 0.99, 2.97, K_R2, K, pairs, q_cut),
        force_phase1(x, np.zeros(2), 0.99, 2.97, K_R2, K, q_cut=q_cut),
        rtol=1e-12,
        atol=1e-12 * scale,
    )


@pytest.mark.parametrize("kind", ["identity", "spd"])
def test_untruncated_repulsion_with_every_pair_equals_dense(kind: str) -> None:
    K = metric(kind)
    x = swarm(np.random.default_rng(10))
    dense = force_agent_repulsion(x, K_R2, K)
    sparse = force_agent_repulsion(x, K_R2, K, agent_pairs(x, 1e3))
    np.testing.assert_allclose(sparse, dense, rtol=1e-10, atol=1e-12 * np.abs(dense).max())


@pytest.mark.parametrize("kind", ["identity", "spd"])
def test_local_attraction_sparse_equals_dense(kind: str) -> None:
    K = metric(kind)
    rng = np.random.default_rng(11)
    slots = rectangle(10, 20, 2.0).slots(np.array([1.0, -2.0]))
    x = slots + rng.normal(size=slots.shape) * 1.5
    dense = force_local_attraction(x, slots, K_A2, K)
    every = force_local_attraction(x, slots, K_A2, K, agent_slot_pairs(x, slots, 1e3))
    np.testing.assert_allclose(every, dense, rtol=1e-10, atol=1e-13)
    if K is None:
        # At the controllers' range each dropped well contributes at most
        # k r exp(-r²/2) ≤ k R exp(-R²/2) (decreasing beyond r = 1).
        cut = force_local_attraction(
            x, slots, K_A2, K, agent_slot_pairs(x, slots, LOCAL_WELL_RANGE)
        )
        R = LOCAL_WELL_RANGE
        bound = len(slots) * K_A2 * R * np.exp(-(R**2) / 2)
        assert np.abs(cut - dense).max() <= bound
        assert np.abs(dense).max() > 100 * bound


def test_phase2_sparse_equals_dense_with_covering_lists() -> None:
    rng = np.random.default_rng(12)
    slots = rectangle(10, 20, 4.0).slots(np.zeros(2))
    x = slots + rng.normal(size=slots.shape) * 0.5
    dense = force_phase2(x, slots, K_A2, K_R2)
    sparse = force_phase2(
        x, slots, K_A2, K_R2, pairs=agent_pairs(x, 1e3), slot_pairs=agent_slot_pairs(x, slots, 1e3)
    )
    np.testing.assert_allclose(sparse, dense, rtol=1e-10, atol=1e-12)


def test_nearest_slot_tree_equals_dense() -> None:
    rng = np.random.default_rng(13)
    slots = ring(150, 30.0).slots(np.array([2.0, 3.0]))
    x = rng.uniform(-40, 40, size=(150, 2))
    tree = force_nearest_slot(x, slots, 0.99)  # one large swarm: k-d tree
    dense = force_nearest_slot(x[None], slots, 0.99)[0]  # batch of one: all pairs
    np.testing.assert_array_equal(tree, dense)


def test_scatter_sum() -> None:
    rng = np.random.default_rng(14)
    idx = rng.integers(0, 7, size=40)
    vals = rng.normal(size=(40, 3))
    expected = np.zeros((7, 3))
    np.add.at(expected, idx, vals)
    np.testing.assert_allclose(scatter_sum(idx, vals, 7), expected, rtol=1e-14, atol=1e-15)


def test_mapf_assigned_tick_is_the_same_sparse_and_dense(monkeypatch) -> None:
    """Its truncated repulsion makes the neighbour-list controller exact."""
    rng = np.random.default_rng(15)
    form = rectangle(10, 20, 4.0)
    leader = np.array([1.0, 2.0])
    x = form.slots(leader) + rng.normal(size=(form.n, 2)) * 1.2
    out = {}
    for name, dense_max in (("sparse", methods.DENSE_MAX), ("dense", 10**9)):
        monkeypatch.setattr(methods, "DENSE_MAX", dense_max)
        ctrl = make_controller("mapf-assigned", form, ControlConfig())
        ctrl.phase = np.array(2, dtype=np.int8)
        ctrl.assigned = np.arange(form.n)
        ctrl.next_renewal = np.array(np.inf)
        out[name] = ctrl.velocity(x, leader, np.zeros(2), 0.0)
    np.testing.assert_allclose(out["sparse"], out["dense"], rtol=1e-12, atol=1e-14)


def test_caches_are_their_owners_own() -> None:
    """Two controllers never see each other's trees: the cache is an object each owns,
    not a hidden per-thread one."""
    x = swarm(np.random.default_rng(13))
    a, b = NeighbourCache(), NeighbourCache()
    agent_pairs(x, 4.0, a)
    assert len(a.entries) == 1 and not b.entries
    f = rectangle(10, 20, 2.0)
    c1 = make_controller("mapf-assigned", f, ControlConfig())
    c2 = make_controller("mapf-assigned", f, ControlConfig())
    assert c1.neighbours is not c2.neighbours
