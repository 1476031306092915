"""What a formation flight is, for the flight and the simulator alike.

A :class:`FormationSetup` holds the formation, the controller's configuration, the
nominal trajectory and the modified leader's parameters, the obstacles, the method and
the tolerance of the success criterion. The flight (``swarmctl.fly``) flies it; the
offline simulator's ``Scenario`` (``swarmctl.sim.scenario``) adds its own plant, time
step, horizon and starts. Built from a mission by
:func:`swarmctl.mission.setup.setup_from_mission` (the control core does not read
missions).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from swarmctl.control.formations import Formation
from swarmctl.control.leader import LeaderParams, Trajectory
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Obstacle
from swarmctl.control.pacing import PacingParams
from swarmctl.control.reference import ReferenceLimits


@dataclass(frozen=True)
class FormationSetup:
    formation: Formation
    control: ControlConfig
    trajectory: Trajectory
    leader: LeaderParams
    obstacles: list[Obstacle] = field(default_factory=list)
    method: str = "mapf"
    #: ε of the success criterion: every tracking error ≤ ε, one agent per slot.
    tolerance: float = 0.059
    #: "formed": the leader waits until the formation is first reached; "start": it
    #: sets off at t = 0.
    leader_start: Literal["formed", "start"] = "formed"
    #: Smooth the trajectory (and any route given in flight) to these limits; None: fly
    #: it as it is (the paper's setups).
    reference: ReferenceLimits | None = None
    #: Each vehicle's velocity for the tracking law from its positions and its reported
    #: velocity (swarmctl.control.velocity_estimator); False: the reported one as it is.
    velocity_filter: bool = False
    #: Formation feedback: the route's clock slows while the vehicles cannot follow
    #: (swarmctl.control.pacing); None: the route runs at its own speed.
    pacing: PacingParams | None = None

    @property
    def dim(self) -> int:
        return self.formation.dim
