"""Virtual forces of the MAPF potential field (eqs. 9–14, 27–28).

Each force is the negative gradient of one potential term and is named after it.
Eqs. 27 and 28 carry a factor 2 that contradicts "= -∇U" on the same line; we use the
plain gradient (NOTES item 2). Phase 1 also gets the inter-agent repulsion of eq. 13
(NOTES item 3): without it motion is purely radial and agents collide.

Positions are ``(..., n, d)``. Pairwise sums are dense by default (fine for tens of
agents and for batches of Monte Carlo trials); for one large swarm pass index pairs
from :mod:`swarmctl.control.neighbours` to sum over a cut-off radius only.
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.neighbours import IndexPairs, scatter_sum
from swarmctl.control.tasks import (
    Array,
    grad_f_ga,
    grad_f_la,
    grad_f_lr,
    grad_f_lr_truncated,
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
    return -k_a2 * scatter_sum(i, grad_f_la(x[i], slots[j], K), x.shape[0])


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
        n = x.shape[-2]
        w[..., np.arange(n), np.arange(n)] = 0.0
        return -k_r2 * pair_sum(x, x, w, K)
    i, j = pairs
    g = grad_f_lr(x[i], x[j], K) if q_cut is None else grad_f_lr_truncated(x[i], x[j], q_cut, K)
    return -k_r2 * scatter_sum(i, g, x.shape[0])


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
    """F¹ = -∇U¹, eq. 27 (plain gradient) plus inter-agent repulsion (NOTES item 3)."""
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
    """F² = -∇U², eq. 28 (plain gradient, NOTES item 2)."""
    return force_local_attraction(x, slots, k_a2, K, slot_pairs) + force_agent_repulsion(
        x, k_r2, K, pairs
    )


def force_nearest_slot(x: Array, slots: Array, k_g: float) -> Array:
    """FPF (model) global attraction: ``-k_g (x - x^d_nearest)`` (NOTES item 9).

    Non-smooth on the Voronoi boundaries between slots, which is the discontinuity the
    paper's Figure 1 blames for FPF's abrupt accelerations.
    """
    slots = np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:])
    diff = x[..., :, None, :] - slots[..., None, :, :]
    nearest = np.einsum("...i,...i->...", diff, diff).argmin(axis=-1)
    target = np.take_along_axis(slots, nearest[..., None], axis=-2)
    return -k_g * (x - target)


def force_assigned_slot(x: Array, targets: Array, k_a: float) -> Array:
    """``mapf-assigned`` Phase-2 attraction: each agent towards its own slot."""
    return -k_a * (x - targets)
