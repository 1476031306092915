"""What the velocity loop delivers against what its model says it should (ours; the
equations are in docs/algorithm.md, "Disturbance observer", D1–D4).

Eq. T1 models each autopilot's loop with one steady ratio ρ; the firmware does not keep
to it. PX4 SIH's loop closes its last part through a slow integrator (the ratio the
vehicle delivers climbs from ~0.65 to ~0.9 over a 20 s leg) and its true motion wanders
off its estimate by a 3 s-correlated 0.2 m/s (docs/sitl.md, "True motion and reported
velocity"). The position law's integral (T6) removes such errors only below a quarter of
its crossover. A disturbance observer removes them at the velocity, where they enter:

    ŷ_i ← ŷ_i + (u_i(t − L − a_i) − ŷ_i) Δt / τ        the loop's model response (D1)
    δ_i = v_i − ρ ŷ_i                                   what it delivers beyond it (D2)
    d̂_i ← clip(d̂_i + (δ_i − d̂_i) Δt / T_d, |d̂_i| ≤ d_max)   low-passed          (D3)
    u_d,i = −w_i d̂_i / ρ                                its compensation in T7    (D4)

``u_i(t − L − a_i)``: the command sent ``L`` plus the position's age ``a_i`` ago (the
velocity ``v_i`` is as old as the position); ``v_i`` the velocity estimate (V1–V5).
``T_d`` is the observer's time constant, ``w_i`` the prediction weight of T2 (the
observer acts near the slot, not while an agent still crosses the formation).
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.tasks import Array, norm


def model_response(
    y: Array, u_delayed: Array, dt: float, lag: float, max_accel: float = np.inf
) -> Array:
    """Eq. D1: one step of the loop's first-order lag driven by the delayed command,
    its change within the loop's acceleration limit (in norm)."""
    step = np.asarray(u_delayed, float) - y
    if lag > 0:
        step = step * min(dt / lag, 1.0)
    size = norm(step)
    return y + step * np.minimum(1.0, max_accel * dt / np.maximum(size, 1e-300))[..., None]


def observe(
    d_hat: Array, velocity: Array, y: Array, ratio: float, dt: float, time: float, limit: float
) -> Array:
    """Eqs. D2–D3: the low-passed difference between the delivered and the modelled
    velocity, clipped to ``limit`` in norm. Non-finite velocities keep the estimate."""
    delta = np.asarray(velocity, float) - ratio * y
    ok = np.isfinite(delta).all(axis=-1, keepdims=True)
    d = d_hat + np.where(ok, delta - d_hat, 0.0) * min(dt / time, 1.0)
    size = norm(d)
    return d * np.minimum(1.0, limit / np.maximum(size, 1e-300))[..., None]


class CommandHistory:
    """The commands sent over the last ``horizon`` seconds, to read the one in force at
    an earlier instant (the loop's delay plus each position's age, eq. D1)."""

    def __init__(self, horizon: float) -> None:
        self.horizon = horizon
        self.times: list[float] = []
        self.commands: list[np.ndarray] = []

    def push(self, t: float, command: Array) -> None:
        self.times.append(t)
        self.commands.append(np.array(command, float))
        while len(self.times) > 2 and self.times[1] < t - self.horizon:
            del self.times[0], self.commands[0]

    def keep(self, mask: np.ndarray) -> None:
        """Keep the batch rows of ``mask`` (the simulator compacts its batch)."""
        self.commands = [c[mask] for c in self.commands]

    def at(self, when: Array, default: Array) -> np.ndarray:
        """The command in force at ``when`` (per agent: shaped like ``default[..., 0]``);
        ``default`` where none was sent yet."""
        if not self.times:
            return np.asarray(default, float)
        stack = np.stack(self.commands)  # (k, ..., n, d)
        idx = np.searchsorted(np.asarray(self.times), np.asarray(when, float), side="right") - 1
        idx = np.broadcast_to(idx, stack.shape[1:-1])
        got = np.take_along_axis(stack, np.clip(idx, 0, None)[None, ..., None], axis=0)[0]
        return np.where((idx >= 0)[..., None], got, default)
