"""Pre-flight checks: everything that must hold before any vehicle is armed."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import numpy as np

from swarmctl.fly.arming import Arming
from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.errors import PreflightFailed
from swarmctl.fly.plan import FlightPlan
from swarmctl.link.frames import SharedFrame
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.flight import FailsafeSpec
from swarmctl.mission.schema import Mission

#: The shortest take-off climb (m) to a layer from a vehicle's home.
MIN_CLIMB = 2.0


def home_height(home, frame: SharedFrame) -> float:
    """How far (m) a vehicle's home (lat, lon, alt AMSL) stands above the origin (0
    without a home): what its take-off climb is shorter by to reach a layer above the
    origin."""
    if home is None:
        return 0.0
    return float(home[2]) - float(frame.alt)


def preflight_problems(
    vehicles: list[Vehicle], ned: np.ndarray, frame: SharedFrame, plan: FlightPlan, fs: FailsafeSpec
) -> list[tuple[int, str]]:
    """``(sysid, what)`` for every check a vehicle fails: battery, home, armed, a layer
    too close above its home, geofence."""
    problems: list[tuple[int, str]] = []
    for k, v in enumerate(vehicles):
        tel = v.telemetry
        if fs.min_battery > 0 and tel.battery is not None and tel.battery < fs.min_battery:
            problems.append((v.id, f"battery {tel.battery:g} % < {fs.min_battery:g} %"))
        home_ned = frame.to_ned(*tel.home)
        if np.linalg.norm(ned[k, :2] - home_ned[:2]) > fs.max_home_distance:
            problems.append((v.id, f"more than {fs.max_home_distance:g} m from its home"))
        if tel.armed:
            problems.append((v.id, "already armed (someone else is flying it?)"))
        if k >= len(plan.altitudes):
            continue  # a spare: its layer is the one it takes over, checked in flight
        # One altitude reference (issue 20): the layer is above the origin; the climb to
        # it is from the vehicle's own home, which may stand higher or lower.
        climb = float(plan.altitudes[k]) - home_height(tel.home, frame)
        if climb < MIN_CLIMB:
            problems.append(
                (
                    v.id,
                    f"its layer ({plan.altitudes[k]:.1f} m above the origin) is {climb:.1f} m "
                    f"above its home ({home_height(tel.home, frame):+.1f} m): less than a "
                    f"{MIN_CLIMB:g} m climb",
                )
            )
    if plan.geofence is not None:
        # On the ground only the horizontal limits apply (it is below min_altitude).
        flat = plan.geofence.violations(ned[:, :2], np.full(len(vehicles), np.nan))
        for k, breaches in enumerate(flat):
            for b in breaches:
                if b.kind.horizontal:
                    problems.append((vehicles[k].id, f"starts {b}"))
    return problems


async def wait_until_armable(
    vehicles: Sequence[Vehicle],
    clock: VehicleClock,
    arming: Arming,
    mission: Mission,
    extra: dict[int, float],
    plans: Sequence[dict[int, float] | None] | None = None,
) -> None:
    """Ask for the telemetry (the bridge's, and ``extra`` for the interfaces; each
    vehicle's link plan's rates, ``plans``, where its link has a budget), then
    wait, as a pilot would, until every vehicle is armable and the vehicles' clock is
    learnt; PreflightFailed past ``vehicles.ready_timeout``, naming each one's reason.

    Readiness is judged per dialect in the mode the vehicle will be armed in
    (ArduCopter: GUIDED, whose pre-arm checks need the EKF's absolute position,
    ~40 s after power-on on real firmware). Meanwhile each vehicle shows
    "waiting: <why>" (its autopilot's own latest reason where it gave one).
    """
    rate = mission.flight.telemetry_rate or mission.flight.rate
    plans = plans or [None] * len(vehicles)
    await asyncio.gather(
        *(
            v.request_streams(position_rate=rate, extra=extra, plan=plan)
            for v, plan in zip(vehicles, plans, strict=True)
        )
    )
    loop = asyncio.get_running_loop()
    arming.ready_by = deadline = loop.time() + mission.vehicles.ready_timeout
    mode_tried: dict[int, float] = {}
    while not clock.calibrated or not all(v.ready for v in vehicles):
        await arming.into_arm_mode(mode_tried)
        arming.show_waiting()
        if loop.time() > deadline:
            problems = [(v.id, v.not_ready) for v in vehicles if not v.ready]
            if not clock.calibrated:
                problems.append((vehicles[0].id, "no position timestamps to learn its clock from"))
            raise PreflightFailed(problems)
        await asyncio.sleep(0.05)
    arming.show_waiting()
