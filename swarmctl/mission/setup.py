"""A mission's formation setup: the control core's objects its sections describe.

Here rather than in ``swarmctl.control`` because the control core is pure numpy and
never reads missions (``swarmctl.mission`` already builds on ``swarmctl.control``).
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.leader import ConstantVelocity, LeaderParams, Trajectory, Waypoints
from swarmctl.control.methods import ControlConfig, Gains
from swarmctl.control.obstacles import Ball, Box, Obstacle, Polygon
from swarmctl.control.setup import FormationSetup
from swarmctl.mission.schema import BallSpec, BoxSpec, Mission, PolygonSpec


def setup_from_mission(mission: Mission, method: str | None = None) -> FormationSetup:
    """The formation setup a mission describes (``method`` overrides the mission's)."""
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
    return FormationSetup(
        formation=formation,
        control=control,
        trajectory=trajectory,
        leader=leader,
        obstacles=[obstacle_from_spec(o) for o in mission.obstacles],
        method=method or mission.method,
        tolerance=mission.tolerance,
        leader_start=ld.start_when,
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
