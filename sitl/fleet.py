"""The vehicles' state and physics, vectorised over the whole fleet.

Positions are metres in each vehicle's own local NED frame, whose origin is its home
(as a real vehicle's EKF origin). Horizontally each vehicle is the paper's LTI plant
(eq. 37), ẋ = F + G u, flown by its own inner velocity loop u = G⁺(v_sp − F̂); with
F̂ = F it realises the setpoint exactly, a mismatch or wind shows up as drift.
Vertically it follows its climb-rate setpoint. The optional multicopter model adds a
first-order velocity response with acceleration and speed limits. That is the ``plant``
model; the default ``calibrated`` one instead flies every velocity setpoint through the
velocity response fitted to recordings of the real firmware of the vehicle's flavour
(:class:`VelocityResponse`, ``ARDUCOPTER`` and ``PX4_SIH``; see docs/sitl.md, "Velocity
response", and benchmarks/fit_velocity_response.py). Heading is a state of
its own (body-frame setpoints are turned by it): it holds, turns to a yaw setpoint or at
a yaw rate, or (ArduCopter's default WP_YAW_BEHAVIOR) faces the direction of travel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarmctl_sitl.battery import BatteryModel
from swarmctl_sitl.modes import Mode

GRAVITY = 9.81

TARGET_NONE, TARGET_VELOCITY, TARGET_POSITION = 0, 1, 2

#: The modes the guidance compares its int16 ``Fleet.mode`` array with, as plain ints:
#: comparing an array with an IntEnum member makes numpy look the member's class up for
#: the array protocols (``EnumType.__getattr__``), a dozen lookups every physics step.
_OFFBOARD, _GUIDED, _TAKEOFF, _LAND, _RTL = (
    int(m) for m in (Mode.OFFBOARD, Mode.GUIDED, Mode.TAKEOFF, Mode.LAND, Mode.RTL)
)

#: The velocity models: the real firmware's fitted response, or the paper's LTI plant.
DYNAMICS_MODELS = ("calibrated", "plant")


def _row_norms(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm of each row of ``x`` (n, k): ``np.linalg.norm(x, axis=1)`` with the
    same arithmetic (the sum of squares along the row, then the square root), without its
    argument handling, which cost more than the sum for the fleet's few rows."""
    return np.sqrt(np.add.reduce(x * x, axis=1, keepdims=keepdims))


@dataclass(frozen=True)
class AxisResponse:
    """The closed velocity loop of one axis group (horizontal: the N-E vector; vertical).

    The setpoint reaches the loop ``dead_time`` later. A PI loop commands an acceleration
    ``kp·e + ki·∫e`` (e: velocity error; the integral term at most ``max_accel``), limited
    to ``max_accel`` (the norm, horizontally), which the vehicle realises with a first-order
    lag ``tau`` (attitude and thrust) against a linear drag ``drag``:

        a_cmd = clip(kp·e + ki·∫e, max_accel),   τ·ȧ = a_cmd − a,   v̇ = a − drag·v.

    Without drag (ArduCopter) the loop settles on the setpoint and the integral is idle.
    With drag (PX4 SIH's airframe) the proportional part settles at kp/(kp + drag) of it
    and the integral closes the rest only slowly: the deficit seen on the real firmware.
    Parameters may be arrays of one value per vehicle (the fit evaluates candidates so).
    """

    dead_time: float
    kp: float
    ki: float = 0.0
    drag: float = 0.0
    tau: float = 0.0
    max_accel: float = math.inf


@dataclass(frozen=True)
class ReportBias:
    """How far the velocity an estimator reports is off the vehicle's true velocity (N-E).

    The velocity loop (:class:`AxisResponse`) flies the *estimate* v̂, which is also what
    GLOBAL_POSITION_INT and LOCAL_POSITION_NED report; the vehicle truly moves at
    v = v̂ − b, and its reported position follows the truth. The bias is a part that
    builds with sustained speed and decays, plus a Gauss–Markov part:

        τ_b·ḃ_d = k_b·v̂ − b_d,    ḃ_g = −b_g/τ_c + σ·√(2/τ_c)·w,    b = b_d + b_g

    (w white, unit intensity; per horizontal axis). Fitted by
    ``benchmarks/fit_px4_truth.py fit`` to PX4 SIH's ground truth (px4-sih-formation).
    """

    gain: float
    tau: float
    sigma: float
    corr_time: float


@dataclass(frozen=True)
class VelocityResponse:
    """A flavour's velocity response: its horizontal and vertical loops."""

    horizontal: AxisResponse
    vertical: AxisResponse
    #: The estimator's velocity error (None: it reports the true velocity).
    report: ReportBias | None = None
    #: Where the parameters come from (the recording they were fitted to).
    source: str = ""


# Fitted by `python benchmarks/fit_velocity_response.py` (least squares over the whole
# recorded step sequence, 50 Hz physics) to the recordings of /work/shared/real-firmware
# (extracted to tests/data/firmware-steps/); docs/sitl.md "Velocity response" compares them.
ARDUCOPTER = VelocityResponse(
    horizontal=AxisResponse(dead_time=0.2, kp=2.108, tau=0.114, max_accel=2.36),
    vertical=AxisResponse(dead_time=0.11, kp=2.112, tau=0.313, max_accel=2.5),
    source="ArduCopter V4.7.0-dev SITL (arducopter-boot-and-steps)",
)
PX4_SIH = VelocityResponse(
    horizontal=AxisResponse(
        dead_time=0.137, kp=1.752, ki=0.395, drag=0.953, tau=0.035, max_accel=9.81
    ),
    vertical=AxisResponse(
        dead_time=0.031, kp=4.752, ki=6.08, drag=2.037, tau=0.063, max_accel=9.81
    ),
    # Fitted to the reported (estimated) velocity, which PX4's loop flies; the truth is
    # ``report`` off it (benchmarks/fit_px4_truth.py, px4-sih-formation's ground truth).
    report=ReportBias(gain=0.073, tau=0.25, sigma=0.215, corr_time=3.05),
    source="PX4 master SIH sihsim_quadx (px4-sih-boot-and-steps; truth: px4-sih-formation)",
)
#: The calibrated response of each autopilot flavour.
RESPONSES = {"ardupilot": ARDUCOPTER, "px4": PX4_SIH}


class ResponseState:
    """The velocity-response state of N vehicles: setpoint history, velocity, acceleration, integral."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.v = np.zeros((n, 3))  # the loop's velocity (without drift or wind)
        self.a = np.zeros((n, 3))
        self.i = np.zeros((n, 3))
        self._hist: np.ndarray | None = None  # (L, n, 3) ring of past setpoints
        self._k = 0
        self._dt = 0.0
        self._gains: _Gains | None = None  # of the response and dt the last step used

    def reset(self, mask: np.ndarray, vel: np.ndarray | None = None) -> None:
        """Vehicles at rest (or at ``vel``) with no pending setpoint: on the ground, after a fall."""
        v = 0.0 if vel is None else vel
        self.v[mask] = v
        self.a[mask] = 0.0
        self.i[mask] = 0.0
        if self._hist is not None:
            self._hist[:, mask] = v

    def _delayed(
        self,
        lag: tuple[np.ndarray | int, np.ndarray],
        cols: np.ndarray | slice,
        axis: int | slice = slice(None),
    ) -> np.ndarray:
        """Setpoint of a dead time ago (linear between steps), per vehicle: ``lag`` is the
        dead time's whole steps and fraction (``_Gains``); ``axis`` picks the components
        (the vertical loop needs only down: each component is interpolated alone)."""
        k0, f = lag
        L = self._hist.shape[0]
        if not isinstance(axis, slice):
            f = f[:, 0]
        a = self._hist[(self._k - k0) % L, cols, axis]
        b = self._hist[(self._k - k0 - 1) % L, cols, axis]
        return (1.0 - f) * a + f * b

    def step(self, r: VelocityResponse, v_sp: np.ndarray, dt: float) -> np.ndarray:
        """Advance by ``dt`` towards the setpoints ``v_sp`` (n, 3); returns the velocity."""
        g = self._gains_of(r, dt)
        if self._hist is None or self._dt != dt or self._hist.shape[0] < g.need:
            self._hist = np.zeros((g.need, self.n, 3))  # at rest, no setpoint pending
            self._k, self._dt = 0, dt
        self._k += 1
        self._hist[self._k % self._hist.shape[0]] = v_sp
        ref = self._delayed(g.lag_h, g.cols)
        ref[:, 2] = self._delayed(g.lag_z, g.cols, 2)
        kp, ki, drag, amax, alpha = g.kp, g.ki, g.drag, g.amax, g.alpha
        e = ref - self.v
        self.i += e * dt
        integral = np.clip(ki * self.i, -amax, amax)
        self.i = np.where(g.ki_on, integral / g.ki_safe, 0.0)
        a_cmd = kp * e + integral
        hn = _row_norms(a_cmd[:, :2])
        a_cmd[:, :2] *= np.minimum(1.0, amax[:, 0] / np.maximum(hn, 1e-9))[:, None]
        a_cmd[:, 2] = np.clip(a_cmd[:, 2], -amax[:, 2], amax[:, 2])
        self.a += (a_cmd - self.a) * alpha
        self.v = self.v + (self.a - drag * self.v) * dt
        return self.v

    def _gains_of(self, r: VelocityResponse, dt: float) -> _Gains:
        """The step's constants for ``r`` at ``dt``, built once (the stand-in steps a
        flight at one ``dt`` with one frozen response; building them every step was a
        third of the velocity response's CPU)."""
        if self._gains is None or self._gains.response is not r or self._gains.dt != dt:
            self._gains = _Gains.of(r, dt, self.n)
        return self._gains


@dataclass(frozen=True)
class _Gains:
    """A velocity response's constants at one ``dt``: each loop's gains as (n|1, 3)
    columns (north, east: the horizontal loop; down: the vertical), the acceleration
    lag's factor, and each dead time as whole steps and a fraction."""

    response: VelocityResponse
    dt: float
    need: int  # setpoints to keep: the longest dead time's steps and two
    kp: np.ndarray
    ki: np.ndarray
    ki_on: np.ndarray  # ki > 0: the loops with an integral
    ki_safe: np.ndarray  # ki where on, else 1 (a divisor)
    drag: np.ndarray
    amax: np.ndarray
    alpha: np.ndarray
    lag_h: tuple[np.ndarray | int, np.ndarray]
    lag_z: tuple[np.ndarray | int, np.ndarray]
    #: The vehicles' columns of the setpoint ring: all of them (a slice) when every
    #: vehicle has the same dead times, so that a delayed setpoint is one row of the
    #: ring (basic indexing) instead of a gather of one row per vehicle.
    cols: np.ndarray | slice

    @staticmethod
    def of(r: VelocityResponse, dt: float, n: int) -> _Gains:
        h, z = r.horizontal, r.vertical

        def col(x: float, y: float) -> np.ndarray:  # per-vehicle or scalar, as (n|1, 3)
            x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
            return np.stack([x, x, y], axis=-1).reshape(-1, 3)

        def lag(dead: float | np.ndarray) -> tuple[np.ndarray | int, np.ndarray]:
            m = np.broadcast_to(np.asarray(dead, float) / dt, (n,))
            k0 = np.floor(m).astype(int)
            f = (m - k0)[:, None]
            return (int(k0[0]) if (k0 == k0[0]).all() else k0), f

        tau, ki = col(h.tau, z.tau), col(h.ki, z.ki)
        lag_h, lag_z = lag(h.dead_time), lag(z.dead_time)
        one_row = isinstance(lag_h[0], int) and isinstance(lag_z[0], int)
        longest = float(np.max(np.maximum(h.dead_time, z.dead_time)))
        return _Gains(
            response=r,
            dt=dt,
            need=int(math.ceil(longest / dt)) + 2,
            kp=col(h.kp, z.kp),
            ki=ki,
            ki_on=ki > 0,
            ki_safe=np.where(ki > 0, ki, 1.0),
            drag=col(h.drag, z.drag),
            amax=col(h.max_accel, z.max_accel),
            alpha=np.where(tau > 0, 1.0 - np.exp(-dt / np.where(tau > 0, tau, 1.0)), 1.0),
            lag_h=lag_h,
            lag_z=lag_z,
            cols=slice(None) if one_row else np.arange(n),
        )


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
    #: The velocity response that flies every setpoint (``calibrated``): horizontally
    #: ẋ = response(v_sp) + (F − F̂) + wind, vertically response(v_sp). None: the paper's
    #: plant above (``plant``). ``SitlConfig.dynamics_model`` sets it to the flavour's.
    response: VelocityResponse | None = None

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
        #: The packs' drain and reports (``SitlConfig.battery``); None: the old drain.
        self.battery_model: BatteryModel | None = None
        self.commanded = np.zeros((n, 3))  # velocity setpoint of the last step
        self.response = ResponseState(n)  # state of the calibrated velocity response
        #: The estimator's velocity error (``VelocityResponse.report``): its deterministic
        #: and Gauss–Markov parts (n, 2), and their random draws.
        self.report_bias = np.zeros((n, 2))
        self.report_noise = np.zeros((n, 2))
        self.rng = np.random.default_rng(0x7678)
        self.yaw = np.zeros(n)  # heading (rad, NED: 0 north, π/2 east); homes face north
        self.yaw_target = np.full(n, np.nan)  # NaN: no yaw setpoint
        self.yaw_rate = np.zeros(n)  # commanded yaw rate when there is no yaw setpoint
        self.yaw_to_course = np.zeros(n, dtype=bool)  # face the direction of travel
        #: Each vehicle's take-off climb rate as a share of the model's (SitlConfig
        #: ``climb_spread``); None: all climb alike.
        self.climb_factor: np.ndarray | None = None

    @property
    def reported_vel(self) -> np.ndarray:
        """The velocity the autopilot reports (its estimate): ``vel`` is the true one."""
        out = self.vel.copy()
        out[:, :2] += self.report_bias + self.report_noise
        return out

    def _report(self, est: np.ndarray, dt: float, rest: np.ndarray) -> None:
        """Advance the estimator's velocity error against the estimate ``est`` (n, 2)."""
        rb = self.dyn.response.report if self.dyn.response is not None else None
        if rb is None:
            return
        self.report_bias += (rb.gain * est - self.report_bias) * min(1.0, dt / rb.tau)
        phi = math.exp(-dt / rb.corr_time)
        draw = self.rng.standard_normal((self.n, 2))
        self.report_noise = phi * self.report_noise + rb.sigma * math.sqrt(1 - phi**2) * draw
        if rest.any():
            self.report_bias[rest] = 0.0
            self.report_noise[rest] = 0.0

    # --- guidance -------------------------------------------------------------------
    def _position_control(self, target: np.ndarray) -> np.ndarray:
        v = self.dyn.position_gain * (target - self.pos)
        return v

    def setpoints(self, t: float | np.ndarray, guided_timeout: float | None) -> np.ndarray:
        """Velocity setpoint of every vehicle from its mode (NED, m/s); ``t`` is the
        vehicles' own time (one per vehicle when they were powered on apart)."""
        mode = self.mode
        v = self._position_control(self.hold_pos)  # hold by default
        ext = (mode == _OFFBOARD) | (mode == _GUIDED)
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
        # A masked assignment costs more than asking whether the mask has any vehicle.
        vel_t = ext & (self.target_kind == TARGET_VELOCITY)
        if vel_t.any():
            v[vel_t] = self.target_vel[vel_t]
        pos_t = ext & (self.target_kind == TARGET_POSITION)
        if pos_t.any():
            v[pos_t] = self._position_control(self.target_pos)[pos_t]

        climbing = (self.takeoff_alt > 0) & ((mode == _TAKEOFF) | (mode == _GUIDED))
        if climbing.any():
            goal = self.hold_pos.copy()
            goal[:, 2] = -self.takeoff_alt
            v[climbing] = self._position_control(goal)[climbing]
            if self.climb_factor is not None:
                vz = np.maximum(v[climbing, 2], -self.dyn.max_climb)  # the model's rate
                v[climbing, 2] = vz * self.climb_factor[climbing]
        land = mode == _LAND
        if land.any():
            v[land, :2] = self._position_control(self.hold_pos)[land, :2]
            v[land, 2] = self.dyn.land_speed
        rtl = mode == _RTL
        if rtl.any():
            v[rtl] = self._rtl(rtl)
        idle = ~self.armed | (~self.in_air & ~climbing & (v[:, 2] >= 0))
        if idle.any():
            v[idle] = 0.0
        return v

    def _rtl(self, mask: np.ndarray) -> np.ndarray:
        """Climb to the return altitude, fly home, then descend (landing is a mode change)."""
        p = self.pos[mask]
        alt = -p[:, 2]
        rtl_alt = self.rtl_alt[mask]
        far = _row_norms(p[:, :2]) > 1.0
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
        speed = _row_norms(horiz, keepdims=True)
        horiz = horiz * np.minimum(1.0, d.max_speed / np.maximum(speed, 1e-9))
        rate = np.empty_like(v_sp)
        climb = np.clip(v_sp[:, 2], -d.max_climb, d.max_descent)
        if d.response is not None:
            sp = np.empty_like(v_sp)  # (horiz, climb), without column_stack's checks
            sp[:, :2] = horiz
            sp[:, 2] = climb
            rate[:] = self.response.step(d.response, sp, dt)
            if d.response.report is not None:
                # The loop flies the estimate; the vehicle moves at the estimate minus
                # the estimator's error (ReportBias). Zero on the ground.
                self._report(rate[:, :2], dt, ~self.in_air | self.falling)
                rate[:, :2] -= self.report_bias + self.report_noise
            rate[:, :2] += d.F - d.F_hat + d.wind
        else:
            u = (horiz - d.F_hat) @ d.G_pinv.T
            un = _row_norms(u, keepdims=True)
            u = u * np.minimum(1.0, d.u_max / np.maximum(un, 1e-9))
            rate[:, :2] = d.F + u @ d.G.T + d.wind
            rate[:, 2] = climb
            if d.multicopter:
                dv = (rate - self.vel) * min(1.0, dt / d.time_constant)
                dvn = _row_norms(dv, keepdims=True)
                dv *= np.minimum(1.0, d.max_accel * dt / np.maximum(dvn, 1e-9))
                rate = self.vel + dv
        self._ground_and_fall(rate, climb, dt)
        self.vel = rate
        self.pos = self.pos + rate * dt
        self._turn(dt)
        self.in_air |= self.pos[:, 2] < -0.05
        touched = self.in_air & (self.pos[:, 2] >= 0.0)
        if touched.any():
            self.pos[touched, 2] = 0.0
            self.vel[touched] = 0.0
            self.response.reset(touched)
            self.in_air[touched] = False
            self.falling[touched] = False
        if self.battery_model is None:
            self.battery = np.maximum(0.0, self.battery - self.armed * dt / 1800.0)
        else:
            self.battery = self.battery_model.drain(
                self.battery, self.armed, self.in_air, self.vel, dt
            )
        return np.flatnonzero(touched)

    def _ground_and_fall(self, rate: np.ndarray, climb: np.ndarray, dt: float) -> None:
        """In ``rate`` (the step's velocities): the vehicles on the ground stay there
        until their climb lifts them off, the falling ones fall; the velocity response
        of both starts again from rest."""
        d = self.dyn
        on_ground = ~self.in_air & ~self.falling
        # (Masked assignments only when the mask has a vehicle: asking is the cheaper.)
        grounded = on_ground
        if on_ground.any():
            if d.response is not None:  # lifts off once the response climbs, never sinks in
                grounded = on_ground & ~(climb < 0)
                rate[on_ground, 2] = np.minimum(rate[on_ground, 2], 0.0)
            else:
                grounded = on_ground & ~(rate[:, 2] < 0)
            rate[grounded] = 0.0
        falling = self.falling.any()
        if falling:
            rate[self.falling, :2] = self.vel[self.falling, :2]
            rate[self.falling, 2] = self.vel[self.falling, 2] + GRAVITY * dt
        if d.response is not None and (falling or grounded.any()):
            self.response.reset(grounded | self.falling)  # a fall ends in a disarm

    def _turn(self, dt: float) -> None:
        """Yaw of the vehicles in the air: to the yaw setpoint, at the yaw rate, or to the course."""
        flying = self.in_air & self.armed
        if not flying.any():
            return
        goal = self.yaw_target
        if self.yaw_to_course.any():  # (ArduCopter's default; PX4 never faces its course)
            goal = goal.copy()
            speed = np.hypot(self.vel[:, 0], self.vel[:, 1])
            follow = np.isnan(goal) & self.yaw_to_course & (self.yaw_rate == 0) & (speed > 0.5)
            if follow.any():
                goal[follow] = np.arctan2(self.vel[follow, 1], self.vel[follow, 0])
        limit = self.dyn.max_yaw_rate * dt
        err = (goal - self.yaw + math.pi) % (2 * math.pi) - math.pi
        # err is NaN only where the goal is (no setpoint), and np.where takes the yaw rate
        # there: clipping a NaN is harmless, so no nan_to_num (a tenth of the step's CPU).
        turn = np.where(np.isfinite(goal), np.clip(err, -limit, limit), self.yaw_rate * dt)
        yaw = np.where(flying, self.yaw + turn, self.yaw)
        self.yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
