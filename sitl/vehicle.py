"""One simulated vehicle's autopilot logic: commands, modes, arming and failsafes.

Continuous state lives in :class:`sitl.fleet.Fleet` (row ``index``); this class holds
the discrete state and answers MAVLink as the firmware does. Flavour-specific rules
come from :mod:`sitl.autopilots`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl import telemetry as tm
from sitl.autopilots import (
    ACCEPTED,
    DENIED,
    FAILED,
    FORCE_MAGIC,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    ArduCopter,
    Autopilot,
    Px4,
)
from sitl.faults import Faults
from sitl.fleet import TARGET_POSITION, TARGET_VELOCITY, Fleet
from sitl.modes import Mode

M = mavlink
Reply = Callable[[mavlink.MAVLink_message], None]

# SET_POSITION_TARGET type_mask bits.
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3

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
        ready_after: float,
        default_intervals: dict[int, float],
    ) -> None:
        self.index = index
        self.sysid = sysid
        self.ap = autopilot
        self.fleet = fleet
        self.home = home  # lat, lon, alt AMSL
        self.ready_after = ready_after
        self.params: dict[str, float] = {k: p.value for k, p in autopilot.defaults.items()}
        self.param_types = {k: p.type for k, p in autopilot.defaults.items()}
        for key in ("MAV_SYS_ID", "SYSID_THISMAV", "MAV_SYSID"):
            if key in self.params:
                self.params[key] = sysid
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
        self.pending_target: tuple[int, np.ndarray | None, np.ndarray, float] | None = None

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
        """GPS fix, home and EKF up: armable (pre-arm checks pass)."""
        return t >= self.ready_after and not self.faults.gps_lost

    def gps_fix(self, t: float) -> bool:
        return t >= 0.5 * self.ready_after and not self.faults.gps_lost

    def landed_state(self) -> int:
        f, i = self.fleet, self.index
        if not f.in_air[i]:
            return LANDED["ground"] if f.takeoff_alt[i] == 0 else LANDED["takeoff"]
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
        if isinstance(self.ap, Px4) and self.mode not in (Mode.MANUAL, Mode.POSCTL, Mode.ALTCTL):
            f.mode[i] = int(Mode.HOLD)  # PX4 falls back to hold when disarmed
        self.statustext("Disarmed")

    def _cmd_arm(self, p1: float, p2: float, t: float) -> int:
        force = int(p2) == FORCE_MAGIC
        if p1 >= 0.5:
            if self.armed:
                return ACCEPTED
            if not force and not self.ready(t):
                self.statustext("PreArm: Need Position Estimate", M.MAV_SEVERITY_CRITICAL)
                return FAILED if isinstance(self.ap, ArduCopter) else TEMPORARILY_REJECTED
            if not force and self.mode in (Mode.LAND, Mode.RTL):
                return DENIED if isinstance(self.ap, Px4) else FAILED
            if not force and isinstance(self.ap, Px4) and self.mode == Mode.OFFBOARD:
                # Real PX4 SIH refused arming straight into OFFBOARD on the ground.
                self.statustext("Arming denied: offboard on the ground", M.MAV_SEVERITY_CRITICAL)
                return DENIED
            self.arm(t)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.fleet.in_air[self.index] and not force:
            return DENIED
        self.disarm(t)
        return ACCEPTED

    # --- take-off, land, return -------------------------------------------------------
    def _cmd_takeoff(self, p7: float, t: float) -> int:
        f, i = self.fleet, self.index
        if not self.armed:
            return DENIED if isinstance(self.ap, Px4) else FAILED
        if isinstance(self.ap, ArduCopter) and self.mode != Mode.GUIDED:
            return FAILED  # ArduCopter takes off only in GUIDED
        if f.in_air[i] and isinstance(self.ap, ArduCopter):
            return FAILED
        alt = self.ap.takeoff_altitude(p7, float(self.home[2]), self.params)
        if alt is None:
            return DENIED
        f.hold_pos[i] = f.pos[i]
        f.takeoff_alt[i] = alt
        if isinstance(self.ap, Px4):
            f.mode[i] = int(Mode.TAKEOFF)
        else:
            f.target_kind[i] = TARGET_POSITION
            f.target_pos[i] = [f.pos[i, 0], f.pos[i, 1], -alt]
        return ACCEPTED

    def _cmd_land(self, t: float) -> int:
        if not self.armed:
            return DENIED
        self.set_mode(Mode.LAND)
        return ACCEPTED

    def _cmd_rtl(self, t: float) -> int:
        if not self.armed:
            return DENIED
        self._start_rtl()
        return ACCEPTED

    def _start_rtl(self) -> None:
        if isinstance(self.ap, Px4):
            alt = self.params["RTL_RETURN_ALT"]
        else:
            alt = self.params["RTL_ALT"] / 100.0
        self.fleet.rtl_alt[self.index] = alt
        self.set_mode(Mode.RTL)

    def _cmd_set_mode(self, p1: float, p2: float, p3: float, t: float) -> int:
        mode = self.ap.mode_from_command(p1, p2, p3)
        if mode is None:
            return UNSUPPORTED if isinstance(self.ap, Px4) else FAILED
        if mode == self.mode:
            return ACCEPTED
        if mode == Mode.OFFBOARD and not self.setpoints_streaming(t):
            # PX4 refuses OFFBOARD unless setpoints are already streaming (> 2 Hz).
            self.statustext(
                "Switching to Offboard is currently not available", M.MAV_SEVERITY_CRITICAL
            )
            return TEMPORARILY_REJECTED
        if mode == Mode.GUIDED and not self.ready(t):
            return FAILED
        if mode == Mode.TAKEOFF:
            return self._cmd_takeoff(math.nan, t)
        if mode == Mode.RTL:
            if not self.armed:
                return DENIED if isinstance(self.ap, Px4) else FAILED
            self._start_rtl()
            return ACCEPTED
        if mode == Mode.LAND and not self.armed:
            return DENIED if isinstance(self.ap, Px4) else ACCEPTED
        self.set_mode(mode)
        return ACCEPTED

    def setpoints_streaming(self, t: float) -> bool:
        """At least two setpoints in the last second, the newest under half a second old."""
        recent = [s for s in self.setpoint_times if t - s <= 1.0]
        return len(recent) >= 2 and t - recent[-1] <= 0.5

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
            yaw = math.atan2(f.vel[i, 1], f.vel[i, 0]) if np.hypot(*f.vel[i, :2]) > 0.2 else 0.0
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
        self._take_target(mask, pos, vel, t)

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
        self._take_target(m.type_mask, pos, vel, t)

    def _take_target(self, mask: int, pos: np.ndarray | None, vel: np.ndarray, t: float) -> None:
        if self.mode != self.ap.external_mode:
            if isinstance(self.ap, Px4):
                self.pending_target = (mask, pos, vel, t)  # proves the stream; flown on switch
            return  # ArduCopter ignores targets outside GUIDED
        self._apply_target(mask, pos, vel, t)

    def _apply_target(self, mask: int, pos: np.ndarray | None, vel: np.ndarray, t: float) -> None:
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

    # --- periodic rules (run at the logic rate) ----------------------------------------
    def periodic(self, t: float) -> None:
        f, i = self.fleet, self.index
        if not self.armed:
            return
        if f.takeoff_alt[i] > 0 and -f.pos[i, 2] >= f.takeoff_alt[i] - 0.1:
            f.takeoff_alt[i] = 0.0
            f.hold_pos[i] = f.pos[i]
            if self.mode == Mode.TAKEOFF:
                f.mode[i] = int(Mode.HOLD)  # PX4: AUTO.TAKEOFF ends in AUTO.LOITER
            else:
                f.target_kind[i] = TARGET_POSITION
                f.target_pos[i] = f.pos[i]
        if not f.in_air[i] and f.takeoff_alt[i] == 0:
            on_ground_for = t - max(self.landed_at, self.armed_at)
            if self.mode in (Mode.LAND, Mode.RTL) and self.landed_at > self.armed_at:
                if on_ground_for > self._land_disarm_delay():
                    self.disarm(t)  # landed: auto-disarm
                    return
            elif on_ground_for > self.ap.disarm_delay(self.params):
                self.statustext("Disarming: not flown after arming")
                self.disarm(t)
                return
        if isinstance(self.ap, Px4) and self.mode == Mode.OFFBOARD:
            last = self.setpoint_times[-1] if self.setpoint_times else -math.inf
            if t - last > self.params["COM_OF_LOSS_T"]:
                loss_mode = self.ap.offboard_loss_mode(self.params)
                self.statustext("Failsafe: offboard signal lost", M.MAV_SEVERITY_WARNING)
                if loss_mode is None:
                    self.disarm(t)
                elif loss_mode == Mode.RTL:
                    self._start_rtl()
                else:
                    self.set_mode(loss_mode)
        if isinstance(self.ap, ArduCopter) and f.in_air[i] and not self.gcs_failsafe_fired:
            fs = self.ap.gcs_failsafe_mode(self.params)
            if fs is not None and t - self.last_gcs_heartbeat > self.params["FS_GCS_TIMEOUT"]:
                self.gcs_failsafe_fired = True
                self.statustext("GCS Failsafe", M.MAV_SEVERITY_WARNING)
                if fs == Mode.RTL:
                    self._start_rtl()
                else:
                    self.set_mode(Mode.LAND)

    def _land_disarm_delay(self) -> float:
        return self.params.get("COM_DISARM_LAND", 1.0)

    def on_touchdown(self, t: float) -> None:
        self.landed_at = t

    # --- parameters ---------------------------------------------------------------------
    def param_value(self, name: str, index: int) -> mavlink.MAVLink_message:
        return M.MAVLink_param_value_message(
            name.encode(), float(self.params[name]), self.param_types[name], len(self.params), index
        )

    def param_names(self) -> list[str]:
        return list(self.params)
