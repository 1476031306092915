"""Autopilot dialects: what differs between PX4 and ArduPilot, behind one interface.

Chosen from the HEARTBEAT's autopilot field. A dialect knows its mode table, how to
take off, how velocity control starts and how long the autopilot follows a setpoint
that is not renewed.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.errors import UnknownAutopilot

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
    setpoint_timeout = 1.0  # COM_OF_LOSS_T default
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
    takeoff_in_velocity_mode = True
    streams = {**Dialect.streams, M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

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
