"""A mission turned into what the flight needs, once the shared frame's origin is known."""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import pairwise
from pathlib import Path

import numpy as np

from swarmctl.control.formations import Formation
from swarmctl.control.leader import ConstantVelocity, Trajectory, Waypoints
from swarmctl.control.methods import formation_lambda
from swarmctl.control.setup import FormationSetup
from swarmctl.control.tracking import VelocityLoop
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


#: The lowest a slot of a 3D formation, or its Phase-1 gathering ball, may be planned
#: (m above the origin), whatever the geofence allows.
GROUND_CLEARANCE = 2.0


def flight_problems(mission: Mission) -> list[tuple[str, str]]:
    """What ``fly`` needs of the mission's content beyond the schema (no files read)."""
    problems: list[tuple[str, str]] = []
    formation = mission.formation.build()
    if formation.dim == 3:
        problems += altitude_problems(mission, formation)
        problems += repulsion_problems(mission, formation)
        if mission.flight.end == "rtl":
            problems.append(
                (
                    "flight.end",
                    "rtl is not flown with a 3D formation (the autopilots' own return "
                    "paths of stacked vehicles may cross); use land: the bridge lands "
                    "it in a safe order",
                )
            )
    return problems


def repulsion_problems(mission: Mission, formation: Formation) -> list[tuple[str, str]]:
    """In 3D no altitude layers keep vehicles apart while they gather and form: only the
    inter-agent repulsion of ``mapf-assigned``. It reaches S_max at half its range,
    ``repulsion_range_ratio · smallest spacing / 2``: the closest it defends. A separation
    failsafe above that trips on the controller's own manoeuvres (measured: a cube of
    eight, spacing 6 m, ratio 0.5, gathered neighbours 1.9-2.0 m apart against a 2 m
    failsafe in half the flights; ratio 0.8 in none of 9)."""
    if mission.method != "mapf-assigned" or formation.n < 2:
        return []
    ratio = mission.assigned.repulsion_range_ratio
    defended = ratio * formation.min_spacing / 2
    need = mission.failsafe.min_separation
    if defended >= need:
        return []
    return [
        (
            "assigned.repulsion_range_ratio",
            f"{ratio:g}: the repulsion keeps 3D neighbours only {defended:.2f} m apart, below "
            f"failsafe.min_separation {need:g} m; raise it to at least "
            f"{2 * need / formation.min_spacing:.2f} (below 1) or lower the failsafe",
        )
    ]


def _up(vec: list[float] | None, altitude: float) -> float:
    """The up coordinate of a leader point: its third component, else flight.altitude."""
    return altitude if vec is None or len(vec) < 3 else float(vec[2])


def gathering_radius(mission: Mission, formation: Formation) -> float:
    """Radius about the leader of the Phase-1 gathering ring (a sphere in 3D): for
    ``mapf-assigned`` ``ring_ratio · λ``, for the paper's Phase 1 the ring radius of
    paper notes item 4, k_a1 r⁴ = k_r1 + k_r2 (n² − 1)/24."""
    lam = mission.switch.lam or formation_lambda(formation)
    if mission.method == "mapf-assigned":
        return mission.assigned.ring_ratio * lam
    g, n = mission.gains, formation.n
    return float(((g.k_r1 + g.k_r2 * (n * n - 1) / 24.0) / g.k_a1) ** 0.25)


def altitude_problems(mission: Mission, formation: Formation) -> list[tuple[str, str]]:
    """A 3D formation's altitude envelope at every leader point: its lowest slot (and the
    Phase-1 gathering ball where it gathers) above the geofence's ``min_altitude`` and
    :data:`GROUND_CLEARANCE`, its highest below ``max_altitude``; the legs' climb; the
    gathering ring's spacing; and the take-off layers below ``max_altitude``. Leader
    points without an up component (and the vehicles' centroid, when ``leader.start`` is
    not given) are at ``flight.altitude``."""
    fl, ld, fence = mission.flight, mission.leader, mission.geofence
    ceiling = None if fence is None else fence.max_altitude
    points = [("leader.start" if ld.start is not None else "flight.altitude", ld.start)]
    points += [(f"leader.waypoints[{i}]", w) for i, w in enumerate(ld.waypoints or [])]
    gather = gathering_radius(mission, formation)
    problems = _envelope_problems(mission, formation, points, gather)
    problems += _climb_problems(mission, points)
    sep = mission.failsafe.min_separation
    chord = 2.0 * gather * np.sin(np.pi / formation.n) if formation.n > 1 else np.inf
    if chord < sep:
        field = "assigned.ring_ratio" if mission.method == "mapf-assigned" else "gains.k_r1"
        problems.append(
            (
                field,
                f"the Phase-1 gathering ring (radius {gather:.2f} m) holds {formation.n} "
                f"vehicles gathering from one level only {chord:.2f} m apart, closer than "
                f"failsafe.min_separation ({sep:g} m): widen it",
            )
        )
    top = fl.altitude + fl.layer_step * (formation.n - 1)
    if ceiling is not None and top > ceiling:
        problems.append(
            (
                "flight.layer_step",
                f"the highest take-off layer is at {top:.1f} m, above geofence.max_altitude "
                f"({ceiling:g} m)",
            )
        )
    return problems


def _envelope_problems(
    mission: Mission, formation: Formation, points: list, gather: float
) -> list[tuple[str, str]]:
    """The formation's lowest and highest point at each leader point, against the floor
    (ground clearance or ``min_altitude``) and ``max_altitude``."""
    fl, ld, fence = mission.flight, mission.leader, mission.geofence
    floor, floor_why = GROUND_CLEARANCE, f"the ground clearance ({GROUND_CLEARANCE:g} m)"
    if fence is not None and fence.min_altitude is not None and fence.min_altitude > floor:
        floor, floor_why = fence.min_altitude, f"geofence.min_altitude ({fence.min_altitude:g} m)"
    ceiling = None if fence is None else fence.max_altitude
    up_off = formation.offsets[:, 2]
    problems = []
    for i, (where, vec) in enumerate(points):
        centre = _up(vec, fl.altitude)
        gathers = i == 0 or ld.start_when == "start"
        low, high = centre + up_off.min(), centre + up_off.max()
        what_low = what_high = "slot"
        if gathers and centre - gather < low:
            low, what_low = centre - gather, "point of the Phase-1 gathering ball"
        if gathers and centre + gather > high:
            high, what_high = centre + gather, "point of the Phase-1 gathering ball"
        if low < floor:
            problems.append(
                (
                    where,
                    f"the formation's lowest {what_low} there is at {low:.1f} m, below {floor_why}",
                )
            )
        if ceiling is not None and high > ceiling:
            problems.append(
                (
                    where,
                    f"the formation's highest {what_high} there is at {high:.1f} m, above "
                    f"geofence.max_altitude ({ceiling:g} m)",
                )
            )
    return problems


def _climb_problems(mission: Mission, points: list) -> list[tuple[str, str]]:
    """Each leg the leader climbs or descends faster than ``flight.max_climb`` at its speed."""
    fl, ld = mission.flight, mission.leader
    problems = []
    for (_, a), (where, b) in pairwise(points):
        if ld.speed is None or a is None:  # from the vehicles' centroid: its run is unknown
            continue
        run = float(np.hypot(b[0] - a[0], b[1] - a[1]))
        rise = abs(_up(b, fl.altitude) - _up(a, fl.altitude))
        climb = ld.speed * rise / max(float(np.hypot(run, rise)), 1e-9)
        if climb > fl.max_climb:
            problems.append(
                (
                    where,
                    f"the leg there climbs or descends at {climb:.2f} m/s at leader.speed, "
                    f"above flight.max_climb ({fl.max_climb:g} m/s)",
                )
            )
    return problems


def prepare_flight(mission: Mission, mission_path: str | Path) -> list[tuple[str, str]]:
    """Every ``(field, problem)`` that stops the mission at ``mission_path`` from flying,
    beyond the schema: :func:`flight_problems`, the signing keys and the MQTT and NTRIP
    passwords (files relative to the mission's folder, environment variables). All are collected;
    none is raised. An empty list: the flight can start."""
    problems = flight_problems(mission)
    base = Path(mission_path).parent
    try:
        signing_keys(mission, Path(mission_path))
    except PlanError as exc:
        problems.append((exc.field, exc.message))
    # The passwords the interfaces will need (MQTT broker, NTRIP caster) and the ground
    # stations' signing key: a missing one is named before anything is opened.
    for name in ("mqtt", "rtk"):
        section = getattr(mission, name)
        if section is None:
            continue
        try:
            section.password(base)
        except ValueError as exc:
            field = "password_env" if section.password_env is not None else "password_file"
            problems.append((f"{name}.{field}", str(exc)))
    g = mission.gcs
    if g is not None and g.signing is not None:
        try:
            g.signing.load_key(base)
        except ValueError as exc:
            problems.append(("gcs.signing", str(exc)))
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

    @property
    def dim(self) -> int:
        """2: the controller flies [north, east] (altitude layers); 3: [north, east, up]."""
        return self.setup.formation.dim


def build_plan(
    mission: Mission,
    frame: SharedFrame,
    centre: np.ndarray | None = None,
    loop: VelocityLoop | None = None,
) -> FlightPlan:
    """``centre``: where the formation forms when the mission gives no ``leader.start``
    (the vehicles' centroid at the start of control). ``loop``: the vehicles' velocity
    loop, for the tracking law (swarmctl.control.tracking)."""
    sc = setup_from_mission(mission, loop=loop)
    fl = mission.flight
    start = None if mission.leader.start is not None else centre
    if sc.dim == 3:
        sc = replace(sc, trajectory=_route_3d(mission, frame, centre))
    elif fl.geodetic_waypoints is not None:
        pts = np.array(
            [frame.to_ned(lat, lon, frame.alt)[:2] for lat, lon in fl.geodetic_waypoints]
        )
        first = sc.trajectory.position(0.0) if start is None else np.asarray(start, float)
        sc = replace(sc, trajectory=Waypoints(np.vstack([first, pts]), mission.leader.speed))
    elif start is not None:
        sc = _moved_start(sc, np.asarray(start, dtype=float))
    altitudes = fl.altitude + fl.layer_step * np.arange(sc.formation.n)
    return FlightPlan(mission, sc, frame, altitudes, _geofence(mission, frame))


def _route_3d(mission: Mission, frame: SharedFrame, centre: np.ndarray | None) -> Trajectory:
    """The leader's route in the 3D frame [north, east, up]: 3D points as given, 2D ones
    (geodetic waypoints, the vehicles' centroid) at ``flight.altitude``."""
    fl, ld = mission.flight, mission.leader

    def lifted(p) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return p[:3] if len(p) >= 3 else np.append(p[:2], fl.altitude)

    if ld.start is not None:
        start = lifted(ld.start)
    else:
        start = lifted(np.zeros(2) if centre is None else np.asarray(centre)[:2])
    if fl.geodetic_waypoints is not None:
        pts = [lifted(frame.to_ned(lat, lon, frame.alt)[:2]) for lat, lon in fl.geodetic_waypoints]
        return Waypoints(np.vstack([start, *pts]), ld.speed)
    if ld.waypoints is not None:
        return Waypoints(np.vstack([start, *(lifted(w) for w in ld.waypoints)]), ld.speed)
    velocity = np.zeros(3)
    if ld.velocity is not None:
        velocity[: len(ld.velocity)] = ld.velocity
    return ConstantVelocity(start, velocity)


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


def signing_keys(mission: Mission, mission_path: Path | None) -> list[bytes | None]:
    """Each network's signing key (None: unsigned), in network order."""
    v = mission.vehicles
    base = None if mission_path is None else mission_path.parent
    keys: list[bytes | None] = []
    for j, net in enumerate(v.network_list()):
        if net.signing is None:
            keys.append(None)
            continue
        where = "vehicles.signing" if v.networks is None else f"vehicles.networks[{j}].signing"
        try:
            keys.append(net.signing.load_key(base))
        except ValueError as exc:
            raise PlanError(where, str(exc)) from None
    return keys
