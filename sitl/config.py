"""Configuration of a SITL run (the command line and Python both build one)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

from swarmctl_sitl.battery import BatteryConfig
from swarmctl_sitl.fleet import DYNAMICS_MODELS, RESPONSES, Dynamics
from swarmctl_sitl.radio import RadioConfig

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
    #: :func:`swarmctl_sitl.faults.apply_schedule` takes them (``{"t": 0, "sysid":
    #: "all", "loss": 0.1}``; ``sysid`` or the older 0-based ``vehicle`` index); those due at t = 0 are in force from the first message.
    faults: list[dict] = field(default_factory=list)
    # --- vehicles that differ (docs/sitl.md, "Vehicles that differ"); all off by default
    #: Simulated second at which each vehicle is powered on (one value: all of them):
    #: silent before (it sends and answers nothing), its ``time_boot_ms`` and its boot
    #: start there. None: every vehicle at 0.
    power_on: float | Sequence[float] | None = None
    #: Metres added to each vehicle's home altitude (one value: all of them), ground
    #: that is not flat: its AMSL ``alt``, HOME_POSITION and ground are that much
    #: higher; ``relative_alt`` stays above its own home. None: all at ``home``'s.
    home_altitudes: float | Sequence[float] | None = None
    #: Take-off climb rates differ by up to this fraction: vehicle i climbs at
    #: (1 − climb_spread · u_i) of the model's rate, u_i uniform in [0, 1) from ``seed``.
    climb_spread: float = 0.0
    #: PX4: simulated seconds from the ACK of a mode change accepted in AUTO_TAKEOFF to
    #: the commander's mode update; a take-off that completes (within NAV_MC_ALT_RAD,
    #: 0.8 m) before then wins, AUTO_LOITER, and the mode asked for is lost (recorded:
    #: px4-sih-offboard-after-takeoff). 0: off (a change applies at once, the take-off
    #: ends 0.1 m short of its altitude as before).
    px4_takeoff_race: float = 0.0
    #: A SiK telemetry radio between the vehicles and the bridge (:mod:`swarmctl_sitl.radio`;
    #: a mapping of ``RadioConfig``'s fields is taken too, as a mission's ``sitl.radio``
    #: gives it). None: no radio, unlimited links as before.
    radio: RadioConfig | Mapping | None = None
    #: A battery that drains with flight time and load, reported as the firmware does
    #: (:mod:`swarmctl_sitl.battery`; a mapping of ``BatteryConfig``'s fields is taken
    #: too). None: the old drain (1800 s armed) and reports, unchanged.
    battery: BatteryConfig | Mapping | None = None

    def __post_init__(self) -> None:
        if isinstance(self.radio, Mapping):
            self.radio = RadioConfig(**self.radio)
        if isinstance(self.battery, Mapping):
            self.battery = BatteryConfig(**self.battery)
        # The fleet's velocity response follows dynamics_model and the flavour.
        if self.dynamics_model not in DYNAMICS_MODELS:
            raise ValueError(f"dynamics_model must be one of {DYNAMICS_MODELS}")
        response = RESPONSES.get(self.autopilot) if self.dynamics_model == "calibrated" else None
        if self.dynamics.response is not response:
            self.dynamics = replace(self.dynamics, response=response)
        self._resolve_boot()
        self.power_on_times()  # validate now, not when the stand-in starts
        self.home_altitude_offsets()
        if not (math.isfinite(self.climb_spread) and 0.0 <= self.climb_spread <= 0.5):
            raise ValueError(f"climb_spread is a fraction in [0, 0.5], not {self.climb_spread!r}")
        if not (math.isfinite(self.px4_takeoff_race) and 0.0 <= self.px4_takeoff_race <= 10.0):
            raise ValueError(
                f"px4_takeoff_race is seconds in [0, 10], not {self.px4_takeoff_race!r}"
            )

    def power_on_times(self) -> list[float]:
        """Each vehicle's power-on time (simulated s), from ``power_on``."""
        times = per_vehicle("power_on", self.power_on, self.count)
        bad = [x for x in times if x < 0]
        if bad:
            raise ValueError(f"power_on is simulated seconds >= 0, not {bad[0]!r}")
        return times

    def home_altitude_offsets(self) -> list[float]:
        """Metres added to each vehicle's home altitude, from ``home_altitudes``."""
        offsets = per_vehicle("home_altitudes", self.home_altitudes, self.count)
        bad = [x for x in offsets if abs(x) > 1000]
        if bad:
            raise ValueError(f"home_altitudes are metres within ±1000, not {bad[0]!r}")
        return offsets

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


def per_vehicle(name: str, value: float | Sequence[float] | None, n: int) -> list[float]:
    """``value`` as one finite number per vehicle: None is 0 for all, one number (or a
    list of one) is that for all, else a list of exactly ``n``."""
    if value is None:
        return [0.0] * n
    items = [value] if isinstance(value, int | float) else list(value)
    try:
        out = [float(x) for x in items]
    except (TypeError, ValueError):
        raise ValueError(f"{name} is a number or a list of numbers, not {value!r}") from None
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name} must be finite numbers, not {value!r}")
    if len(out) == 1:
        return out * n
    if len(out) != n:
        raise ValueError(f"{name} has {len(out)} values for {n} vehicles (give 1 or {n})")
    return out
