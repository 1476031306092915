"""A mission turned into what the flight needs, once the shared frame's origin is known."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from swarmctl.control.leader import Waypoints
from swarmctl.fly.geofence import Geofence
from swarmctl.link.frames import SharedFrame
from swarmctl.mission.schema import Mission
from swarmctl.sim.scenario import Scenario, scenario_from_mission


class PlanError(ValueError):
    """A mission that validates but cannot be flown (``field``, ``message``)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def flight_problems(mission: Mission) -> list[tuple[str, str]]:
    """What ``fly`` needs beyond the schema."""
    problems = []
    if mission.formation.build().dim != 2:
        problems.append(
            ("formation", "fly supports planar (2D) formations; the altitude is flight.altitude")
        )
    return problems


@dataclass(frozen=True)
class FlightPlan:
    mission: Mission
    scenario: Scenario
    frame: SharedFrame
    #: Target altitude (m above the origin) of each slot-ordered vehicle.
    altitudes: np.ndarray
    geofence: Geofence | None

    @property
    def n(self) -> int:
        return self.scenario.formation.n


def build_plan(
    mission: Mission, frame: SharedFrame, centre: np.ndarray | None = None
) -> FlightPlan:
    """``centre``: where the formation forms when the mission gives no ``leader.start``
    (the vehicles' centroid at the start of control)."""
    sc = scenario_from_mission(mission)
    fl = mission.flight
    start = None if mission.leader.start is not None else centre
    if fl.geodetic_waypoints is not None:
        pts = np.array(
            [frame.to_ned(lat, lon, frame.alt)[:2] for lat, lon in fl.geodetic_waypoints]
        )
        first = sc.trajectory.position(0.0) if start is None else np.asarray(start, float)
        sc = replace(sc, trajectory=Waypoints(np.vstack([first, pts]), mission.leader.speed))
    elif start is not None:
        sc = _moved_start(sc, np.asarray(start, dtype=float))
    altitudes = fl.altitude + fl.layer_step * np.arange(sc.formation.n)
    return FlightPlan(mission, sc, frame, altitudes, _geofence(mission, frame))


def _moved_start(sc: Scenario, start: np.ndarray) -> Scenario:
    from swarmctl.control.leader import ConstantVelocity

    tr = sc.trajectory
    if isinstance(tr, Waypoints):
        points = tr.points.copy()
        points[0] = start
        return replace(sc, trajectory=Waypoints(points, tr.speed))
    return replace(sc, trajectory=ConstantVelocity(start, tr.velocity))


def _geofence(mission: Mission, frame: SharedFrame) -> Geofence | None:
    g = mission.geofence
    if g is None:
        return None
    polygon = None
    if g.polygon is not None:
        polygon = np.array(g.polygon, dtype=float)
    elif g.polygon_geodetic is not None:
        polygon = np.array([frame.to_ned(a, b, frame.alt)[:2] for a, b in g.polygon_geodetic])
    return Geofence(polygon, g.radius, g.min_altitude, g.max_altitude, g.lookahead)


def signing_key(mission: Mission, mission_path: Path | None) -> bytes | None:
    s = mission.vehicles.signing
    if s is None:
        return None
    try:
        return s.load_key(None if mission_path is None else mission_path.parent)
    except ValueError as exc:
        raise PlanError("vehicles.signing", str(exc)) from None
