"""One simulated vehicle's autopilot logic: commands, modes, arming and failsafes.

Continuous state lives in :class:`swarmctl_sitl.fleet.Fleet` (row ``index``); this class holds
the discrete state and answers MAVLink as the firmware does. Flavour-specific rules
come from :mod:`swarmctl_sitl.autopilots`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmctl_sitl import telemetry as tm
from swarmctl_sitl.autopilots import (
    ACCEPTED,
    DENIED,
    FAILED,
    FORCE_MAGIC,
    TEMPORARILY_REJECTED,
    Autopilot,
)
from swarmctl_sitl.boot import Boot
from swarmctl_sitl.faults import Faults
from swarmctl_sitl.fleet import TARGET_POSITION, TARGET_VELOCITY, Fleet
from swarmctl_sitl.modes import Mode

M = mavlink
Reply = Callable[[mavlink.MAVLink_message], None]

#: PX4's NAV_MC_ALT_RAD default (m): its take-off is complete this close to the take-off
#: altitude. The recording px4-sih-offboard-after-takeoff shows it: vehicle 1 reported
#: AUTO_LOITER 0.6 m, vehicle 2 0.77 m below the altitude it was sent to, both still
#: climbing the rest in AUTO_LOITER. Used with ``SitlConfig.px4_takeoff_race``.
PX4_TAKEOFF_ALT_RADIUS = 0.8

# SET_POSITION_TARGET type_mask bits.
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_YAW = M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
IGNORE_YAW_RATE = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

LANDED = {
    "ground": M.MAV_LANDED_STATE_ON_GROUND,
    "air": M.MAV_LANDED_STATE_IN_AIR,
    "takeoff": M.MAV_LANDED_STATE_TAKEOFF,
    "landing": M.MAV_LANDED_STATE_LANDING,
}


class Vehicle:
    """The autopilot of fleet row ``index``."""

    def __init__(
        self,
        index: int,
        sysid: int,
        autopilot: Autopilot,
        fleet: Fleet,
        home: np.ndarray,
        boot: Boot | float,
        default_intervals: dict[int, float],
    ) -> None:
        self.index = index
        self.sysid = sysid
        self.ap = autopilot
        self.fleet = fleet
        self.home = home  # lat, lon, alt AMSL
        #: The boot timeline (a number: the fast boot's ``ready_after``).
        self.boot = boot if isinstance(boot, Boot) else Boot(float(boot))
        self.ready_after = self.boot.ready_after
        self._next_text = 0  # the boot's next timed STATUSTEXT
        self._home_sent = False
        self._next_prearm_report = 30.0 + 0.4  # ArduCopter: first unprompted PreArm text
        self.param_types = {k: p.type for k, p in autopilot.defaults.items()}
        #: Parameter values as PARAM_VALUE and PARAM_SET carry them: PX4 puts integers
        #: bytewise into the float, ArduPilot casts. Read with param(), write with set_param().
        self.params: dict[str, float] = {
            k: autopilot.encode_param(p.value, p.type) for k, p in autopilot.defaults.items()
        }
        for key in ("MAV_SYS_ID", "SYSID_THISMAV", "MAV_SYSID"):
            if key in self.params:
                self.set_param(key, sysid)
        self.faults = Faults()
        self.setpoint_times: deque[float] = deque(maxlen=8)
        self.last_gcs_heartbeat = -math.inf
        self.armed_at = -math.inf
        self.landed_at = -math.inf
        self.gcs_failsafe_fired = False
        self.default_intervals = default_intervals
        self.intervals = dict(default_intervals)  # message id → seconds (inf: off)
        self.pending: list[mavlink.MAVLink_message] = []  # one-shot messages to send
        self.counters = {"commands": 0, "setpoints": 0}
        #: PX4: the last setpoint received outside OFFBOARD, flown when OFFBOARD starts.
        self.pending_target: tuple | None = None
        self.fleet.yaw_to_course[index] = autopilot.yaw_to_course
        #: Simulated second of the stand-in at which this vehicle is powered on: its own
        #: clock (``time_boot_ms``, the ``t`` every method here takes) is sim time minus it.
        self.power_on = 0.0
        #: PX4 (``SitlConfig.px4_takeoff_race``): seconds from the ACK of a mode change in
        #: AUTO_TAKEOFF to the commander's mode update (0: at once).
        self.takeoff_race = 0.0
        #: A mode change accepted in AUTO_TAKEOFF and when it applies (vehicle s).
        self.pending_mode: tuple[Mode, float] | None = None

    def clock(self, sim_time: float) -> float:
        """This vehicle's own time (s since its power-on) at the stand-in's ``sim_time``."""
        return sim_time - self.power_on

    def powered(self, sim_time: float) -> bool:
        return sim_time >= self.power_on

    # --- state ----------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return Mode(int(self.fleet.mode[self.index]))

    def set_mode(self, mode: Mode) -> None:
        """Switch mode: hold-like modes capture the current position, take-off is cancelled."""
        f, i = self.fleet, self.index
        if mode == self.mode:
            return
        f.takeoff_alt[i] = 0.0
        f.hold_pos[i] = f.pos[i]
        f.yaw_target[i] = np.nan  # hold the heading (ArduCopter: face the course)
        f.yaw_rate[i] = 0.0
        if mode == self.ap.external_mode:
            f.target_kind[i] = TARGET_POSITION
            f.target_pos[i] = f.pos[i]
            if self.pending_target is not None:
                # PX4 flies the setpoint stream it was given before the switch.
                self._apply_target(*self.pending_target)
        f.mode[i] = int(mode)

    @property
    def armed(self) -> bool:
        return bool(self.fleet.armed[self.index])

    def ready(self, t: float) -> bool:
        """Armable in the current mode: the SYS_STATUS pre-arm bit (pre-arm checks pass)."""
        return not self.arm_refusals(t)

    def arm_refusals(self, t: float) -> list[str]:
        """Why an arm in the current mode is refused now: the boot's reasons and faults."""
        out = self.boot.refusals(t, self.mode)
        fa = self.faults
        if fa.gps_lost and "Need Position Estimate" not in out:
            out = [*out, "Need Position Estimate"]
        if fa.prearm_fail:
            reason = fa.prearm_fail
            for prefix in ("PreArm: ", "Arm: "):
                reason = reason.removeprefix(prefix)
            out = [*out, reason]
        return out

    def gps_fix(self, t: float) -> bool:
        return self.boot.gps(t) and not self.faults.gps_lost

    def has_position(self, t: float) -> bool:
        """The EKF's absolute horizontal position (GLOBAL_POSITION_INT carries it)."""
        return self.boot.position(t) and not self.faults.gps_lost

    def landed_state(self) -> int:
        f, i = self.fleet, self.index
        if not f.in_air[i]:
            taking_off = self.armed and f.takeoff_alt[i] > 0
            return LANDED["takeoff"] if taking_off else LANDED["ground"]
        if f.takeoff_alt[i] > 0:
            return LANDED["takeoff"]
        if self.mode == Mode.LAND:
            return LANDED["landing"]
        return LANDED["air"]

    def heartbeat(self) -> mavlink.MAVLink_message:
        return tm.heartbeat(
            self.ap.mav_autopilot,
            self.armed,
            self.ap.custom_mode(self.mode),
            bool(self.fleet.in_air[self.index]),
        )

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self.pending.append(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    # --- arming -----------------------------------------------------------------------
    def arm(self, t: float) -> None:
        f, i = self.fleet, self.index
        f.armed[i] = True
        f.hold_pos[i] = f.pos[i]
        self.armed_at = t
        self.statustext("Armed by external command")

    def disarm(self, t: float) -> None:
        f, i = self.fleet, self.index
        if f.in_air[i]:
            f.falling[i] = True  # motors off in the air
        f.armed[i] = False
        f.takeoff_alt[i] = 0.0
        f.target_kind[i] = 0
        self.pending_mode = None
        f.mode[i] = int(self.ap.mode_after_disarm(self.mode))  # PX4: hold
        self.statustext("Disarmed")

    # --- commands (the server's COMMAND_LONG / COMMAND_INT; each returns the ACK's result)
    def command_arm(self, p1: float, p2: float, t: float) -> int:
        """COMPONENT_ARM_DISARM. PX4 answers any refusal with TEMPORARILY_REJECTED,
        ArduPilot with FAILED (``Autopilot.refused``)."""
        if not math.isfinite(p1) or round(p1) not in (0, 1):
            return DENIED  # param 1 must say arm (1) or disarm (0)
        force = math.isfinite(p2) and round(p2) == FORCE_MAGIC
        refused = self.ap.refused
        if round(p1) == 1:
            if self.armed:
                return ACCEPTED
            if self.faults.failure:
                self.statustext("PreArm: motors failed", M.MAV_SEVERITY_CRITICAL)
                return refused  # a crashed or silent vehicle stays down
            reasons = [] if force else self.arm_refusals(t)
            if reasons:
                prefix = self.boot.arm_prefix
                if self.faults.prearm_fail and not prefix:
                    prefix = "Preflight Fail: "  # PX4 (its boot refusal has no text)
                if prefix:
                    for why in reasons:
                        self.statustext(prefix + why, M.MAV_SEVERITY_CRITICAL)
                return refused
            if not force and self.mode in (Mode.LAND, Mode.RTL):
                return refused
            denial = self.ap.external_mode_arm_refusal
            if not force and denial and self.mode == self.ap.external_mode:
                self.statustext(denial, M.MAV_SEVERITY_CRITICAL)  # PX4: not in OFFBOARD
                return refused
            if not force and self.faults.arm_refused(t):
                # Refused though ready (Faults.arm_refused_for): what each firmware says.
                if self.ap.arm_refused_text:
                    self.statustext(self.ap.arm_refused_text, M.MAV_SEVERITY_CRITICAL)
                return refused
            self.arm(t)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.fleet.in_air[self.index] and not force:
            self.statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)
            return refused
        self.disarm(t)
        return ACCEPTED

    # --- take-off, land, return -------------------------------------------------------
    def command_takeoff(self, p7: float, t: float) -> int:
        """NAV_TAKEOFF to ``p7`` (``Autopilot.takeoff_altitude`` reads it)."""
        f, i = self.fleet, self.index
        refusal = self.ap.takeoff_refusal(
            armed=self.armed, ready=self.ready(t), mode=self.mode, in_air=bool(f.in_air[i])
        )
        if refusal is not None:
            return refusal
        alt = self.ap.takeoff_altitude(p7, float(self.home[2]), self.param_values())
        if alt is None:
            return DENIED
        if self.ap.takeoff_mode is not None:
            self.set_mode(self.ap.takeoff_mode)  # PX4: AUTO.TAKEOFF
        else:
            f.target_kind[i] = TARGET_POSITION
            f.target_pos[i] = [f.pos[i, 0], f.pos[i, 1], -alt]
        f.hold_pos[i] = f.pos[i]
        f.takeoff_alt[i] = alt
        return ACCEPTED

    def command_land(self, t: float) -> int:
        """NAV_LAND: land where it is."""
        if not self.armed and self.ap.land_needs_armed:
            return self.ap.refused
        self.set_mode(Mode.LAND)
        return ACCEPTED

    def command_rtl(self, t: float) -> int:
        """NAV_RETURN_TO_LAUNCH."""
        if not self.armed:
            return DENIED
        self._start_rtl()
        return ACCEPTED

    def _start_rtl(self) -> None:
        alt = self.ap.rtl_altitude(self.param)
        # Both climb to the return altitude if lower, and return at their altitude if higher.
        f, i = self.fleet, self.index
        f.rtl_alt[i] = max(alt, float(-f.pos[i, 2]))
        self.set_mode(Mode.RTL)

    def command_set_mode(self, p1: float, p2: float, p3: float, t: float) -> int:
        """DO_SET_MODE (base mode, custom main mode, custom sub mode)."""
        refusal = self.ap.mode_set_refusal(p1)  # ArduPilot takes custom modes only
        if refusal is not None:
            return refusal
        mode = self.ap.mode_from_command(p1, p2, p3)
        if mode is None:
            return self.ap.unknown_mode_result
        if mode == self.mode:
            return ACCEPTED
        if mode == Mode.OFFBOARD and not self.setpoints_streaming(t):
            # PX4 refuses OFFBOARD unless setpoints are already streaming (> 2 Hz).
            self.statustext(
                "Switching to Offboard is currently not available", M.MAV_SEVERITY_CRITICAL
            )
            return TEMPORARILY_REJECTED
        if mode == Mode.GUIDED and not self._guided_allowed(t):
            return FAILED
        if mode == Mode.TAKEOFF:
            return self.command_takeoff(math.nan, t)
        if mode == Mode.RTL:
            if not self.armed:
                return self.ap.refused
            self._start_rtl()
            return ACCEPTED
        if mode == Mode.LAND and not self.armed and self.ap.land_needs_armed:
            return self.ap.refused
        if self._in_takeoff_race():
            # PX4 acknowledges it now and switches at its next mode update, unless the
            # take-off completes first (periodic): then AUTO_LOITER wins.
            self.pending_mode = (mode, t + self.takeoff_race)
            return ACCEPTED
        self.set_mode(mode)
        return ACCEPTED

    def _in_takeoff_race(self) -> bool:
        """A mode change now races the take-off's end (``SitlConfig.px4_takeoff_race``)."""
        f, i = self.fleet, self.index
        return (
            self.takeoff_race > 0
            and self.ap.takeoff_races_mode_change
            and self.mode == Mode.TAKEOFF
            and self.armed
            and f.takeoff_alt[i] > 0
        )

    def _guided_allowed(self, t: float) -> bool:
        # ArduCopter skips a mode's position check while disarmed (the recording's
        # GUIDED at 1 s was accepted); armed, GUIDED needs the EKF position. The same
        # with either boot: only the timeline differs.
        return not self.armed or self.has_position(t)

    def setpoints_streaming(self, t: float) -> bool:
        """A setpoint newer than half a second: what a stream of more than 2 Hz guarantees.

        Real PX4 (offboardCheck) asks only for a setpoint fresher than COM_OF_LOSS_T; the
        stricter 0.5 s keeps the documented "> 2 Hz" rule while still accepting MAVSDK's
        usual ``set_velocity_ned()`` then ``start()`` with one setpoint in between.
        """
        return bool(self.setpoint_times) and t - self.setpoint_times[-1] <= 0.5

    # --- setpoints ----------------------------------------------------------------------
    def on_local_target(self, m: mavlink.MAVLink_message, t: float) -> None:
        f, i = self.fleet, self.index
        self.setpoint_times.append(t)
        self.counters["setpoints"] += 1
        mask = m.type_mask
        frame = m.coordinate_frame
        vel = np.array([m.vx, m.vy, m.vz], dtype=float)
        pos = np.array([m.x, m.y, m.z], dtype=float)
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD):
            yaw = float(f.yaw[i])  # body axes turn with the vehicle's heading
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            vel = rot @ vel
            pos = rot @ pos
            if frame != M.MAV_FRAME_BODY_NED or not mask & IGNORE_POS:
                pos = f.pos[i] + pos
        elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            pos = f.pos[i] + pos
        elif frame not in (M.MAV_FRAME_LOCAL_NED,):
            return
        self._take_target(mask, pos, vel, t, *_yaw_setpoint(m))

    def on_global_target(self, m: mavlink.MAVLink_message, t: float) -> None:
        import pymap3d

        self.setpoint_times.append(t)
        self.counters["setpoints"] += 1
        vel = np.array([m.vx, m.vy, m.vz], dtype=float)
        pos = None
        if not m.type_mask & IGNORE_POS:
            alt = m.alt
            if m.coordinate_frame in (
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            ):
                alt = m.alt + float(self.home[2])
            n, e, d = pymap3d.geodetic2ned(m.lat_int / 1e7, m.lon_int / 1e7, alt, *self.home)
            pos = np.array([n, e, d], dtype=float)
        self._take_target(m.type_mask, pos, vel, t, *_yaw_setpoint(m))

    def _take_target(
        self,
        mask: int,
        pos: np.ndarray | None,
        vel: np.ndarray,
        t: float,
        yaw: float = math.nan,
        yaw_rate: float = math.nan,
    ) -> None:
        if (not mask & IGNORE_VEL and not np.isfinite(vel).all()) or (
            pos is not None and not mask & IGNORE_POS and not np.isfinite(pos).all()
        ):
            self.counters["rejected_setpoints"] = self.counters.get("rejected_setpoints", 0) + 1
            return  # a NaN setpoint would poison the physics of the whole fleet
        target = (mask, pos, vel, t, yaw, yaw_rate)
        if self.mode != self.ap.external_mode:
            if self.ap.keeps_target_outside_external_mode:
                self.pending_target = target  # PX4: proves the stream; flown on switch
            return  # ArduCopter ignores targets outside GUIDED
        self._apply_target(*target)

    def _apply_target(
        self,
        mask: int,
        pos: np.ndarray | None,
        vel: np.ndarray,
        t: float,
        yaw: float = math.nan,
        yaw_rate: float = math.nan,
    ) -> None:
        f, i = self.fleet, self.index
        if not mask & IGNORE_VEL and mask & IGNORE_POS:
            f.target_kind[i] = TARGET_VELOCITY
            f.target_vel[i] = vel
        elif pos is not None and not mask & IGNORE_POS:
            f.target_kind[i] = TARGET_POSITION
            f.target_pos[i] = pos
        else:
            return
        f.target_time[i] = t
        if not self.armed or f.in_air[i]:
            f.takeoff_alt[i] = 0.0
        # Yaw: a setpoint, else a rate, else hold (ArduCopter: face the direction of travel).
        f.yaw_target[i] = yaw
        f.yaw_rate[i] = 0.0 if math.isfinite(yaw) or not math.isfinite(yaw_rate) else yaw_rate

    # --- periodic rules (run at the logic rate) ----------------------------------------
    def boot_texts(self, t: float) -> None:
        """Queue the boot's STATUSTEXTs due by ``t``, and ArduCopter's 30 s PreArm report."""
        texts = self.boot.texts
        while self._next_text < len(texts) and texts[self._next_text][0] <= t:
            _, severity, text = texts[self._next_text]
            self.statustext(text, severity)
            self._next_text += 1
        if not self._home_sent and self.boot.arm_prefix == "Arm: " and self.boot.home(t):
            # ArduCopter announces its EKF origin and home when they are set.
            self._home_sent = True
            usec = int(t * 1e6)
            self.pending += [tm.home_position(self.home), tm.gps_global_origin(self.home, usec)]
        period = self.boot.prearm_report_period
        if period and t >= self._next_prearm_report:
            self._next_prearm_report += period
            if not self.armed:
                for why in self.arm_refusals(t):
                    self.statustext("PreArm: " + why, M.MAV_SEVERITY_CRITICAL)

    def periodic(self, t: float) -> None:
        """The autopilot's rules at the logic rate, in the firmware's order: boot texts,
        the take-off's end, a raced mode change, the disarm on the ground, then the
        setpoint-loss and GCS failsafes (a rule that disarms ends the turn)."""
        self.boot_texts(t)
        if not self.armed:
            return
        self._end_takeoff()
        self._apply_pending_mode(t)
        if self._disarm_on_ground(t):
            return
        self._setpoint_loss_failsafe(t)
        self._gcs_failsafe(t)

    def _end_takeoff(self) -> None:
        """A take-off within its radius of the altitude ends: hold there (PX4:
        AUTO.TAKEOFF ends in AUTO.LOITER)."""
        f, i = self.fleet, self.index
        recorded_end = self.takeoff_race > 0 and self.mode == Mode.TAKEOFF
        radius = PX4_TAKEOFF_ALT_RADIUS if recorded_end else 0.1
        if not (f.takeoff_alt[i] > 0 and -f.pos[i, 2] >= f.takeoff_alt[i] - radius):
            return
        goal = float(f.takeoff_alt[i])
        f.takeoff_alt[i] = 0.0
        f.hold_pos[i] = f.pos[i]
        if self.mode == Mode.TAKEOFF:
            f.mode[i] = int(Mode.HOLD)  # PX4: AUTO.TAKEOFF ends in AUTO.LOITER
            if recorded_end:
                f.hold_pos[i, 2] = -goal  # it loiters at the take-off altitude
                self.pending_mode = None  # the accepted change is lost, as recorded
        else:
            f.target_kind[i] = TARGET_POSITION
            f.target_pos[i] = f.pos[i]

    def _apply_pending_mode(self, t: float) -> None:
        """A mode change accepted in the take-off applies at the commander's update."""
        if self.pending_mode is not None and t >= self.pending_mode[1]:
            mode, _ = self.pending_mode
            self.pending_mode = None
            if self.mode == Mode.TAKEOFF:
                self.set_mode(mode)

    def _disarm_on_ground(self, t: float) -> bool:
        """Auto-disarm on the ground after a landing or when never flown; True if it did."""
        f, i = self.fleet, self.index
        if f.in_air[i] or f.takeoff_alt[i] != 0:
            return False
        on_ground_for = t - max(self.landed_at, self.armed_at)
        flown = self.landed_at > self.armed_at
        if flown and self.ap.disarms_after_landing_in(self.mode):
            # PX4: COM_DISARM_LAND after any landing; ArduCopter: LAND and RTL
            # disarm on touchdown, other modes after DISARM_DELAY (below).
            if on_ground_for > self.ap.land_disarm_delay(self.param_values()):
                self.statustext("Landing detected: disarming")
                self.disarm(t)
                return True
        elif on_ground_for > self.ap.disarm_delay(self.param_values()):
            self.statustext("Disarming: not flown after arming")
            self.disarm(t)
            return True
        return False

    def _setpoint_loss_failsafe(self, t: float) -> None:
        """PX4's offboard loss: no setpoint for COM_OF_LOSS_T in OFFBOARD."""
        timeout = self.ap.setpoint_loss_param
        if timeout is None or self.mode != self.ap.external_mode:
            return
        last = self.setpoint_times[-1] if self.setpoint_times else -math.inf
        if t - last > self.param(timeout):
            loss_mode = self.ap.offboard_loss_mode(self.param_values())
            self.statustext("Failsafe: offboard signal lost", M.MAV_SEVERITY_WARNING)
            if loss_mode is None:
                self.disarm(t)
            elif loss_mode == Mode.RTL:
                self._start_rtl()
            else:
                self.set_mode(loss_mode)

    def _gcs_failsafe(self, t: float) -> None:
        """ArduCopter's GCS failsafe: only once a GCS has been heard (it never fires for
        a vehicle no GCS ever talked to); on the ground it disarms."""
        f, i = self.fleet, self.index
        timeout = self.ap.gcs_timeout_param
        seen_gcs = self.last_gcs_heartbeat > -math.inf
        if timeout is None or not seen_gcs or self.gcs_failsafe_fired:
            return
        fs = self.ap.gcs_failsafe_mode(self.param_values())
        if fs is not None and t - self.last_gcs_heartbeat > self.param(timeout):
            self.gcs_failsafe_fired = True
            if not f.in_air[i]:
                self.statustext("GCS Failsafe - Disarming", M.MAV_SEVERITY_WARNING)
                self.disarm(t)
                return
            self.statustext("GCS Failsafe", M.MAV_SEVERITY_WARNING)
            if fs == Mode.RTL:
                self._start_rtl()
            else:
                self.set_mode(fs)

    def on_heartbeat(self, m: mavlink.MAVLink_message, t: float) -> None:
        """A HEARTBEAT heard: a GCS's (``Autopilot.is_gcs``) feeds the GCS failsafe."""
        if self.ap.is_gcs(m.get_srcSystem(), m.type, self.param):
            self.last_gcs_heartbeat = t
            self.gcs_failsafe_fired = False

    def on_touchdown(self, t: float) -> None:
        self.landed_at = t
        if self.faults.failure == "falls" and self.armed:
            # Its motors failed: the impact is a crash, after which the autopilot disarms
            # (rather than climbing back to its setpoint on motors it does not have).
            self.statustext("Crash detected: disarming", M.MAV_SEVERITY_CRITICAL)
            self.disarm(t)

    # --- parameters ---------------------------------------------------------------------
    def param(self, name: str) -> float:
        """The value of a parameter (decoded from its wire form)."""
        return self.ap.decode_param(self.params[name], self.param_types[name])

    def set_param(self, name: str, value: float) -> None:
        self.params[name] = self.ap.encode_param(value, self.param_types[name])

    def param_values(self) -> dict[str, float]:
        return {name: self.param(name) for name in self.params}

    def param_value(self, name: str, index: int) -> mavlink.MAVLink_message:
        return M.MAVLink_param_value_message(
            name.encode(), float(self.params[name]), self.param_types[name], len(self.params), index
        )

    def param_names(self) -> list[str]:
        return list(self.params)


def _yaw_setpoint(m: mavlink.MAVLink_message) -> tuple[float, float]:
    """(yaw, yaw rate) of a SET_POSITION_TARGET_*, NaN where the type mask ignores it."""
    mask = m.type_mask
    yaw = float(m.yaw) if not mask & IGNORE_YAW else math.nan
    rate = float(m.yaw_rate) if not mask & IGNORE_YAW_RATE else math.nan
    return yaw, rate
