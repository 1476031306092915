"""The two autopilot flavours: what differs between PX4 and ArduCopter.

Each class answers the questions where the firmware differ (mode encoding, arming and
take-off rules, setpoint timeouts, failsafes, parameter names, streams, ports, boot);
everything they share lives in :mod:`swarmctl_sitl.vehicle` and
:mod:`swarmctl_sitl.server`, which ask the vehicle's :class:`Autopilot` and never test
which flavour it is. :class:`Autopilot` holds a neutral default for every question, so
a third flavour overrides only where it differs.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl.boot import BOOTS, ArduCopterBoot, Boot, Px4Boot
from swarmctl_sitl.config import SitlConfig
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

#: ArduCopter's refusal of an arm (``Faults.arm_refused_for``) as recorded
#: (arducopter-boot-and-steps: "Arm: Need Position Estimate", severity 2, result 4 FAILED,
#: the GUIDED arm refused while the STABILIZE pre-arm checks already passed).
ARDUCOPTER_ARM_REFUSAL = "Arm: Need Position Estimate"
#: Ports between network j and j + 1 with PX4's per-vehicle ports (its API ports
#: 14540 + i and a GCS port are 1000 apart from the next network's).
PX4_STRIDE = 1000
#: A parameter getter: a vehicle's decoded value of a parameter by name.
ParamGetter = Callable[[str], float]
#: One UDP link of a vehicle: (name, local port to bind (0: ephemeral), remote port).
LinkPlan = tuple[str, int, int]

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
    """Interface of a flavour. ``name`` is what ``--autopilot`` takes.

    Every attribute and method below is one rule where the firmware differ; the
    defaults are neutral (no timeout, no failsafe, nothing refused beyond the shared
    rules), so each flavour states only what it does.
    """

    name: str
    mav_autopilot: int
    #: AUTOPILOT_VERSION's flight_sw_version (major << 24 | minor << 16 | patch << 8 | type).
    firmware_version: int = 0
    #: Guidance-level timeout of external velocity targets (None: no timeout).
    velocity_target_timeout: float | None = None
    #: Modes in which external setpoints are followed.
    external_mode: Mode
    #: Without a heading setpoint the vehicle yaws to face its course (else holds it).
    yaw_to_course: bool = False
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

    # --- modes --------------------------------------------------------------------------
    #: COMMAND_ACK result of a DO_SET_MODE naming a mode the firmware does not have.
    unknown_mode_result: int = UNSUPPORTED
    #: Modes a disarm leaves as they are (the others fall back to ``disarmed_mode``).
    modes_kept_on_disarm: frozenset[Mode] = frozenset()
    #: The mode a disarm falls back to (None: the mode stays).
    disarmed_mode: Mode | None = None

    def mode_set_refusal(self, p1: float) -> int | None:
        """The result a DO_SET_MODE with base mode ``p1`` is refused with before its mode
        is looked at (None: looked at)."""
        return None

    def mode_after_disarm(self, mode: Mode) -> Mode:
        """The mode a vehicle is in after a disarm in ``mode``."""
        if self.disarmed_mode is None or mode in self.modes_kept_on_disarm:
            return mode
        return self.disarmed_mode

    # --- arming, take-off, landing ------------------------------------------------------
    #: Arming on the ground in ``external_mode`` is refused (with this STATUSTEXT; None:
    #: allowed).
    external_mode_arm_refusal: str | None = None
    #: STATUSTEXT of an arm refused though ready (``Faults.arm_refused_for``; None: none).
    arm_refused_text: str | None = None
    #: NAV_TAKEOFF switches to a take-off mode of its own (Mode.TAKEOFF) rather than
    #: climbing to a position target in the current mode.
    takeoff_mode: Mode | None = None
    #: A take-off mode's end races a mode change accepted in it
    #: (``SitlConfig.px4_takeoff_race``).
    takeoff_races_mode_change: bool = False
    #: NAV_LAND and DO_SET_MODE(LAND) are refused while disarmed.
    land_needs_armed: bool = False
    #: The parameter of the return altitude and its units per metre.
    rtl_alt_param: tuple[str, float] = ("RTL_ALT", 1.0)

    def takeoff_refusal(self, *, armed: bool, ready: bool, mode: Mode, in_air: bool) -> int | None:
        """The result NAV_TAKEOFF is refused with in this state (None: accepted so far)."""
        return None

    def rtl_altitude(self, param: ParamGetter) -> float:
        """The return altitude above home (m): climbed to if lower, kept if higher."""
        name, per_metre = self.rtl_alt_param
        return param(name) / per_metre

    def disarms_after_landing_in(self, mode: Mode) -> bool:
        """A landing in ``mode`` disarms after ``land_disarm_delay`` (else after
        ``disarm_delay``, as any time on the ground)."""
        return True

    # --- setpoints and failsafes --------------------------------------------------------
    #: A setpoint received outside ``external_mode`` is kept and flown when the mode
    #: starts (it also proves the stream); otherwise it is ignored.
    keeps_target_outside_external_mode: bool = False
    #: The parameter of the timeout after which setpoints count as lost in
    #: ``external_mode`` (None: no such failsafe).
    setpoint_loss_param: str | None = None
    #: The parameter of the GCS failsafe's timeout (None: no GCS failsafe).
    gcs_timeout_param: str | None = None

    def offboard_loss_mode(self, params: dict[str, float]) -> Mode | None:
        """The mode a setpoint loss switches to (None: disarm). Only asked when
        ``setpoint_loss_param`` is set; the neutral answer is to hold."""
        return Mode.HOLD

    def gcs_failsafe_mode(self, params: dict[str, float]) -> Mode | None:
        """The mode the GCS failsafe switches to (None: no GCS failsafe)."""
        return None

    def is_gcs(self, src_system: int, mav_type: int, param: ParamGetter) -> bool:
        """Whether a HEARTBEAT from ``src_system`` of ``mav_type`` is the GCS's."""
        return mav_type == mavlink.MAV_TYPE_GCS

    # --- streams ------------------------------------------------------------------------
    #: Streams go out unasked on a fresh link (else only HEARTBEAT until asked).
    streams_unasked: bool = False
    #: GLOBAL_POSITION_INT goes out (zeros) before a fix; else nothing before the
    #: estimator's position (realistic boot) or the fix (fast boot).
    position_before_fix: bool = False
    #: ArduPilot's EKF_STATUS_REPORT is sent.
    ekf_status_report: bool = False
    #: PX4's further streams (``telemetry.PX4_ONLY``) are sent.
    px4_streams: bool = False

    # --- ports and boot -----------------------------------------------------------------
    def udp_links(self, cfg: SitlConfig, i: int) -> list[LinkPlan]:
        """Vehicle ``i``'s own UDP links in the firmware's SITL port convention."""
        raise NotImplementedError

    def network_stride(self, cfg: SitlConfig) -> int:
        """Ports between network j and j + 1 of per-vehicle links."""
        raise NotImplementedError

    def realistic_boot(self, home_alt: float) -> Boot:
        """The recorded firmware's boot timeline."""
        raise NotImplementedError

    def make_boot(self, kind: str, ready_after: float, home_alt: float) -> Boot:
        """A vehicle's boot: ``fast`` (armable after ``ready_after``) or ``realistic``."""
        if kind == "fast":
            return Boot(ready_after)
        if kind != "realistic":
            raise ValueError(f"boot must be one of {BOOTS}, not {kind!r}")
        return self.realistic_boot(home_alt)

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
    firmware_version = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release
    external_mode = Mode.OFFBOARD
    #: Commander answers a denied arm, disarm or mode change with TEMPORARILY_REJECTED.
    refused = TEMPORARILY_REJECTED
    bytewise_params = True
    #: PX4 falls back to hold when disarmed (the manual modes stay).
    modes_kept_on_disarm = frozenset({Mode.MANUAL, Mode.POSCTL, Mode.ALTCTL})
    disarmed_mode = Mode.HOLD
    #: Real PX4 SIH refused arming straight into OFFBOARD on the ground.
    external_mode_arm_refusal = "Arming denied: offboard on the ground"
    takeoff_mode = Mode.TAKEOFF
    takeoff_races_mode_change = True
    land_needs_armed = True  # (ArduCopter switches to LAND on the ground too)
    rtl_alt_param = ("RTL_RETURN_ALT", 1.0)
    #: The last setpoint outside OFFBOARD proves the stream and is flown on the switch.
    keeps_target_outside_external_mode = True
    setpoint_loss_param = "COM_OF_LOSS_T"
    #: PX4 streams by itself; ``telemetry.PX4_ONLY`` are its further streams.
    streams_unasked = True
    px4_streams = True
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

    def takeoff_refusal(self, *, armed: bool, ready: bool, mode: Mode, in_air: bool) -> int | None:
        # PX4 switches to AUTO.TAKEOFF armed or not (it climbs once armed), but not
        # without a position estimate.
        return None if ready else TEMPORARILY_REJECTED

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

    def udp_links(self, cfg: SitlConfig, i: int) -> list[LinkPlan]:
        """PX4 SITL: an API link to 14540 + i and, if set, a GCS link to one port."""
        api_bind = cfg.api_bind + i if cfg.api_bind else 0
        links = [(f"api{i}", api_bind, cfg.api_port + i)]
        if cfg.gcs_port:
            gcs_bind = cfg.gcs_bind + i if cfg.gcs_bind else 0
            links.append((f"gcs{i}", gcs_bind, cfg.gcs_port))
        return links

    def network_stride(self, cfg: SitlConfig) -> int:
        return PX4_STRIDE

    def realistic_boot(self, home_alt: float) -> Boot:
        return Px4Boot()


class ArduCopter(Autopilot):
    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    firmware_version = (4 << 24) | (5 << 16) | (0 << 8) | 0xFF  # 4.5.0 release
    external_mode = Mode.GUIDED
    velocity_target_timeout = 3.0
    unknown_mode_result = FAILED
    arm_refused_text = ARDUCOPTER_ARM_REFUSAL
    rtl_alt_param = ("RTL_ALT", 100.0)  # centimetres
    gcs_timeout_param = "FS_GCS_TIMEOUT"
    #: ArduCopter sends GLOBAL_POSITION_INT with zeros before its fix.
    position_before_fix = True
    ekf_status_report = True
    #: ArduCopter yaws to face the direction of travel unless told a heading.
    yaw_to_course = True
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

    def mode_set_refusal(self, p1: float) -> int | None:
        return None if self.custom_mode_flag(p1) else DENIED  # custom modes only

    def takeoff_refusal(self, *, armed: bool, ready: bool, mode: Mode, in_air: bool) -> int | None:
        # ArduCopter takes off only armed, in GUIDED, from the ground.
        return None if armed and mode == Mode.GUIDED and not in_air else FAILED

    def disarms_after_landing_in(self, mode: Mode) -> bool:
        # LAND and RTL disarm on touchdown; other modes after DISARM_DELAY.
        return mode in (Mode.LAND, Mode.RTL)

    def is_gcs(self, src_system: int, mav_type: int, param: ParamGetter) -> bool:
        """ArduCopter counts only its SYSID_MYGCS as the GCS."""
        return src_system == int(param("SYSID_MYGCS"))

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

    def udp_links(self, cfg: SitlConfig, i: int) -> list[LinkPlan]:
        """ArduPilot SITL: vehicle i's SERIAL0 to ``ardupilot_port`` + step x i."""
        return [(f"serial0-{i}", 0, cfg.ardupilot_port + cfg.ardupilot_step * i)]

    def network_stride(self, cfg: SitlConfig) -> int:
        return cfg.ardupilot_step * cfg.count

    def realistic_boot(self, home_alt: float) -> Boot:
        return ArduCopterBoot(home_alt)


AUTOPILOTS: dict[str, type[Autopilot]] = {"px4": Px4, "ardupilot": ArduCopter}
