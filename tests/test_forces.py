"""Virtual forces (eqs. 9–14, 27–28) against finite differences of their potentials."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.forces import (
    force_agent_repulsion,
    force_assigned_slot,
    force_centre_repulsion,
    force_global_attraction,
    force_local_attraction,
    force_nearest_slot,
    force_phase1,
    force_phase2,
)
from swarmctl.control.neighbours import agent_pairs, agent_slot_pairs

H = 1e-6
# Paper gains (section 4).
K_A1, K_R1, K_A2, K_R2 = 0.99, 2.97, 0.99, 2.30
PAPER_SLOTS = np.array([[-2.0, -2.0], [-2.0, 2.0], [2.0, -2.0], [2.0, 2.0]])
EPS = 0.059


def random_spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.5 * np.eye(d)


def metric(kind: str, rng: np.random.Generator, d: int) -> np.ndarray | None:
    return None if kind == "identity" else random_spd(rng, d)


def qform(e: np.ndarray, K: np.ndarray | None) -> float:
    Km = np.eye(e.shape[-1]) if K is None else K
    return float(e @ Km @ e)


# Potentials written out independently of swarmctl.control.tasks.
def u_ga(xi, src, K):
    return 0.5 * qform(xi - src, K)


def u_la(xi, src, K):
    return -np.exp(-0.5 * qform(xi - src, K))


def u_lr(xi, src, K):
    return 0.5 / qform(xi - src, K)


def u_lr_trunc(xi, src, K, q_cut):
    q = qform(xi - src, K)
    return 0.5 / q + 0.5 * q / q_cut**2 - 1.0 / q_cut if q < q_cut else 0.0


def agent_potential_gradients(potential, x: np.ndarray) -> np.ndarray:
    """∂U_i/∂x_i for every agent i by central differences (others held fixed)."""
    n, d = x.shape
    g = np.zeros_like(x)
    for i in range(n):
        for k in range(d):
            xp, xm = x.copy(), x.copy()
            xp[i, k] += H
            xm[i, k] -= H
            g[i, k] = (potential(i, xp) - potential(i, xm)) / (2 * H)
    return g


def spread_points(rng: np.random.Generator, n: int, d: int, min_sep: float = 0.8) -> np.ndarray:
    while True:
        x = rng.uniform(-3, 3, size=(n, d))
        diff = x[:, None] - x[None]
        dist = np.linalg.norm(diff, axis=-1) + np.eye(n) * 1e9
        if dist.min() > min_sep:
            return x


DIMS = [2, 3]
METRICS = ["identity", "spd"]


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_global_attraction_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(d)
    K = metric(kind, rng, d)
    x = rng.normal(size=(5, d)) * 2
    src = rng.normal(size=d)
    expected = -agent_potential_gradients(lambda i, y: K_A1 * u_ga(y[i], src, K), x)
    np.testing.assert_allclose(force_global_attraction(x, src, K_A1, K), expected, rtol=1e-6)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_centre_repulsion_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(10 + d)
    K = metric(kind, rng, d)
    src = rng.normal(size=d)
    x = src + spread_points(rng, 5, d)
    x = x[np.linalg.norm(x - src, axis=1) > 0.5]
    expected = -agent_potential_gradients(lambda i, y: K_R1 * u_lr(y[i], src, K), x)
    got = force_centre_repulsion(x, src, K_R1, K)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
    # Repulsion points away from the centre (in the K metric).
    Km = np.eye(d) if K is None else K
    assert np.all(np.einsum("ni,ij,nj->n", got, Km, x - src) > 0)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_local_attraction_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(20 + d)
    K = metric(kind, rng, d)
    x = rng.normal(size=(4, d)) * 1.5
    slots = rng.normal(size=(6, d)) * 1.5

    def pot(i, y):
        return 1.0 + K_A2 * sum(u_la(y[i], s, K) for s in slots)  # eq. 12

    expected = -agent_potential_gradients(pot, x)
    np.testing.assert_allclose(
        force_local_attraction(x, slots, K_A2, K), expected, rtol=1e-6, atol=1e-10
    )


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_agent_repulsion_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(30 + d)
    K = metric(kind, rng, d)
    x = spread_points(rng, 5, d)
    n = len(x)

    def pot(i, y):
        return K_R2 * sum(u_lr(y[i], y[j], K) for j in range(n) if j != i)  # eq. 13

    expected = -agent_potential_gradients(pot, x)
    np.testing.assert_allclose(force_agent_repulsion(x, K_R2, K), expected, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_truncated_agent_repulsion_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(40 + d)
    K = metric(kind, rng, d)
    x = spread_points(rng, 6, d)
    n = len(x)
    q = np.array([[qform(x[i] - x[j], K) for j in range(n)] for i in range(n)])
    q_cut = float(np.median(q[~np.eye(n, dtype=bool)]))
    if np.any(np.abs(q - q_cut)[~np.eye(n, dtype=bool)] < 1e-3):
        q_cut *= 1.01

    def pot(i, y):
        return K_R2 * sum(u_lr_trunc(y[i], y[j], K, q_cut) for j in range(n) if j != i)

    expected = -agent_potential_gradients(pot, x)
    got = force_agent_repulsion(x, K_R2, K, q_cut=q_cut)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
    # Some pairs are beyond the cut-off, so it differs from the untruncated force.
    assert not np.allclose(got, force_agent_repulsion(x, K_R2, K))


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_phase1_force_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(50 + d)
    K = metric(kind, rng, d)
    leader = rng.normal(size=d)
    x = leader + spread_points(rng, 4, d)
    x = x[np.linalg.norm(x - leader, axis=1) > 0.5]
    n = len(x)

    def pot(i, y):  # U¹ + inter-agent term, paper notes, item 3 (docs/paper-notes.md#item-3)
        return (
            K_A1 * u_ga(y[i], leader, K)
            + K_R1 * u_lr(y[i], leader, K)
            + K_R2 * sum(u_lr(y[i], y[j], K) for j in range(n) if j != i)
        )

    expected = -agent_potential_gradients(pot, x)
    np.testing.assert_allclose(
        force_phase1(x, leader, K_A1, K_R1, K_R2, K), expected, rtol=1e-5, atol=1e-9
    )


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_phase2_force_is_minus_gradient(d: int, kind: str) -> None:
    rng = np.random.default_rng(60 + d)
    K = metric(kind, rng, d)
    x = spread_points(rng, 4, d)
    slots = rng.normal(size=(4, d)) * 2
    n = len(x)

    def pot(i, y):
        return (
            1.0
            + K_A2 * sum(u_la(y[i], s, K) for s in slots)
            + K_R2 * sum(u_lr(y[i], y[j], K) for j in range(n) if j != i)
        )

    expected = -agent_potential_gradients(pot, x)
    np.testing.assert_allclose(
        force_phase2(x, slots, K_A2, K_R2, K), expected, rtol=1e-5, atol=1e-9
    )


@pytest.mark.parametrize("kind", METRICS)
def test_batched_equals_loop(kind: str) -> None:
    rng = np.random.default_rng(70)
    B, n, d = 5, 4, 3
    K = metric(kind, rng, d)
    x = rng.uniform(-4, 4, size=(B, n, d))
    leader = rng.normal(size=(B, d))
    slots_b = rng.normal(size=(B, n, d)) * 2
    slots_shared = rng.normal(size=(n, d)) * 2
    f1 = force_phase1(x, leader, K_A1, K_R1, K_R2, K)
    f1t = force_phase1(x, leader, K_A1, K_R1, K_R2, K, q_cut=4.0)
    f2 = force_phase2(x, slots_b, K_A2, K_R2, K)
    f2s = force_phase2(x, slots_shared, K_A2, K_R2, K)
    fg = force_global_attraction(x, leader, K_A1, K)
    fc = force_centre_repulsion(x, leader, K_R1, K)
    fn = force_nearest_slot(x, slots_shared, 0.3)
    assert f1.shape == f2.shape == f2s.shape == fn.shape == (B, n, d)
    for b in range(B):
        np.testing.assert_allclose(f1[b], force_phase1(x[b], leader[b], K_A1, K_R1, K_R2, K))
        np.testing.assert_allclose(
            f1t[b], force_phase1(x[b], leader[b], K_A1, K_R1, K_R2, K, q_cut=4.0)
        )
        np.testing.assert_allclose(f2[b], force_phase2(x[b], slots_b[b], K_A2, K_R2, K))
        np.testing.assert_allclose(f2s[b], force_phase2(x[b], slots_shared, K_A2, K_R2, K))
        np.testing.assert_allclose(fg[b], force_global_attraction(x[b], leader[b], K_A1, K))
        np.testing.assert_allclose(fc[b], force_centre_repulsion(x[b], leader[b], K_R1, K))
        np.testing.assert_allclose(fn[b], force_nearest_slot(x[b], slots_shared, 0.3))


def test_batched_with_two_leading_axes() -> None:
    rng = np.random.default_rng(71)
    x = rng.uniform(-4, 4, size=(2, 3, 4, 2))
    slots = PAPER_SLOTS
    got = force_phase2(x, slots, K_A2, K_R2)
    for a in range(2):
        for b in range(3):
            np.testing.assert_allclose(got[a, b], force_phase2(x[a, b], slots, K_A2, K_R2))


def test_neighbour_pairs_reproduce_dense_sums() -> None:
    rng = np.random.default_rng(72)
    x = spread_points(rng, 8, 2, min_sep=0.3)
    slots = rng.normal(size=(8, 2)) * 2
    pairs = agent_pairs(x, 100.0)  # every pair
    slot_pairs = agent_slot_pairs(x, slots, 100.0)
    np.testing.assert_allclose(
        force_agent_repulsion(x, K_R2, pairs=pairs), force_agent_repulsion(x, K_R2), rtol=1e-10
    )
    np.testing.assert_allclose(
        force_agent_repulsion(x, K_R2, pairs=pairs, q_cut=3.0),
        force_agent_repulsion(x, K_R2, q_cut=3.0),
        rtol=1e-10,
        atol=1e-14,
    )
    np.testing.assert_allclose(
        force_phase2(x, slots, K_A2, K_R2, pairs=pairs, slot_pairs=slot_pairs),
        force_phase2(x, slots, K_A2, K_R2),
        rtol=1e-10,
        atol=1e-14,
    )


def square(radius: float, phase: float = np.pi / 4) -> np.ndarray:
    a = phase + np.pi / 2 * np.arange(4)
    return radius * np.column_stack([np.cos(a), np.sin(a)])


def gradient_flow(force, x: np.ndarray, dt: float, steps: int) -> np.ndarray:
    for _ in range(steps):
        x = x + dt * force(x)
    return x


def assert_regular_square(x: np.ndarray, centre: np.ndarray, radius: float, tol: float) -> None:
    r = np.linalg.norm(x - centre, axis=1)
    np.testing.assert_allclose(r, radius, atol=tol)
    np.testing.assert_allclose(x.mean(axis=0), centre, atol=tol)
    angles = np.sort(np.arctan2(x[:, 1] - centre[1], x[:, 0] - centre[0]))
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * np.pi]]))
    np.testing.assert_allclose(gaps, np.pi / 2, atol=tol)


def test_phase1_equilibrium_ring_radius_with_inter_agent_term() -> None:
    """Paper notes, item 4 (docs/paper-notes.md#item-4): a regular n-gon settles where
    k_a1 r⁴ = k_r1 + k_r2 (n² − 1)/24."""
    n = 4
    r_expected = ((K_R1 + K_R2 * (n**2 - 1) / 24) / K_A1) ** 0.25
    assert r_expected == pytest.approx(1.45, abs=0.005)
    leader = np.array([0.7, -1.2])
    rng = np.random.default_rng(80)
    x0 = leader + square(3.0) + rng.normal(scale=0.15, size=(4, 2))  # slightly irregular
    x = gradient_flow(lambda y: force_phase1(y, leader, K_A1, K_R1, K_R2), x0, 0.01, 3000)
    assert_regular_square(x, leader, r_expected, tol=1e-4)
    # It is an equilibrium: the force has vanished.
    assert np.abs(force_phase1(x, leader, K_A1, K_R1, K_R2)).max() < 1e-5


def test_phase1_equilibrium_radius_without_inter_agent_term() -> None:
    """Paper notes, item 4 (docs/paper-notes.md#item-4): without eq. 13 in Phase 1,
    r = (k_r1/k_a1)^¼, not √(k_r1/k_a1)."""
    r_expected = (K_R1 / K_A1) ** 0.25
    leader = np.zeros(2)
    x = gradient_flow(
        lambda y: force_phase1(y, leader, K_A1, K_R1, 0.0), leader + square(3.0), 0.01, 1500
    )
    assert_regular_square(x, leader, r_expected, tol=1e-6)
    assert not np.isclose(r_expected, np.sqrt(K_R1 / K_A1), atol=0.1)


def test_phase2_equilibrium_offset_is_below_tolerance() -> None:
    """Paper notes, item 2 (docs/paper-notes.md#item-2): with the plain gradient the settled
    offset is ≈ 0.0588 < ε = 0.059."""
    centre = np.array([3.0, -1.0])
    slots = centre + PAPER_SLOTS
    x = gradient_flow(lambda y: force_phase2(y, slots, K_A2, K_R2), slots.copy(), 0.05, 2000)
    offset = np.linalg.norm(x - slots, axis=1)
    assert np.all((offset > 0.0585) & (offset < 0.0592)), offset
    assert np.all(offset < EPS)
    # Pushed outwards, away from the other agents.
    assert np.all(np.einsum("ni,ni->n", x - slots, slots - centre) > 0)
    assert np.abs(force_phase2(x, slots, K_A2, K_R2)).max() < 1e-8


def test_force_nearest_slot_is_discontinuous_across_voronoi_boundary() -> None:
    slots = np.array([[-2.0, 0.0], [2.0, 0.0]])
    k_g = 0.5
    left = np.array([[-1e-9, 0.5]])
    right = np.array([[1e-9, 0.5]])
    f_left = force_nearest_slot(left, slots, k_g)[0]
    f_right = force_nearest_slot(right, slots, k_g)[0]
    np.testing.assert_allclose(f_left, -k_g * (left[0] - slots[0]), atol=1e-12)
    np.testing.assert_allclose(f_right, -k_g * (right[0] - slots[1]), atol=1e-12)
    # A jump of k_g · |slot separation| for a 2e-9 move.
    assert np.linalg.norm(f_left - f_right) == pytest.approx(k_g * 4.0, rel=1e-6)


def test_force_nearest_slot_targets_the_nearest_slot() -> None:
    rng = np.random.default_rng(81)
    x = rng.uniform(-5, 5, size=(20, 3))
    slots = rng.uniform(-3, 3, size=(5, 3))
    got = force_nearest_slot(x, slots, 0.7)
    for i in range(len(x)):
        j = np.argmin(np.linalg.norm(slots - x[i], axis=1))
        np.testing.assert_allclose(got[i], -0.7 * (x[i] - slots[j]))


def test_force_assigned_slot() -> None:
    x = np.array([[1.0, 2.0], [-1.0, 0.5]])
    targets = np.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(force_assigned_slot(x, targets, 2.0), [[-2.0, -4.0], [4.0, 1.0]])
