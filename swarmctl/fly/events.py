"""What happens in a flight, as events and a status snapshot that every view reads.

The terminal view, the ``--json`` printer, the flight log and MQTT all follow the
same stream (through :class:`~swarmctl.fly.port.FlightPort`), so they can never
disagree about what happened.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

Level = Literal["info", "warning", "error"]


@dataclass(frozen=True)
class Event:
    kind: str
    message: str
    t: float | None = None  # vehicle seconds since control start (None before it)
    #: The vehicle it concerns (a :data:`VehicleId`), if one.
    sysid: int | str | None = None
    level: Level = "info"
    wall: float = field(default_factory=time.time)
    data: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(d.pop("data"))
        return d


#: How the outputs (view, flight log, ``--json``, MQTT) name a vehicle: its system id
#: when the flight has one MAVLink network, ``"net:sysid"`` when it has several (a
#: system id is unique only within its network).
VehicleId = int | str


def vehicle_id(network: str | None, sysid: int) -> VehicleId:
    """The name of vehicle ``sysid`` of ``network`` (None: the flight has one network)."""
    return sysid if network is None else f"{network}:{sysid}"


@dataclass
class VehicleStatus:
    sysid: int
    slot: int
    autopilot: str = ""
    #: A :class:`~swarmctl.fly.states.VehicleState` value.
    state: str = "connecting"
    mode: str = ""
    armed: bool = False
    link_quality: float = 0.0  # fraction of the expected position messages received
    battery: float | None = None
    position: tuple[float, float, float] | None = None  # north, east, up (m)
    geodetic: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    setpoint: tuple[float, float, float] | None = None
    error: float | None = None  # distance to its slot (m)
    #: Before arming: why it is not armable yet (its autopilot's reason); None when ready.
    waiting: str | None = None
    #: Its MAVLink network's name when the flight has several (None: one network).
    network: str | None = None
    #: Degrees clockwise from north, as the vehicle reports it (None: unknown).
    heading: float | None = None
    #: Where its slot is now (north, east, up; up None for a planar formation flown in
    #: altitude layers), while the controller flies it; None otherwise.
    target: tuple[float, float, float | None] | None = None
    #: A spare (``vehicles.spares``): ready on the ground until it takes a slot.
    spare: bool = False
    #: Times it rejoined the formation after it was lost to its link (issue 24).
    rejoins: int = 0

    @property
    def id(self) -> VehicleId:
        """The vehicle's name in every output: ``sysid``, or ``"net:sysid"``."""
        return vehicle_id(self.network, self.sysid)


@dataclass
class FlightStatus:
    mission: str
    phase: str = "connect"
    t: float | None = None
    formation_error: float | None = None
    min_separation: float | None = None
    leader: tuple[float, float] | None = None
    vehicles: list[VehicleStatus] = field(default_factory=list)
    ticks: int = 0
    #: The map of the flight for a plan view, in the shared frame (north, east[, up]):
    #: the leader's route as last set (its start, then its waypoints; None for a
    #: velocity), the obstacles where they are now, the geofence. Set once control starts.
    route: list[list[float]] | None = None
    obstacles: list[dict[str, Any]] = field(default_factory=list)
    geofence: dict[str, Any] | None = None
    #: What plugged interfaces report of themselves, by name (``"rtk"``: the corrections'
    #: age and rate; ``"gcs"``: the forwarding counters), shown by every view.
    interfaces: dict[str, dict[str, Any]] = field(default_factory=dict)


Listener = Callable[[Event], None]


class EventBus:
    def __init__(self) -> None:
        self.listeners: list[Listener] = []
        self.history: list[Event] = []

    def subscribe(self, listener: Listener) -> None:
        self.listeners.append(listener)

    def emit(self, event: Event) -> Event:
        self.history.append(event)
        for listener in list(self.listeners):
            with contextlib.suppress(Exception):  # a broken view must never stop the flight
                listener(event)
        return event
