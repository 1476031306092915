"""What the supervisor reads and says: the records of one tick (no I/O, no clock).

A :class:`Snapshot` is the swarm at one tick, a :class:`Policy` what the mission asks,
a :class:`Decision` what the tick does (with its :class:`Notice` events); the
:class:`Controller` is what the supervisor needs of the formation controller. They are
here, apart from the judgement, because every part of the supervisor
(:mod:`~swarmctl.fly.supervisor`, :mod:`~swarmctl.fly.links`,
:mod:`~swarmctl.fly.healing`) reads them, and the shell builds and applies them;
:class:`Roster` is what those parts share of the supervisor: who is flown, in what
state, and the one way a vehicle stops being flown.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from swarmctl.fly.events import Level
from swarmctl.fly.geofence import Geofence
from swarmctl.fly.states import Outcome, Phase, VehicleState
from swarmctl.mission.flight import FailsafeSpec

#: Wall seconds between two ticks beyond which our own loop was late.
LATE_TICK = 0.25
#: A vehicle above this (m above home) is in the air.
AIRBORNE_ABOVE = 0.5


@dataclass(frozen=True)
class Notice:
    """An event the shell reports (to the log, the views, MQTT)."""

    kind: str
    message: str
    level: Level = "info"
    sysid: int | str | None = None  # the vehicle's name (Policy.sysids)
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Snapshot:
    """The swarm at one tick, every array indexed by vehicle (slot order).

    Ages and gaps are vehicle seconds (the wall times the clock's rate), so the
    failsafe limits mean the same under a SITL speedup as on a real vehicle.
    """

    t: float  # mission time: vehicle seconds since formation control started
    #: Wall seconds since the previous tick (0 for the first).
    since_last_tick: float
    rate: float  # vehicle seconds per wall second
    ned: np.ndarray  # (n, 3) north, east, down in the shared frame; NaN without a fix
    has_fix: np.ndarray  # (n,) bool
    position_age: np.ndarray  # (n,)
    #: Vehicle seconds since its newest HEARTBEAT or position, whichever is newer.
    heard_age: np.ndarray  # (n,)
    armed: np.ndarray  # (n,) bool
    in_velocity_mode: np.ndarray  # (n,) bool
    mode: tuple[str, ...]
    relative_altitude: np.ndarray  # (n,) m above home; NaN when unknown
    #: Longest gap between two setpoints sent to each vehicle, recently (vehicle s).
    stream_gap: np.ndarray  # (n,)
    #: (n, 3) measured velocity, north, east, down (m/s, ``Telemetry.velocity``); NaN
    #: when unknown (None: unknown for every vehicle).
    velocity: np.ndarray | None = None
    #: Longest recent silence of each vehicle's link, no position (vehicle s); None:
    #: unknown for every vehicle.
    silence: np.ndarray | None = None
    #: (n,) each vehicle's battery (percent, NaN unknown); None: unknown for all.
    battery: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.ned)

    def measured_velocity(self) -> np.ndarray:
        """``velocity`` as an (n, 3) NED array, NaN where unknown."""
        if self.velocity is None:
            return np.full((self.n, 3), np.nan)
        return np.asarray(self.velocity, dtype=float)


@dataclass(frozen=True)
class Policy:
    """What the mission says the supervisor should do, and what each vehicle tolerates."""

    failsafe: FailsafeSpec
    #: Each vehicle's name in notices and reports: its system id, or "net:sysid" when the
    #: flight spans several MAVLink networks.
    sysids: tuple[int | str, ...]
    #: Per vehicle: the mode that follows our setpoints, and how long it does so without one.
    velocity_mode: tuple[str, ...]
    setpoint_timeout: np.ndarray  # (n,) vehicle seconds
    altitudes: np.ndarray  # (n,) target altitude of each vehicle (m above the origin)
    rate: float = 10.0  # control ticks per vehicle second
    max_time: float = np.inf
    altitude_gain: float = 1.0
    max_climb: float = 1.0
    geofence: Geofence | None = None
    #: The controller's frame: 2, [north, east] with each vehicle holding its altitude
    #: layer (``altitudes``); 3, [north, east, up] with the vertical from the formation.
    dim: int = 2
    #: (n, 2) where each vehicle (slot order) took off, [north, east] in the shared frame:
    #: a 3D formation flies there (at the ``altitudes``) before it lands.
    launch: np.ndarray | None = None
    #: Speed (m/s) of the synchronised flight to the landing layout, and how close to its
    #: place every vehicle must come (m).
    layout_speed: float = 1.0
    tolerance: float = 0.5
    #: Per vehicle: its autopilot's hold mode (a vehicle lost to its link is reclaimed
    #: only from it or the velocity mode); empty: not known, any mode but a pilot's.
    hold_mode: tuple[str, ...] = ()
    #: Horizontal distance within which one vehicle is above another (landing order).
    column_radius: float = 1.0
    #: Fastest a rejoining or departing vehicle is flown (m/s): the controller's S_max.
    approach_speed: float = 2.0
    #: The spares (vehicle indices, after the slots' vehicles): ready on the ground, not
    #: flown until one takes a vacated slot (``vehicles.spares``).
    spares: tuple[int, ...] = ()

    def late_after(self, clock_rate: float) -> float:
        """Wall seconds between ticks beyond which a tick is late."""
        return max(LATE_TICK, 5.0 / (self.rate * clock_rate))


class Controller(Protocol):
    """What the supervisor needs of the formation controller (FormationControl)."""

    formed_at: float | None

    def step(
        self,
        t: float,
        x: np.ndarray,
        foreign: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
        age: np.ndarray | None = None,
    ) -> Any: ...

    def hold(self, t: float) -> None:
        """Time up to ``t`` is not the controller's to integrate (a pause)."""

    def retire(self, index: int, x: np.ndarray) -> int | None: ...

    # Vehicles coming back (issue 24); FormationControl has them.
    def free_slots(self) -> np.ndarray: ...

    def slot_position(self, slot: int) -> np.ndarray: ...

    def slot_velocity(self) -> np.ndarray: ...

    def admit(self, slot: int, x: np.ndarray) -> None: ...


@dataclass
class Decision:
    """What one tick does. ``targets[j]`` gets ``velocity[j]`` (NED m/s)."""

    targets: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: Vehicles no longer commanded from now on (they leave the setpoint stream).
    retired: list[int] = field(default_factory=list)
    #: Vehicles to put back into the velocity mode (streaming first): they rejoin.
    reclaim: list[int] = field(default_factory=list)
    #: Vehicles to land now, one by one (a low battery), out of the setpoint stream.
    land: list[int] = field(default_factory=list)
    #: Vehicles to send home now (RTL), likewise.
    rtl: list[int] = field(default_factory=list)
    #: Spares to launch now: (vehicle, altitude above the origin): arm, take off
    #: vertically there, then into the velocity mode (streaming first).
    launch: list[tuple[int, float]] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)
    #: The flight's phase from now on (None: unchanged).
    phase: Phase | None = None
    #: The phase this tick is logged under (None: the tick is not logged).
    log_phase: Phase | None = None
    step: Any = None
    separation: float | None = None
    outcome: Outcome | None = None
    late: bool = False

    def stop(self, ks: Sequence[int]) -> None:
        self.targets = np.asarray(list(ks), dtype=int)
        self.velocity = np.zeros((len(self.targets), 3))

    def notice(self, kind: str, message: str, level: Level = "info", **data: Any) -> None:
        sysid = data.pop("sysid", None)
        self.notices.append(Notice(kind, message, level, sysid, data))


class Roster(Protocol):
    """What the supervisor's parts share of it (the :class:`~swarmctl.fly.supervisor.
    Supervisor` is one): each vehicle's state, who is commanded (in the controller's
    order), the controller, and the one way a vehicle stops being commanded, so that
    the link judgement and the healing change them as the supervisor itself does."""

    policy: Policy
    states: list[VehicleState]
    commanded: list[int]
    control: Controller | None

    def retire(self, k: int, s: Snapshot, d: Decision, state: VehicleState) -> None:
        """``k`` is no longer commanded: off the controller (its slot freed), ``state``."""

    def frame(self, s: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's position and velocity in the controller's frame."""

    @property
    def ending(self) -> bool:
        """Whether the end has begun (a landing layout, an operator's end)."""
