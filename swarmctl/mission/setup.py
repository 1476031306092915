"""A mission's formation setup: the control core's objects its sections describe.

Here rather than in ``swarmctl.control`` because the control core is pure numpy and
never reads missions (``swarmctl.mission`` already builds on ``swarmctl.control``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from swarmctl.control.leader import ConstantVelocity, LeaderParams, Trajectory, Waypoints
from swarmctl.control.methods import ControlConfig, Gains
from swarmctl.control.obstacles import Ball, Box, Obstacle, Polygon
from swarmctl.control.pacing import pacing_params
from swarmctl.control.reference import ReferenceLimits, reference_limits
from swarmctl.control.setup import FormationSetup
from swarmctl.control.tracking import TrackingGains, VelocityLoop, derive_gains
from swarmctl.mission.schema import BallSpec, BoxSpec, Mission, PolygonSpec


def setup_from_mission(
    mission: Mission, method: str | None = None, loop: VelocityLoop | None = None
) -> FormationSetup:
    """The formation setup a mission describes (``method`` overrides the mission's).

    ``loop``: the velocity loop of the vehicles flown (their autopilot's); None is an
    ideal one, as the simulator's plant is. The mission's ``tracking`` fields override it.
    """
    method = method or mission.method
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
    reference = None
    velocity_filter, pacing = False, None
    if mission.tracking.active(mission.units, method):
        loop = vehicle_loop(mission, loop)
        gains = tracking_gains(mission, loop, formation.min_spacing if formation.n > 1 else 1.0)
        control = replace(control, tracking=gains)
        reference = smoothing_limits(mission, loop)
        velocity_filter = mission.tracking.velocity_filter
        if mission.tracking.pacing:
            pacing = pacing_params(gains.integral_radius, reference.max_accel, reference.max_jerk)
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
        method=method,
        tolerance=mission.tolerance,
        leader_start=ld.start_when,
        reference=reference,
        velocity_filter=velocity_filter,
        pacing=pacing,
    )


def vehicle_loop(mission: Mission, loop: VelocityLoop | None) -> VelocityLoop:
    """The vehicles' velocity loop: ``loop`` (ideal if None) with the mission's overrides."""
    loop = loop or VelocityLoop()
    tr = mission.tracking
    given = {k: getattr(tr, k) for k in ("delay", "lag", "ratio") if getattr(tr, k) is not None}
    if given:
        loop = replace(loop, **given, source=f"{loop.source}, mission tracking overrides")
    return loop


def tracking_gains(mission: Mission, loop: VelocityLoop, spacing: float) -> TrackingGains:
    """Gains derived from the loop and the formation, with the mission's overrides."""
    gains = derive_gains(loop, spacing, mission.limits.s_max, mission.tolerance)
    tr = mission.tracking
    names = ("k_p", "k_i", "integral_limit", "integral_radius")
    given = {k: getattr(tr, k) for k in names if getattr(tr, k) is not None}
    return replace(gains, **given)


def smoothing_limits(mission: Mission, loop: VelocityLoop) -> ReferenceLimits:
    """The reference's limits: derived from the loop, with the mission's overrides."""
    limits = reference_limits(loop.max_accel, loop.delay + loop.lag)
    tr = mission.tracking
    return ReferenceLimits(tr.max_accel or limits.max_accel, tr.max_jerk or limits.max_jerk)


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
