"""What the flight derives from its mission and its vehicles once they are known: the
supervisor's policy, the shared frame, the vehicles' velocity loop, the log header."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from swarmctl.control.tracking import VelocityLoop
from swarmctl.fly.end_plan import EndRules
from swarmctl.fly.plan import FlightPlan
from swarmctl.fly.supervisor import Policy
from swarmctl.link.frames import SharedFrame
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission


def policy(
    mission: Mission,
    vehicles: Sequence[Vehicle],
    plan: FlightPlan | None,
    launch: np.ndarray | None,
    rate: float | None = None,
) -> Policy:
    """The supervisor's policy for the vehicles known so far (and the plan, once made);
    ``rate``: the control rate the link allows (default ``flight.rate``). The spares come
    after the slots' vehicles (:class:`~swarmctl.fly.connect.Links`): no layer of their
    own (NaN until one takes a vacated one), no launch spot in the landing layout
    (spares fly planar formations only)."""
    m, fl, vs = mission, mission.flight, vehicles
    slots = len(vs) - len(m.vehicles.spares) if vs else 0
    spares = tuple(range(slots, len(vs)))
    altitudes = np.zeros(len(vs)) if plan is None else plan.altitudes
    if spares:
        altitudes = np.concatenate(
            [np.asarray(altitudes, float)[:slots], np.full(len(spares), np.nan)]
        )
        launch = None if launch is None else launch[:slots]
    return Policy(
        failsafe=m.failsafe,
        sysids=tuple(v.id for v in vs),
        velocity_mode=tuple(v.dialect.velocity_mode for v in vs),
        setpoint_timeout=np.array([v.dialect.setpoint_timeout for v in vs], dtype=float),
        altitudes=altitudes,
        rate=fl.rate if rate is None else rate,
        max_time=fl.max_time,
        altitude_gain=fl.altitude_gain,
        max_climb=fl.max_climb,
        geofence=None if plan is None else plan.geofence,
        dim=2 if plan is None else plan.dim,
        launch=launch,
        layout_speed=layout_speed(mission, plan),
        tolerance=m.tolerance,
        hold_mode=tuple(v.dialect.hold_mode for v in vs),
        column_radius=column_radius(mission),
        approach_speed=1.0 if plan is None else float(plan.setup.control.s_max),
        spares=spares,
    )


def layout_speed(mission: Mission, plan: FlightPlan | None) -> float:
    """A 3D formation flies to its landing layout at the leader's speed (within its cap)."""
    if plan is None:
        return 1.0
    cap = plan.setup.leader.speed_cap
    return min(mission.leader.speed or cap, cap)


def column_radius(mission: Mission) -> float:
    """Horizontal distance within which one vehicle is above another (take-off, landing)."""
    return max(mission.failsafe.min_separation, 1.0)


def end_rules(mission: Mission) -> EndRules:
    """What the end's plan takes of the mission."""
    fs = mission.failsafe
    return EndRules(
        mission.flight.end, fs.after_hold, fs.hold_time, fs.link_timeout, column_radius(mission)
    )


def velocity_loop(
    mission: Mission, vehicles: Sequence[Vehicle], standin: bool, rate: float | None = None
) -> VelocityLoop:
    """The vehicles' velocity loop, for the tracking law: their autopilot's (the
    slowest if they differ), or ideal for the stand-in flying the paper's plant; with
    the link's setpoint ``rate`` below ``flight.rate``, the longer hold is delay."""
    sitl = mission.sitl
    if standin and sitl is not None and sitl.dynamics == "plant":
        loop = VelocityLoop(source="the stand-in's plant (an ideal velocity loop)")
    else:
        loop = max((v.dialect.velocity_loop for v in vehicles), key=lambda lp: lp.delay + lp.lag)
    return with_setpoint_rate(loop, mission.flight.rate, rate)


def with_setpoint_rate(loop: VelocityLoop, tuned: float, rate: float | None) -> VelocityLoop:
    """``loop`` as seen through setpoints at ``rate`` instead of ``tuned`` Hz.

    A setpoint is held until the next, which delays it by half a period on average (a
    zero-order hold). The loops were fitted, and the tracking law tuned and measured,
    at the mission's rate, so a slower link adds ``1/(2 rate) − 1/(2 tuned)`` to the
    delay: the law's prediction horizon (eqs. T2, T3) and gains (``derive_gains``'s cap
    at ``1/(2L)``) follow the rate the link allows (issue 25)."""
    if rate is None or rate >= tuned:
        return loop
    extra = 0.5 / rate - 0.5 / tuned
    return replace(
        loop,
        delay=loop.delay + extra,
        source=f"{loop.source}; +{1000 * extra:.0f} ms hold at {rate:g} Hz",
    )


def shared_frame(mission: Mission, vehicles: Sequence[Vehicle], standin: bool) -> SharedFrame:
    """The mission's origin; on the stand-in, its home; else the first vehicle's home."""
    origin = mission.flight.origin
    if origin is None and standin:
        origin = mission.sitl.home
    if origin is not None:
        return SharedFrame(*origin)
    return SharedFrame.at_home(vehicles[0].telemetry.home)


def log_header(
    mission: Mission,
    vehicles: Sequence[Vehicle],
    plan: FlightPlan,
    frame: SharedFrame,
    networks: list[dict[str, Any]],
) -> dict[str, Any]:
    """The flight log's first line."""
    m = mission
    return {
        "mission": m.name,
        "method": m.method,
        "units": m.units,
        "sysids": [v.id for v in vehicles],
        "networks": networks,
        "autopilots": [v.dialect.name for v in vehicles],
        "offsets": plan.setup.formation.offsets.tolist(),
        "tolerance": m.tolerance,
        "origin": [frame.lat, frame.lon, frame.alt],
        "obstacles": [o.model_dump() for o in m.obstacles],
        "rate": m.flight.rate,
        # Only with spares: a flight without them logs the header it always did.
        **(
            {"spares": [v.id for v in vehicles[len(vehicles) - len(m.vehicles.spares) :]]}
            if m.vehicles.spares
            else {}
        ),
    }
