"""Configuration of a SITL run (the command line and Python both build one)."""

from __future__ import annotations

from dataclasses import dataclass, field

from sitl.fleet import Dynamics


@dataclass
class SitlConfig:
    count: int = 4
    autopilot: str = "px4"  # "px4" or "ardupilot"
    #: Geodetic home of the grid: latitude, longitude (degrees), altitude AMSL (m).
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    spacing: float = 3.0
    home_noise: float = 0.0
    #: Explicit homes as (north, east) metres from ``home``, one per vehicle (instead of the grid).
    home_offsets: list[tuple[float, float]] | None = None
    sysids: list[int] | None = None  # default 1..N
    speedup: float = 1.0
    physics_rate: float = 50.0
    logic_rate: float = 10.0
    #: Default stream rates in Hz (simulated time); the autopilot's own defaults if None.
    position_rate: float = 10.0
    host: str = "127.0.0.1"
    #: "default": per-vehicle ports as PX4/ArduPilot SITL; "shared": one socket for all.
    layout: str = "default"
    #: PX4: vehicle i sends its API link to api_port + i and its GCS link to gcs_port.
    api_port: int = 14540
    gcs_port: int = 14550
    #: PX4 local ports: api link binds api_bind + i, GCS link gcs_bind + i (0: ephemeral).
    api_bind: int = 14580
    gcs_bind: int = 18570
    #: ArduPilot: vehicle i sends to ardupilot_port + ardupilot_step · i.
    ardupilot_port: int = 14550
    ardupilot_step: int = 10
    #: Shared layout: all vehicles send to shared_port from one socket bound to shared_bind.
    shared_port: int = 14550
    shared_bind: int = 0
    #: Also serve every vehicle on one TCP server port (ArduPilot SITL's 5760; 0: an
    #: ephemeral port, see ``Sitl.tcp.bind``); None: no TCP server.
    tcp_port: int | None = None
    #: Simulated seconds from start until GPS fix (half of it) and armable.
    ready_after: float = 2.0
    signing_key: bytes | None = None
    #: Send the frames of one event-loop turn as one datagram (as PX4 does); fewer syscalls.
    coalesce: bool = False
    seed: int = 0
    dynamics: Dynamics = field(default_factory=Dynamics)

    def sysid(self, i: int) -> int:
        return self.sysids[i] if self.sysids else i + 1
