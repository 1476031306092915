"""Task functions (eqs. 6–8), their gradients and the pairwise helpers."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.tasks import (
    f_ga,
    f_la,
    f_lr,
    f_lr_truncated,
    grad_f_ga,
    grad_f_la,
    grad_f_lr,
    grad_f_lr_truncated,
    pair_quadratic_form,
    pair_sum,
    quadratic_form,
)

H = 1e-6


def random_spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.5 * np.eye(d)


def metric(kind: str, rng: np.random.Generator, d: int) -> np.ndarray | None:
    return None if kind == "identity" else random_spd(rng, d)


def numeric_grad(f, x: np.ndarray) -> np.ndarray:
    """Central differences of a row-wise function ``f`` (shape ``(N, d)`` -> ``(N,)``)."""
    g = np.empty_like(x)
    for k in range(x.shape[-1]):
        step = np.zeros(x.shape[-1])
        step[k] = H
        g[..., k] = (f(x + step) - f(x - step)) / (2 * H)
    return g


def points_away_from(rng: np.random.Generator, xs: np.ndarray, n: int, r_min: float, r_max: float):
    d = xs.shape[-1]
    direction = rng.normal(size=(n, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return xs + direction * rng.uniform(r_min, r_max, size=(n, 1))


def qform(e: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    Km = np.eye(e.shape[-1]) if K is None else K
    return np.einsum("...i,ij,...j->...", e, Km, e)


DIMS = [2, 3]
METRICS = ["identity", "spd"]


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_values_match_closed_forms(d: int, kind: str) -> None:
    rng = np.random.default_rng(10 + d)
    K = metric(kind, rng, d)
    xs = rng.normal(size=d)
    x = points_away_from(rng, xs, 50, 0.3, 3.0)
    q = qform(x - xs, K)
    np.testing.assert_allclose(quadratic_form(x - xs, K), q, rtol=1e-12)
    np.testing.assert_allclose(f_ga(x, xs, K), 0.5 * q, rtol=1e-12)
    np.testing.assert_allclose(f_la(x, xs, K), -np.exp(-0.5 * q), rtol=1e-12)
    np.testing.assert_allclose(f_lr(x, xs, K), 1.0 / (2.0 * q), rtol=1e-12)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
@pytest.mark.parametrize(
    ("f", "grad"),
    [(f_ga, grad_f_ga), (f_la, grad_f_la), (f_lr, grad_f_lr)],
    ids=["ga", "la", "lr"],
)
def test_gradients_match_finite_differences(d: int, kind: str, f, grad) -> None:
    rng = np.random.default_rng(100 + d)
    K = metric(kind, rng, d)
    xs = rng.normal(size=d)
    x = points_away_from(rng, xs, 40, 0.5, 3.0)
    expected = numeric_grad(lambda p: f(p, xs, K), x)
    got = grad(x, xs, K)
    assert got.shape == x.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_truncated_gradient_matches_finite_differences(d: int, kind: str) -> None:
    rng = np.random.default_rng(200 + d)
    K = metric(kind, rng, d)
    xs = rng.normal(size=d)
    x = points_away_from(rng, xs, 80, 0.5, 3.0)
    q_cut = float(np.median(qform(x - xs, K)))
    q = qform(x - xs, K)
    # Stay off the cut-off itself, where only the first derivative is continuous.
    x = x[np.abs(q - q_cut) > 1e-3 * q_cut]
    expected = numeric_grad(lambda p: f_lr_truncated(p, xs, q_cut, K), x)
    got = grad_f_lr_truncated(x, xs, q_cut, K)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-8)
    inside = qform(x - xs, K) < q_cut
    assert inside.any() and (~inside).any()
    assert np.all(np.linalg.norm(got[inside], axis=1) > 0)


@pytest.mark.parametrize("kind", METRICS)
def test_truncated_value_closed_form_inside(kind: str) -> None:
    rng = np.random.default_rng(3)
    K = metric(kind, rng, 2)
    xs = np.array([0.3, -0.2])
    x = points_away_from(rng, xs, 30, 0.2, 1.0)
    q = qform(x - xs, K)
    q_cut = 1.5 * q.max()
    # 1/(2q) + q/(2 qc²) - 1/qc = (qc - q)² / (2 q qc²) > 0.
    np.testing.assert_allclose(
        f_lr_truncated(x, xs, q_cut, K), (q_cut - q) ** 2 / (2 * q * q_cut**2), rtol=1e-10
    )
    # Inside the cut-off it differs from eq. 8 only by an affine function of q.
    np.testing.assert_allclose(
        f_lr_truncated(x, xs, q_cut, K) - f_lr(x, xs, K),
        0.5 * q / q_cut**2 - 1.0 / q_cut,
        rtol=1e-9,
        atol=1e-12,
    )


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_truncated_zero_beyond_cutoff(d: int, kind: str) -> None:
    rng = np.random.default_rng(300 + d)
    K = metric(kind, rng, d)
    xs = rng.normal(size=d)
    x = points_away_from(rng, xs, 200, 0.1, 4.0)
    q_cut = float(np.median(qform(x - xs, K)))
    outside = qform(x - xs, K) >= q_cut
    assert outside.sum() >= 100 and (~outside).sum() >= 99
    value = f_lr_truncated(x, xs, q_cut, K)
    grad = grad_f_lr_truncated(x, xs, q_cut, K)
    assert np.all(value[outside] == 0.0)
    assert np.all(grad[outside] == 0.0)
    assert np.all(value[~outside] > 0.0)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_truncated_continuous_at_cutoff(d: int, kind: str) -> None:
    rng = np.random.default_rng(400 + d)
    K = metric(kind, rng, d)
    xs = rng.normal(size=d)
    q_cut = 1.3
    e = rng.normal(size=(20, d))
    e /= np.sqrt(qform(e, K))[:, None]  # eᵀKe = 1
    for scale in (1 - 1e-7, 1 + 1e-7):
        x = xs + e * np.sqrt(q_cut * scale)
        assert np.all(np.abs(f_lr_truncated(x, xs, q_cut, K)) < 1e-12)
        assert np.all(np.linalg.norm(grad_f_lr_truncated(x, xs, q_cut, K), axis=1) < 1e-6)
    # Just inside, the value is small but strictly positive: the cut-off is not a step.
    x_in = xs + e * np.sqrt(q_cut * 0.9)
    assert np.all(f_lr_truncated(x_in, xs, q_cut, K) > 1e-5)


def test_repulsion_is_finite_at_coincident_points() -> None:
    x = np.zeros((1, 2))
    assert np.isfinite(f_lr(x, x)).all()
    assert np.isfinite(grad_f_lr(x, x)).all()
    assert np.isfinite(f_lr_truncated(x, x, 1.0)).all()


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", METRICS)
def test_pair_sum_equals_double_loop(d: int, kind: str) -> None:
    rng = np.random.default_rng(500 + d)
    K = metric(kind, rng, d)
    n, m = 5, 7
    x = rng.normal(size=(n, d))
    s = rng.normal(size=(m, d))
    w = rng.normal(size=(n, m))
    Km = np.eye(d) if K is None else K
    expected = np.zeros((n, d))
    for i in range(n):
        for j in range(m):
            expected[i] += w[i, j] * Km @ (x[i] - s[j])
    np.testing.assert_allclose(pair_sum(x, s, w, K), expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", METRICS)
def test_pair_sum_batched(kind: str) -> None:
    rng = np.random.default_rng(6)
    d, B, n, m = 3, 4, 5, 6
    K = metric(kind, rng, d)
    x = rng.normal(size=(B, n, d))
    s = rng.normal(size=(B, m, d))
    w = rng.normal(size=(B, n, m))
    got = pair_sum(x, s, w, K)
    for b in range(B):
        np.testing.assert_allclose(got[b], pair_sum(x[b], s[b], w[b], K), rtol=1e-12)


@pytest.mark.parametrize("kind", METRICS)
def test_pair_quadratic_form_equals_double_loop(kind: str) -> None:
    rng = np.random.default_rng(7)
    d, n, m = 3, 4, 6
    K = metric(kind, rng, d)
    x = rng.normal(size=(n, d))
    s = rng.normal(size=(m, d))
    expected = np.array([[qform(x[i] - s[j], K) for j in range(m)] for i in range(n)])
    np.testing.assert_allclose(pair_quadratic_form(x, s, K), expected, rtol=1e-12)


@pytest.mark.parametrize("kind", METRICS)
def test_pair_sum_of_slopes_is_sum_of_gradients(kind: str) -> None:
    """The factorised sum reproduces Σ_j ∇f_la(x_i, s_j): what the forces rely on."""
    from swarmctl.control.tasks import slope_la

    rng = np.random.default_rng(8)
    d, n, m = 2, 4, 5
    K = metric(kind, rng, d)
    x = rng.normal(size=(n, d))
    s = rng.normal(size=(m, d))
    w = slope_la(pair_quadratic_form(x, s, K))
    expected = sum(grad_f_la(x, s[j], K) for j in range(m))
    np.testing.assert_allclose(pair_sum(x, s, w, K), expected, rtol=1e-10, atol=1e-14)
