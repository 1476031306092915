"""The velocity estimator over positions and reported velocity (eqs. V1–V5)."""

from __future__ import annotations

import numpy as np

from swarmctl.control.velocity_estimator import VelocityEstimator

DT = 0.05


def _fly(bias_of_t, n=600, age=0.1, noise=0.0, seed=0):
    """A vehicle accelerating and cruising at 2 m/s east; reports z_v = v + β(t)."""
    rng = np.random.default_rng(seed)
    est = VelocityEstimator()
    p = np.zeros((1, 2))
    out, true, rep = [], [], []
    hist = [p.copy()]
    for k in range(n):
        t = k * DT
        v = np.array([[0.0, min(2.0, 0.5 * t)]])
        p = p + v * DT
        hist.append(p.copy())
        lag = int(round(age / DT))
        z_p = hist[max(0, len(hist) - 1 - lag)] + noise * rng.standard_normal((1, 2))
        z_v = v + bias_of_t(t)
        out.append(est.update(DT, z_p, z_v, age)[0])
        true.append(v[0])
        rep.append(z_v[0])
    return np.array(out), np.array(true), np.array(rep)


def test_a_constant_bias_is_removed():
    v_hat, v, z_v = _fly(lambda t: np.array([[0.0, 0.3]]))
    late = slice(200, None)
    assert np.abs(z_v[late] - v[late]).max() > 0.29
    assert np.abs(v_hat[late] - v[late]).max() < 0.03


def test_agreeing_signals_pass_through():
    v_hat, v, _ = _fly(lambda t: np.zeros((1, 2)), noise=0.02)
    assert np.sqrt(np.mean((v_hat[100:] - v[100:]) ** 2)) < 0.05


def test_a_slowly_wandering_bias_is_mostly_removed():
    rng = np.random.default_rng(3)
    phi = np.exp(-DT / 3.0)
    state = {"b": np.zeros((1, 2))}

    def bias(t):
        state["b"] = phi * state["b"] + 0.25 * np.sqrt(1 - phi**2) * rng.standard_normal((1, 2))
        return state["b"]

    v_hat, v, z_v = _fly(bias, n=2000, noise=0.05)
    raw = np.sqrt(np.mean((z_v[200:] - v[200:]) ** 2))
    filtered = np.sqrt(np.mean((v_hat[200:] - v[200:]) ** 2))
    assert filtered < 0.7 * raw  # white position noise of 5 cm at 20 Hz leaks in


def test_non_finite_rows_restart_and_keep_drops_rows():
    est = VelocityEstimator()
    x = np.zeros((2, 2))
    v = np.ones((2, 2))
    est.update(DT, x, v)
    bad = v.copy()
    bad[1] = np.nan
    out = est.update(DT, x, bad)
    assert np.isnan(out[1]).all() and np.isfinite(out[0]).all()
    out = est.update(DT, x, v)
    assert np.isfinite(out).all()
    est.keep(np.array([True, False]))
    assert est.update(DT, x[:1], v[:1]).shape == (1, 2)
