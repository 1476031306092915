"""A simulation scenario: a formation setup plus the simulator's own plant, time step,
horizon and starts, built from a mission file."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from swarmctl.control.formations import Formation
from swarmctl.control.leader import LeaderParams, Trajectory
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Obstacle
from swarmctl.control.setup import FormationSetup
from swarmctl.control.tasks import Array
from swarmctl.mission.schema import Mission, StartSpec
from swarmctl.mission.setup import obstacle_from_spec, setup_from_mission

__all__ = ["Plant", "Scenario", "StartBox", "obstacle_from_spec", "scenario_from_mission"]


@dataclass(frozen=True)
class Plant:
    """The LTI agent model ``ẋ = F + G u`` (eqs. 24, 37, paper notes, item 1
    (docs/paper-notes.md#item-1)).

    ``F_estimate`` is the controller's model of F (``F̂``); a mismatch with ``F`` models
    an unmodelled drift such as wind.
    """

    F: Array
    G: Array
    F_estimate: Array | None = None

    @cached_property
    def G_pinv(self) -> Array:
        """``G⁺`` of eq. 25, computed once: the plant is frozen, and the simulator asks
        for it every step (an SVD each time was ~8 % of a run)."""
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
    """``setup`` flown by the simulator's ``plant`` for ``horizon`` in steps of ``dt``.

    The setup's fields read through (``scenario.formation`` is ``scenario.setup.formation``);
    to change one, replace the setup: ``replace(sc, setup=replace(sc.setup, ...))``.
    """

    setup: FormationSetup
    plant: Plant
    dt: float = 0.05
    horizon: float = 400.0
    start_positions: Array | None = None
    start_box: StartBox | None = None
    seed: int = 0

    @property
    def formation(self) -> Formation:
        return self.setup.formation

    @property
    def control(self) -> ControlConfig:
        return self.setup.control

    @property
    def trajectory(self) -> Trajectory:
        return self.setup.trajectory

    @property
    def leader(self) -> LeaderParams:
        return self.setup.leader

    @property
    def obstacles(self) -> list[Obstacle]:
        return self.setup.obstacles

    @property
    def method(self) -> str:
        return self.setup.method

    @property
    def tolerance(self) -> float:
        return self.setup.tolerance

    @property
    def leader_start(self) -> Literal["formed", "start"]:
        return self.setup.leader_start

    @property
    def dim(self) -> int:
        return self.setup.dim


def scenario_from_mission(mission: Mission, method: str | None = None) -> Scenario:
    """The simulation a mission describes (``method`` overrides the mission's)."""
    pl = mission.plant
    plant = Plant(
        np.array(pl.F, dtype=float),
        np.array(pl.G, dtype=float),
        None if pl.F_estimate is None else np.array(pl.F_estimate, dtype=float),
    )
    st = mission.start if mission.start is not None else StartSpec(box=None, positions=[])
    return Scenario(
        setup=setup_from_mission(mission, method),
        plant=plant,
        dt=mission.sim.dt,
        horizon=mission.sim.horizon,
        start_positions=None if not st.positions else np.array(st.positions, dtype=float),
        start_box=None
        if st.box is None
        else StartBox(np.array(st.box.lower), np.array(st.box.upper), st.min_separation),
        seed=mission.sim.seed,
    )
