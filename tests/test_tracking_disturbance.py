"""The disturbance observer's parts (control/disturbance.py, eqs. D1-D4)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.disturbance import CommandHistory, model_response, observe


def test_history_reads_the_command_in_force_at_an_earlier_instant_per_agent():
    h = CommandHistory(horizon=1.0)
    for k in range(10):
        h.push(0.1 * k, np.full((2, 2), float(k)))
    got = h.at(np.array([0.45, 0.05]), np.zeros((2, 2)))
    assert got[:, 0] == pytest.approx([4.0, 0.0])
    # Before the first command: the default.
    assert h.at(np.array([-1.0, -1.0]), np.full((2, 2), 7.0))[:, 0] == pytest.approx([7.0, 7.0])


def test_history_forgets_beyond_its_horizon():
    h = CommandHistory(horizon=0.5)
    for k in range(100):
        h.push(0.1 * k, np.zeros((1, 2)))
    assert len(h.times) <= 8


def test_model_response_is_a_first_order_lag_within_the_acceleration_limit():
    y = np.zeros((1, 2))
    u = np.array([[1.0, 0.0]])
    assert model_response(y, u, 0.05, 0.5)[0, 0] == pytest.approx(0.1)
    assert model_response(y, u, 0.05, 0.5, max_accel=1.0)[0, 0] == pytest.approx(0.05)
    assert model_response(y, u, 0.05, 0.0)[0, 0] == pytest.approx(1.0)


def test_observer_converges_on_what_the_loop_delivers_beyond_its_model_and_is_clipped():
    d = np.zeros((1, 2))
    y = np.array([[2.0, 0.0]])  # the model says the loop flies 2 m/s x ratio 0.8 = 1.6
    for _ in range(200):
        d = observe(d, np.array([[1.4, 0.1]]), y, 0.8, 0.05, 0.2, limit=1.0)
    assert d[0] == pytest.approx([-0.2, 0.1], abs=1e-6)
    big = observe(np.zeros((1, 2)), np.array([[9.0, 0.0]]), y, 0.8, 1.0, 0.2, limit=0.5)
    assert np.linalg.norm(big) == pytest.approx(0.5)
    # An unknown velocity keeps the estimate.
    kept = observe(d, np.array([[np.nan, 0.0]]), y, 0.8, 0.05, 0.2, limit=1.0)
    assert kept == pytest.approx(d)
