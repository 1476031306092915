"""The take-off phase: vertical climbs over the launch spots to the layers, in waves
that never climb through an occupied layer
(:func:`~swarmctl.fly.supervisor.takeoff_waves`)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from swarmctl.fly.plan import FlightPlan
from swarmctl.fly.preflight import home_height
from swarmctl.fly.setup import column_radius
from swarmctl.fly.states import VehicleState
from swarmctl.fly.supervisor import takeoff_waves
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission

#: Metres below its target a take-off may stop for the vehicle to count as there (at
#: most 10 % of the climb): a quarter of a 1.5 m layer step with some margin.
TAKEOFF_WITHIN = 0.3


async def take_off(
    vehicles: Sequence[Vehicle],
    plan: FlightPlan,
    launch: np.ndarray,
    mission: Mission,
    set_state: Callable[[int, VehicleState], None],
    emit: Callable[..., Any],
) -> None:
    """Climb every vehicle to its layer, wave after wave.

    One altitude reference: a layer is above the origin, for the take-off as for the
    altitude hold, so each vehicle climbs its layer's height less its home's height
    above the origin (ground that is not flat), and is there within TAKEOFF_WITHIN m
    (so neighbouring layers never start control mixed up)."""
    alts, timeout = plan.altitudes, mission.flight.takeoff_timeout
    radius = column_radius(mission)
    waves = takeoff_waves(launch, alts, radius)
    if len(waves) > 1:
        order = "; then ".join(", ".join(str(vehicles[k].id) for k in w) for w in waves)
        emit(
            "takeoff-order",
            f"launch spots closer than {radius:g} m: the higher layers climb first: {order}",
            waves=[[vehicles[k].id for k in w] for w in waves],
        )

    async def one(k: int, v: Vehicle) -> None:
        # Straight to its layer in the shared frame: the take-off's altitude is above
        # the vehicle's own home, which stands home_height above the origin.
        climb = float(alts[k]) - home_height(v.telemetry.home, plan.frame)
        await v.takeoff(climb, timeout, within=min(0.1 * climb, TAKEOFF_WITHIN))
        set_state(k, VehicleState.AIRBORNE)
        emit(
            "airborne",
            f"vehicle {v.id} at {alts[k]:.1f} m (climbed {climb:.1f} m)",
            sysid=v.id,
            climb=climb,
        )

    for wave in waves:
        await all_of(one(k, vehicles[k]) for k in wave)


async def launch_spare(v: Vehicle, altitude: float, plan: FlightPlan, mission: Mission) -> None:
    """A spare mid-flight (issue 24): armed and climbed vertically over where it stands
    to ``altitude`` (m above the origin), as the take-off phase climbs one vehicle
    (:meth:`Vehicle.takeoff` arms it), then put into the velocity mode, streaming first.
    The supervisor chose the layer and checked that nothing flies over it."""
    climb = float(altitude) - home_height(v.telemetry.home, plan.frame)
    timeout = mission.flight.takeoff_timeout
    await v.takeoff(climb, timeout, within=min(0.1 * climb, TAKEOFF_WITHIN))
    await v.start_velocity_control()


async def all_of(coros) -> None:
    """Run all; if any fails, let the others finish, then raise the first failure."""
    results = await asyncio.gather(*coros, return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r
