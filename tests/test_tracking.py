"""Reference smoothing and slot tracking (swarmctl.control.reference, .tracking), each term
alone and closed-loop against a velocity loop that lags and under-delivers (eq. T1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmctl.control.formations import rectangle
from swarmctl.control.leader import ConstantVelocity, Waypoints
from swarmctl.control.methods import ControlConfig, make_controller
from swarmctl.control.reference import SmoothedTrajectory
from swarmctl.control.tracking import (
    VelocityLoop,
    derive_gains,
    feed_forward,
    integrate,
    predicted_error,
    priority_sum,
)

SQUARE = Waypoints(np.array([[10, 7.5], [40, 7.5], [40, 37.5], [10, 37.5], [10, 7.5]]), 1.5)


# --- reference smoothing (eqs. R1-R3) --------------------------------------------------
@pytest.mark.parametrize(("a_max", "j_max"), [(1.0, 1.0), (0.5, 2.0), (2.0, 0.5)])
def test_smoothed_route_keeps_its_acceleration_and_jerk_limits(a_max: float, j_max: float):
    ref = SmoothedTrajectory(SQUARE, a_max, j_max)
    t = np.arange(-1.0, ref.duration + 2.0, 0.005)
    a = ref.acceleration_at(t)
    assert np.linalg.norm(a, axis=1).max() <= a_max * 1.002
    jerk = np.linalg.norm(np.diff(a, axis=0), axis=1) / 0.005
    assert jerk.max() <= j_max * 1.01
    # Velocity and acceleration are the derivatives of the position and velocity.
    p, v = ref.position(t), ref.velocity_at(t)
    assert np.abs(np.diff(p, axis=0) / 0.005 - v[:-1]).max() < 0.01
    assert np.abs(np.diff(v, axis=0) / 0.005 - a[:-1]).max() < 0.01 + a_max * 0.005 * 2


def test_smoothed_route_starts_and_ends_at_rest_where_the_route_does():
    ref = SmoothedTrajectory(SQUARE, 1.0, 1.0)
    assert np.allclose(ref.position(0.0), SQUARE.points[0])
    assert np.allclose(ref.velocity_at(0.0), 0.0, atol=1e-3)
    assert np.allclose(ref.position(ref.duration + 1), SQUARE.points[-1])
    assert np.allclose(ref.velocity_at(ref.duration + 1), 0.0)
    assert ref.duration == pytest.approx(SQUARE.duration + ref.t_accel + ref.t_jerk)
    # The nominal jumps by 1.5 m/s at the start: ramped at 1 m/s², so T_a = 1.5 / 1... but
    # the corners turn by 1.5·√2 m/s: the window is set by them.
    assert ref.t_accel == pytest.approx(1.5 * math.sqrt(2) / 1.0, rel=0.01)


def test_smoothed_route_stays_inside_the_routes_hull_and_cuts_corners_a_little():
    ref = SmoothedTrajectory(SQUARE, 1.0, 1.0)
    p = ref.position(np.arange(0, ref.duration, 0.05))
    assert p[:, 0].min() >= 10 - 1e-9 and p[:, 0].max() <= 40 + 1e-9
    assert p[:, 1].min() >= 7.5 - 1e-9 and p[:, 1].max() <= 37.5 + 1e-9
    corner = np.array([40.0, 7.5])
    cut = np.linalg.norm(p - corner, axis=1).min()
    assert 0.1 < cut < 1.5 * (ref.t_accel + ref.t_jerk) / 8 * math.sqrt(2)


def test_smoothed_constant_velocity_ramps_up_and_then_runs_one_lag_behind():
    c = ConstantVelocity(np.zeros(2), np.array([2.0, 0.0]))
    ref = SmoothedTrajectory(c, 1.0, 1.0)
    assert ref.duration == math.inf
    assert np.allclose(ref.velocity_at(0.0), 0.0, atol=1e-3)
    assert np.allclose(ref.velocity_at(10.0), [2.0, 0.0])
    assert np.allclose(ref.position(100.0), c.position(100.0 - ref.lag), atol=1e-6)


def test_close_corners_widen_the_window_to_keep_the_limit():
    # Legs of 0.5 m at 1.5 m/s: several corners within one window add up.
    zigzag = Waypoints(np.array([[0, 0], [0.5, 0.5], [1.0, 0], [1.5, 0.5], [2.0, 0]]), 1.5)
    ref = SmoothedTrajectory(zigzag, 1.0, 1.0)
    t = np.arange(0, ref.duration, 0.005)
    assert np.linalg.norm(ref.acceleration_at(t), axis=1).max() <= 1.002


@pytest.mark.parametrize("turn", [0.0, 90.0, 180.0])
def test_a_route_entered_at_speed_turns_onto_its_leg_within_the_limits(turn: float):
    """Eq. R4: with an entry velocity the reference comes in at it (a line before τ = 0)
    and turns onto the new leg as at a corner, not from rest."""
    entry = np.array([2.0, 0.0])
    heading = np.radians(turn)
    leg = Waypoints(np.array([[0.0, 0.0], [20 * np.cos(heading), 20 * np.sin(heading)]]), 2.0)
    ref = SmoothedTrajectory(leg, 1.0, 1.0, tuple(entry))
    assert np.allclose(ref.velocity_at(0.0), entry) and np.allclose(ref.velocity_at(-1.0), entry)
    assert np.allclose(ref.acceleration_at(0.0), 0.0, atol=1e-9)
    # On the entry line, one lag behind the nominal's start (a box mean of a line).
    assert np.allclose(ref.position(0.0), -entry * ref.lag, atol=1e-6)
    t = np.arange(0.0, ref.duration + 1.0, 0.005)
    a = ref.acceleration_at(t)
    assert np.linalg.norm(a, axis=1).max() <= 1.002
    assert (np.linalg.norm(np.diff(a, axis=0), axis=1) / 0.005).max() <= 1.01
    p, v = ref.position(t), ref.velocity_at(t)
    assert np.abs(np.diff(p, axis=0) / 0.005 - v[:-1]).max() < 0.01
    assert np.allclose(ref.position(ref.duration + 1), leg.points[-1])
    # Straight on, nothing changes speed: no window at all is needed.
    if turn == 0.0:
        assert np.allclose(v[t < 9.0], entry, atol=1e-9)


# --- the tracking terms (eqs. T2-T7) ----------------------------------------------------
def test_predicted_error_is_zero_for_a_vehicle_riding_its_moving_slot():
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    v_r, a_r = np.array([1.5, -0.5]), np.array([0.3, 0.1])
    # The vehicle is where its slot was ``age`` ago and moves as the slot will at L.
    for age, L in [(0.0, 0.0), (0.1, 0.3), (0.3, 0.5)]:
        slot_then = x + v_r * age + 0.5 * a_r * age**2
        vel = np.broadcast_to(v_r + a_r * (age + 0.5 * L), x.shape)
        e = predicted_error(x, vel, age, slot_then, v_r, a_r, L)
        # Second order in the lookahead: the vehicle's velocity is taken as constant.
        assert np.abs(e).max() <= 0.5 * np.linalg.norm(a_r) * (age + L) ** 2 + 1e-12


def test_predicted_error_looks_ahead_by_the_velocity_times_age_plus_delay():
    x, targets = np.zeros((1, 2)), np.zeros((1, 2))
    e = predicted_error(
        x, np.array([[1.0, 0.0]]), np.array([0.2]), targets, np.zeros(2), np.zeros(2), 0.3
    )
    assert e == pytest.approx(np.array([[-0.5, 0.0]]))


def test_feed_forward_leads_by_delay_plus_lag_and_undoes_the_ratio():
    u = feed_forward(np.array([1.0, 0.0]), np.array([0.0, 2.0]), 0.5, 0.8)
    assert u == pytest.approx([1.25, 1.25])


def test_integral_clamps_freezes_and_integrates_only_near_the_slot():
    I0 = np.zeros((3, 2))
    e = np.array([[0.5, 0.0], [0.5, 0.0], [5.0, 0.0]])  # the last one is far off
    frozen = np.array([False, True, False])
    I1 = integrate(I0, e, 0.1, k_i=1.0, limit=10.0, radius=1.0, frozen=frozen)
    np.testing.assert_allclose(I1, [[0.05, 0.0], [0.0, 0.0], [0.0, 0.0]])
    for _ in range(1000):
        I1 = integrate(I1, e, 0.1, k_i=2.0, limit=0.3, radius=1.0, frozen=frozen)
    assert 2.0 * np.linalg.norm(I1[0]) == pytest.approx(0.3)  # anti-windup clamp


def test_a_wound_integral_outside_the_radius_leaks_unless_the_agent_is_closing():
    """An agent held outside the radius by its own integral (its pull and k_i I in
    balance, I no longer growing) must not stay there for good: with a tracking time
    T_t its integral leaks at 1/T_t; one closing on its slot keeps its integral."""
    wound = np.array([[-0.4, 0.0], [-0.4, 0.0], [-0.4, 0.0]])
    e = np.array([[0.6, 0.0], [0.6, 0.0], [0.2, 0.0]])  # outside, outside, inside
    closing = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]])  # the second is closing
    frozen = np.zeros(3, bool)
    args = dict(k_i=1.0, limit=10.0, radius=0.5, frozen=frozen, closing=closing, k_p=1.0)
    out = integrate(wound, e, 0.1, tracking_time=2.0, **args)
    np.testing.assert_allclose(out[0], wound[0] * (1 - 0.1 / 2.0))  # leaks
    np.testing.assert_allclose(out[1], wound[1])  # arriving: kept
    np.testing.assert_allclose(out[2], wound[2] + 0.1 * e[2])  # inside: integrates
    # Without a tracking time (no back-calculation configured) nothing leaks.
    np.testing.assert_allclose(integrate(wound, e, 0.1, **args)[0], wound[0])


def test_priority_sum_keeps_the_safety_term_whole_and_the_norm_within_s_max():
    rng = np.random.default_rng(1)
    first = rng.normal(size=(500, 3))
    second = 3 * rng.normal(size=(500, 3))
    out, over = priority_sum(first, second, 2.0)
    norm = np.linalg.norm(out, axis=1)
    assert norm.max() <= 2.0 + 1e-9
    small = np.linalg.norm(first, axis=1) < 2.0
    # out = first + α second, α in [0, 1]: the part along ``second`` is what was cut.
    alpha = np.einsum("ij,ij->i", out - first, second) / np.einsum("ij,ij->i", second, second)
    resid = out - first - alpha[:, None] * second
    assert np.abs(resid[small]).max() < 1e-9
    assert (alpha[small] >= -1e-12).all() and (alpha[small] <= 1 + 1e-12).all()
    fits = np.linalg.norm(first + second, axis=1) <= 2.0
    assert not over[fits].any() and np.allclose(out[fits], (first + second)[fits])
    assert np.allclose(norm[over & small], 2.0)


def test_derived_gains_give_the_phase_margin_they_are_chosen_for():
    loop = VelocityLoop(delay=0.2, lag=0.66, ratio=0.86)
    g = derive_gains(loop, spacing=8.0, s_max=2.0)
    # Open loop after prediction: k_p ρ / (s (τ s + 1)); find its crossover numerically.
    w = np.logspace(-2, 2, 20000)
    mag = g.k_p * loop.ratio / (w * np.sqrt(1 + (loop.lag * w) ** 2))
    wc = w[np.argmin(np.abs(mag - 1))]
    margin = 180 - 90 - math.degrees(math.atan(loop.lag * wc))
    assert margin == pytest.approx(60.0, abs=1.0)
    assert g.lookahead == loop.delay and g.lead == pytest.approx(loop.delay + loop.lag)
    assert g.integral_radius == 2.0 and g.integral_limit == 0.5


# --- closed loop on the LTI plant with a lag, a dead time and a speed deficit ------------
class LaggingPlant:
    """Eq. T1 discretised: the command acts ``delay`` later through a lag ``tau``, and
    the loop delivers ``ratio`` of it; positions integrate the velocity."""

    def __init__(self, x0: np.ndarray, delay: float, tau: float, ratio: float, dt: float):
        self.x, self.v = x0.astype(float).copy(), np.zeros_like(x0, dtype=float)
        self.dt, self.tau, self.ratio = dt, tau, ratio
        self.queue = [np.zeros_like(self.v)] * max(0, round(delay / dt))

    def step(self, u: np.ndarray) -> None:
        self.queue.append(u.copy())
        acting = self.queue.pop(0)
        self.v += self.dt / self.tau * (self.ratio * acting - self.v)
        self.x += self.v * self.dt


def fly(
    trajectory,
    plant_loop: VelocityLoop,
    model: VelocityLoop,
    *,
    k_i=None,
    lookahead=True,
    seconds=60.0,
    smooth: tuple[float, float] | None = None,
    observer=True,
):
    """Two agents riding a moving formation; returns times and worst slot errors.
    ``observer=False``: without the disturbance observer (eqs. D1-D4)."""
    formation = rectangle(1, 2, 8.0)
    gains = derive_gains(model, 8.0, 4.0)
    if k_i is not None:
        gains = type(gains)(**{**gains.__dict__, "k_i": k_i})
    if not observer:
        gains = type(gains)(**{**gains.__dict__, "disturbance_time": math.inf})
    if not lookahead:
        gains = type(gains)(**{**gains.__dict__, "lookahead": 0.0, "lead": 0.0})
    ctrl = make_controller("mapf-assigned", formation, ControlConfig(s_max=4.0, tracking=gains))
    ctrl.phase = np.full((), 2, dtype=np.int8)
    ctrl.assigned = np.arange(2)
    ref = trajectory if smooth is None else SmoothedTrajectory(trajectory, *smooth)
    dt = 0.05
    plant = LaggingPlant(
        formation.slots(ref.position(0.0)), plant_loop.delay, plant_loop.lag, plant_loop.ratio, dt
    )
    times, worst = [], []
    for k in range(int(seconds / dt)):
        t = k * dt
        c, vr, ar = ref.position(t), ref.velocity_at(t), ref.acceleration_at(t)
        u = ctrl.velocity(plant.x, c, vr, t, ar, plant.v.copy(), np.zeros(2))
        plant.step(u)
        err = np.linalg.norm(plant.x - formation.slots(ref.position(t + dt)), axis=1)
        times.append(t + dt)
        worst.append(err.max())
    return np.array(times), np.array(worst)


STRAIGHT = ConstantVelocity(np.zeros(2), np.array([1.5, 0.0]))


def test_integral_removes_the_steady_error_of_a_loop_that_under_delivers():
    # The plant flies 80 % of the command; the model thinks it flies all of it.
    plant = VelocityLoop(delay=0.1, lag=0.3, ratio=0.8)
    model = VelocityLoop(delay=0.1, lag=0.3, ratio=1.0)
    t, with_i = fly(STRAIGHT, plant, model, smooth=(1.0, 1.0))
    _, p_only = fly(STRAIGHT, plant, model, k_i=0.0, smooth=(1.0, 1.0), observer=False)
    late = t > 40
    k_p = derive_gains(model, 8.0, 4.0).k_p
    # Proportional only: e = (1 − ρ) V / (ρ k_p), as a type-1 loop leaves it.
    assert p_only[late].mean() == pytest.approx(0.2 * 1.5 / (0.8 * k_p), rel=0.05)
    assert with_i[late].max() < 0.01


def test_disturbance_observer_alone_removes_the_steady_error_of_a_loop_that_under_delivers():
    # As above, without the integral: the observer (D1-D4) sees the plant fly 80 % of
    # what its model says and sends the rest, so the type-1 error of the proportional
    # law (0.19 m here) goes.
    plant = VelocityLoop(delay=0.1, lag=0.3, ratio=0.8)
    model = VelocityLoop(delay=0.1, lag=0.3, ratio=1.0)
    t, observed = fly(STRAIGHT, plant, model, k_i=0.0, smooth=(1.0, 1.0))
    assert observed[t > 40].max() < 0.01


def test_prediction_and_feed_forward_cut_the_corner_error_of_a_lagging_loop():
    loop = VelocityLoop(delay=0.25, lag=0.6, ratio=0.86)
    _, ahead = fly(SQUARE, loop, loop, smooth=(1.0, 1.0), seconds=90)
    _, blind = fly(SQUARE, loop, loop, lookahead=False, smooth=(1.0, 1.0), seconds=90)
    assert ahead.max() < 0.5 * blind.max()
    assert ahead.max() < 0.25


def test_smoothing_cuts_the_corner_error():
    loop = VelocityLoop(delay=0.25, lag=0.6, ratio=0.86)
    _, smooth = fly(SQUARE, loop, loop, smooth=(1.0, 1.0), seconds=90)
    _, sharp = fly(SQUARE, loop, loop, seconds=90)
    assert smooth.max() < 0.3 * sharp.max()


def test_repulsion_keeps_priority_over_tracking():
    # Two agents assigned slots on top of each other's paths: the tracking pulls them
    # together, the repulsion (within half the spacing) must still push them apart.
    formation = rectangle(1, 2, 8.0)
    gains = derive_gains(VelocityLoop(delay=0.2, lag=0.5, ratio=1.0), 8.0, 2.0)
    ctrl = make_controller("mapf-assigned", formation, ControlConfig(s_max=2.0, tracking=gains))
    ctrl.phase = np.full((), 2, dtype=np.int8)
    ctrl.assigned = np.array([1, 0])  # crossed: each must pass the other
    x = np.array([[-0.6, 0.0], [0.6, 0.0]])  # 1.2 m apart, well inside the range (4 m)
    v = ctrl.velocity(x, np.zeros(2), np.zeros(2), 0.0, np.zeros(2), np.zeros((2, 2)), np.zeros(2))
    assert np.linalg.norm(v, axis=1).max() <= 2.0 + 1e-9
    assert v[0, 0] < 0 and v[1, 0] > 0  # apart, despite their slots lying beyond each other
