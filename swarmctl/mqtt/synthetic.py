"""A synthetic flight for the MQTT interface: a status of N vehicles, no MAVLink.

``MqttInterface(SyntheticPort(synthetic_status(1000)), spec)`` publishes exactly what it
would for a real flight of that many vehicles, so the publishing cost (and the
payloads) can be measured and tested without a simulator able to fly them
(``benchmarks/bench_mqtt.py --isolated``, ``tests/test_mqtt_schema2.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from swarmctl.fly.events import Event, EventBus, FlightStatus, Level, VehicleId, VehicleStatus
from swarmctl.fly.port import Reply

NO_COMMANDS = Reply(False, "a synthetic flight takes no commands")


def synthetic_status(
    n: int, networks: int = 1, mission: str = "synthetic", spacing: float = 5.0
) -> FlightStatus:
    """N controlled vehicles on a grid; with several networks, vehicle k is on network
    ``chr(ord('a') + k % networks)`` (ids ``"a:1"``, ``"b:1"``, ...)."""
    vehicles = []
    for k in range(n):
        net = None if networks == 1 else chr(ord("a") + k % networks)
        sysid = 1 + (k if networks == 1 else k // networks)
        v = VehicleStatus(sysid, k, "px4", "controlled", "OFFBOARD", True, 1.0, 100.0)
        v.network = net
        vehicles.append(v)
    status = FlightStatus(mission, "trajectory", 0.0, 0.1, spacing, (0.0, 0.0), vehicles)
    advance(status, 0.0, spacing)
    return status


def advance(status: FlightStatus, t: float, spacing: float = 5.0) -> None:
    """Move the swarm to time ``t`` (north at 0.5 m/s), as the flight's status refresh does.

    Values are on schema 2's grid (mm, 1e-7 degree, 0.1 % of battery), so a payload
    read back equals the status exactly."""
    side = max(1, math.ceil(math.sqrt(len(status.vehicles))))
    north = 0.5 * t
    status.t = t
    status.leader = (north, 0.0)
    status.ticks = int(20 * t)
    for k, v in enumerate(status.vehicles):
        n = round(north + spacing * (k // side) + 0.01 * math.sin(t + k), 3)
        e = round(spacing * (k % side) + 0.01 * math.cos(t + k), 3)
        up = round(10.0 + 0.001 * k, 3)
        v.position = (n, e, up)
        v.geodetic = (
            round(47.397742 + n / 111_111.0, 7),
            round(8.545594 + e / 75_000.0, 7),
            round(500.0 + up, 3),
        )
        v.velocity = (0.5, round(0.01 * math.cos(t), 3), 0.0)
        v.setpoint = (0.5, 0.0, 0.0)
        v.error = round(0.01 + 0.001 * (k % 7), 3)
        v.battery = round(100.0 - 0.01 * t, 1)


class SyntheticPort:
    """The part of :class:`~swarmctl.fly.port.FlightPort` an interface reads; every verb
    is refused (there is no flight to steer)."""

    def __init__(self, status: FlightStatus) -> None:
        self.status = status
        self.bus = EventBus()

    @property
    def mission_name(self) -> str:
        return self.status.mission

    @property
    def events(self) -> list[Event]:
        return self.bus.history

    @property
    def commanded(self) -> list[VehicleId]:
        return [v.id for v in self.status.vehicles]

    def subscribe(self, listener: Callable[[Event], None]) -> None:
        self.bus.subscribe(listener)

    def note(self, kind: str, message: str, level: Level = "info", **data) -> None:
        self.bus.emit(Event(kind, message, self.status.t, level=level, data=data))

    def pause(self) -> Reply:
        return NO_COMMANDS

    resume = land = return_to_launch = abort = pause

    def move_leader(self, *args, **kwargs) -> Reply:
        return NO_COMMANDS

    def change_formation(self, *args, **kwargs) -> Reply:
        return NO_COMMANDS
