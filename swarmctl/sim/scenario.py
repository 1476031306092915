"""A simulation scenario: everything a run needs, built from a mission file."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from swarmctl.control.formations import Formation
from swarmctl.control.leader import LeaderParams, Trajectory
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Obstacle
from swarmctl.control.tasks import Array


@dataclass(frozen=True)
class Plant:
    """The LTI agent model ``ẋ = F + G u`` (eqs. 24, 37, NOTES item 1).

    ``F_estimate`` is the controller's model of F (``F̂``); a mismatch with ``F`` models
    an unmodelled drift such as wind.
    """

    F: Array
    G: Array
    F_estimate: Array | None = None

    @property
    def G_pinv(self) -> Array:
        return np.linalg.pinv(self.G)

    @property
    def F_hat(self) -> Array:
        return self.F if self.F_estimate is None else self.F_estimate


@dataclass(frozen=True)
class StartBox:
    """Random starts uniform in a box, at least ``min_separation`` apart."""

    lower: Array
    upper: Array
    min_separation: float = 1.0


@dataclass(frozen=True)
class Scenario:
    formation: Formation
    control: ControlConfig
    plant: Plant
    trajectory: Trajectory
    leader: LeaderParams
    obstacles: list[Obstacle] = field(default_factory=list)
    method: str = "mapf"
    tolerance: float = 0.059
    dt: float = 0.05
    horizon: float = 400.0
    #: "formed": the leader waits until the formation is first reached; "start": it
    #: sets off at t = 0.
    leader_start: Literal["formed", "start"] = "formed"
    start_positions: Array | None = None
    start_box: StartBox | None = None
    seed: int = 0

    @property
    def dim(self) -> int:
        return self.formation.dim
