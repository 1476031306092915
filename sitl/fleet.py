"""The vehicles' state and physics, vectorised over the whole fleet.

Positions are metres in each vehicle's own local NED frame, whose origin is its home
(as a real vehicle's EKF origin). Horizontally each vehicle is the paper's LTI plant
(eq. 37), ẋ = F + G u, flown by its own inner velocity loop u = G⁺(v_sp − F̂); with
F̂ = F it realises the setpoint exactly, a mismatch or wind shows up as drift.
Vertically it follows its climb-rate setpoint. The optional multicopter model adds a
first-order velocity response with acceleration and speed limits. Heading is a state of
its own (body-frame setpoints are turned by it): it holds, turns to a yaw setpoint or at
a yaw rate, or (ArduCopter's default WP_YAW_BEHAVIOR) faces the direction of travel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl.modes import Mode

GRAVITY = 9.81

TARGET_NONE, TARGET_VELOCITY, TARGET_POSITION = 0, 1, 2


@dataclass
class Dynamics:
    """Plant and vehicle limits (defaults: the paper's F and G, a small multicopter)."""

    F: np.ndarray = field(default_factory=lambda: np.array([2.0, 4.0]))
    G: np.ndarray = field(default_factory=lambda: 2.0 * np.eye(2))
    F_estimate: np.ndarray | None = None
    wind: np.ndarray = field(default_factory=lambda: np.zeros(2))
    max_speed: float = 12.0
    max_climb: float = 3.0
    max_descent: float = 2.0
    land_speed: float = 0.7
    position_gain: float = 1.0
    multicopter: bool = False
    time_constant: float = 0.3
    max_accel: float = 5.0
    #: Fastest turn towards a yaw setpoint (rad/s; PX4 MPC_YAWRAUTO_MAX is 45 °/s).
    max_yaw_rate: float = math.radians(60.0)

    def __post_init__(self) -> None:
        self.F = np.asarray(self.F, dtype=float)
        self.G = np.asarray(self.G, dtype=float)
        self.G_pinv = np.linalg.pinv(self.G)
        self.F_hat = self.F if self.F_estimate is None else np.asarray(self.F_estimate, float)
        self.wind = np.asarray(self.wind, dtype=float)
        # Enough authority to cancel the modelled drift and still reach max_speed.
        self.u_max = (self.max_speed + np.linalg.norm(self.F_hat)) / np.linalg.svd(self.G)[1].min()


class Fleet:
    """State arrays of N vehicles and their guidance and physics."""

    def __init__(self, n: int, dynamics: Dynamics) -> None:
        self.n = n
        self.dyn = dynamics
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.armed = np.zeros(n, dtype=bool)
        self.in_air = np.zeros(n, dtype=bool)
        self.mode = np.full(n, int(Mode.MANUAL), dtype=np.int16)
        self.hold_pos = np.zeros((n, 3))
        self.target_kind = np.zeros(n, dtype=np.int8)
        self.target_vel = np.zeros((n, 3))
        self.target_pos = np.zeros((n, 3))
        self.target_time = np.full(n, -np.inf)
        self.takeoff_alt = np.zeros(n)  # metres above home; > 0 while a take-off climbs
        self.rtl_alt = np.full(n, 15.0)
        self.falling = np.zeros(n, dtype=bool)
        self.battery = np.ones(n)
        self.commanded = np.zeros((n, 3))  # velocity setpoint of the last step
        self.yaw = np.zeros(n)  # heading (rad, NED: 0 north, π/2 east); homes face north
        self.yaw_target = np.full(n, np.nan)  # NaN: no yaw setpoint
        self.yaw_rate = np.zeros(n)  # commanded yaw rate when there is no yaw setpoint
        self.yaw_to_course = np.zeros(n, dtype=bool)  # face the direction of travel

    # --- guidance -------------------------------------------------------------------
    def _position_control(self, target: np.ndarray) -> np.ndarray:
        v = self.dyn.position_gain * (target - self.pos)
        return v

    def setpoints(self, t: float, guided_timeout: float | None) -> np.ndarray:
        """Velocity setpoint of every vehicle from its mode (NED, m/s)."""
        mode = self.mode
        v = self._position_control(self.hold_pos)  # hold by default
        ext = (mode == Mode.OFFBOARD) | (mode == Mode.GUIDED)
        if guided_timeout is not None:
            # ArduCopter: a velocity target older than the timeout stops the vehicle.
            stale = (
                ext
                & (self.target_kind == TARGET_VELOCITY)
                & (t - self.target_time > guided_timeout)
            )
            if stale.any():
                self.target_kind[stale] = TARGET_POSITION
                self.target_pos[stale] = self.pos[stale]
        vel_t = ext & (self.target_kind == TARGET_VELOCITY)
        pos_t = ext & (self.target_kind == TARGET_POSITION)
        v[vel_t] = self.target_vel[vel_t]
        v[pos_t] = self._position_control(self.target_pos)[pos_t]

        climbing = (self.takeoff_alt > 0) & ((mode == Mode.TAKEOFF) | (mode == Mode.GUIDED))
        if climbing.any():
            goal = self.hold_pos.copy()
            goal[:, 2] = -self.takeoff_alt
            v[climbing] = self._position_control(goal)[climbing]
        land = mode == Mode.LAND
        if land.any():
            v[land, :2] = self._position_control(self.hold_pos)[land, :2]
            v[land, 2] = self.dyn.land_speed
        rtl = mode == Mode.RTL
        if rtl.any():
            v[rtl] = self._rtl(rtl)
        idle = ~self.armed | (~self.in_air & ~climbing & (v[:, 2] >= 0))
        v[idle] = 0.0
        return v

    def _rtl(self, mask: np.ndarray) -> np.ndarray:
        """Climb to the return altitude, fly home, then descend (landing is a mode change)."""
        p = self.pos[mask]
        alt = -p[:, 2]
        rtl_alt = self.rtl_alt[mask]
        far = np.linalg.norm(p[:, :2], axis=1) > 1.0
        v = np.zeros_like(p)
        low = far & (alt < rtl_alt - 0.5)
        v[low, 2] = -self.dyn.max_climb
        cruise = far & ~low
        v[cruise, :2] = -self.dyn.position_gain * p[cruise, :2]
        v[cruise, 2] = self.dyn.position_gain * (-rtl_alt[cruise] - p[cruise, 2])
        v[~far, :2] = -self.dyn.position_gain * p[~far, :2]
        v[~far, 2] = self.dyn.land_speed
        return v

    # --- physics --------------------------------------------------------------------
    def step(self, v_sp: np.ndarray, dt: float) -> np.ndarray:
        """Integrate one step; returns the indices of vehicles that touched down."""
        d = self.dyn
        self.commanded = v_sp
        horiz = v_sp[:, :2]
        speed = np.linalg.norm(horiz, axis=1, keepdims=True)
        horiz = horiz * np.minimum(1.0, d.max_speed / np.maximum(speed, 1e-9))
        u = (horiz - d.F_hat) @ d.G_pinv.T
        un = np.linalg.norm(u, axis=1, keepdims=True)
        u = u * np.minimum(1.0, d.u_max / np.maximum(un, 1e-9))
        rate = np.empty_like(v_sp)
        rate[:, :2] = d.F + u @ d.G.T + d.wind
        rate[:, 2] = np.clip(v_sp[:, 2], -d.max_climb, d.max_descent)
        if d.multicopter:
            dv = (rate - self.vel) * min(1.0, dt / d.time_constant)
            dvn = np.linalg.norm(dv, axis=1, keepdims=True)
            dv *= np.minimum(1.0, d.max_accel * dt / np.maximum(dvn, 1e-9))
            rate = self.vel + dv
        grounded = ~self.in_air & ~(rate[:, 2] < 0) & ~self.falling
        rate[grounded] = 0.0
        if self.falling.any():
            rate[self.falling, :2] = self.vel[self.falling, :2]
            rate[self.falling, 2] = self.vel[self.falling, 2] + GRAVITY * dt
        self.vel = rate
        self.pos = self.pos + rate * dt
        self._turn(dt)
        self.in_air |= self.pos[:, 2] < -0.05
        touched = self.in_air & (self.pos[:, 2] >= 0.0)
        if touched.any():
            self.pos[touched, 2] = 0.0
            self.vel[touched] = 0.0
            self.in_air[touched] = False
            self.falling[touched] = False
        self.battery = np.maximum(0.0, self.battery - self.armed * dt / 1800.0)
        return np.flatnonzero(touched)

    def _turn(self, dt: float) -> None:
        """Yaw of the vehicles in the air: to the yaw setpoint, at the yaw rate, or to the course."""
        flying = self.in_air & self.armed
        if not flying.any():
            return
        goal = self.yaw_target.copy()
        speed = np.hypot(self.vel[:, 0], self.vel[:, 1])
        follow = np.isnan(goal) & self.yaw_to_course & (self.yaw_rate == 0) & (speed > 0.5)
        if follow.any():
            goal[follow] = np.arctan2(self.vel[follow, 1], self.vel[follow, 0])
        limit = self.dyn.max_yaw_rate * dt
        err = (goal - self.yaw + math.pi) % (2 * math.pi) - math.pi
        turn = np.where(
            np.isfinite(goal),
            np.clip(np.nan_to_num(err), -limit, limit),
            self.yaw_rate * dt,
        )
        yaw = np.where(flying, self.yaw + turn, self.yaw)
        self.yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
