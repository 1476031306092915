"""A mission turned into what the flight needs, once the shared frame's origin is known."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from swarmctl.control.leader import ConstantVelocity, Waypoints
from swarmctl.control.setup import FormationSetup
from swarmctl.fly.geofence import Geofence
from swarmctl.link.frames import SharedFrame
from swarmctl.mission.schema import Mission
from swarmctl.mission.setup import setup_from_mission


class PlanError(ValueError):
    """A mission that validates but cannot be flown (``field``, ``message``)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def flight_problems(mission: Mission) -> list[tuple[str, str]]:
    """What ``fly`` needs of the mission's content beyond the schema (no files read)."""
    problems = []
    if mission.formation.build().dim != 2:
        problems.append(
            ("formation", "fly supports planar (2D) formations; the altitude is flight.altitude")
        )
    return problems


def prepare_flight(mission: Mission, mission_path: str | Path) -> list[tuple[str, str]]:
    """Every ``(field, problem)`` that stops the mission at ``mission_path`` from flying,
    beyond the schema: :func:`flight_problems`, the signing key and the MQTT password
    (files relative to the mission's folder, environment variables). All are collected;
    none is raised. An empty list: the flight can start."""
    problems = flight_problems(mission)
    base = Path(mission_path).parent
    try:
        signing_key(mission, Path(mission_path))
    except PlanError as exc:
        problems.append((exc.field, exc.message))
    m = mission.mqtt
    if m is not None:
        try:
            m.password(base)
        except ValueError as exc:
            where = "mqtt.password_env" if m.password_env is not None else "mqtt.password_file"
            problems.append((where, str(exc)))
    return problems


@dataclass(frozen=True)
class FlightPlan:
    mission: Mission
    setup: FormationSetup
    frame: SharedFrame
    #: Target altitude (m above the origin) of each slot-ordered vehicle.
    altitudes: np.ndarray
    geofence: Geofence | None

    @property
    def n(self) -> int:
        return self.setup.formation.n


def build_plan(
    mission: Mission, frame: SharedFrame, centre: np.ndarray | None = None
) -> FlightPlan:
    """``centre``: where the formation forms when the mission gives no ``leader.start``
    (the vehicles' centroid at the start of control)."""
    sc = setup_from_mission(mission)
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


def _moved_start(sc: FormationSetup, start: np.ndarray) -> FormationSetup:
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
