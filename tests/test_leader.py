"""Trajectories and the modified leader (eq. 35)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.leader import ConstantVelocity, LeaderParams, ModifiedLeader, Waypoints
from swarmctl.control.obstacles import Ball

DT = 0.1


def run(leader: ModifiedLeader, steps: int, released=True, t0: float = 0.0):
    """Step the leader with tau = t; return positions after each step and velocities."""
    pos, vel = [], []
    for k in range(steps):
        t = t0 + k * DT
        vel.append(leader.step(t, t, DT, released))
        pos.append(leader.position.copy())
    return np.array(pos), np.array(vel)


# ---------------------------------------------------------------- trajectories
def test_waypoints_position_velocity_and_hold() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), speed=0.5)
    assert w.duration == pytest.approx(14.0)  # (3 + 4) / 0.5
    np.testing.assert_allclose(w.position(0.0), [0.0, 0.0])
    np.testing.assert_allclose(w.position(3.0), [1.5, 0.0])
    np.testing.assert_allclose(w.position(6.0), [3.0, 0.0])
    np.testing.assert_allclose(w.position(10.0), [3.0, 2.0])
    np.testing.assert_allclose(w.position(14.0), [3.0, 4.0])
    np.testing.assert_allclose(w.position(50.0), [3.0, 4.0])  # holds at the end
    np.testing.assert_allclose(w.velocity_at(3.0), [0.5, 0.0])
    np.testing.assert_allclose(w.velocity_at(10.0), [0.0, 0.5])
    np.testing.assert_allclose(w.velocity_at(14.0), [0.0, 0.0])
    np.testing.assert_allclose(w.velocity_at(50.0), [0.0, 0.0])


def test_waypoints_vector_tau() -> None:
    w = Waypoints(np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 2.0, 2.0]]), speed=1.0)
    tau = np.array([0.5, 1.5, 2.5, 3.5, 10.0])
    pos = w.position(tau)
    vel = w.velocity_at(tau)
    assert pos.shape == vel.shape == (5, 3)
    for k, t in enumerate(tau):
        np.testing.assert_allclose(pos[k], w.position(float(t)))
        np.testing.assert_allclose(vel[k], w.velocity_at(float(t)))
    np.testing.assert_allclose(pos[2], [0.0, 2.0, 0.5])
    np.testing.assert_allclose(vel[:, 1], [1.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(vel[:, 2], [0.0, 0.0, 1.0, 1.0, 0.0])
    grid = w.position(np.array([[0.0, 1.0], [2.0, 4.0]]))
    assert grid.shape == (2, 2, 3)
    np.testing.assert_allclose(grid[1, 1], [0.0, 2.0, 2.0])


def test_waypoints_velocity_is_derivative_of_position() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [2.0, 1.0], [-1.0, 3.0], [-1.0, -2.0]]), speed=0.7)
    legs = np.linalg.norm(np.diff(w.points, axis=0), axis=1)
    corners = np.cumsum(legs) / 0.7
    tau = np.linspace(0.05, w.duration + 2.0, 200)
    tau = tau[np.min(np.abs(tau[:, None] - np.r_[0.0, corners][None]), axis=1) > 1e-3]
    h = 1e-5
    fd = (w.position(tau + h) - w.position(tau - h)) / (2 * h)
    np.testing.assert_allclose(w.velocity_at(tau), fd, atol=1e-7)
    moving = tau < w.duration
    np.testing.assert_allclose(np.linalg.norm(w.velocity_at(tau)[moving], axis=1), 0.7)


def test_single_waypoint_holds() -> None:
    w = Waypoints(np.array([[1.0, 2.0]]), speed=1.0)
    assert w.duration == 0.0
    np.testing.assert_allclose(w.position(5.0), [1.0, 2.0])
    np.testing.assert_allclose(w.velocity_at(np.array([0.0, 5.0])), 0.0)


def test_constant_velocity() -> None:
    c = ConstantVelocity(np.array([1.0, 2.0]), np.array([0.5, -0.25]))
    np.testing.assert_allclose(c.position(4.0), [3.0, 1.0])
    tau = np.array([0.0, 2.0, 8.0])
    np.testing.assert_allclose(c.position(tau), [[1.0, 2.0], [2.0, 1.5], [5.0, 0.0]])
    np.testing.assert_allclose(c.velocity_at(tau), np.tile([0.5, -0.25], (3, 1)))
    assert c.duration == float("inf")
    still = ConstantVelocity(np.array([1.0, 2.0, 3.0]), np.zeros(3))
    assert still.duration == 0.0
    np.testing.assert_allclose(still.position(100.0), [1.0, 2.0, 3.0])


# ---------------------------------------------------------------- modified leader
def test_tracks_nominal_without_obstacles() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]), speed=0.05)
    leader = ModifiedLeader(w, [], LeaderParams(), lam=2.0)
    np.testing.assert_allclose(leader.position, [0.0, 0.0])
    steps = int((w.duration + 30) / DT)
    pos, vel = run(leader, steps)
    tau_after = (np.arange(steps) + 1) * DT
    err = np.linalg.norm(pos - w.position(tau_after), axis=1)
    assert err.max() < 0.02  # only a small lag at the corner
    np.testing.assert_allclose(pos[-1], [5.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-6)
    assert not leader.deadlocked


def test_constant_velocity_tracked_exactly() -> None:
    c = ConstantVelocity(np.array([1.0, -1.0, 2.0]), np.array([0.03, 0.04, 0.0]))
    leader = ModifiedLeader(c, [], LeaderParams(), lam=1.0)
    pos, vel = run(leader, 500)
    np.testing.assert_allclose(pos, c.position((np.arange(500) + 1) * DT), atol=1e-9)
    np.testing.assert_allclose(vel, np.tile([0.03, 0.04, 0.0], (500, 1)), atol=1e-12)


def test_deviates_around_obstacle_beside_path_and_returns() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [30.0, 0.0]]), speed=0.05)
    # Ψ at closest approach = 4 - 1 - s0 - λ = 1.5 < ρ0 = 2.
    ball = Ball(np.array([15.0, 4.0]), 1.0)
    leader = ModifiedLeader(w, [ball], LeaderParams(), lam=1.0)
    steps = int((w.duration + 100) / DT)
    pos, _ = run(leader, steps)
    passing = np.abs(pos[:, 0] - 15.0) < 2.0
    assert passing.any()
    # Pushed away from the obstacle (to negative y), never towards it.
    assert pos[passing, 1].max() < 0.0
    assert pos[passing, 1].min() < -0.1
    assert pos[:, 1].max() <= 1e-12
    nominal = w.position((np.arange(steps) + 1) * DT)
    dev = np.linalg.norm(pos - nominal, axis=1)
    assert dev.max() > 0.1
    # Far before and after the obstacle it is back on the nominal trajectory.
    assert dev[pos[:, 0] < 5.0].max() < 1e-9
    assert dev[pos[:, 0] > 25.0].max() < 1e-3
    np.testing.assert_allclose(pos[-1], [30.0, 0.0], atol=1e-4)
    clearance = ball.signed_distance(pos)
    assert clearance.min() > 3.0
    assert not leader.deadlocked


def test_obstacle_on_path_deadlocks() -> None:
    c = ConstantVelocity(np.zeros(2), np.array([0.05, 0.0]))
    ball = Ball(np.array([10.0, 0.0]), 1.0)
    lam = 2 * np.sqrt(2)
    leader = ModifiedLeader(c, [ball], LeaderParams(), lam=lam)
    dead_at = None
    for k in range(4000):
        t = k * DT
        leader.step(t, t, DT)
        if leader.deadlocked and dead_at is None:
            dead_at = t
            break
    assert dead_at is not None, leader.position
    assert leader.deadlocked.shape == ()
    # It stalled in front of the obstacle, short of the safety margin.
    assert ball.signed_distance(leader.position) > LeaderParams().s0 + lam
    assert leader.position[0] < 10.0
    assert abs(leader.position[1]) < 1e-12


def test_deadlock_is_per_swarm_in_a_batch() -> None:
    c = ConstantVelocity(np.zeros(2), np.array([0.05, 0.0]))
    ball = Ball(np.array([10.0, 0.0]), 1.0)
    lam = 2 * np.sqrt(2)
    leader = ModifiedLeader(c, [ball], LeaderParams(), lam=lam, batch_shape=(2,))
    released = np.array([True, False])
    for k in range(3000):
        t = k * DT
        leader.step(np.full(2, t), t, DT, released)
    np.testing.assert_array_equal(leader.deadlocked, [True, False])
    np.testing.assert_allclose(leader.position[1], [0.0, 0.0])


@pytest.mark.parametrize("k_c", [1.0, 20.0])
def test_speed_never_exceeds_cap(k_c: float) -> None:
    params = LeaderParams(k_c=k_c, speed_cap=0.09)
    w = Waypoints(np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 12.0]]), speed=0.08)
    obstacles = [Ball(np.array([6.0, 2.2]), 1.0), Ball(np.array([14.0, 6.0]), 1.0)]
    leader = ModifiedLeader(w, obstacles, params, lam=1.0)
    steps = int((w.duration + 50) / DT)
    pos, vel = run(leader, steps)
    speed = np.linalg.norm(vel, axis=1)
    assert speed.max() <= params.speed_cap * (1 + 1e-12)
    # The cap is actually reached, so the test exercises the saturation.
    assert speed.max() == pytest.approx(params.speed_cap, rel=1e-9)
    step_len = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step_len.max() <= params.speed_cap * DT * (1 + 1e-9)


def test_not_released_does_not_move() -> None:
    w = Waypoints(np.array([[1.0, 1.0], [20.0, 1.0]]), speed=0.05)
    leader = ModifiedLeader(w, [], LeaderParams(), lam=1.0)
    pos, vel = run(leader, 200, released=False)
    np.testing.assert_allclose(pos, np.tile([1.0, 1.0], (200, 1)))
    np.testing.assert_allclose(vel, 0.0)
    assert not leader.deadlocked
    # Released later, it starts from the beginning of the trajectory (tau = 0).
    v = leader.step(0.0, 20.0, DT, True)
    np.testing.assert_allclose(v, [0.05, 0.0])


def test_released_mask_in_batch() -> None:
    c = ConstantVelocity(np.array([0.0, 0.0]), np.array([0.05, 0.0]))
    leader = ModifiedLeader(c, [], LeaderParams(), lam=1.0, batch_shape=(3,))
    assert leader.position.shape == (3, 2)
    released = np.array([True, False, True])
    for k in range(100):
        leader.step(np.full(3, k * DT), k * DT, DT, released)
    np.testing.assert_allclose(leader.position[0], [0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(leader.position[1], [0.0, 0.0])
    np.testing.assert_allclose(leader.position[2], [0.5, 0.0], atol=1e-12)
    leader.keep(np.array([True, False, True]))
    assert leader.position.shape == (2, 2) and leader.deadlocked.shape == (2,)


def test_nominal() -> None:
    w = Waypoints(np.array([[0.0, 0.0], [4.0, 0.0]]), speed=1.0)
    leader = ModifiedLeader(w, [], LeaderParams(), lam=1.0)
    np.testing.assert_allclose(leader.nominal(2.0), [2.0, 0.0])


def test_offset_decays_with_rate_k_t() -> None:
    """Eq. 35 without obstacles: x̃ʳ evolves as ẋ̃ = -k_t x̃ (Euler: factor 1 - k_t dt)."""
    params = LeaderParams(k_t=0.5, speed_cap=10.0)
    c = ConstantVelocity(np.array([1.0, 2.0]), np.array([0.05, 0.0]))
    leader = ModifiedLeader(c, [], params, lam=1.0)
    offset = np.array([0.3, -0.4])
    leader.position = leader.position + offset
    for k in range(20):
        leader.step(k * DT, k * DT, DT)
    expected = offset * (1 - params.k_t * DT) ** 20
    np.testing.assert_allclose(leader.position - c.position(20 * DT), expected, rtol=1e-9)
