"""Configuration of a SITL run (the command line and Python both build one)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from swarmctl_sitl.fleet import DYNAMICS_MODELS, RESPONSES, Dynamics

#: ``SitlConfig.px4_streams``: PX4's unasked stream sets.
PX4_STREAMS = ("recorded", "minimal")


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
    #: Wall seconds the stand-in's own event loop may be held up (the host stalled it: a
    #: scheduler, a garbage collection, a long callback of a bridge in the same process)
    #: before its simulated world waits for the rest, as a lockstep SITL does; 0: never
    #: wait. A host stall of d wall seconds is d x speedup of vehicle time, which no
    #: real autopilot would see; a link or a bridge in another process stalls as before.
    max_host_stall: float = 0.05
    physics_rate: float = 50.0
    logic_rate: float = 10.0
    #: PX4's unasked rate (Hz, simulated time) of GLOBAL_POSITION_INT, LOCAL_POSITION_NED
    #: and ATTITUDE. None: 10 Hz with the minimal streams (fast boot), the recorded rates
    #: (20, 20, 10 Hz) with the recorded ones (realistic boot); see ``px4_streams``.
    position_rate: float | None = None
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
    #: How the vehicles boot (swarmctl_sitl.boot): "realistic" replays the recorded
    #: firmware's boot (ArduCopter armable in GUIDED after ~41 s, PX4 after ~2.5 s) and
    #: PX4's recorded unasked streams; "fast" is the quick start with ``ready_after``.
    #: None: "fast" if ``ready_after`` is given, else "realistic".
    boot: str | None = None
    #: Fast boot only: simulated seconds from start until GPS fix (half of it) and
    #: armable (None: 2 s). Setting it without ``boot`` selects the fast boot.
    ready_after: float | None = None
    #: PX4's unasked stream set: "recorded" is what the recorded firmware streams on its
    #: API link (``telemetry.PX4_RECORDED_RATES``, about 260 messages a second), "minimal"
    #: the fast boot's few streams. None: follows ``boot`` ("recorded" with the realistic
    #: boot, "minimal" with the fast one). ArduCopter streams nothing unasked either way.
    px4_streams: str | None = None
    signing_key: bytes | None = None
    #: Send the frames of one event-loop turn as one datagram (as PX4 does); fewer syscalls.
    coalesce: bool = False
    seed: int = 0
    dynamics: Dynamics = field(default_factory=Dynamics)
    #: "calibrated": every setpoint flies through the velocity response fitted to the real
    #: firmware of ``autopilot`` (docs/sitl.md, "Velocity response"); "plant": the paper's
    #: LTI plant with an ideal inner loop (``dynamics`` F, G, F̂, ``multicopter``).
    dynamics_model: str = "calibrated"
    #: Faults applied when the stand-in is built: events as
    #: :func:`swarmctl_sitl.faults.apply_schedule` takes them (``{"t": 0, "vehicle":
    #: "all", "loss": 0.1}``); those due at t = 0 are in force from the first message.
    faults: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        # The fleet's velocity response follows dynamics_model and the flavour.
        if self.dynamics_model not in DYNAMICS_MODELS:
            raise ValueError(f"dynamics_model must be one of {DYNAMICS_MODELS}")
        response = RESPONSES.get(self.autopilot) if self.dynamics_model == "calibrated" else None
        if self.dynamics.response is not response:
            self.dynamics = replace(self.dynamics, response=response)
        self._resolve_boot()

    def _resolve_boot(self) -> None:
        """``boot`` from ``ready_after`` when unset; ``ready_after`` belongs to the fast boot."""
        if self.boot is None:
            self.boot = "fast" if self.ready_after is not None else "realistic"
        if self.boot not in ("realistic", "fast"):
            raise ValueError(f"boot is 'realistic' or 'fast', not {self.boot!r}")
        if self.boot == "realistic" and self.ready_after is not None:
            raise ValueError("ready_after is the fast boot's; say boot='fast' to use it")
        if self.boot == "fast" and self.ready_after is None:
            self.ready_after = 2.0
        if self.px4_streams is None:
            self.px4_streams = "recorded" if self.boot == "realistic" else "minimal"
        if self.px4_streams not in PX4_STREAMS:
            raise ValueError(f"px4_streams is one of {PX4_STREAMS}, not {self.px4_streams!r}")

    def sysid(self, i: int) -> int:
        return self.sysids[i] if self.sysids else i + 1
