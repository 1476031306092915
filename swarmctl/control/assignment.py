"""Optimal slot assignment for ``mapf-assigned``.

Minimising the sum of *squared* distances gives straight-line paths that do not cross
(Turpin et al., CAPT): agents that fly them in step arrive together without meeting.
Small swarms are solved for a whole Monte Carlo batch at once by enumerating
permutations; larger ones with the Hungarian method (``linear_sum_assignment``).
"""

from __future__ import annotations

from functools import lru_cache
from itertools import permutations

import numpy as np
from scipy.optimize import linear_sum_assignment

from swarmctl.control.tasks import Array

#: Up to this many agents, all n! permutations are enumerated in one vectorised step.
BRUTE_FORCE_MAX = 6


@lru_cache(maxsize=8)
def _permutations(n: int) -> np.ndarray:
    return np.array(list(permutations(range(n))), dtype=np.intp)


def squared_costs(x: Array, slots: Array) -> Array:
    """``|x_i - x^d_j|²`` for every agent and slot; ``(..., n, m)``."""
    diff = x[..., :, None, :] - slots[..., None, :, :]
    return np.einsum("...i,...i->...", diff, diff)


def assignment_cost(costs: Array, assigned: np.ndarray) -> Array:
    """Total cost of an assignment (``assigned[..., i]`` is agent i's slot)."""
    return np.take_along_axis(costs, assigned[..., None], axis=-1)[..., 0].sum(axis=-1)


def optimal_assignment(x: Array, slots: Array, costs: Array | None = None) -> np.ndarray:
    """Slot index for every agent minimising the summed squared distance; ``(..., n)``.

    Needs as many slots as agents or more. ``costs``: ``squared_costs(x, slots)`` when
    the caller has them already (the same values: not computed again).
    """
    if costs is None:
        costs = squared_costs(x, np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:]))
    n, m = costs.shape[-2:]
    if n == m and n <= BRUTE_FORCE_MAX:
        perms = _permutations(n)  # (P, n)
        total = costs[..., np.arange(n), perms].sum(axis=-1)  # (..., P)
        return perms[total.argmin(axis=-1)]
    flat = costs.reshape(-1, n, m)
    out = np.empty(flat.shape[:2], dtype=np.intp)
    for b, c in enumerate(flat):
        rows, cols = linear_sum_assignment(c)
        out[b, rows] = cols
    return out.reshape(costs.shape[:-1])
