"""Each vehicle's velocity from its positions and its reported velocity (ours; the
equations are in docs/algorithm.md, "Velocity estimate", V1–V5).

A reported velocity can disagree with the vehicle's track for seconds (real PX4 SIH:
p95 0.6 m/s at 2 m/s, px4-sih-formation), and the positions alone are too noisy and too
old to differentiate. The estimator trusts each signal where it is good: the reported
velocity's short-term changes and the positions' long-term drift. Per vehicle and axis,

    z_v = v + β + n_v        the reported velocity: the true one plus a slow bias       (V1)
    z_p = p + n_p            the reported position (its age a: z_p is of t − a)          (V2)

a complementary filter (a two-state observer of position and bias driven by z_v):

    p̂ ← p̂ + (z_v − β̂) Δt                                                              (V3)
    r = z_p + (z_v − β̂) a − p̂         the position's innovation, carried to now          (V4)
    p̂ ← p̂ + l₁ r Δt,   β̂ ← clip(β̂ − l₂ r Δt, β_max),   v̂ = z_v − β̂                   (V5)

Its error dynamics are ``s² + l₁ s + l₂``: ``l₁ = 2ζω``, ``l₂ = ω²`` with the bias
tracked up to ``ω`` rad/s (default 4: well above the 3 s correlation time of PX4's error,
below the position noise). A bias constant over seconds is removed entirely; with
agreeing signals (ArduCopter) v̂ = z_v up to the positions' noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmctl.control.tasks import Array


@dataclass(frozen=True)
class EstimatorGains:
    omega: float = 4.0  # rad/s: the observer's natural frequency
    zeta: float = 0.8
    max_bias: float = 1.5  # m/s: β_max of eq. V5

    @property
    def l1(self) -> float:
        return 2.0 * self.zeta * self.omega

    @property
    def l2(self) -> float:
        return self.omega**2


class VelocityEstimator:
    """Eqs. V3–V5 for ``m`` vehicles in ``d`` dimensions (state: p̂, β̂)."""

    def __init__(self, gains: EstimatorGains | None = None) -> None:
        self.gains = gains or EstimatorGains()
        self.p: np.ndarray | None = None
        self.bias: np.ndarray | None = None

    def reset(self) -> None:
        self.p = self.bias = None

    def keep(self, mask: np.ndarray) -> None:
        """Keep the rows of ``mask`` (a vehicle left the formation)."""
        if self.p is not None:
            self.p, self.bias = self.p[mask], self.bias[mask]

    def update(
        self, dt: float, position: Array, velocity: Array, age: Array | float = 0.0
    ) -> np.ndarray:
        """One tick: ``position`` (m, d) of ``age`` s ago, reported ``velocity`` (m, d);
        returns v̂ (m, d). Rows with a non-finite input pass it through and restart."""
        g = self.gains
        z_p = np.asarray(position, float)
        z_v = np.asarray(velocity, float)
        a = np.broadcast_to(np.asarray(age, float), z_p.shape[:-1])[..., None]
        a = np.where(np.isfinite(a), a, 0.0)
        if self.p is None or self.p.shape != z_p.shape:
            self.p = z_p + z_v * a
            self.bias = np.zeros_like(z_p)
        ok = (np.isfinite(z_p).all(axis=-1) & np.isfinite(z_v).all(axis=-1))[..., None]
        v_hat = z_v - self.bias
        p = self.p + v_hat * dt  # V3
        r = z_p + v_hat * a - p  # V4
        p = p + g.l1 * r * dt  # V5
        bias = np.clip(self.bias - g.l2 * r * dt, -g.max_bias, g.max_bias)
        fresh = ~np.isfinite(self.p).all(axis=-1, keepdims=True)
        restart = ~ok | fresh
        self.p = np.where(restart, np.where(ok, z_p + z_v * a, np.nan), p)
        self.bias = np.where(restart, 0.0, bias)
        return np.where(ok, z_v - self.bias, z_v)
