"""The switch from Phase 1 to Phase 2 (eqs. 15–17; paper notes, item 6:
docs/paper-notes.md#item-6).

Eq. 15 and the pseudo-code disagree and neither literal reading works (one never
switches, the other switches at t = 0). The reading we use: switch once

* σ, the standard deviation of the nearest-neighbour distances (eqs. 16–17), is
  below σ0 (or σ/d̄ below σ0 in the scale-free form),
* the agents' centroid is within ε·λ of the modified leader, and
* the mean distance to the modified leader, d̄_r, is below λ;

and latch: a swarm in Phase 2 never returns to Phase 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmctl.control.neighbours import NeighbourCache, nearest_neighbour_distance
from swarmctl.control.tasks import Array, norm


def nearest_neighbour_spread(x: Array, cache: NeighbourCache | None = None) -> tuple[Array, Array]:
    """``(σ, d̄)``, eqs. 16–17: spread and mean of the nearest-neighbour distances."""
    d = nearest_neighbour_distance(x, cache)
    dbar = d.mean(axis=-1)
    sigma = np.sqrt(((d - dbar[..., None]) ** 2).mean(axis=-1))
    return sigma, dbar


def mean_leader_distance(x: Array, leader: Array) -> Array:
    """d̄_r: mean distance from the agents to the (modified) leader."""
    return norm(x - leader[..., None, :]).mean(axis=-1)


@dataclass(frozen=True)
class SwitchRule:
    """Thresholds of the switch. ``relative`` compares σ/d̄ with σ0 (scale-free)."""

    sigma0: float
    eps: float
    lam: float
    relative: bool = False

    def ready(self, x: Array, leader: Array, cache: NeighbourCache | None = None) -> Array:
        """Whether each swarm (batch entry) may enter Phase 2 now (``cache``: the
        controller's, whose pair list of this tick gives the nearest neighbours)."""
        if x.shape[-2] == 1:  # one agent (the rest of a swarm lost): nothing to spread
            spread = np.zeros(x.shape[:-2])
        else:
            sigma, dbar = nearest_neighbour_spread(x, cache)
            spread = sigma / np.maximum(dbar, 1e-12) if self.relative else sigma
        centred = norm(x.mean(axis=-2) - leader) < self.eps * self.lam
        gathered = mean_leader_distance(x, leader) < self.lam
        return (spread < self.sigma0) & centred & gathered
