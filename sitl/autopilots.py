"""The two autopilot flavours: what differs between PX4 and ArduCopter.

Each class answers the questions where the firmware differ (mode encoding, arming and
take-off rules, setpoint timeouts, failsafes, parameter names); everything they share
lives in :mod:`swarmctl_sitl.vehicle`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl.modes import (
    ARDUCOPTER_ENCODE,
    ARDUCOPTER_MODES,
    PX4_ENCODE,
    PX4_MODES,
    Mode,
    px4_custom_mode,
)

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
FAILED = mavlink.MAV_RESULT_FAILED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

FORCE_MAGIC = 21196

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "B",
    mavlink.MAV_PARAM_TYPE_INT8: "b",
    mavlink.MAV_PARAM_TYPE_UINT16: "H",
    mavlink.MAV_PARAM_TYPE_INT16: "h",
    mavlink.MAV_PARAM_TYPE_UINT32: "I",
    mavlink.MAV_PARAM_TYPE_INT32: "i",
}


@dataclass(frozen=True)
class Param:
    value: float
    type: int = REAL32


class Autopilot:
    """Interface of a flavour. ``name`` is what ``--autopilot`` takes."""

    name: str
    mav_autopilot: int
    #: Guidance-level timeout of external velocity targets (None: no timeout).
    velocity_target_timeout: float | None = None
    #: Modes in which external setpoints are followed.
    external_mode: Mode
    defaults: dict[str, Param]

    def custom_mode(self, mode: Mode) -> int:
        raise NotImplementedError

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        """The mode a DO_SET_MODE asks for, or None if it is not one of ours."""
        raise NotImplementedError

    def takeoff_altitude(
        self, p7: float, home_amsl: float, params: dict[str, float]
    ) -> float | None:
        """Take-off altitude above home from NAV_TAKEOFF's param 7 (None: invalid)."""
        raise NotImplementedError

    def disarm_delay(self, params: dict[str, float]) -> float:
        """Seconds armed on the ground without taking off before auto-disarm (inf: never)."""
        raise NotImplementedError

    def land_disarm_delay(self, params: dict[str, float]) -> float:
        """Seconds on the ground after a landing before auto-disarm (inf: never)."""
        raise NotImplementedError

    #: COMMAND_ACK result of an arm, disarm or mode request the firmware turns down.
    refused: int = FAILED

    # --- parameters on the wire -----------------------------------------------------
    #: PX4 sends integer parameters bytewise (the int's bytes in the float field);
    #: ArduPilot casts them to float.
    bytewise_params: bool = False

    def encode_param(self, value: float, param_type: int) -> float:
        """The PARAM_VALUE/PARAM_SET float that carries ``value`` of ``param_type``."""
        fmt = _INT_TYPES.get(param_type)
        if not self.bytewise_params or fmt is None:
            return float(value)
        packed = struct.pack("<" + fmt, int(value)).ljust(4, b"\0")
        return struct.unpack("<f", packed)[0]

    def decode_param(self, wire: float, param_type: int) -> float:
        """The value a PARAM_SET's float carries for ``param_type``."""
        fmt = _INT_TYPES.get(param_type)
        if not self.bytewise_params or fmt is None:
            return float(wire)
        raw = struct.pack("<f", wire)[: struct.calcsize(fmt)]
        return float(struct.unpack("<" + fmt, raw)[0])


class Px4(Autopilot):
    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    external_mode = Mode.OFFBOARD
    #: Commander answers a denied arm, disarm or mode change with TEMPORARILY_REJECTED.
    refused = TEMPORARILY_REJECTED
    bytewise_params = True
    defaults = {
        "MAV_SYS_ID": Param(1, INT32),
        "MIS_TAKEOFF_ALT": Param(2.5),
        "COM_OF_LOSS_T": Param(1.0),
        "COM_OBL_RC_ACT": Param(0, INT32),
        "COM_DISARM_PRFLT": Param(10.0),
        "COM_DISARM_LAND": Param(2.0),
        "RTL_RETURN_ALT": Param(30.0),
        "MPC_XY_VEL_MAX": Param(12.0),
        "MPC_LAND_SPEED": Param(0.7),
        "NAV_DLL_ACT": Param(0, INT32),
        "COM_DL_LOSS_T": Param(10, INT32),
    }

    def custom_mode(self, mode: Mode) -> int:
        return px4_custom_mode(*PX4_ENCODE[mode])

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        if not all(math.isfinite(x) for x in (p1, p2, p3)):
            return None
        if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(p2), int(p3)
        if main != 4:
            sub = 0
        elif sub == 0:
            sub = 3  # AUTO without a sub mode: PX4 picks LOITER
        return PX4_MODES.get((main, sub))

    def takeoff_altitude(
        self, p7: float, home_amsl: float, params: dict[str, float]
    ) -> float | None:
        if math.isnan(p7):
            return params["MIS_TAKEOFF_ALT"]
        alt = p7 - home_amsl  # PX4 takes AMSL
        return alt if alt > 0 else None

    def disarm_delay(self, params: dict[str, float]) -> float:
        delay = params["COM_DISARM_PRFLT"]  # <= 0 disables the pre-takeoff disarm
        return delay if delay > 0 else math.inf

    def land_disarm_delay(self, params: dict[str, float]) -> float:
        delay = params["COM_DISARM_LAND"]  # after any landing, whatever the mode
        return delay if delay > 0 else math.inf

    def offboard_loss_mode(self, params: dict[str, float]) -> Mode | None:
        """COM_OBL_RC_ACT: what PX4 does when offboard setpoints stop (None: disarm)."""
        action = int(params["COM_OBL_RC_ACT"])
        return {
            0: Mode.HOLD,
            1: Mode.HOLD,
            2: Mode.HOLD,
            3: Mode.RTL,
            4: Mode.LAND,
            5: Mode.HOLD,
            6: None,
            7: None,
        }.get(action, Mode.HOLD)


class ArduCopter(Autopilot):
    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    external_mode = Mode.GUIDED
    velocity_target_timeout = 3.0
    defaults = {
        "SYSID_THISMAV": Param(1, INT32),
        "MAV_SYSID": Param(1, INT32),
        "FS_GCS_ENABLE": Param(0, INT32),
        "SYSID_MYGCS": Param(255, INT32),
        "FS_GCS_TIMEOUT": Param(5.0),
        "DISARM_DELAY": Param(10, INT32),
        "RTL_ALT": Param(1500, INT32),  # centimetres, as ArduCopter has it
        "LAND_SPEED": Param(50, INT32),  # cm/s
        "WPNAV_SPEED": Param(1000),  # cm/s
        "ARMING_CHECK": Param(1, INT32),
    }

    def custom_mode(self, mode: Mode) -> int:
        return ARDUCOPTER_ENCODE[mode]

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        if not math.isfinite(p2):
            return None
        return ARDUCOPTER_MODES.get(int(p2))

    @staticmethod
    def custom_mode_flag(p1: float) -> bool:
        """ArduPilot honours DO_SET_MODE only with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in p1."""
        return bool(int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)

    def takeoff_altitude(
        self, p7: float, home_amsl: float, params: dict[str, float]
    ) -> float | None:
        return p7 if p7 > 0 and not math.isnan(p7) else None

    def disarm_delay(self, params: dict[str, float]) -> float:
        delay = params["DISARM_DELAY"]  # 0 disables auto-disarm
        return delay if delay > 0 else math.inf

    def land_disarm_delay(self, params: dict[str, float]) -> float:
        return 1.0  # LAND/RTL disarm once the land detector (about 1 s) says landed

    def gcs_failsafe_mode(self, params: dict[str, float]) -> Mode | None:
        """FS_GCS_ENABLE (ArduCopter 4.x): 0 off, 1 RTL, 2 RTL (continue in AUTO),
        3 SmartRTL or RTL, 4 SmartRTL or LAND, 5 LAND, 6 DO_LAND_START or RTL,
        7 BRAKE or LAND. SmartRTL and DO_LAND_START are flown as RTL here."""
        action = int(params["FS_GCS_ENABLE"])
        if action == 0:
            return None
        return {5: Mode.LAND, 7: Mode.BRAKE}.get(action, Mode.RTL)


AUTOPILOTS: dict[str, type[Autopilot]] = {"px4": Px4, "ardupilot": ArduCopter}
