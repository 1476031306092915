"""The mission schema.

One YAML document describes a flight or a simulation: the formation, the method and
its gains, the plant, the leader's trajectory, obstacles and the starts; a flight adds
the vehicles and their links, the geofence, the failsafes, the log and MQTT, sections
of their own (``swarmctl.mission.flight``, ``swarmctl.mission.mqtt``). Unknown keys
are errors: a misspelt gain must not silently fall back to its default.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field, PositiveFloat, PositiveInt, model_validator

from swarmctl.control import formations as shapes
from swarmctl.control.formations import Formation
from swarmctl.control.methods import METHODS
from swarmctl.mission.faults import cut_errors
from swarmctl.mission.flight import (
    FailsafeSpec,
    FlightSpec,
    GeofenceSpec,
    LogSpec,
    SitlSpec,
    VehiclesSpec,
)
from swarmctl.mission.gcs import GcsSpec
from swarmctl.mission.mqtt import MqttSpec
from swarmctl.mission.rtk import RtkSpec
from swarmctl.mission.schema_base import NonNegFloat, Section, Vec


class FormationSpec(Section):
    """Explicit ``offsets``, or a ``shape`` with its parameters."""

    offsets: list[Vec] | None = None
    shape: Literal["rectangle", "grid", "line", "wedge", "ring", "cube", "sphere"] | None = None
    rows: PositiveInt | None = None
    cols: PositiveInt | None = None
    count: PositiveInt | None = None
    per_side: PositiveInt | None = None
    spacing: PositiveFloat | None = None
    spacing_y: PositiveFloat | None = None
    radius: PositiveFloat | None = None
    angle: Annotated[float, Field(gt=0, lt=360)] | None = None
    #: Where a planar shape (or 2D offsets) lies: "horizontal" (north, east), or
    #: "vertical": stood up in the east–up plane (first axis up, second east), a 3D
    #: formation [north, east, up] (swarmctl.control.formations.vertical).
    plane: Literal["horizontal", "vertical"] = "horizontal"

    _NEEDS = {
        "rectangle": ("rows", "cols", "spacing"),
        "grid": ("rows", "cols", "spacing"),
        "line": ("count", "spacing"),
        "wedge": ("count", "spacing"),
        "ring": ("count", "radius"),
        "cube": ("per_side", "spacing"),
        "sphere": ("count", "radius"),
    }

    @model_validator(mode="after")
    def _one_form(self) -> FormationSpec:
        if (self.offsets is None) == (self.shape is None):
            raise ValueError("give either 'offsets' or 'shape', not both or neither")
        if self.offsets is not None:
            if len({len(o) for o in self.offsets}) != 1:
                raise ValueError("all offsets must have the same dimension (2 or 3)")
            if len({tuple(o) for o in self.offsets}) != len(self.offsets):
                raise ValueError("two offsets are the same slot")
        else:
            missing = [k for k in self._NEEDS[self.shape] if getattr(self, k) is None]
            if missing:
                raise ValueError(f"shape '{self.shape}' needs {', '.join(missing)}")
        if self.plane == "vertical":
            solid = self.shape in ("cube", "sphere") or (
                self.offsets is not None and len(self.offsets[0]) == 3
            )
            if solid:
                raise ValueError("plane 'vertical' stands up a planar shape; this one is 3D")
        return self

    def build(self) -> Formation:
        f = self._build_flat()
        return shapes.vertical(f) if self.plane == "vertical" else f

    def _build_flat(self) -> Formation:
        if self.offsets is not None:
            return Formation(np.array(self.offsets, dtype=float))
        s = self.shape
        if s in ("rectangle", "grid"):
            return shapes.rectangle(self.rows, self.cols, self.spacing, self.spacing_y)
        if s == "line":
            return shapes.line(self.count, self.spacing)
        if s == "wedge":
            return shapes.wedge(self.count, self.spacing, self.angle or 90.0)
        if s == "ring":
            return shapes.ring(self.count, self.radius)
        if s == "cube":
            return shapes.cube(self.per_side, self.spacing)
        return shapes.sphere(self.count, self.radius)


class GainsSpec(Section):
    """Potential-field gains; the defaults are the paper's section 4."""

    k_a1: PositiveFloat = 0.99
    k_r1: PositiveFloat = 2.97
    k_a2: PositiveFloat = 0.99
    k_r2: PositiveFloat = 2.30
    k_g: PositiveFloat = 0.99
    K: list[list[float]] | None = None

    @model_validator(mode="after")
    def _k_positive_definite(self) -> GainsSpec:
        if self.K is not None:
            K = np.array(self.K, dtype=float)
            if K.ndim != 2 or K.shape[0] != K.shape[1] or K.shape[0] not in (2, 3):
                raise ValueError("K must be a 2×2 or 3×3 matrix")
            if not np.allclose(K, K.T) or np.linalg.eigvalsh(K).min() <= 0:
                raise ValueError("K must be symmetric positive definite")
        return self


class SwitchSpec(Section):
    """Phase 1 → 2 switch (paper notes, item 6: docs/paper-notes.md#item-6)."""

    sigma0: PositiveFloat = 0.01
    relative: bool = False
    #: ε of the centroid condition; defaults to the mission's tolerance.
    epsilon: PositiveFloat | None = None
    #: λ for the switch and the obstacle term; defaults to the formation's covering radius.
    lam: PositiveFloat | None = Field(default=None, alias="lambda")


class AssignedSpec(Section):
    """Tuning of ``mapf-assigned``; the defaults are derived from the formation."""

    ring_ratio: Annotated[float, Field(gt=0, le=2)] = 0.5
    repulsion_range_ratio: Annotated[float, Field(gt=0, lt=1)] = 0.5
    settle_ratio: PositiveFloat | None = None
    renew_period: PositiveFloat | None = None


class LimitsSpec(Section):
    s_max: PositiveFloat = 0.1
    #: Cap on the modified leader's speed; defaults to 0.9 S_max (paper notes, item 8:
    #: docs/paper-notes.md#item-8).
    leader_speed_cap: PositiveFloat | None = None

    @model_validator(mode="after")
    def _cap_below_s_max(self) -> LimitsSpec:
        if self.leader_speed_cap is not None and self.leader_speed_cap >= self.s_max:
            raise ValueError("leader_speed_cap must be below s_max, or agents cannot keep up")
        return self


class PlantSpec(Section):
    """The LTI agent model ẋ = F + G u (eq. 37); defaults are the paper's."""

    F: Vec = [2.0, 4.0]
    G: list[Vec] = [[2.0, 0.0], [0.0, 2.0]]
    F_estimate: Vec | None = None

    @model_validator(mode="after")
    def _shapes(self) -> PlantSpec:
        d = len(self.F)
        if len(self.G) != d or any(len(r) != d for r in self.G):
            raise ValueError(f"G must be {d}×{d} to match F")
        if self.F_estimate is not None and len(self.F_estimate) != d:
            raise ValueError(f"F_estimate must have {d} components like F")
        if np.linalg.matrix_rank(np.array(self.G)) < d:
            raise ValueError("G is singular: some direction cannot be controlled")
        return self


class BallSpec(Section):
    type: Literal["circle", "sphere", "ball"]
    center: Vec
    radius: PositiveFloat
    velocity: Vec | None = None


class BoxSpec(Section):
    type: Literal["box"]
    lower: Vec
    upper: Vec
    velocity: Vec | None = None

    @model_validator(mode="after")
    def _ordered(self) -> BoxSpec:
        if len(self.lower) != len(self.upper) or any(
            lo >= hi for lo, hi in zip(self.lower, self.upper, strict=False)
        ):
            raise ValueError("lower must be below upper on every axis")
        return self


class PolygonSpec(Section):
    """A convex polygon (x, y); in 3D a prism from z_min to z_max."""

    type: Literal["polygon", "prism"]
    vertices: Annotated[
        list[Annotated[list[float], Field(min_length=2, max_length=2)]], Field(min_length=3)
    ]
    z_min: float | None = None
    z_max: float | None = None
    velocity: Vec | None = None

    @model_validator(mode="after")
    def _convex(self) -> PolygonSpec:
        v = np.array(self.vertices, dtype=float)
        edges = np.roll(v, -1, axis=0) - v
        cross = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
        if not (np.all(cross > 0) or np.all(cross < 0)):
            raise ValueError("vertices must form a convex polygon (no three in a line)")
        if self.z_min is not None and self.z_max is not None and self.z_min >= self.z_max:
            raise ValueError("z_min must be below z_max")
        return self


ObstacleSpec = Annotated[BallSpec | BoxSpec | PolygonSpec, Field(discriminator="type")]


class LeaderSpec(Section):
    """The formation centre's nominal trajectory and the modified-leader gains."""

    start: Vec | None = None
    velocity: Vec | None = None
    waypoints: list[Vec] | None = None
    speed: PositiveFloat | None = None
    #: "formed": set off once the formation is first reached; "start": at t = 0.
    start_when: Literal["formed", "start"] = "formed"
    k_c: PositiveFloat = 1.0
    rho0: PositiveFloat = 2.0
    s0: NonNegFloat = 0.5
    k_t: NonNegFloat = 0.5

    @model_validator(mode="after")
    def _one_trajectory(self) -> LeaderSpec:
        if self.waypoints is not None and self.velocity is not None:
            raise ValueError("give either 'waypoints' or 'velocity', not both")
        if self.waypoints is not None:
            if self.speed is None:
                raise ValueError("'waypoints' need a 'speed'")
            if not self.waypoints:
                raise ValueError("'waypoints' is empty")
        return self


class BoxRange(Section):
    lower: Vec
    upper: Vec


class StartSpec(Section):
    """Explicit start ``positions``, or a random-start ``box``."""

    positions: list[Vec] | None = None
    box: BoxRange | None = None
    min_separation: NonNegFloat = 1.0

    @model_validator(mode="after")
    def _one_form(self) -> StartSpec:
        if (self.positions is None) == (self.box is None):
            raise ValueError("give either 'positions' or 'box', not both or neither")
        if self.box is not None and any(
            lo >= hi for lo, hi in zip(self.box.lower, self.box.upper, strict=False)
        ):
            raise ValueError("box.lower must be below box.upper on every axis")
        return self


class SimSpec(Section):
    dt: PositiveFloat = 0.05
    horizon: PositiveFloat = 400.0
    seed: int = 0


class TrackingSpec(Section):
    """Reference smoothing and slot tracking of ``mapf-assigned`` (docs/algorithm.md,
    "Reference smoothing" and "Slot tracking"). Unset fields are derived: the vehicle
    response from the autopilot flown (``swarmctl fly``) or an ideal loop (``simulate``),
    the gains and limits from that response and the formation."""

    #: Default: on for ``units: si`` missions flown with ``mapf-assigned``; off for the
    #: paper's units (its studies stay as published).
    enabled: bool | None = None
    #: Reference limits (m/s², m/s³): the route's corners, start and stop are smoothed
    #: to these. Default: 0.4 × the autopilot's acceleration limit, and that over the
    #: loop's response time (delay + lag).
    max_accel: PositiveFloat | None = None
    max_jerk: PositiveFloat | None = None
    #: The vehicles' velocity loop (eq. T1): dead time L (s), lag τ (s), steady ratio ρ.
    delay: NonNegFloat | None = None
    lag: NonNegFloat | None = None
    ratio: Annotated[float, Field(gt=0.2, le=2.0)] | None = None
    #: Gains (eqs. T6–T7): proportional (1/s), integral (1/s²), the integral's share of
    #: S_max (m/s) and the slot distance (m) within which it integrates.
    k_p: PositiveFloat | None = None
    k_i: NonNegFloat | None = None
    integral_limit: NonNegFloat | None = None
    integral_radius: PositiveFloat | None = None
    #: Each vehicle's velocity from its positions and its reported velocity (a
    #: complementary filter, eqs. V1-V5) rather than the reported one alone.
    velocity_filter: bool = True
    #: Formation feedback (eqs. P1-P5): the route slows while the vehicles cannot follow.
    pacing: bool = True

    def active(self, units: str, method: str) -> bool:
        on = self.enabled if self.enabled is not None else units == "si"
        return on and method == "mapf-assigned"


class Mission(Section):
    """A whole mission file."""

    name: str = "mission"
    description: str = ""
    #: "paper": the paper's abstract length and time units; "si": metres and seconds.
    units: Literal["paper", "si"] = "si"
    formation: FormationSpec
    method: Literal[tuple(METHODS)] = "mapf"  # type: ignore[valid-type]
    gains: GainsSpec = GainsSpec()
    switch: SwitchSpec = SwitchSpec()
    assigned: AssignedSpec = AssignedSpec()
    limits: LimitsSpec = LimitsSpec()
    tolerance: PositiveFloat = 0.059
    plant: PlantSpec = PlantSpec()
    leader: LeaderSpec = LeaderSpec()
    obstacles: list[ObstacleSpec] = []
    #: Where the agents start: needed by the simulator; for a flight they start where
    #: they are (the bundled SITL places its vehicles there).
    start: StartSpec | None = None
    sim: SimSpec = SimSpec()
    # --- flying (swarmctl fly) ---
    vehicles: VehiclesSpec = VehiclesSpec()
    flight: FlightSpec = FlightSpec()
    geofence: GeofenceSpec | None = None
    failsafe: FailsafeSpec = FailsafeSpec()
    log: LogSpec = LogSpec()
    sitl: SitlSpec | None = None
    mqtt: MqttSpec | None = None
    #: Ground stations that see the swarm through the bridge (``docs/operators.md``).
    gcs: GcsSpec | None = None
    #: RTCM 3 corrections sent to every vehicle (``docs/operators.md``).
    rtk: RtkSpec | None = None
    tracking: TrackingSpec = TrackingSpec()


def consistency_errors(mission: Mission) -> list[tuple[str, str]]:
    """Cross-section checks a single section cannot make: ``(field, problem)`` pairs.

    Every vector must have the formation's dimension, and explicit starts must match
    the number of slots.
    """
    formation = mission.formation.build()
    d = formation.dim
    checks: list[tuple[str, list | None]] = [
        ("plant.F", mission.plant.F),
        ("plant.F_estimate", mission.plant.F_estimate),
        ("leader.start", mission.leader.start),
        ("leader.velocity", mission.leader.velocity),
    ]
    checks += [(f"leader.waypoints[{i}]", w) for i, w in enumerate(mission.leader.waypoints or [])]
    start = mission.start
    if start is not None:
        checks += [(f"start.positions[{i}]", p) for i, p in enumerate(start.positions or [])]
    if start is not None and start.box is not None:
        checks += [("start.box.lower", start.box.lower)]
        checks += [("start.box.upper", start.box.upper)]
    for i, ob in enumerate(mission.obstacles):
        for key in ("center", "lower", "upper", "velocity"):
            checks.append((f"obstacles[{i}].{key}", getattr(ob, key, None)))
    errors = [
        (where, f"has {len(vec)} components, but the formation is {d}D")
        for where, vec in checks
        if vec is not None and len(vec) != d
    ]
    if mission.gains.K is not None and len(mission.gains.K) != d:
        errors.append(("gains.K", f"must be {d}×{d} for a {d}D formation"))
    if start is not None and start.positions is not None and len(start.positions) != formation.n:
        errors.append(
            ("start.positions", f"{len(start.positions)} positions for {formation.n} slots")
        )
    errors += flight_errors(mission, formation)
    errors += spare_errors(mission, formation)
    if mission.sitl is not None:
        everyone = formation.n + len(mission.vehicles.spares)  # the spares stand in too
        errors += cut_errors(mission.sitl.faults, everyone)
        errors += mission.sitl.vehicle_list_errors(everyone)
    return errors


def flight_errors(mission: Mission, formation: Formation) -> list[tuple[str, str]]:
    """Checks of the flying sections against the formation."""
    errors: list[tuple[str, str]] = []
    n = formation.n
    v = mission.vehicles
    if v.networks is None:
        if v.sysids is not None and len(v.sysids) != n:
            errors.append(("vehicles.sysids", f"{len(v.sysids)} system ids for {n} slots"))
        if v.count is not None and v.count != n:
            errors.append(("vehicles.count", f"{v.count} vehicles for {n} slots"))
    else:
        errors += network_errors(v.networks, n)
    if mission.flight.geodetic_waypoints is not None and mission.leader.waypoints is not None:
        errors.append(
            ("flight.geodetic_waypoints", "give either these or leader.waypoints, not both")
        )
    if mission.flight.geodetic_waypoints is not None and mission.leader.speed is None:
        errors.append(("leader.speed", "geodetic waypoints need a speed"))
    return errors


def spare_errors(mission: Mission, formation: Formation) -> list[tuple[str, str]]:
    """Spares fly a planar formation (they take a vacated altitude layer), and the
    stand-in has one place for each."""
    spares = mission.vehicles.spares
    errors: list[tuple[str, str]] = []
    if spares and formation.dim == 3:
        errors.append(("vehicles.spares", "spares fly planar formations (altitude layers)"))
    at = None if mission.sitl is None else mission.sitl.spare_positions
    if at is not None and len(at) != len(spares):
        errors.append(("sitl.spare_positions", f"{len(at)} positions for {len(spares)} spares"))
    return errors


def network_errors(networks: list, n: int) -> list[tuple[str, str]]:
    """Several networks: each says how many vehicles it holds, and they fill the slots."""
    if len(networks) == 1:
        size = networks[0].size
        if size is not None and size != n:
            return [("vehicles.networks[0]", f"{size} vehicles for {n} slots")]
        return []
    errors = []
    for j, net in enumerate(networks):
        if net.size is None:
            errors.append(
                (f"vehicles.networks[{j}]", "give 'sysids' or 'count' (there are several networks)")
            )
    if not errors:
        total = sum(net.size for net in networks)
        if total != n:
            sizes = " + ".join(str(net.size) for net in networks)
            errors.append(("vehicles.networks", f"{sizes} = {total} vehicles for {n} slots"))
    return errors


def simulation_errors(mission: Mission) -> list[tuple[str, str]]:
    """What the simulator needs beyond the schema: a start."""
    if mission.start is None:
        return [("start", "the simulator needs a 'start' section (positions or box)")]
    return []
