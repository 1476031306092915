"""Neighbour lists for large swarms.

The repulsive and local attractive forces decay quickly (as 1/r³ and exp(-r²/2)), so
beyond a cut-off radius their contribution is negligible. A k-d tree turns the
all-pairs sum (O(n²) memory and time) into a sum over the pairs within the cut-off,
which is what keeps a 1000-agent control step in the millisecond range.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.control.tasks import Array

IndexPairs = tuple[np.ndarray, np.ndarray]


def agent_pairs(x: Array, radius: float) -> IndexPairs:
    """Ordered pairs ``(i, j)``, ``i != j``, of agents closer than ``radius`` (both orders)."""
    pairs = cKDTree(x).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    return np.concatenate([i, j]), np.concatenate([j, i])


def agent_slot_pairs(x: Array, slots: Array, radius: float) -> IndexPairs:
    """Pairs ``(agent i, slot j)`` closer than ``radius``."""
    m = cKDTree(x).sparse_distance_matrix(cKDTree(slots), radius, output_type="ndarray")
    return m["i"].astype(np.intp), m["j"].astype(np.intp)


def scatter_sum(index: np.ndarray, values: Array, n: int) -> Array:
    """Sum the rows of ``values`` (shape ``(m, d)``) into ``n`` rows by ``index``."""
    d = values.shape[-1]
    out = np.empty((n, d))
    for k in range(d):
        out[:, k] = np.bincount(index, weights=values[:, k], minlength=n)
    return out


def nearest_neighbour_distance(x: Array) -> Array:
    """Distance from each agent to its nearest other agent; ``(..., n)``.

    Dense for batches and small swarms, a k-d tree for one large swarm.
    """
    n = x.shape[-2]
    if x.ndim == 2 and n > 64:
        dist, _ = cKDTree(x).query(x, k=2)
        return dist[:, 1]
    diff = x[..., :, None, :] - x[..., None, :, :]
    dist = np.sqrt(np.einsum("...i,...i->...", diff, diff))
    idx = np.arange(n)
    dist[..., idx, idx] = np.inf
    return dist.min(axis=-1)
