"""Task functions (eqs. 6–8) and their gradients.

Each task is a potential of the displacement ``e = x - x_s`` from a source ``x_s``,
weighted by the matrix ``K`` (eq. 6). All functions broadcast over leading axes, so
one call evaluates every (agent, source) pair at once. ``K`` is ``None`` for the
identity, which skips the matrix product on the hot path.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Smallest quadratic form used in the repulsive task, so that coincident points
#: give a large but finite force instead of a division by zero.
Q_FLOOR = 1e-12


def norm(v: Array, keepdims: bool = False) -> Array:
    """``|v|`` over the last axis: ``np.linalg.norm(v, axis=-1)``'s own arithmetic (the
    root of the squares summed in the same order, so bit for bit the same) without its
    argument handling, which is most of its cost on the 2- and 3-vectors of a step."""
    return np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=keepdims))


def weighted(e: Array, K: Array | None) -> Array:
    """``K e`` for every displacement in ``e`` (shape ``(..., d)``)."""
    return e if K is None else e @ K.T


def quadratic_form(e: Array, K: Array | None) -> Array:
    """``eᵀ K e`` for every displacement in ``e``; shape ``e.shape[:-1]``."""
    return np.einsum("...i,...i->...", e, weighted(e, K))


def pair_sum(x: Array, sources: Array, w: Array, K: Array | None = None) -> Array:
    """``Σ_j w_ij K (x_i - s_j)`` for ``x`` ``(..., n, d)``, sources ``(..., m, d)``, ``w`` ``(..., n, m)``.

    Every task gradient is ``w(q) K e`` (see the ``slope_*`` functions), so the sum over
    sources factors into ``x_i Σ_j w_ij - Σ_j w_ij s_j``: one matrix product instead of
    an ``(n, m, d)`` temporary, which is what makes dense sums cheap for Monte Carlo
    batches. A weight on a zero displacement (an agent's own term) must be zero.
    """
    total = x * w.sum(axis=-1)[..., None] - w @ sources
    return weighted(total, K)


def pair_quadratic_form(x: Array, sources: Array, K: Array | None = None) -> Array:
    """``q_ij = (x_i - s_j)ᵀ K (x_i - s_j)`` for every pair; ``(..., n, m)``.

    In the plane with ``K = I`` the two squared components are added directly, without
    the ``(..., n, m, 2)`` displacement array: 3-4x faster for Monte Carlo batches and
    bit for bit the same as the einsum (a sum of two terms has one rounding).
    """
    if K is None and x.shape[-1] == 2 and sources.shape[-1] == 2:
        q = x[..., :, None, 0] - sources[..., None, :, 0]
        e1 = x[..., :, None, 1] - sources[..., None, :, 1]
        q *= q
        e1 *= e1
        q += e1
        return q
    return quadratic_form(x[..., :, None, :] - sources[..., None, :, :], K)


# Each task is a function of q = eᵀKe. Its gradient is ``slope(q) · K e``.


def f_ga(x: Array, xs: Array, K: Array | None = None) -> Array:
    """Global attractive task, eq. 6: ``½ (x - x_s)ᵀ K (x - x_s)``."""
    return 0.5 * quadratic_form(x - xs, K)


def grad_f_ga(x: Array, xs: Array, K: Array | None = None) -> Array:
    """∂f_ga/∂x = K (x - x_s)."""
    return weighted(x - xs, K)


def f_la(x: Array, xs: Array, K: Array | None = None) -> Array:
    """Local attractive task, eq. 7: ``-exp(-½ (x - x_s)ᵀ K (x - x_s))``."""
    return -np.exp(-0.5 * quadratic_form(x - xs, K))


def slope_la(q: Array) -> Array:
    """∂f_la/∂x = exp(-q/2) K e."""
    return np.exp(-0.5 * q)


def grad_f_la(x: Array, xs: Array, K: Array | None = None) -> Array:
    e = x - xs
    return slope_la(quadratic_form(e, K))[..., None] * weighted(e, K)


def f_lr(x: Array, xs: Array, K: Array | None = None) -> Array:
    """Local repulsive task, eq. 8: ``1 / (2 (x - x_s)ᵀ K (x - x_s))``."""
    return 0.5 / np.maximum(quadratic_form(x - xs, K), Q_FLOOR)


def slope_lr(q: Array) -> Array:
    """∂f_lr/∂x = -K e / q²."""
    q = np.maximum(q, Q_FLOOR)
    if not isinstance(q, np.ndarray):  # a scalar
        return -1.0 / (q * q)
    q *= q  # in place: same arithmetic as -1 / (q q), one temporary fewer
    return np.divide(-1.0, q, out=q)


def grad_f_lr(x: Array, xs: Array, K: Array | None = None) -> Array:
    e = x - xs
    return slope_lr(quadratic_form(e, K))[..., None] * weighted(e, K)


def f_lr_truncated(x: Array, xs: Array, q_cut: float, K: Array | None = None) -> Array:
    """Eq. 8 shifted so that it and its gradient vanish at ``eᵀKe = q_cut``.

    ``1/(2q) + q/(2 q_c²) - 1/q_c`` for ``q < q_c``, else 0. Used by ``mapf-assigned``:
    a repulsion that is exactly zero once agents sit at their slots leaves no
    equilibrium offset, and its finite range lets a neighbour list replace the
    all-pairs sum.
    """
    q = np.maximum(quadratic_form(x - xs, K), Q_FLOOR)
    value = 0.5 / q + 0.5 * q / q_cut**2 - 1.0 / q_cut
    return np.where(q < q_cut, value, 0.0)


def slope_lr_truncated(q: Array, q_cut: float) -> Array:
    """∂f/∂x = -K e (1/q² - 1/q_c²) inside the cut-off, 0 outside."""
    q = np.maximum(q, Q_FLOOR)
    return np.where(q < q_cut, 1.0 / q_cut**2 - 1.0 / (q * q), 0.0)


def grad_f_lr_truncated(x: Array, xs: Array, q_cut: float, K: Array | None = None) -> Array:
    e = x - xs
    return slope_lr_truncated(quadratic_form(e, K), q_cut)[..., None] * weighted(e, K)
