"""How a vehicle boots: when it has a GPS fix, a home, an EKF position, and may arm.

Two boots (``SitlConfig.boot``):

- ``realistic`` (the default) replays the timeline of the real firmware recorded in
  ``/work/shared/real-firmware`` (see docs/sitl.md, "Boot and arming"), in simulated
  seconds since power-on (the stand-in's ``time_boot_ms``), so a speedup shortens it:
  ArduCopter refuses to arm for ~41 s (~23 s in STABILIZE) with the firmware's reasons,
  PX4 SIH for ~2.5 s.
- ``fast`` is the quick start tests about other things use: GPS fix at half of
  ``ready_after``, home, position and armable at ``ready_after``, in any mode.

A boot answers questions about time and mode only; faults (``gps_lost``,
``prearm_fail``) are added by :class:`swarmctl_sitl.vehicle.Vehicle`.
"""

from __future__ import annotations

from swarmctl_sitl.modes import Mode

BOOTS = ("realistic", "fast")

# EKF_STATUS_REPORT flags (ardupilotmega EKF_STATUS_FLAGS).
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_REL = 256
EKF_PRED_POS_HORIZ_ABS = 512
EKF_UNINITIALIZED = 1024

#: ArduCopter modes that need a position estimate to arm (Mode::requires_GPS()).
POSITION_MODES = frozenset(
    {Mode.GUIDED, Mode.HOLD, Mode.RTL, Mode.MISSION, Mode.POSCTL, Mode.BRAKE}
)


class Boot:
    """The fast boot (and the interface): everything at ``ready_after``, fix at half."""

    name = "fast"
    #: Prefix of the STATUSTEXT reason sent on a refused arm ("" : no text).
    arm_prefix = "PreArm: "
    #: Period (s) of unprompted "PreArm: ..." texts while refused (0: none).
    prearm_report_period = 0.0

    def __init__(self, ready_after: float = 2.0) -> None:
        self.ready_after = ready_after
        #: Timed STATUSTEXTs ``(t, severity, text)`` in time order, sent as they fall due.
        self.texts: list[tuple[float, int, str]] = []

    def initialised(self, t: float) -> bool:
        """Streams and command handling are up (ArduPilot: "ArduPilot Ready")."""
        return True

    def gps(self, t: float) -> bool:
        return t >= 0.5 * self.ready_after

    def home(self, t: float) -> bool:
        return t >= self.ready_after

    def position(self, t: float) -> bool:
        """The EKF's absolute horizontal position (GLOBAL_POSITION_INT, GUIDED arming)."""
        return t >= self.ready_after

    def local_position(self, t: float) -> bool:
        """LOCAL_POSITION_NED is sent."""
        return self.gps(t)

    def refusals(self, t: float, mode: Mode) -> list[str]:
        """Why an arm in ``mode`` is refused at ``t`` ([]: armable)."""
        return [] if t >= self.ready_after else ["Need Position Estimate"]

    def ekf_flags(self, t: float) -> int | None:
        """EKF_STATUS_REPORT flags (None: not sent yet)."""
        if t < 0.5 * self.ready_after:
            return EKF_UNINITIALIZED
        flags = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_VERT_ABS
        if self.position(t):
            flags |= (
                EKF_POS_HORIZ_REL
                | EKF_POS_HORIZ_ABS
                | EKF_PRED_POS_HORIZ_REL
                | EKF_PRED_POS_HORIZ_ABS
            )
        else:
            flags |= EKF_CONST_POS_MODE
        return flags


# Times (simulated seconds since power-on) of the ArduCopter recording, read off its
# time_boot_ms (arducopter-boot-and-steps.tlog): see docs/sitl.md, "Boot and arming".
AC_READY = 2.4  # "ArduPilot Ready": streams start, "System not initialised" ends
AC_EKF_START = 4.0  # first EKF_STATUS_REPORT (flags: uninitialised)
AC_EKF_INIT = 4.4  # "EKF3 IMU0 initialised", "AHRS: EKF3 active"
AC_ATTITUDE = 5.8  # "EKF3 IMU0 tilt alignment complete": attitude, altitude estimate
AC_GYROS = 13.0  # "Accels inconsistent" turns into "Gyros inconsistent"
AC_GPS = 9.8  # "GPS 1: detected u-blox": 3D fix, SYS_STATUS GPS health bit
AC_HOME = 20.0  # "EKF3 IMU0 origin set": HOME_POSITION, GPS_GLOBAL_ORIGIN
AC_AHRS = 23.0  # SYS_STATUS AHRS health, pre-arm bit in STABILIZE: armable there
AC_POSITION = 41.4  # "EKF3 IMU0 is using GPS": EKF_POS_HORIZ_ABS, GUIDED armable
AC_PREARM_FIRST = 30.4  # first unprompted "PreArm: ..." (then every 30 s)


class ArduCopterBoot(Boot):
    """ArduCopter V4.7 SITL's cold start, as recorded."""

    name = "realistic"
    arm_prefix = "Arm: "
    prearm_report_period = 30.0

    def __init__(self, home_alt: float = 488.0) -> None:
        super().__init__(AC_POSITION)
        info = 6  # MAV_SEVERITY_INFO
        self.texts = [
            (AC_READY, info, "ArduPilot Ready"),
            (AC_READY, info, "AHRS: DCM active"),
            (AC_EKF_INIT, info, "EKF3 IMU0 initialised"),
            (AC_EKF_INIT, info, "AHRS: EKF3 active"),
            (AC_ATTITUDE, info, "EKF3 IMU0 tilt alignment complete"),
            (AC_ATTITUDE + 0.1, info, "EKF3 IMU0 MAG0 initial yaw alignment complete"),
            (AC_GPS, info, "GPS 1: detected u-blox"),
            (AC_HOME, info, "EKF3 IMU0 origin set"),
            (AC_HOME, info, f"Field Elevation Set: {home_alt:.0f}m"),
            (AC_POSITION, info, "EKF3 IMU0 is using GPS"),
        ]

    def initialised(self, t: float) -> bool:
        return t >= AC_READY

    def gps(self, t: float) -> bool:
        return t >= AC_GPS

    def home(self, t: float) -> bool:
        return t >= AC_HOME

    def position(self, t: float) -> bool:
        return t >= AC_POSITION

    def local_position(self, t: float) -> bool:
        return t >= AC_POSITION  # the recording's first LOCAL_POSITION_NED: 41.5 s

    def refusals(self, t: float, mode: Mode) -> list[str]:
        if t < AC_READY:
            return ["System not initialised"]
        out = []
        if t < AC_ATTITUDE:
            out.append("Need Alt Estimate")
        if t < AC_AHRS:
            out.append("Accels inconsistent" if t < AC_GYROS else "Gyros inconsistent")
        if t < AC_ATTITUDE:
            out.append("EKF attitude is bad")
        if t < AC_HOME:
            out.append("AHRS: waiting for home")
        elif t < AC_POSITION and mode in POSITION_MODES:
            out.append("Need Position Estimate")
        return out

    def ekf_flags(self, t: float) -> int | None:
        if t < AC_EKF_START:
            return None
        if t < AC_ATTITUDE:
            return EKF_UNINITIALIZED
        if t < AC_POSITION:
            # 0xa7, as recorded: attitude, velocities, vertical position, constant position mode
            return (
                EKF_ATTITUDE
                | EKF_VELOCITY_HORIZ
                | EKF_VELOCITY_VERT
                | EKF_POS_VERT_ABS
                | EKF_CONST_POS_MODE
            )
        # 0x33f, as recorded once the EKF uses GPS.
        return (
            EKF_ATTITUDE
            | EKF_VELOCITY_HORIZ
            | EKF_VELOCITY_VERT
            | EKF_POS_HORIZ_REL
            | EKF_POS_HORIZ_ABS
            | EKF_POS_VERT_ABS
            | EKF_PRED_POS_HORIZ_REL
            | EKF_PRED_POS_HORIZ_ABS
        )


#: PX4 SIH (px4-sih-boot-and-steps.tlog): an arm at 2.17 s was refused (result 1,
#: TEMPORARILY_REJECTED, no STATUSTEXT), the pre-arm bit was set in the SYS_STATUS of
#: 3.01 s (clear at 2.01 s), GLOBAL_POSITION_INT began at 2.49 s; GPS health and
#: HOME_POSITION were in the first messages.
PX4_READY = 2.5


class Px4Boot(Boot):
    """PX4 SIH's cold start, as recorded."""

    name = "realistic"
    arm_prefix = ""  # the recording has no STATUSTEXT for the refused arm

    def __init__(self) -> None:
        super().__init__(PX4_READY)

    def gps(self, t: float) -> bool:
        return True

    def home(self, t: float) -> bool:
        return True

    def local_position(self, t: float) -> bool:
        return True

    def refusals(self, t: float, mode: Mode) -> list[str]:
        return [] if t >= PX4_READY else ["Preflight Fail: ekf2 not ready"]
