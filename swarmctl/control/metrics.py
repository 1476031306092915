"""Measures of a formation shared by the simulator and the live bridge.

The paper's goal (eq. 3) bounds the *sum* of tracking errors by ε, which no method can
hold (the equilibrium sum is ≈ 0.235 on the paper setup: paper notes, item 7,
docs/paper-notes.md#item-7), so success is judged per agent: every tracking error ≤ ε and
every slot held by exactly one agent.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.control.neighbours import TREE_MIN, NeighbourCache, nearest_neighbour_distance
from swarmctl.control.tasks import Array

#: Relative margin within which a k-d tree's nearest slot is a near tie, and the exact
#: distances decide (the tree only finds candidates; the values are computed as
#: :func:`slot_distances` computes them).
NEAR_TIE = 1e-9


def slot_distances(x: Array, slots: Array) -> Array:
    """``|x_i - x^d_j|`` for every agent i and slot j; ``(..., n, m)``."""
    diff = x[..., :, None, :] - slots[..., None, :, :]
    return np.sqrt(np.einsum("...i,...i->...", diff, diff))


def tracking_error(x: Array, slots: Array) -> Array:
    """Eq. 4: each agent's distance to its nearest slot; ``(..., n)``."""
    return slot_distances(x, slots).min(axis=-1)


def nearest_slot(x: Array, slots: Array) -> Array:
    """Index of each agent's nearest slot; ``(..., n)``."""
    return slot_distances(x, slots).argmin(axis=-1)


def slots_uniquely_held(x: Array, slots: Array) -> Array:
    """Whether the agent → nearest slot map is one-to-one; shape ``x.shape[:-2]``."""
    idx = np.sort(nearest_slot(x, slots), axis=-1)
    return np.all(idx[..., 1:] != idx[..., :-1], axis=-1)


def nearest_slot_distance(x: Array, slots: Array) -> tuple[Array, Array]:
    """``(slot_distances(x, slots).min(-1), .argmin(-1))`` for one swarm ``x`` ``(n, d)``,
    bit for bit, without the ``(n, m)`` matrix when the swarm is large.

    A k-d tree over the slots gives each agent its two nearest candidates; the distance
    to each is then computed as :func:`slot_distances` does. An agent whose two
    candidates are a near tie (to :data:`NEAR_TIE`), and any swarm with a non-finite
    coordinate, gets the whole row of exact distances, so the minimum and the first
    index holding it are the dense computation's.
    """
    x = np.asarray(x, dtype=float)
    slots = np.asarray(slots, dtype=float)
    n, m = x.shape[0], slots.shape[0]
    if x.ndim != 2 or slots.ndim != 2 or m <= TREE_MIN or n == 0:
        dist = slot_distances(x, slots)
        return dist.min(axis=-1), dist.argmin(axis=-1)
    if not (np.isfinite(x).all() and np.isfinite(slots).all()):
        dist = slot_distances(x, slots)
        return dist.min(axis=-1), dist.argmin(axis=-1)
    tree = cKDTree(slots, balanced_tree=False, compact_nodes=False)
    near, cand = tree.query(x, k=2)
    diff = x[:, None, :] - slots[cand]  # (n, 2, d): as slot_distances computes it
    exact = np.sqrt(np.einsum("...i,...i->...", diff, diff))
    scale = 1.0 + max(float(np.abs(x).max()), float(np.abs(slots).max()))
    margin = NEAR_TIE * (near[:, 0] + scale)
    # The second candidate clearly farther: the first is the nearest (no other slot can
    # tie it: all others are at least as far as the second, by the tree).
    clear = near[:, 1] - near[:, 0] > 2.0 * margin
    errors = exact[:, 0].copy()
    index = cand[:, 0].astype(np.intp)
    unclear = np.flatnonzero(~clear)
    if unclear.size:
        rows = slot_distances(x[unclear], slots)
        errors[unclear] = rows.min(axis=-1)
        index[unclear] = rows.argmin(axis=-1)
    return errors, index


def formation_status(x: Array, slots: Array, eps: float) -> tuple[Array, Array]:
    """``(tracking errors, reached)`` from one distance computation.

    Reached is the per-agent success of paper notes, item 7 (docs/paper-notes.md#item-7):
    every error ≤ ε and every slot held by exactly one agent.
    """
    if np.ndim(x) == 2 and np.ndim(slots) == 2 and np.shape(slots)[0] > TREE_MIN:
        errors, nearest = nearest_slot_distance(x, slots)
        held = np.sort(nearest)
        unique = bool(np.all(held[1:] != held[:-1]))
        return errors, np.all(errors <= eps) & unique
    dist = slot_distances(x, slots)
    errors = dist.min(axis=-1)
    held = np.sort(dist.argmin(axis=-1), axis=-1)
    unique = np.all(held[..., 1:] != held[..., :-1], axis=-1)
    return errors, np.all(errors <= eps, axis=-1) & unique


def formation_reached(x: Array, slots: Array, eps: float) -> Array:
    """Per-agent success (paper notes, item 7: docs/paper-notes.md#item-7): all errors ≤ ε and
    one agent per slot."""
    return formation_status(x, slots, eps)[1]


def formation_error(x: Array, slots: Array) -> Array:
    """The left-hand side of eq. 3: the sum of the tracking errors."""
    return tracking_error(x, slots).sum(axis=-1)


def min_separation(x: Array, cache: NeighbourCache | None = None) -> Array:
    """Smallest distance between any two agents; shape ``x.shape[:-2]`` (``cache``: a
    controller's, when ``x`` is what it will step next)."""
    return nearest_neighbour_distance(x, cache).min(axis=-1)
