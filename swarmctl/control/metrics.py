"""Measures of a formation shared by the simulator and the live bridge.

The paper's goal (eq. 3) bounds the *sum* of tracking errors by ε, which no method can
hold (the equilibrium sum is ≈ 0.235 on the paper setup: paper notes, item 7,
docs/paper-notes.md#item-7), so success is judged per agent: every tracking error ≤ ε and
every slot held by exactly one agent.
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.neighbours import nearest_neighbour_distance
from swarmctl.control.tasks import Array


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


def formation_status(x: Array, slots: Array, eps: float) -> tuple[Array, Array]:
    """``(tracking errors, reached)`` from one distance computation.

    Reached is the per-agent success of paper notes, item 7 (docs/paper-notes.md#item-7):
    every error ≤ ε and every slot held by exactly one agent.
    """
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


def min_separation(x: Array) -> Array:
    """Smallest distance between any two agents; shape ``x.shape[:-2]``."""
    return nearest_neighbour_distance(x).min(axis=-1)
