"""Slot tracking against a velocity loop that lags and under-delivers (ours; the
equations are in docs/algorithm.md, "Slot tracking").

An autopilot does not fly the commanded velocity: it flies it ``delay`` later, through a
lag, and (PX4) settles short of it. Modelled per flavour as first order plus dead time,

    v(s) = ρ e^{−L s} / (τ s + 1) · u(s)                                             (T1)

(:class:`VelocityLoop`: ``L`` delay, ``τ`` lag, ``ρ`` ratio), the slot error of the
paper's proportional law ``u = ẋ^r* + k (x^d − x)`` jumps at every corner and never
settles on PX4. The tracking law of ``mapf-assigned`` (Phase 2) instead commands, for
each agent ``i`` with assigned slot ``x^d_i = x^r* + Δ_i``:

    x̂_i = x_i + w_i v_i (a_i + L)                   where it will be when u acts      (T2)
    x̂^d_i = x^d_i + ẋ^r* L + ½ ẍ^r* L²              where its slot will be             (T3)
    e_i = x̂^d_i − x̂_i                                                                   (T4)
    u_ff = (ẋ^r* + ẍ^r* (L + τ)) / ρ                 the slot's velocity, led and scaled (T5)
    I_i ← clip(I_i + (n_i e_i + b_i − s_i I_i / T_t) Δt, |k_i I_i| ≤ I_max)            (T6)
          n_i: near the slot; b_i = (u_i − ũ_i) / (k_i T_t), back-calculation from the
          last command; s_i: outside the radius and not closing (the integral leaks)
    u_i = sat_p(F^rep_i, sat_sync(k_p e_i) + k_i I_i + u_ff + u_d,i, S_max)               (T7)
          u_d,i: the disturbance observer's compensation (eqs. D1–D4, control/disturbance.py)

``a_i`` is the age of the position ``x_i``; ``v_i`` its measured velocity; ``w_i`` fades
the extrapolation out far from the slot (:func:`prediction_weight`). ``sat_p``
(:func:`priority_sum`) keeps the inter-agent repulsion whole and scales the tracking
part into what is left of S_max: separation keeps priority over tracking. The gains are
derived from T1 (:func:`derive_gains`): a phase margin of 60° on the loop left after
the prediction, and the integral's corner a quarter of the crossover below it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# VelocityLoop lives in control/loop.py (the link names it without the tracking law);
# importing it from here goes on working.
from swarmctl.control.loop import VelocityLoop
from swarmctl.control.tasks import Array, norm

#: Phase margin the proportional gain is chosen for (T1 with its delay predicted away).
PHASE_MARGIN_DEG = 60.0
#: The integral's corner frequency as a share of the crossover (a PI zero well below it).
INTEGRAL_SHARE = 0.25
#: The disturbance observer's time constant T_d as a share of the loop's response time.
DISTURBANCE_SHARE = 1.0 / 3.0


@dataclass(frozen=True)
class TrackingGains:
    """The tracking law's gains (eqs. T2–T7); see :func:`derive_gains`."""

    k_p: float  # 1/s
    k_i: float  # 1/s²
    lookahead: float  # s, L of eqs. T2-T3
    lead: float  # s, L + τ of eq. T5
    ratio: float  # ρ of eq. T5
    integral_limit: float  # m/s, I_max of eq. T6
    integral_radius: float  # m, r_I of eq. T6
    #: m: beyond this distance from its slot an agent's own motion is not extrapolated
    #: (eq. T2, weight w of :func:`prediction_weight`); full within ``integral_radius``.
    prediction_radius: float = math.inf
    #: s: T_d of the disturbance observer (eqs. D1–D4, control/disturbance.py); inf: off.
    disturbance_time: float = math.inf
    #: m/s²: the loop's acceleration limit (the model response of eq. D1 keeps to it).
    max_accel: float = math.inf


def derive_gains(
    loop: VelocityLoop, spacing: float, s_max: float, tolerance: float = math.inf
) -> TrackingGains:
    """Gains from the flavour's loop and the formation.

    With the delay predicted away (T2–T4) the position loop is ``k_p ρ / (s (τ s + 1))``:
    its phase margin at the crossover ``ω_c`` is ``90° − atan(ω_c τ)``, so 60° puts
    ``ω_c = tan 30° / τ`` and ``k_p = ω_c √(1 + (ω_c τ)²) / ρ`` (capped at ``1 / (2 L)``
    if the delay is the larger part, and at 2/s against a loop without lag). The
    integral's corner sits at a quarter of the crossover: ``k_i = ω_c k_p / 4``.
    The integral may take a quarter of S_max and integrates within the formation's
    tolerance, at most a quarter of the smallest slot spacing (the repulsion, at half
    the spacing, is silent there): an agent still arriving does not wind it up.
    """
    k_p, crossover = 2.0, 2.0 * loop.ratio
    if loop.lag > 0:
        crossover = math.tan(math.radians(90.0 - PHASE_MARGIN_DEG)) / loop.lag
        k_p = min(k_p, crossover * math.hypot(1.0, crossover * loop.lag) / loop.ratio)
    if loop.delay > 0 and k_p > 1.0 / (2.0 * loop.delay):
        k_p = 1.0 / (2.0 * loop.delay)
    crossover = min(crossover, k_p * loop.ratio)
    k_i = INTEGRAL_SHARE * crossover * k_p
    return TrackingGains(
        k_p=k_p,
        k_i=k_i,
        lookahead=loop.delay,
        lead=loop.delay + loop.lag,
        ratio=loop.ratio,
        integral_limit=0.25 * s_max,
        integral_radius=min(0.25 * spacing, tolerance),
        prediction_radius=0.5 * spacing,
        disturbance_time=DISTURBANCE_SHARE * (loop.delay + loop.lag) if loop.lag > 0 else math.inf,
        max_accel=loop.max_accel,
    )


def prediction_weight(distance: Array, near: float, far: float) -> Array:
    """Weight ``w`` of the agent's own extrapolation in eq. T2, ``x̂ = x + w v (a + L)``:
    1 within ``near`` of the slot, 0 beyond ``far``, linear between.

    Forming from far away, ``mapf-assigned`` flies straight lines in step (CAPT); the
    velocity an agent still has from Phase 1 points elsewhere, and extrapolating it bends
    those lines (measured: a cube of eight then came within 1.9 m). Near its slot, where
    the prediction is what removes the loop's delay, it acts in full.
    """
    d = np.asarray(distance, dtype=float)
    if not np.isfinite(far) or far <= near:
        return np.where(d <= near, 1.0, 0.0) if np.isfinite(far) else np.ones_like(d)
    return np.clip((far - d) / (far - near), 0.0, 1.0)


def predicted_error(
    x: Array,
    velocity: Array,
    age: Array | float,
    targets: Array,
    leader_velocity: Array,
    leader_acceleration: Array,
    lookahead: float,
) -> Array:
    """Eqs. T2–T4: the slot error at the time the next command takes effect."""
    ahead = np.asarray(age, dtype=float)[..., None] + lookahead
    x_hat = x + velocity * ahead
    slot_hat = (
        targets
        + np.asarray(leader_velocity)[..., None, :] * lookahead
        + 0.5 * np.asarray(leader_acceleration)[..., None, :] * lookahead**2
    )
    return slot_hat - x_hat


def feed_forward(
    leader_velocity: Array, leader_acceleration: Array, lead: float, ratio: float
) -> Array:
    """Eq. T5: the slots' velocity ``lead`` seconds on, divided by the loop's ratio."""
    return (np.asarray(leader_velocity) + np.asarray(leader_acceleration) * lead) / ratio


def integrate(
    integral: Array,
    error: Array,
    dt: float,
    k_i: float,
    limit: float,
    radius: float,
    frozen: np.ndarray,
    closing: Array | None = None,
    k_p: float = 0.0,
    windup: Array | None = None,
    tracking_time: float = math.inf,
) -> Array:
    """Eq. T6: conditional integration with back-calculation and a clamp (anti-windup).

    The error is integrated only for agents near their slot (``|e| < radius``), not
    closing on it faster than the proportional term would at that radius (``closing``:
    their speed relative to the slot, ``|v − ẋ^r*| < k_p radius``; an agent flying
    through its slot is still arriving), and not ``frozen`` (not yet in Phase 2).
    Saturation does not switch it off: ``windup`` = u − ũ, the last command as sent
    minus as asked for (zero unless it was scaled into S_max), is fed back with the
    tracking time constant ``T_t`` (back-calculation), so the integral keeps working
    near the limit and unwinds by as much as the limit took away. An agent outside the
    radius and not closing leaks its integral with ``T_t``: a wound integral would
    otherwise hold it at the radius for good, its pull and ``k_i I`` in balance where
    ``I`` no longer changes (seen when a pilot's hovering vehicle had pushed the
    formation about). Its contribution ``k_i I`` is clipped to ``limit`` in norm.
    """
    if k_i <= 0 or dt <= 0:
        return integral
    inside = norm(error) < radius
    slow = np.ones(inside.shape, bool) if closing is None else norm(closing) < k_p * radius
    grow = (inside & slow & ~frozen)[..., None]
    out = integral + np.where(grow, error * dt, 0.0)
    if np.isfinite(tracking_time) and tracking_time > 0:
        if windup is not None:
            back = np.asarray(windup, float) / (k_i * tracking_time)
            out = out + np.where(frozen[..., None], 0.0, back * dt)
        # Outside the radius and not closing: held there by its own integral (the
        # proportional pull and k_i I balance at the radius, where I no longer
        # changes). It leaks with T_t, so the pull wins and the agent comes in.
        stuck = (~inside & slow & ~frozen)[..., None]
        out = out - np.where(stuck, integral * (dt / tracking_time), 0.0)
    size = k_i * norm(out)
    scale = np.minimum(1.0, limit / np.maximum(size, 1e-300))
    return out * scale[..., None]


def priority_sum(first: Array, second: Array, s_max: float) -> tuple[Array, np.ndarray]:
    """``first + α second`` with the largest ``α ∈ [0, 1]`` keeping the norm ``≤ s_max``
    (``first`` alone saturated if it exceeds ``s_max``); and where ``α < 1``.

    Solves ``|f + α s|² = S²`` for its positive root per agent: the safety term ``first``
    is never scaled down for the sake of ``second``.
    """
    f, s = np.asarray(first, float), np.asarray(second, float)
    ff = np.einsum("...i,...i->...", f, f)
    fs = np.einsum("...i,...i->...", f, s)
    ss = np.einsum("...i,...i->...", s, s)
    total = f + s
    over = np.einsum("...i,...i->...", total, total) > s_max**2
    room = np.maximum(s_max**2 - ff, 0.0)
    alpha = np.where(
        ss > 0, (-fs + np.sqrt(np.maximum(fs**2 + ss * room, 0.0))) / np.maximum(ss, 1e-300), 0.0
    )
    alpha = np.clip(np.where(over, alpha, 1.0), 0.0, 1.0)
    out = f + alpha[..., None] * s
    # A safety term alone above S_max: scale it (the sum above is then just f).
    norm = np.sqrt(np.einsum("...i,...i->...", out, out))
    out = out * np.minimum(1.0, s_max / np.maximum(norm, 1e-300))[..., None]
    return out, over
