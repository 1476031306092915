"""A simulation scenario: everything a run needs, built from a mission file."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from swarmctl.control.formations import Formation
from swarmctl.control.leader import LeaderParams, Trajectory
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Ball, Box, Obstacle, Polygon
from swarmctl.control.tasks import Array
from swarmctl.mission.schema import BallSpec, BoxSpec, Mission, PolygonSpec, StartSpec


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


def scenario_from_mission(mission: Mission, method: str | None = None) -> Scenario:
    """The simulation a mission describes (``method`` overrides the mission's)."""
    from swarmctl.control.leader import ConstantVelocity, Waypoints
    from swarmctl.control.methods import Gains

    formation = mission.formation.build()
    d = formation.dim
    g = mission.gains
    gains = Gains(g.k_a1, g.k_r1, g.k_a2, g.k_r2, g.k_g, None if g.K is None else np.array(g.K))
    a = mission.assigned
    control = ControlConfig(
        gains=gains,
        s_max=mission.limits.s_max,
        sigma0=mission.switch.sigma0,
        sigma_relative=mission.switch.relative,
        switch_eps=mission.switch.epsilon or mission.tolerance,
        lam=mission.switch.lam,
        ring_ratio=a.ring_ratio,
        repulsion_range_ratio=a.repulsion_range_ratio,
        settle_ratio=a.settle_ratio,
        renew_period=a.renew_period,
    )
    ld = mission.leader
    start = np.array(ld.start if ld.start is not None else np.zeros(d), dtype=float)
    if ld.waypoints is not None:
        points = np.vstack([start, np.array(ld.waypoints, dtype=float)])
        trajectory: Trajectory = Waypoints(points, ld.speed)
    else:
        velocity = np.zeros(d) if ld.velocity is None else np.array(ld.velocity, dtype=float)
        trajectory = ConstantVelocity(start, velocity)
    cap = mission.limits.leader_speed_cap or 0.9 * mission.limits.s_max
    leader = LeaderParams(k_c=ld.k_c, rho0=ld.rho0, s0=ld.s0, k_t=ld.k_t, speed_cap=cap)
    pl = mission.plant
    plant = Plant(
        np.array(pl.F, dtype=float),
        np.array(pl.G, dtype=float),
        None if pl.F_estimate is None else np.array(pl.F_estimate, dtype=float),
    )
    st = mission.start if mission.start is not None else StartSpec(box=None, positions=[])
    return Scenario(
        formation=formation,
        control=control,
        plant=plant,
        trajectory=trajectory,
        leader=leader,
        obstacles=[obstacle_from_spec(o) for o in mission.obstacles],
        method=method or mission.method,
        tolerance=mission.tolerance,
        dt=mission.sim.dt,
        horizon=mission.sim.horizon,
        leader_start=ld.start_when,
        start_positions=None if not st.positions else np.array(st.positions, dtype=float),
        start_box=None
        if st.box is None
        else StartBox(np.array(st.box.lower), np.array(st.box.upper), st.min_separation),
        seed=mission.sim.seed,
    )


def obstacle_from_spec(spec: BallSpec | BoxSpec | PolygonSpec) -> Obstacle:
    """The obstacle a mission entry describes."""
    velocity = None if spec.velocity is None else np.array(spec.velocity, dtype=float)
    if isinstance(spec, BallSpec):
        return Ball(np.array(spec.center, dtype=float), spec.radius, velocity=velocity)
    if isinstance(spec, BoxSpec):
        return Box(
            np.array(spec.lower, dtype=float), np.array(spec.upper, dtype=float), velocity=velocity
        )
    return Polygon(
        np.array(spec.vertices, dtype=float),
        -np.inf if spec.z_min is None else spec.z_min,
        np.inf if spec.z_max is None else spec.z_max,
        velocity=velocity,
    )
