"""A leader reference the vehicles can follow: the route smoothed within acceleration and
jerk limits (ours, not the paper's; docs/algorithm.md, "Reference smoothing").

The paper's nominal trajectory ``x^r(τ)`` (:mod:`swarmctl.control.leader`) turns its
velocity instantly at every corner and starts and stops at full speed; no vehicle can
follow that, so every slot error jumps at each corner. Here the nominal velocity is
passed through two causal moving averages (box filters) of widths ``T_a`` and ``T_j``:

    v̄ = B_{T_j} * B_{T_a} * v,     x̄(τ) = x^r(0) + ∫₀^τ v̄                     (R1)

A box of width ``T`` turns a velocity jump ``Δv`` into a ramp of slope ``Δv / T``, so

    |ā| ≤ max_τ |v(τ) − v(τ − T_a)| / T_a ≤ a_max,   T_a = Δv_max / a_max        (R2)
    |j̄| ≤ max_τ |ā(τ) − ā(τ − T_j)| / T_j ≤ j_max,   T_j = ā_max / j_max         (R3)

(the two-stage FIR trajectory filter: a trapezoidal acceleration profile at every
corner). Each smoothed position is a convex combination of nominal positions, so the
smoothed route stays inside the convex hull of the route (a fence around the route
still holds it) and cuts each corner by about ``V (T_a + T_j) / 8`` for a right angle.
The reference lags the nominal one by ``(T_a + T_j) / 2``: the time it needs to turn.
Velocity and acceleration are known in closed form, so they can be fed forward.

A route that takes over from one being flown (an operator's move-leader) is given a
past: before τ = 0 its nominal came in along a line at the entry velocity ``v_0``,

    v(τ) = v_0,   x^r(τ) = x^r(0) + v_0 τ          (τ < 0)                     (R4)

so its reference starts in motion and turns onto the new route as at a corner.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from swarmctl.control.tasks import Array

#: Grid step of the precomputed reference (s): fine against the 20 Hz control tick.
GRID = 0.01


@dataclass(frozen=True)
class ReferenceLimits:
    """The acceleration (m/s²) and jerk (m/s³) the smoothed reference keeps to."""

    max_accel: float
    max_jerk: float


def reference_limits(max_accel: float, response_time: float) -> ReferenceLimits:
    """Default limits from a vehicle: 0.4 of its acceleration limit (the rest is left to
    the tracking feedback), changed no faster than its velocity loop responds (its
    delay plus lag); 1 m/s² and 1 m/s³ for a vehicle with no known limits."""
    a = 0.4 * max_accel if np.isfinite(max_accel) else 1.0
    return ReferenceLimits(a, a / response_time if response_time > 0 else a)


def smooth(trajectory, limits: ReferenceLimits | None, entry_velocity: Array | None = None):
    """The trajectory to fly: smoothed to ``limits`` (eq. R1), or as it is without.

    ``entry_velocity``: the nominal velocity before ``τ = 0`` (default: at rest), for a
    route that takes over from one being flown (eq. R4)."""
    if limits is None or isinstance(trajectory, SmoothedTrajectory):
        return trajectory
    entry = None if entry_velocity is None else tuple(float(x) for x in entry_velocity)
    return SmoothedTrajectory(trajectory, limits.max_accel, limits.max_jerk, entry)


def interp_columns(t: Array, knots: np.ndarray, columns: tuple[np.ndarray, ...]) -> Array:
    """``np.interp`` of each column of a table at ``t``, on a last axis ``(..., d)``.

    The columns are passed stored contiguous (``np.interp`` copies a strided column view
    at every call) and written into one output (no list of temporaries to stack): a
    trajectory is looked up several times a step."""
    t = np.asarray(t, dtype=float)
    out = np.empty(t.shape + (len(columns),))
    for k, column in enumerate(columns):
        out[..., k] = np.interp(t, knots, column)
    return out


def contiguous_columns(table: np.ndarray) -> tuple[np.ndarray, ...]:
    """A table's columns, each contiguous, for :func:`interp_columns`."""
    return tuple(np.ascontiguousarray(table[:, k]) for k in range(table.shape[1]))


def box_mean(a: np.ndarray, n: int, before: np.ndarray | float) -> np.ndarray:
    """Causal moving average of ``a`` (along axis 0) over ``n`` samples, the samples
    before the first being ``before`` (the route waits at its start: its position
    there, velocity zero)."""
    if n <= 1:
        return a.copy()
    pad = np.broadcast_to(np.asarray(before, dtype=float), (n - 1,) + a.shape[1:])
    padded = np.concatenate([pad, a])
    c = np.cumsum(padded, axis=0)
    c = np.concatenate([np.zeros_like(a[:1]), c])
    return (c[n:] - c[:-n]) / n


def window_for(change: float, limit: float) -> float:
    """The box width that turns a step of ``change`` into a ramp of slope ``limit``
    (eqs. R2, R3)."""
    return change / limit if limit > 0 else 0.0


@dataclass(frozen=True)
class SmoothedTrajectory:
    """``x̄(τ)`` of eq. R1 for a nominal trajectory (``Waypoints`` or ``ConstantVelocity``).

    ``max_accel`` and ``max_jerk`` are the limits the smoothed reference keeps to; the
    windows are chosen from the nominal velocity's largest change over a window, so
    corners close together (legs shorter than a turn) still keep the limits.
    """

    nominal: object  # swarmctl.control.leader.Trajectory (no import: leader imports us)
    max_accel: float
    max_jerk: float
    #: The nominal velocity before τ = 0 (None: at rest), eq. R4.
    entry_velocity: tuple[float, ...] | None = None
    t_accel: float = field(init=False)
    t_jerk: float = field(init=False)
    _t: np.ndarray = field(init=False, repr=False)
    _p: np.ndarray = field(init=False, repr=False)
    _v: np.ndarray = field(init=False, repr=False)
    _a: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        nominal = self.nominal
        d = np.asarray(nominal.position(0.0)).shape[-1]
        span = nominal.duration if np.isfinite(nominal.duration) else 0.0
        # Windows: first from the largest single jump, then widened until the sampled
        # reference keeps the limits (corners closer than a window add up).
        t_a = window_for(self._largest_change(span), self.max_accel)
        t_j = 0.0
        for _ in range(8):
            t, p, v, a = self._filtered(span, t_a, t_j)
            a_peak = float(np.linalg.norm(a, axis=-1).max()) if len(a) else 0.0
            if a_peak > self.max_accel * (1 + 1e-3):
                t_a *= a_peak / self.max_accel
                continue
            want = window_for(a_peak, self.max_jerk)
            j_peak = self._jerk(a)
            if t_j < want or j_peak > self.max_jerk * (1 + 1e-3):
                t_j = max(want, t_j * j_peak / self.max_jerk if t_j > 0 else want)
                continue
            break
        t, p, v, a = self._filtered(span, t_a, t_j)
        object.__setattr__(self, "t_accel", t_a)
        object.__setattr__(self, "t_jerk", t_j)
        for name, value in (("_t", t), ("_p", p.reshape(-1, d)), ("_v", v), ("_a", a)):
            object.__setattr__(self, name, value)

    def _entry(self, d: int) -> np.ndarray:
        return np.zeros(d) if self.entry_velocity is None else np.array(self.entry_velocity)

    def _largest_change(self, span: float) -> float:
        tau = np.arange(-GRID, span + 2 * GRID, GRID)
        entry = self._entry(np.asarray(self.nominal.position(0.0)).shape[-1])
        v = np.where((tau < 0)[:, None], entry, self.nominal.velocity_at(tau))
        return float(np.linalg.norm(np.diff(v, axis=0), axis=-1).max()) if len(v) > 1 else 0.0

    def _filtered(self, span: float, t_a: float, t_j: float):
        n_a, n_j = max(1, round(t_a / GRID)), max(1, round(t_j / GRID))
        t = GRID * np.arange(int(np.ceil(span / GRID)) + n_a + n_j + 2)
        # The nominal one sample late, so that the reference is at rest at τ = 0 (and
        # its acceleration starts from zero there, not from its first ramp step).
        late = t - GRID
        p0 = np.asarray(self.nominal.position(0.0), float)
        entry = self._entry(p0.shape[-1])
        # Before τ = 0 the nominal came in along a line at the entry velocity (eq. R4):
        # the boxes are given that much of it, and its samples dropped after.
        back = n_a + n_j
        late = np.concatenate([GRID * np.arange(-back, 0) - GRID, late])
        v = np.where((late < 0)[:, None], entry, self.nominal.velocity_at(late))
        p = np.where(
            (late < 0)[:, None],
            p0 + np.minimum(late, 0.0)[:, None] * entry,
            self.nominal.position(np.maximum(late, 0.0)),
        )
        # One box each for position and velocity keeps them consistent; the acceleration
        # is the exact difference of the first box, averaged by the second.
        vb = box_mean(box_mean(v, n_a, entry), n_j, entry)
        pb = box_mean(box_mean(p, n_a, p[0]), n_j, p[0])
        shifted = np.concatenate([np.broadcast_to(entry, v[:n_a].shape), v[:-n_a]])[: len(v)]
        ab = box_mean((v - shifted) / (n_a * GRID), n_j, 0.0)
        return t, pb[back:], vb[back:], ab[back:]

    @staticmethod
    def _jerk(a: np.ndarray) -> float:
        if len(a) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(a, axis=0), axis=-1).max() / GRID)

    # --- the trajectory interface ----------------------------------------------------
    @property
    def lag(self) -> float:
        """How far the reference runs behind the nominal one on a straight leg (s)."""
        n_a, n_j = max(1, round(self.t_accel / GRID)), max(1, round(self.t_jerk / GRID))
        return (0.5 * (n_a - 1 + n_j - 1) + 1) * GRID

    @property
    def duration(self) -> float:
        base = self.nominal.duration
        return base + self.t_accel + self.t_jerk if np.isfinite(base) else float("inf")

    @cached_property
    def _columns(self) -> dict[str, tuple[np.ndarray, ...]]:
        """The position, velocity and acceleration tables as contiguous columns."""
        return {name: contiguous_columns(getattr(self, name)) for name in ("_p", "_v", "_a")}

    def _interp(self, table: str, tau: Array | float) -> Array:
        """The table ``table`` (``"_p"``, ``"_v"``, ``"_a"``) at ``tau``, held at its ends."""
        tau = np.asarray(tau, dtype=float)
        t = np.clip(tau, 0.0, self._t[-1])
        return interp_columns(t, self._t, self._columns[table])

    def position(self, tau: Array | float) -> Array:
        tau = np.asarray(tau, dtype=float)
        p = self._interp("_p", tau)
        beyond = tau > self._t[-1]
        if np.any(beyond):  # past the table: the nominal trajectory, one lag late
            late = self.nominal.position(np.maximum(tau - self.lag, 0.0))
            p = np.where(beyond[..., None], late, p)
        return p

    def velocity_at(self, tau: Array | float) -> Array:
        tau = np.asarray(tau, dtype=float)
        v = self._interp("_v", tau)
        v = np.where((tau < 0)[..., None], self._v[0], v)
        beyond = tau > self._t[-1]
        if np.any(beyond):
            late = self.nominal.velocity_at(np.maximum(tau - self.lag, 0.0))
            v = np.where(beyond[..., None], late, v)
        return v

    def acceleration_at(self, tau: Array | float) -> Array:
        tau = np.asarray(tau, dtype=float)
        a = self._interp("_a", tau)
        outside = (tau < 0) | (tau > self._t[-1])
        return np.where(outside[..., None], 0.0, a)
