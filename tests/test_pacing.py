"""Formation feedback (eqs. P1-P5): the route waits for vehicles that cannot follow it,
and runs at the asked speed for vehicles that can."""

from __future__ import annotations

import numpy as np
import pytest
from test_fly import mission

from swarmctl.control.pacing import PacingParams, RoutePace
from swarmctl.control.tracking import VelocityLoop
from swarmctl.fly.formation_control import FormationControl
from swarmctl.mission.setup import setup_from_mission

DT = 0.05


def _fly(delivered: float, pacing: bool = True, seconds: float = 90.0):
    """Four vehicles on a 40 m straight-and-corner route at 1.5 m/s; the plant moves
    each at ``delivered`` of its command (after a 0.2 s delay), velocity reported as
    flown. Returns (max error on the route, route_time dict, the rates seen)."""
    m = mission(
        formation={"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0, "spacing_y": None},
        limits={"s_max": 2.0, "leader_speed_cap": 1.5},
        tolerance=1.0,
        leader={"start": [0, 0], "waypoints": [[30, 0], [30, 10]], "speed": 1.5},
        obstacles=[],
        tracking={"enabled": True, "pacing": pacing},
    )
    loop = VelocityLoop(delay=0.2, lag=0.0, ratio=1.0, max_accel=3.0)
    setup = setup_from_mission(m, loop=loop)
    assert (setup.pacing is not None) == pacing
    fc = FormationControl(setup, 1.0, 1.0)
    x = fc.formation.slots(fc.leader.position).copy()
    v = np.zeros_like(x)
    queue = [np.zeros_like(x)] * 4
    worst, rates, last = 0.0, [], None
    for k in range(int(seconds / DT)):
        t = k * DT
        step = fc.step(t, x.copy(), velocity=v.copy(), age=np.zeros(len(x)))
        queue.append(np.asarray(step.v, float))
        v = delivered * queue.pop(0)
        x = x + v * DT
        if step.phase == "trajectory":
            worst = max(worst, float(step.errors.max()))
            rates.append(step.route_rate)
        last = step
        if step.phase == "hold":
            break
    return worst, last.route_time, np.array(rates)


def test_a_perfect_plant_flies_the_route_at_its_nominal_speed():
    worst, route, rates = _fly(1.0)
    # measured: the rate dips to 0.94 for a moment as the formation settles, 0.2 % lost
    assert route["ratio"] == pytest.approx(1.0, abs=0.01)
    assert rates.min() > 0.9 and np.median(rates) == pytest.approx(1.0)
    assert worst < 0.6


def test_a_plant_delivering_60_percent_slows_the_route_and_the_error_stays_bounded():
    worst, route, rates = _fly(0.6)
    assert rates.min() < 0.9  # the route slowed (measured: to 0.73, 21 % longer)
    assert route["ratio"] > 1.1
    assert worst < 1.0  # measured 0.50 m
    unpaced, unpaced_route, _ = _fly(0.6, pacing=False)
    assert unpaced_route["ratio"] == pytest.approx(1.0)
    assert unpaced > 2.0  # measured 5.8 m: the route left the vehicles behind


def test_the_rate_changes_within_the_acceleration_and_jerk_limits():
    p = PacingParams(k_f=2.0, deadband=0.25, max_accel=0.5, max_jerk=1.0)
    pace = RoutePace(p)
    speed = 2.0
    r, rd = [], []
    for k in range(400):
        errors = [3.0] if 40 <= k < 200 else [0.0]
        pace.update(DT, errors, speed)
        r.append(pace.rate)
        rd.append(pace.rate_dot)
    r, rd = np.array(r), np.array(rd)
    assert r.min() < 0.6 and r[-1] == pytest.approx(1.0, abs=1e-3)
    assert np.abs(rd).max() * speed <= p.max_accel + 1e-9  # speed change of the leader
    assert np.abs(np.diff(rd)).max() / DT * speed <= p.max_jerk + 1e-9
    assert r.max() <= 1.0
