"""One vehicle's telemetry, typed: each message the bridge uses is converted once, on arrival.

The flight never reads a raw MAVLink message: it reads these fields. What a field
means is decided here, in one place: a GLOBAL_POSITION_INT of all zeros is "no fix"
(ArduCopter sends it before its first fix), a negative ``battery_remaining`` is
"unknown", a HEARTBEAT counts only from the autopilot component (a camera or gimbal
on the same system id sends HEARTBEATs of its own, with other modes and no armed flag).

Times are the flight clock's (``swarmctl.timebase.now``, the loop's) seconds of arrival; the vehicle's own clock is
``boot_time`` (``time_boot_ms``), which runs faster than the wall under a SITL speedup.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmctl.link.gaps import GapLog

M = mavlink
#: A position, as (latitude °, longitude °, altitude m AMSL).
Geodetic = tuple[float, float, float]


def _no_mode(_custom_mode: int) -> str:
    return ""


@dataclass(slots=True)
class Telemetry:
    """The latest state of one vehicle as its messages told it."""

    #: Turns a HEARTBEAT's custom_mode into a mode name (set by the autopilot dialect).
    mode_names: Callable[[int], str] = field(default=_no_mode, repr=False)

    # HEARTBEAT (autopilot component only)
    heartbeat_at: float = 0.0
    heartbeats: int = 0
    armed: bool = False
    #: Whether this vehicle has been seen armed since we connected.
    ever_armed: bool = False
    custom_mode: int = 0
    mode: str = ""
    system_status: int = 0

    # GLOBAL_POSITION_INT
    position_at: float | None = None
    positions: int = 0
    #: The recent long gaps between two positions: the link's silences (silence_since).
    silences: GapLog = field(default_factory=GapLog, repr=False)
    #: The usual interval between two positions (wall s, a running average).
    position_interval: float = 0.0
    #: None until the vehicle has a fix (and whenever it reports all zeros).
    geodetic: Geodetic | None = None
    relative_altitude: float | None = None  # m above home
    velocity: tuple[float, float, float] | None = None  # NED m/s
    #: Degrees clockwise from north (GLOBAL_POSITION_INT.hdg); None when not known.
    heading: float | None = None
    boot_time: float | None = None  # s, the vehicle's clock

    # SYS_STATUS
    status_at: float | None = None
    sensors_health: int = 0
    battery: float | None = None  # percent; None when the vehicle does not know

    # HOME_POSITION
    home: Geodetic | None = None

    # EXTENDED_SYS_STATE
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED

    # EKF_STATUS_REPORT (ArduPilot)
    ekf_flags: int | None = None
    ekf_at: float | None = None

    # STATUSTEXT
    last_text: str = ""
    last_text_at: float | None = None
    #: The latest text that explains a refused arm ("PreArm: …", "Arm: …", PX4's
    #: "Preflight Fail: …" / "Arming denied …").
    arm_reason: str = ""
    #: Texts not yet taken by the flight: (severity, text, wall); bounded.
    texts: deque = field(default_factory=lambda: deque(maxlen=64), repr=False)

    def update(self, m: mavlink.MAVLink_message, wall: float) -> None:
        """Fold one message in (types the bridge does not use are ignored)."""
        convert = _CONVERTERS.get(m.get_type())
        if convert is not None:
            convert(self, m, wall)

    def position_fields(self, fields: tuple, wall: float) -> None:
        """A GLOBAL_POSITION_INT as raw fields (time_boot_ms, lat, lon, alt, relative_alt,
        vx, vy, vz, hdg: ``fastpath.unpack_position``), folded in as :meth:`update` would."""
        ms, lat, lon, alt, rel, vx, vy, vz, hdg = fields
        last = self.position_at
        if last is not None:
            gap = wall - last
            if not self.position_interval:
                self.position_interval = gap  # the first interval: the usual one so far
            elif not self.silences.note(gap, wall, self.position_interval):
                self.position_interval += 0.1 * (gap - self.position_interval)
        self.position_at = wall
        self.positions += 1
        self.boot_time = ms / 1000.0
        if lat == 0 and lon == 0:  # ArduCopter before its first fix
            self.geodetic = None
            self.relative_altitude = None
            self.velocity = None
            return
        self.geodetic = (lat / 1e7, lon / 1e7, alt / 1000.0)
        self.relative_altitude = rel / 1000.0
        self.velocity = (vx / 100.0, vy / 100.0, vz / 100.0)
        self.heading = None if hdg == 65535 else hdg / 100.0  # UINT16_MAX: unknown

    def silence_since(self, since: float, now: float, merge: float = 0.0) -> float:
        """The longest wall-time gap between two positions that ended after ``since``
        (wall), counting the one still open ``now``: how long the vehicle's link was
        silent, which explains it leaving the velocity mode as much as a pilot would.
        Silences less than ``merge`` wall s apart count as one (``GapLog.longest``)."""
        open_gap = 0.0 if self.position_at is None else now - self.position_at
        return self.silences.longest(since, open_gap, now, merge)

    def set_mode_names(self, mode_names: Callable[[int], str]) -> None:
        self.mode_names = mode_names
        self.mode = mode_names(self.custom_mode) if self.heartbeats else ""

    # --- derived ------------------------------------------------------------------------
    @property
    def has_fix(self) -> bool:
        return self.geodetic is not None

    @property
    def gps_healthy(self) -> bool:
        return bool(self.sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS)

    @property
    def prearm_ok(self) -> bool:
        return bool(self.sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)


def _heartbeat(t: Telemetry, m, wall: float) -> None:
    if m.get_srcComponent() != M.MAV_COMP_ID_AUTOPILOT1:
        return
    t.heartbeat_at = wall
    t.heartbeats += 1
    t.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    t.ever_armed = t.ever_armed or t.armed
    if m.custom_mode != t.custom_mode or t.heartbeats == 1:
        t.custom_mode = m.custom_mode
        t.mode = t.mode_names(m.custom_mode)
    t.system_status = m.system_status


def _position(t: Telemetry, m, wall: float) -> None:
    t.position_fields(
        (m.time_boot_ms, m.lat, m.lon, m.alt, m.relative_alt, m.vx, m.vy, m.vz, m.hdg), wall
    )


def _sys_status(t: Telemetry, m, wall: float) -> None:
    t.status_at = wall
    t.sensors_health = m.onboard_control_sensors_health
    t.battery = None if m.battery_remaining < 0 else float(m.battery_remaining)


def _home(t: Telemetry, m, wall: float) -> None:
    t.home = (m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)


def _extended(t: Telemetry, m, wall: float) -> None:
    t.landed_state = m.landed_state


#: How a refused arm's reason starts (ArduPilot, PX4).
ARM_REASONS = ("PreArm:", "Arm:", "Preflight Fail", "Arming denied", "Preflight")


def _statustext(t: Telemetry, m, wall: float) -> None:
    text = m.text
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    text = text.rstrip("\x00")
    t.last_text = text
    t.last_text_at = wall
    if text.startswith(ARM_REASONS):
        t.arm_reason = text
    t.texts.append((m.severity, text, wall))


def _ekf(t: Telemetry, m, wall: float) -> None:
    t.ekf_flags = m.flags
    t.ekf_at = wall


#: The messages the bridge reads (the converters above, and the acknowledgements its
#: commands wait for): a flight's connections drop every other id by its header.
USED_MESSAGES = frozenset(
    {
        M.MAVLINK_MSG_ID_HEARTBEAT,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_HOME_POSITION,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        M.MAVLINK_MSG_ID_STATUSTEXT,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
        M.MAVLINK_MSG_ID_COMMAND_ACK,
    }
)

_CONVERTERS: dict[str, Callable[[Telemetry, mavlink.MAVLink_message, float], None]] = {
    "HEARTBEAT": _heartbeat,
    "GLOBAL_POSITION_INT": _position,
    "SYS_STATUS": _sys_status,
    "HOME_POSITION": _home,
    "EXTENDED_SYS_STATE": _extended,
    "STATUSTEXT": _statustext,
    "EKF_STATUS_REPORT": _ekf,
}
