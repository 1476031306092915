"""How far a mission has got: formed → released → trajectory over (no I/O).

The simulator (:mod:`swarmctl.sim.engine`, a batch of swarms) and the flight
(:mod:`swarmctl.fly.formation_control`, one swarm) follow the same progression:

1. **released**: the leader's route starts at once (``leader_start: start``) or when
   the swarm first reaches the formation (``formed``); before that the route waits;
2. **formed**: the first time every agent is within the tolerance of its slot (the
   caller decides what counts as reached: the flight also wants Phase 2);
3. **trajectory over**: the route's time since its release has run past its duration
   and the leader has stopped (below a thousandth of S_max).

One :class:`MissionProgress` keeps the times for ``B`` swarms as arrays (the flight's
``B`` is 1), so that the rules are written once. Not yet released is ``inf`` and not
yet formed is ``nan``: a comparison with either is False, as "not yet" must be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmctl.control.tasks import Array

#: The leader has stopped below this share of S_max.
STOPPED = 1e-3


@dataclass
class MissionProgress:
    """The release and formation times of ``B`` swarms; every method takes ``idx``, the
    swarms it is about (integer indices, e.g. the active part of a shrinking batch)."""

    #: (B,) vehicle time at which each route started (inf: not released yet). A paced
    #: or paused route moves it later (its clock lost that much).
    released_at: Array
    #: (B,) when each swarm first reached its formation (nan: not yet).
    formed_at: Array

    @classmethod
    def start(cls, batch: int, release_at_start: bool) -> MissionProgress:
        """``batch`` swarms at t = 0: released now, or waiting to be formed first."""
        released = np.zeros(batch) if release_at_start else np.full(batch, np.inf)
        return cls(released, np.full(batch, np.nan))

    def released(self, t: float, idx: np.ndarray) -> np.ndarray:
        """Whether each swarm's route runs at ``t``."""
        return self.released_at[idx] <= t

    def formed(self, reached: np.ndarray, t: float, idx: np.ndarray) -> np.ndarray:
        """Note the swarms that reached the formation at ``t``: the first time counts,
        and a route that waited for it starts now. Returns the newly formed."""
        newly = reached & np.isnan(self.formed_at[idx])
        self.formed_at[idx[newly]] = t
        self.released_at[idx[newly & (self.released_at[idx] == np.inf)]] = t
        return newly

    def trajectory_over(
        self, t: float, idx: np.ndarray, duration: float, leader_speed: Array, s_max: float
    ) -> np.ndarray:
        """Whether each route is over at ``t``: run for its ``duration`` since its
        release, and its leader stopped (``leader_speed``, ``(len(idx),)`` m/s)."""
        ran = t - self.released_at[idx] >= duration
        return ran & (np.asarray(leader_speed) < STOPPED * s_max)
