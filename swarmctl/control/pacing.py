"""The formation sets the pace: the route's clock slows while the vehicles cannot follow
(ours, formation feedback in the sense of Ren & Beard's coordinated formations; the
equations are in docs/algorithm.md, "Formation feedback", P1–P5).

The leader's reference is the route at route time σ, ``x^r*(σ)``; σ runs at the rate
``r ∈ [r_min, 1]`` of the clock:

    E = max_i (|e_i| − e₀)₊                the worst slot error beyond a dead band      (P1)
    r* = 1 / (1 + k_F E)                    the rate the formation can keep              (P2)
    ṙ_goal = clip((r* − r) / T_r, ±a_p / V), braking for r's bounds within j_p          (P3)
    ṙ ← ṙ + clip(ṙ_goal − ṙ, ±j_p Δt / V),   r ← clip(r + ṙ Δt, r_min, 1)                (P4)
    σ̇ = r,   ẋ^r = r ẋ^r*(σ),   ẍ^r = r² ẍ^r*(σ) + ṙ ẋ^r*(σ)                           (P5)

``V`` is the route's nominal speed at σ: a change of rate changes the leader's speed by
``ṙ V``, so P3–P4 keep that within ``a_p`` (m/s²) and its change within ``j_p`` (m/s³),
a share of the reference's own limits. At full ability (every error within ``e₀``)
``r* = 1`` and the route runs at the asked speed; the clock never runs faster than 1,
so the lost time is not caught up by flying faster than asked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarmctl.control.tasks import Array


@dataclass(frozen=True)
class PacingParams:
    k_f: float  # 1/m: formation feedback gain of P2
    deadband: float  # m: e₀ of P1
    max_accel: float  # m/s²: a_p of P3
    max_jerk: float  # m/s³: j_p of P4
    settle_time: float = 1.0  # s: T_r of P3
    min_rate: float = 0.2  # r_min of P4


def pacing_params(integral_radius: float, max_accel: float, max_jerk: float) -> PacingParams:
    """Defaults: a dead band of a quarter of the integral's radius (the tracking law's own
    "near the slot"), the rate halved by an error of half that radius beyond it, and half
    the reference's acceleration and jerk limits for the changes of pace."""
    r = integral_radius if math.isfinite(integral_radius) and integral_radius > 0 else 1.0
    return PacingParams(
        k_f=2.0 / r, deadband=0.25 * r, max_accel=0.5 * max_accel, max_jerk=0.5 * max_jerk
    )


def _braking(distance: float, step: float, dt: float) -> float:
    """The fastest ṙ that still stops within ``distance`` (of r) when it may change by
    ``step`` per tick of ``dt``: k steps down from k·step cover step·dt·k(k+1)/2."""
    if step <= 0 or dt <= 0:
        return math.inf
    k = math.floor(math.sqrt(0.25 + 2.0 * distance / (step * dt)) - 0.5)
    return max(k * step, distance / dt) if k < 1 else k * step


class RoutePace:
    """The route clock's rate (eqs. P1–P4) and the time it has lost (``delay``)."""

    def __init__(self, params: PacingParams) -> None:
        self.p = params
        self.rate = 1.0
        self.rate_dot = 0.0
        self.delay = 0.0  # s of route time lost: Σ (1 − r) Δt

    def target(self, errors: Array) -> float:
        """Eqs. P1–P2."""
        e = np.asarray(errors, float)
        e = e[np.isfinite(e)]
        worst = float(np.max(e - self.p.deadband, initial=0.0)) if len(e) else 0.0
        return 1.0 / (1.0 + self.p.k_f * max(worst, 0.0))

    def update(self, dt: float, errors: Array, speed: float) -> float:
        """Eqs. P3–P4 over ``dt``; ``speed``: the route's nominal speed V now (m/s)."""
        if dt <= 0:
            return self.rate
        p = self.p
        v = max(float(speed), 1e-3)
        goal = (self.target(errors) - self.rate) / p.settle_time
        goal = float(np.clip(goal, -p.max_accel / v, p.max_accel / v))
        step = p.max_jerk * dt / v
        # Brake in time (within the jerk limit) for the bounds of r: r_min and 1.
        goal = min(goal, _braking(max(1.0 - self.rate, 0.0), step, dt))
        goal = max(goal, -_braking(max(self.rate - p.min_rate, 0.0), step, dt))
        self.rate_dot += float(np.clip(goal - self.rate_dot, -step, step))
        rate = self.rate + self.rate_dot * dt
        if rate >= 1.0 or rate <= p.min_rate:
            rate = float(np.clip(rate, p.min_rate, 1.0))
            self.rate_dot = 0.0
        self.rate = rate
        self.delay += (1.0 - rate) * dt
        return rate
