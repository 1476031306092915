"""Telemetry messages built from the fleet state, with simulated time stamps."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl.fleet import Fleet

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
]
COLUMN = {msg_id: k for k, msg_id in enumerate(STREAMED)}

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

    def update(self, fleet: Fleet, t: float, noise: np.ndarray) -> np.ndarray:
        if t != self.t:
            p = fleet.pos + noise
            lat, lon, alt = pymap3d.ned2geodetic(
                p[:, 0], p[:, 1], p[:, 2], self.homes[:, 0], self.homes[:, 1], self.homes[:, 2]
            )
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
    v = fleet.vel[i]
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
    p, v = fleet.pos[i], fleet.vel[i]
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


def sys_status(healthy_gps: bool, ready: bool, battery: float) -> M.MAVLink_message:
    health = SENSORS if healthy_gps else SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS
    present = SENSORS | PREARM
    if ready:
        health |= PREARM
    voltage = int(14800 + 2000 * battery)
    return M.MAVLink_sys_status_message(
        present, present, health, 200, voltage, 1000, int(battery * 100), 0, 0, 0, 0, 0, 0
    )


def gps_raw(lla: np.ndarray, i: int, fleet: Fleet, usec: int, fix: bool) -> M.MAVLink_message:
    if not fix:
        return M.MAVLink_gps_raw_int_message(
            usec, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0
        )
    lat, lon, alt = lla[i]
    speed = int(np.hypot(*fleet.vel[i, :2]) * 100)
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


def battery_status(battery: float) -> M.MAVLink_message:
    cells = [4200 - int(600 * (1 - battery))] * 4 + [65535] * 6
    return M.MAVLink_battery_status_message(
        0,
        M.MAV_BATTERY_FUNCTION_ALL,
        M.MAV_BATTERY_TYPE_LIPO,
        2500,
        cells,
        1000,
        -1,
        -1,
        int(battery * 100),
    )


def autopilot_version(sysid: int, autopilot_name: str) -> M.MAVLink_message:
    caps = (
        M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )
    if autopilot_name == "px4":
        version = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release
    else:
        version = (4 << 24) | (5 << 16) | (0 << 8) | 0xFF  # 4.5.0 release
    uid = 0x5157_0000 + sysid
    return M.MAVLink_autopilot_version_message(
        caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1234, 0x5678, uid, [0] * 18
    )
