"""Virtual forces of the MAPF potential field (eqs. 9–14, 27–28).

Each force is the negative gradient of one potential term and is named after it.
Eqs. 27 and 28 carry a factor 2 that contradicts "= -∇U" on the same line; we use the
plain gradient (paper notes, item 2: docs/paper-notes.md#item-2). Phase 1 also gets the
inter-agent repulsion of eq. 13 (paper notes, item 3: docs/paper-notes.md#item-3): without it
motion is purely radial and agents collide.

Positions are ``(..., n, d)``. Pairwise sums are dense by default (fine for tens of
agents and for batches of Monte Carlo trials); for one large swarm pass index pairs
from :mod:`swarmctl.control.neighbours` to sum over a cut-off radius only.
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.neighbours import (
    TREE_MIN,
    IndexPairs,
    NeighbourCache,
    SymmetricPairs,
    nearest_slot_index,
    scatter_antisymmetric,
    set_diagonal,
)
from swarmctl.control.tasks import (
    Array,
    grad_f_ga,
    grad_f_lr,
    pair_quadratic_form,
    pair_sum,
    slope_la,
    slope_lr,
    slope_lr_truncated,
)


def force_global_attraction(x: Array, source: Array, k_a1: float, K: Array | None = None) -> Array:
    """F^ga = -∇U^ga, eq. 9: pulls every agent towards ``source`` (the leader in Phase 1)."""
    return -k_a1 * grad_f_ga(x, source[..., None, :], K)


def force_centre_repulsion(x: Array, centre: Array, k_r1: float, K: Array | None = None) -> Array:
    """F^lr = -∇U^lr, eq. 10: pushes every agent off the formation centre (Phase 1)."""
    return -k_r1 * grad_f_lr(x, centre[..., None, :], K)


def force_local_attraction(
    x: Array,
    slots: Array,
    k_a2: float,
    K: Array | None = None,
    pairs: IndexPairs | None = None,
) -> Array:
    """F^la = -∇U^la, eq. 12: each agent is drawn by every slot's local (Gaussian) well.

    ``slots`` is ``(..., n_slots, d)``. With ``pairs`` (agent, slot) only those terms
    are summed (unbatched ``x`` only).
    """
    if pairs is None:
        slots = np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:])
        w = slope_la(pair_quadratic_form(x, slots, K))
        return -k_a2 * pair_sum(x, slots, w, K)
    i, j = pairs
    Ke, q = _sparse_terms(x, slots, i, j, K)
    return -k_a2 * _scatter(i, slope_la(q) * Ke, x.shape[0])


def force_agent_repulsion(
    x: Array,
    k_r2: float,
    K: Array | None = None,
    pairs: IndexPairs | None = None,
    q_cut: float | None = None,
) -> Array:
    """F^lr = -∇U^lr, eq. 13: every other agent repels agent i.

    ``q_cut`` switches to the truncated repulsion (:func:`grad_f_lr_truncated`) that
    vanishes at ``eᵀKe = q_cut``. The ``j = i`` term is zero because its displacement
    is zero.
    """

    if pairs is None:
        q = pair_quadratic_form(x, x, K)
        w = slope_lr(q) if q_cut is None else slope_lr_truncated(q, q_cut)
        set_diagonal(w, 0.0)
        return -k_r2 * pair_sum(x, x, w, K)
    if isinstance(pairs, SymmetricPairs):
        i, j = pairs.i, pairs.j
    else:
        i, j = pairs
    Ke, q = _sparse_terms(x, x, i, j, K)
    w = slope_lr(q) if q_cut is None else slope_lr_truncated(q, q_cut)
    if isinstance(pairs, SymmetricPairs):
        return -k_r2 * scatter_antisymmetric(i, j, w * Ke, x.shape[0])
    return -k_r2 * _scatter(i, w * Ke, x.shape[0])


def _sparse_terms(
    x: Array, sources: Array, i: np.ndarray, j: np.ndarray, K: Array | None
) -> tuple[Array, Array]:
    """``(K e, eᵀ K e)`` for ``e = x[i] - sources[j]``, as ``(d, m)`` rows and ``(m,)``."""
    xt = np.ascontiguousarray(x.T, dtype=np.float64)
    st = xt if sources is x else np.ascontiguousarray(sources.T, dtype=np.float64)
    e = np.take(xt, i, axis=1)
    e -= np.take(st, j, axis=1)
    Ke = e if K is None else K @ e
    return Ke, np.einsum("km,km->m", e, Ke)


def _scatter(i: np.ndarray, g: Array, n: int) -> Array:
    """``out[a] = Σ_{i=a} g`` for ``g`` ``(d, m)``; ``(n, d)``."""
    out = np.empty((n, g.shape[0]))
    for k, row in enumerate(g):
        out[:, k] = np.bincount(i, weights=row, minlength=n)
    return out


def force_phase1(
    x: Array,
    leader: Array,
    k_a1: float,
    k_r1: float,
    k_r2: float,
    K: Array | None = None,
    pairs: IndexPairs | None = None,
    q_cut: float | None = None,
) -> Array:
    """F¹ = -∇U¹, eq. 27 (plain gradient) plus inter-agent repulsion (paper notes, item 3:
    docs/paper-notes.md#item-3)."""
    return (
        force_global_attraction(x, leader, k_a1, K)
        + force_centre_repulsion(x, leader, k_r1, K)
        + force_agent_repulsion(x, k_r2, K, pairs, q_cut)
    )


def force_phase2(
    x: Array,
    slots: Array,
    k_a2: float,
    k_r2: float,
    K: Array | None = None,
    pairs: IndexPairs | None = None,
    slot_pairs: IndexPairs | None = None,
) -> Array:
    """F² = -∇U², eq. 28 (plain gradient; paper notes, item 2: docs/paper-notes.md#item-2)."""
    return force_local_attraction(x, slots, k_a2, K, slot_pairs) + force_agent_repulsion(
        x, k_r2, K, pairs
    )


def force_nearest_slot(
    x: Array, slots: Array, k_g: float, cache: NeighbourCache | None = None
) -> Array:
    """FPF (model) global attraction: ``-k_g (x - x^d_nearest)`` (paper notes, item 9:
    docs/paper-notes.md#item-9).

    Non-smooth on the Voronoi boundaries between slots, which is the discontinuity the
    paper's Figure 1 blames for FPF's abrupt accelerations.
    """
    if x.ndim == 2 and slots.ndim == 2 and slots.shape[0] > TREE_MIN:
        # One large swarm: a k-d tree over the slots instead of all (agent, slot) pairs.
        return -k_g * (x - slots[nearest_slot_index(x, slots, cache)])
    slots = np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:])
    nearest = pair_quadratic_form(x, slots).argmin(axis=-1)
    target = np.take_along_axis(slots, nearest[..., None], axis=-2)
    return -k_g * (x - target)


def force_assigned_slot(x: Array, targets: Array, k_a: float) -> Array:
    """``mapf-assigned`` Phase-2 attraction: each agent towards its own slot."""
    return -k_a * (x - targets)
