"""Telemetry messages built from the fleet state, with simulated time stamps."""

from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl.battery import BatteryReading
from swarmctl_sitl.fleet import Fleet
from swarmctl_sitl.geodesy import HomeFrames
from swarmctl_sitl.rtk import RTK_EPH, RTK_EPV, RTK_H_ACC, RTK_V_ACC

M = mavlink

#: Messages a vehicle can stream, by id; the order is the column of the interval table.
STREAMED = [
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_ATTITUDE,
    M.MAVLINK_MSG_ID_SYS_STATUS,
    M.MAVLINK_MSG_ID_GPS_RAW_INT,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_HOME_POSITION,
    M.MAVLINK_MSG_ID_BATTERY_STATUS,
    # ArduPilot (ardupilotmega dialect): sent when asked.
    apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    # PX4's further unasked streams on its API (onboard) link (realistic boot).
    M.MAVLINK_MSG_ID_HIGHRES_IMU,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    M.MAVLINK_MSG_ID_ODOMETRY,
    M.MAVLINK_MSG_ID_TIMESYNC,
    M.MAVLINK_MSG_ID_ALTITUDE,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    M.MAVLINK_MSG_ID_VFR_HUD,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE,
    M.MAVLINK_MSG_ID_PING,
    M.MAVLINK_MSG_ID_MISSION_CURRENT,
    M.MAVLINK_MSG_ID_VIBRATION,
]
#: PX4 SIH's unasked rates (Hz) on its API link, from px4-sih-boot-and-steps.tlog
#: (boot 6–20 s; PX4's nominal rates, the recording ran 1–2 % slow). GLOBAL_POSITION_INT,
#: LOCAL_POSITION_NED, ATTITUDE, GPS_RAW_INT, SYS_STATUS, EXTENDED_SYS_STATE and
#: HOME_POSITION were set by the recording's ground station (20, 20, 10, 2, 1, 1,
#: 0.5 Hz): those are the rates it shows. docs/sitl.md, "Boot and arming".
PX4_RECORDED_RATES = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
    M.MAVLINK_MSG_ID_PING: 1.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_VIBRATION: 0.5,
}
COLUMN = {msg_id: k for k, msg_id in enumerate(STREAMED)}
EKF_STATUS_REPORT = apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT
#: Streams built by ``Sitl._build_extra``: the EKF report and PX4's placeholders.
EXTRA = frozenset(STREAMED[STREAMED.index(EKF_STATUS_REPORT) :])
PX4_ONLY = EXTRA - {EKF_STATUS_REPORT}

#: REQUEST_DATA_STREAM groups (ArduPilot) → messages.
DATA_STREAMS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: [M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT],
    M.MAV_DATA_STREAM_POSITION: [
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ],
    M.MAV_DATA_STREAM_EXTRA1: [M.MAVLINK_MSG_ID_ATTITUDE],
    M.MAV_DATA_STREAM_EXTRA3: [
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    ],
}
DATA_STREAMS[M.MAV_DATA_STREAM_ALL] = [m for group in DATA_STREAMS.values() for m in group]

SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
)
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK


class Geodetic:
    """Each vehicle's geodetic position, computed once per telemetry tick for all."""

    def __init__(self, homes: np.ndarray) -> None:
        self.homes = homes  # (n, 3) lat, lon, alt AMSL
        self.t = -1.0
        self.lla = homes.copy()
        #: The homes' part of the conversion, done once (pymap3d's, bit for bit).
        self.frames = HomeFrames(homes)

    def update(self, fleet: Fleet, t: float, noise: np.ndarray) -> np.ndarray:
        if t != self.t:
            p = fleet.pos + noise
            lat, lon, alt = self.frames.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
            self.lla = np.column_stack([lat, lon, alt])
            self.t = t
        return self.lla


def heartbeat(autopilot_id: int, armed: bool, custom_mode: int, in_air: bool) -> M.MAVLink_message:
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    state = M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, autopilot_id, base, custom_mode, state, 3
    )


def global_position(i: int, fleet: Fleet, lla: np.ndarray, ms: int, fix: bool, home_alt: float):
    if not fix:  # no fix yet: all zeros, as a real ArduCopter sends before its EKF is up
        return M.MAVLink_global_position_int_message(ms, 0, 0, 0, 0, 0, 0, 0, 0)
    lat, lon, alt = lla[i]
    v = fleet.reported_vel[i]  # the estimate (fleet.vel is the truth)
    hdg = int(math.degrees(float(fleet.yaw[i])) % 360 * 100)
    return M.MAVLink_global_position_int_message(
        ms,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round(alt * 1000)),
        int(round((alt - home_alt) * 1000)),
        int(v[0] * 100),
        int(v[1] * 100),
        int(v[2] * 100),
        hdg,
    )


def local_position(i: int, fleet: Fleet, ms: int) -> M.MAVLink_message:
    p, v = fleet.pos[i], fleet.reported_vel[i]
    return M.MAVLink_local_position_ned_message(ms, *map(float, p), *map(float, v))


def attitude(i: int, fleet: Fleet, ms: int) -> M.MAVLink_message:
    v = fleet.vel[i]
    yaw = float(fleet.yaw[i])
    # Small tilt into the direction of travel (body frame), as a multicopter flies.
    forward = math.cos(yaw) * v[0] + math.sin(yaw) * v[1]
    right = -math.sin(yaw) * v[0] + math.cos(yaw) * v[1]
    pitch, roll = -0.02 * float(forward), 0.02 * float(right)
    return M.MAVLink_attitude_message(
        ms,
        roll,
        pitch,
        (yaw + math.pi) % (2 * math.pi) - math.pi,
        0.0,
        0.0,
        float(fleet.yaw_rate[i]),
    )


def sys_status(
    healthy_gps: bool, ready: bool, battery: float, reading: BatteryReading | None = None
) -> M.MAVLink_message:
    """SYS_STATUS: sensors, the pre-arm bit and the battery (a modelled pack's
    ``reading`` when the stand-in has one, ``swarmctl_sitl.battery``)."""
    health = SENSORS if healthy_gps else SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS
    present = SENSORS | PREARM
    if ready:
        health |= PREARM
    voltage, current, remaining = int(14800 + 2000 * battery), 1000, int(battery * 100)
    if reading is not None:
        voltage, current, remaining = reading.voltage_mv, reading.current_ca, reading.remaining
    return M.MAVLink_sys_status_message(
        present, present, health, 200, voltage, current, remaining, 0, 0, 0, 0, 0, 0
    )


def gps_raw(
    lla: np.ndarray, i: int, fleet: Fleet, usec: int, fix: bool, rtk: bool = False
) -> M.MAVLink_message:
    """GPS_RAW_INT: no fix, a 3D fix, or with fresh RTK corrections an RTK fixed one
    (fix type 6, smaller DOP, centimetre accuracies; ``swarmctl_sitl.rtk``)."""
    if not fix:
        return M.MAVLink_gps_raw_int_message(
            usec, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0
        )
    lat, lon, alt = lla[i]
    speed = int(np.hypot(*fleet.vel[i, :2]) * 100)
    if rtk:
        return M.MAVLink_gps_raw_int_message(
            usec,
            M.GPS_FIX_TYPE_RTK_FIXED,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000)),
            RTK_EPH,
            RTK_EPV,
            speed,
            65535,
            12,
            h_acc=RTK_H_ACC,
            v_acc=RTK_V_ACC,
        )
    return M.MAVLink_gps_raw_int_message(
        usec,
        M.GPS_FIX_TYPE_3D_FIX,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round(alt * 1000)),
        80,
        120,
        speed,
        65535,
        12,
    )


def extended_sys_state(landed_state: int) -> M.MAVLink_message:
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_MC, landed_state)


def home_position(home: np.ndarray) -> M.MAVLink_message:
    lat, lon, alt = home
    return M.MAVLink_home_position_message(
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round(alt * 1000)),
        0.0,
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
    )


def battery_status(battery: float, reading: BatteryReading | None = None) -> M.MAVLink_message:
    """BATTERY_STATUS: per-cell voltages, current, mAh drawn and the remaining %."""
    cells = [4200 - int(600 * (1 - battery))] * 4 + [65535] * 6
    current, consumed, remaining = 1000, -1, int(battery * 100)
    if reading is not None:
        cells, current = reading.cells_mv, reading.current_ca
        consumed, remaining = reading.consumed_mah, reading.remaining
    return M.MAVLink_battery_status_message(
        0,
        M.MAV_BATTERY_FUNCTION_ALL,
        M.MAV_BATTERY_TYPE_LIPO,
        2500,
        cells,
        current,
        consumed,
        -1,
        remaining,
    )


def autopilot_version(sysid: int, version: int) -> M.MAVLink_message:
    """AUTOPILOT_VERSION of ``sysid`` running firmware ``version`` (flight_sw_version)."""
    caps = (
        M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )
    uid = 0x5157_0000 + sysid
    return M.MAVLink_autopilot_version_message(
        caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1234, 0x5678, uid, [0] * 18
    )


# --- placeholders of PX4's further streams and ArduPilot's EKF report ----------------
# Plausible contents derived from the simulated state (what the stand-in does not model
# is constant); built from plain floats, so each costs about as much as one pack.
_GRAVITY = 9.80665
_NAN21 = [math.nan] * 21
_ZERO4 = [0.0] * 4


def quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def _tilt(i: int, fleet: Fleet) -> tuple[float, float, float]:
    """(roll, pitch, yaw) as ATTITUDE reports them."""
    vn, ve = float(fleet.vel[i, 0]), float(fleet.vel[i, 1])
    yaw = float(fleet.yaw[i])
    c, s = math.cos(yaw), math.sin(yaw)
    return 0.02 * (-s * vn + c * ve), -0.02 * (c * vn + s * ve), yaw


def highres_imu(i: int, fleet: Fleet, usec: int, alt: float) -> M.MAVLink_message:
    roll, pitch, _ = _tilt(i, fleet)
    press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
    return M.MAVLink_highres_imu_message(
        usec,
        _GRAVITY * pitch,
        -_GRAVITY * roll,
        -_GRAVITY,
        0.0,
        0.0,
        float(fleet.yaw_rate[i]),
        0.21,
        0.02,
        0.43,
        press,
        0.0,
        alt,
        25.0,
        0x1FFF,
        0,
    )


def attitude_quaternion(i: int, fleet: Fleet, ms: int) -> M.MAVLink_message:
    q = quaternion(*_tilt(i, fleet))
    return M.MAVLink_attitude_quaternion_message(
        ms, q[0], q[1], q[2], q[3], 0.0, 0.0, float(fleet.yaw_rate[i]), _ZERO4
    )


def odometry(i: int, fleet: Fleet, usec: int) -> M.MAVLink_message:
    p, v = fleet.pos[i], fleet.reported_vel[i]
    return M.MAVLink_odometry_message(
        usec,
        M.MAV_FRAME_LOCAL_NED,
        M.MAV_FRAME_BODY_FRD,
        float(p[0]),
        float(p[1]),
        float(p[2]),
        quaternion(*_tilt(i, fleet)),
        float(v[0]),
        float(v[1]),
        float(v[2]),
        0.0,
        0.0,
        float(fleet.yaw_rate[i]),
        _NAN21,
        _NAN21,
        0,
        M.MAV_ESTIMATOR_TYPE_NAIVE,
        100,
    )


def timesync(t: float) -> M.MAVLink_message:
    return M.MAVLink_timesync_message(0, max(1, int(t * 1e9)))  # a request (tc1 = 0)


def altitude(i: int, fleet: Fleet, usec: int, amsl: float, home_alt: float) -> M.MAVLink_message:
    up = -float(fleet.pos[i, 2])
    return M.MAVLink_altitude_message(usec, amsl, amsl, up, up, math.nan, max(up, 0.0))


def distance_sensor(i: int, fleet: Fleet, ms: int) -> M.MAVLink_message:
    cm = max(1, min(4000, int(-float(fleet.pos[i, 2]) * 100)))
    return M.MAVLink_distance_sensor_message(
        ms, 1, 4000, cm, M.MAV_DISTANCE_SENSOR_LASER, 0, M.MAV_SENSOR_ROTATION_PITCH_270, 0
    )


def attitude_target(i: int, fleet: Fleet, ms: int, armed: bool) -> M.MAVLink_message:
    q = quaternion(*_tilt(i, fleet))
    return M.MAVLink_attitude_target_message(
        ms, 0, q, 0.0, 0.0, float(fleet.yaw_rate[i]), 0.5 if armed else 0.0
    )


def position_target_local(i: int, fleet: Fleet, ms: int) -> M.MAVLink_message:
    p, v = fleet.pos[i], fleet.vel[i]
    nan = math.nan
    return M.MAVLink_position_target_local_ned_message(
        ms,
        M.MAV_FRAME_LOCAL_NED,
        0,
        float(p[0]),
        float(p[1]),
        float(p[2]),
        float(v[0]),
        float(v[1]),
        float(v[2]),
        nan,
        nan,
        nan,
        float(fleet.yaw[i]),
        float(fleet.yaw_rate[i]),
    )


def servo_output_raw(usec: int, armed: bool) -> M.MAVLink_message:
    pwm = 1500 if armed else 900
    return M.MAVLink_servo_output_raw_message(usec % (1 << 32), 0, pwm, pwm, pwm, pwm, 0, 0, 0, 0)


def vfr_hud(i: int, fleet: Fleet, amsl: float, armed: bool) -> M.MAVLink_message:
    v = fleet.reported_vel[i]
    speed = math.hypot(float(v[0]), float(v[1]))
    heading = int(math.degrees(float(fleet.yaw[i])) % 360)
    return M.MAVLink_vfr_hud_message(speed, speed, heading, 50 if armed else 0, amsl, -float(v[2]))


def estimator_status(usec: int, position: bool) -> M.MAVLink_message:
    flags = 0x0F7F if position else 0x00A7  # ESTIMATOR_STATUS_FLAGS: attitude, velocities, …
    return M.MAVLink_estimator_status_message(
        usec, flags, 0.02, 0.01, 0.01, 0.03, 0.0, 0.0, 0.5, 0.7
    )


def system_time(ms: int, unix_usec: int) -> M.MAVLink_message:
    return M.MAVLink_system_time_message(unix_usec, ms)


def scaled_pressure(ms: int, alt: float) -> M.MAVLink_message:
    press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
    return M.MAVLink_scaled_pressure_message(ms, press, 0.0, 2500)


def ping(usec: int, seq: int) -> M.MAVLink_message:
    return M.MAVLink_ping_message(usec, seq & 0xFFFFFFFF, 0, 0)  # a request to all


def mission_current() -> M.MAVLink_message:
    return M.MAVLink_mission_current_message(0)


def vibration(usec: int) -> M.MAVLink_message:
    return M.MAVLink_vibration_message(usec, 0.01, 0.01, 0.01, 0, 0, 0)


def ekf_status_report(flags: int) -> apm.MAVLink_message:
    good = flags & 16  # EKF_POS_HORIZ_ABS
    var = 0.01 if good else 0.0
    return apm.MAVLink_ekf_status_report_message(flags, var, var, var, var, 0.0, 0.0)


def gps_global_origin(home: np.ndarray, usec: int) -> M.MAVLink_message:
    lat, lon, alt = home
    return M.MAVLink_gps_global_origin_message(
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), usec
    )


# --- the position streams of many vehicles at once -----------------------------------------
try:
    from fastcrc.crc16 import mcrf4xx as crc16
except ImportError:  # pragma: no cover - fastcrc is a dependency
    crc16 = None

#: Whether :data:`FAST_STREAMS` can pack (needs fastcrc).
FAST_PACK = crc16 is not None
#: MAVLink 2 header: STX, length, flags, compat flags, seq, sysid, compid, id (24 bits).
HEADER_V2 = struct.Struct("<BBBBBBBHB")
_NUMPY_TYPES = {
    "B": "u1",
    "b": "i1",
    "H": "<u2",
    "h": "<i2",
    "I": "<u4",
    "i": "<i4",
    "Q": "<u8",
    "q": "<i8",
    "f": "<f4",
    "d": "<f8",
}


class FastStream:
    """One stream's payloads for many vehicles, built from the fleet's arrays with the
    arithmetic of the per-message builder above (so the bytes are the same), packed
    as MAVLink 2 frames without a pymavlink message object (unsigned only)."""

    def __init__(self, cls: type, fill) -> None:
        self.msg_id = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        fmt = cls.unpacker.format.lstrip("<")
        if not fmt.isalpha():  # pragma: no cover - arrays are not needed here
            raise ValueError(f"{cls.__name__}: only scalar fields")
        self.dtype = np.dtype(
            [(n, _NUMPY_TYPES[c]) for n, c in zip(cls.ordered_fieldnames, fmt, strict=True)]
        )
        self.fill = fill

    def valid(self, idx: np.ndarray, fleet: Fleet, lla: np.ndarray) -> np.ndarray:
        """Rows whose numbers fit (finite, integer fields in range); the rest take the
        per-message path, which raises as ``struct`` does."""
        pos, vel = fleet.pos[idx], fleet.vel[idx]
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        ok &= np.isfinite(fleet.yaw[idx]) & np.isfinite(fleet.yaw_rate[idx])
        ok &= np.isfinite(lla[idx]).all(axis=1)
        ok &= (np.abs(vel) < 300).all(axis=1) & (np.abs(lla[idx, 2]) < 2e6)
        return ok

    def payloads(
        self, idx: np.ndarray, fleet: Fleet, lla: np.ndarray, homes: np.ndarray, ms: int
    ) -> list[bytes]:
        """The payload (trailing zeros stripped, as MAVLink 2 sends it) of each row."""
        rec = np.zeros(len(idx), self.dtype)
        self.fill(rec, idx, fleet, lla, homes, ms)
        buf = rec.tobytes()
        size = self.dtype.itemsize
        out = []
        for o in range(0, len(buf), size):
            p = buf[o : o + size]
            out.append(p.rstrip(b"\0") or p[:1])
        return out

    def frame(self, payload: bytes, mav: mavlink.MAVLink) -> bytes:
        """One unsigned MAVLink 2 frame from ``mav``'s system and sequence (bumped), as
        ``swarmctl.link.codec.pack`` gives for the same message."""
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        msg_id = self.msg_id
        body = (
            HEADER_V2.pack(
                0xFD,
                len(payload),
                0,
                0,
                seq,
                mav.srcSystem,
                mav.srcComponent,
                msg_id & 0xFFFF,
                msg_id >> 16,
            )
            + payload
        )
        return body + crc16(body[1:] + self.crc_extra).to_bytes(2, "little")


def _fill_global_position(rec, idx, fleet, lla, homes, ms) -> None:
    # As global_position (with a fix): round() is round-half-even like np.rint, int() of
    # a float truncates like np.trunc.
    p = lla[idx]
    v = fleet.reported_vel[idx]
    rec["time_boot_ms"] = ms
    rec["lat"] = np.rint(p[:, 0] * 1e7)
    rec["lon"] = np.rint(p[:, 1] * 1e7)
    rec["alt"] = np.rint(p[:, 2] * 1000)
    rec["relative_alt"] = np.rint((p[:, 2] - homes[idx, 2]) * 1000)
    vi = np.trunc(v * 100)
    rec["vx"], rec["vy"], rec["vz"] = vi[:, 0], vi[:, 1], vi[:, 2]
    rec["hdg"] = np.trunc(np.degrees(fleet.yaw[idx]) % 360 * 100)


def _fill_local_position(rec, idx, fleet, lla, homes, ms) -> None:
    p, v = fleet.pos[idx], fleet.reported_vel[idx]
    rec["time_boot_ms"] = ms
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    rec["vx"], rec["vy"], rec["vz"] = v[:, 0], v[:, 1], v[:, 2]


def _fill_attitude(rec, idx, fleet, lla, homes, ms) -> None:
    # As attitude(); cos and sin from math (numpy's may differ in the last bit).
    v = fleet.vel[idx]
    yaw = fleet.yaw[idx]
    ys = yaw.tolist()
    c = np.array([math.cos(y) for y in ys])
    s = np.array([math.sin(y) for y in ys])
    forward = c * v[:, 0] + s * v[:, 1]
    right = -s * v[:, 0] + c * v[:, 1]
    rec["time_boot_ms"] = ms
    rec["roll"] = 0.02 * right
    rec["pitch"] = -0.02 * forward
    rec["yaw"] = (yaw + math.pi) % (2 * math.pi) - math.pi
    rec["yawspeed"] = fleet.yaw_rate[idx]


#: The streams :meth:`swarmctl_sitl.server.Sitl.send_due_telemetry` builds from arrays.
FAST_STREAMS = {
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: FastStream(
        M.MAVLink_global_position_int_message, _fill_global_position
    ),
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: FastStream(
        M.MAVLink_local_position_ned_message, _fill_local_position
    ),
    M.MAVLINK_MSG_ID_ATTITUDE: FastStream(M.MAVLink_attitude_message, _fill_attitude),
}
