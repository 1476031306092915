"""Autopilot dialects: what differs between PX4 and ArduPilot, behind one interface.

Chosen from the HEARTBEAT's autopilot field. A dialect knows its mode table, how to
take off, how velocity control starts and how long the autopilot follows a setpoint
that is not renewed.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmctl.control.loop import VelocityLoop
from swarmctl.link.errors import UnknownAutopilot
from swarmctl.link.telemetry import Telemetry

M = mavlink


class Dialect(ABC):
    name: ClassVar[str]
    autopilot: ClassVar[int]
    #: Mode names the bridge uses → what DO_SET_MODE needs.
    modes: ClassVar[dict[str, tuple[int, int]]]
    #: The mode in which the vehicle follows our velocity setpoints.
    velocity_mode: ClassVar[str]
    hold_mode: ClassVar[str]
    #: Vehicle seconds without a setpoint after which the autopilot stops following us
    #: (PX4: COM_OF_LOSS_T, then it leaves OFFBOARD; ArduCopter: the GUIDED velocity
    #: target expires and it stops, staying in GUIDED).
    setpoint_timeout: ClassVar[float]
    #: How the autopilot's velocity loop follows a setpoint (first order plus dead time,
    #: swarmctl.control.tracking eq. T1), for the tracking law's gains and prediction.
    #: From the step responses of the real firmware (benchmarks/fit_velocity_loop.py:
    #: L from the 10 % time, L + τ the mean delay ∫(1 − y/y∞) dt, ρ the final ratio).
    velocity_loop: ClassVar[VelocityLoop]
    #: Streams to request on connect: message id → rate (Hz; 0 turns a stream off).
    #: PX4 streams ATTITUDE and LOCAL_POSITION_NED on its API link by default; the
    #: bridge uses neither, and with 100 vehicles they are half of all it would parse.
    streams: ClassVar[dict[int, float]] = {
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
        M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        M.MAVLINK_MSG_ID_ATTITUDE: 0.0,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.0,
    }

    #: The mode to be in before arming, when readiness depends on it (ArduCopter:
    #: GUIDED, whose pre-arm checks need the EKF's absolute position); None: as it is.
    arm_mode: ClassVar[str | None] = None

    def not_ready(self, t: Telemetry) -> str | None:
        """Why the vehicle cannot be armed for a take-off yet (None: it can), from its
        telemetry, judged as in :attr:`arm_mode`. The autopilot's own latest reason
        ("PreArm: …") is named when it gave one."""
        missing = self._missing(t)
        if not missing:
            return None
        why = ", ".join(missing)
        return f"{why} ({t.arm_reason})" if t.arm_reason else why

    def _missing(self, t: Telemetry) -> list[str]:
        """What the common checks find missing: telemetry, GPS, home, pre-arm, a fix."""
        if t.status_at is None:
            return ["no SYS_STATUS (telemetry streams not arriving?)"]
        missing = []
        if not t.gps_healthy:
            missing.append("GPS unhealthy")
        if not t.has_fix:
            missing.append("no position fix" if t.position_at is not None else "no position")
        if t.home is None:
            missing.append("no home position")
        if not t.prearm_ok:
            missing.append("pre-arm checks failing")
        return missing

    @abstractmethod
    def mode_name(self, custom_mode: int) -> str:
        """The mode a HEARTBEAT reports, by name ("" if not one of ours)."""

    def set_mode_params(self, mode: str, armed: bool) -> tuple[float, float, float]:
        main, sub = self.modes[mode]
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return float(base), float(main), float(sub)

    @abstractmethod
    def takeoff_params(self, altitude: float, home_amsl: float | None) -> list[float]:
        """The seven NAV_TAKEOFF parameters for a climb to ``altitude`` above home."""

    #: Whether take-off needs the velocity mode first (ArduCopter: GUIDED).
    takeoff_in_velocity_mode: ClassVar[bool] = False
    #: The mode the autopilot climbs in after NAV_TAKEOFF and leaves by itself once the
    #: take-off has completed (PX4: AUTO_TAKEOFF, then AUTO_LOITER); None: it stays in
    #: the mode it took off in (ArduCopter: GUIDED).
    takeoff_mode: ClassVar[str | None] = None
    #: Whether setpoints must already stream before the velocity mode is accepted (PX4).
    stream_before_velocity_mode: ClassVar[bool] = False


class Px4(Dialect):
    name = "px4"
    autopilot = M.MAV_AUTOPILOT_PX4
    modes = {
        "MANUAL": (1, 0),
        "POSCTL": (3, 0),
        "TAKEOFF": (4, 2),
        "HOLD": (4, 3),
        "MISSION": (4, 4),
        "RTL": (4, 5),
        "LAND": (4, 6),
        "OFFBOARD": (6, 0),
    }
    velocity_mode = "OFFBOARD"
    hold_mode = "HOLD"
    takeoff_mode = "TAKEOFF"
    setpoint_timeout = 1.0  # COM_OF_LOSS_T default
    # PX4 SIH's horizontal steps (python benchmarks/fit_velocity_loop.py: medians of the
    # recorded steps). max_accel: MPC_ACC_HOR's default. ratio: what the vehicle truly
    # delivers, 0.78 of the command (px4-sih-formation's ground truth, all four vehicles
    # 0.773; python benchmarks/fit_px4_truth.py measure), not the 0.87 its reported
    # velocity shows: the positions the tracking law closes on move at the true speed.
    velocity_loop = VelocityLoop(
        delay=0.20,
        lag=0.43,
        ratio=0.78,
        max_accel=3.0,
        source="PX4 SIH step responses; ratio from its ground truth",
    )
    #: PX4 streams ~260 messages a second per vehicle unasked on its API link (the
    #: real-firmware recording); the bridge reads none of these: all off.
    streams = {
        **Dialect.streams,
        **{
            getattr(M, f"MAVLINK_MSG_ID_{name}"): 0.0
            for name in (
                "HIGHRES_IMU",
                "ATTITUDE_QUATERNION",
                "ODOMETRY",
                "ALTITUDE",
                "DISTANCE_SENSOR",
                "ATTITUDE_TARGET",
                "POSITION_TARGET_LOCAL_NED",
                "POSITION_TARGET_GLOBAL_INT",
                "SERVO_OUTPUT_RAW",
                "VFR_HUD",
                "GPS_RAW_INT",
                "ESTIMATOR_STATUS",
                "SCALED_PRESSURE",
                "VIBRATION",
                "BATTERY_STATUS",
                "OPEN_DRONE_ID_LOCATION",
                "OPEN_DRONE_ID_SYSTEM",
                "TIMESYNC",
                "SYSTEM_TIME",
                "PING",
                "MISSION_CURRENT",
            )
        },
    }
    stream_before_velocity_mode = True

    def mode_name(self, custom_mode: int) -> str:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main != 4:
            sub = 0
        for name, code in self.modes.items():
            if code == (main, sub):
                return name
        return ""

    def takeoff_params(self, altitude: float, home_amsl: float | None) -> list[float]:
        # PX4 takes an AMSL altitude in param 7 (NaN: MIS_TAKEOFF_ALT).
        alt = math.nan if home_amsl is None else home_amsl + altitude
        return [-1.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt]


class ArduCopter(Dialect):
    name = "ardupilot"
    autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes = {
        "STABILIZE": (0, 0),
        "GUIDED": (4, 0),
        "LOITER": (5, 0),
        "RTL": (6, 0),
        "LAND": (9, 0),
        "BRAKE": (17, 0),
    }
    velocity_mode = "GUIDED"
    hold_mode = "LOITER"
    setpoint_timeout = 3.0  # GUIDED velocity targets expire after 3 s
    # ArduCopter SITL's horizontal steps (python benchmarks/fit_velocity_loop.py);
    # max_accel: the acceleration limit seen at the 4 m/s step (~2.4 m/s²).
    velocity_loop = VelocityLoop(
        delay=0.35, lag=0.49, ratio=1.0, max_accel=2.4, source="ArduCopter SITL step responses"
    )
    takeoff_in_velocity_mode = True
    arm_mode = "GUIDED"
    streams = {
        **Dialect.streams,
        M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    }
    #: What a GUIDED take-off needs of the EKF (EKF_STATUS_REPORT flags).
    ekf_needs = {
        M.EKF_ATTITUDE: "EKF attitude",
        M.EKF_VELOCITY_HORIZ: "EKF horizontal velocity",
        M.EKF_POS_HORIZ_ABS: "EKF absolute horizontal position",
    }

    def _missing(self, t: Telemetry) -> list[str]:
        missing = super()._missing(t)
        if missing and t.status_at is None:
            return missing
        if t.mode != self.arm_mode:
            missing.append(f"not in {self.arm_mode} (now {t.mode or 'unknown'})")
        if t.ekf_flags is None:
            missing.append("no EKF_STATUS_REPORT")
        else:
            missing += [
                f"no {what}" for bit, what in self.ekf_needs.items() if not t.ekf_flags & bit
            ]
            if t.ekf_flags & M.EKF_GPS_GLITCHING:
                missing.append("GPS glitch")
        return missing

    def mode_name(self, custom_mode: int) -> str:
        for name, (number, _) in self.modes.items():
            if number == custom_mode:
                return name
        return ""

    def takeoff_params(self, altitude: float, home_amsl: float | None) -> list[float]:
        return [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, altitude]  # relative to home


DIALECTS: dict[int, type[Dialect]] = {d.autopilot: d for d in (Px4, ArduCopter)}


def dialect_for(heartbeat: mavlink.MAVLink_message) -> Dialect:
    """The dialect named by a HEARTBEAT's autopilot field."""
    try:
        return DIALECTS[heartbeat.autopilot]()
    except KeyError:
        raise UnknownAutopilot(
            f"autopilot {heartbeat.autopilot} is neither PX4 nor ArduPilot"
        ) from None
