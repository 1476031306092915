"""The virtual leader and its modified trajectory (eqs. 32–35).

The desired formation centre ``x^r(t)`` follows a trajectory; obstacles push only on
the *modified* leader ``x^r*``, which is pulled back to ``x^r`` by ``k_t`` (eq. 35):

    ẋ^r* = ẋ^r + F^c(x^r*) - k_t (x^r* - x^r)

F^c is evaluated at ``x^r*``, not at ``x^r`` as eq. 32 says (paper notes, item 8:
docs/paper-notes.md#item-8), and the leader's speed is capped below S_max so the agents can
keep up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarmctl.control.command import saturate
from swarmctl.control.obstacles import Obstacle, obstacle_force
from swarmctl.control.reference import SmoothedTrajectory, contiguous_columns, interp_columns
from swarmctl.control.tasks import Array, norm


@dataclass(frozen=True)
class ConstantVelocity:
    """``x^r(t) = start + velocity · t`` (a velocity of zero holds the centre still)."""

    start: Array
    velocity: Array

    def position(self, t: Array | float) -> Array:
        t = np.asarray(t, dtype=float)[..., None]
        return np.asarray(self.start, float) + np.asarray(self.velocity, float) * t

    def velocity_at(self, t: Array | float) -> Array:
        t = np.asarray(t, dtype=float)[..., None]
        return np.broadcast_to(
            np.asarray(self.velocity, float), t.shape[:-1] + (len(self.start),)
        ).copy()

    def acceleration_at(self, t: Array | float) -> Array:
        """Zero: the velocity never changes (its start is a jump; smooth it for that)."""
        return np.zeros_like(self.velocity_at(t))

    @property
    def duration(self) -> float:
        """A constant velocity never ends; a zero one is over at once."""
        return 0.0 if not np.any(self.velocity) else float("inf")


@dataclass(frozen=True)
class Waypoints:
    """Straight legs between waypoints flown at a constant speed; holds at the last one."""

    points: Array
    speed: float

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        legs = np.diff(pts, axis=0)
        lengths = np.linalg.norm(legs, axis=1, keepdims=True)
        object.__setattr__(self, "points", pts)
        object.__setattr__(
            self, "_arrival", np.concatenate([[0.0], np.cumsum(lengths[:, 0])]) / self.speed
        )
        # Each leg's velocity (unit vector times speed), once: ``velocity_at`` is called
        # every tick and the legs never change.
        unit = np.divide(legs, lengths, out=np.zeros_like(legs), where=lengths > 0)
        object.__setattr__(self, "_leg_velocity", unit * self.speed)
        object.__setattr__(self, "_columns", contiguous_columns(pts))

    @property
    def duration(self) -> float:
        return float(self._arrival[-1])

    def position(self, t: Array | float) -> Array:
        return interp_columns(t, self._arrival, self._columns)

    def velocity_at(self, t: Array | float) -> Array:
        t = np.asarray(t, dtype=float)
        d = self.points.shape[1]
        if len(self.points) == 1:
            return np.zeros(t.shape + (d,))
        legs = self._leg_velocity
        k = np.clip(np.searchsorted(self._arrival, t, side="right") - 1, 0, len(legs) - 1)
        moving = (t >= 0) & (t < self.duration)
        return np.where(moving[..., None], legs[k], 0.0)

    def acceleration_at(self, t: Array | float) -> Array:
        """Zero between corners; the corners themselves are jumps of the velocity (a
        :class:`~swarmctl.control.reference.SmoothedTrajectory` spreads them out)."""
        return np.zeros(np.asarray(t, dtype=float).shape + (self.points.shape[1],))


Trajectory = ConstantVelocity | Waypoints | SmoothedTrajectory


@dataclass(frozen=True)
class LeaderParams:
    """Gains of the modified leader: ``k_c``, ``ρ0``, ``s0`` (eqs. 32–34), ``k_t`` (eq. 35)."""

    k_c: float = 1.0
    rho0: float = 2.0
    s0: float = 0.5
    k_t: float = 0.5
    speed_cap: float = 0.09
    #: The leader counts as deadlocked once it has been this slow (a fraction of its
    #: speed cap) for ``deadlock_time`` while more than λ from the nominal centre.
    deadlock_ratio: float = 0.05
    deadlock_time: float = 10.0


@dataclass
class ModifiedLeader:
    """State of ``x^r*`` for one swarm or a batch (``start_shape`` leading axes).

    Each swarm has its own trajectory clock ``tau`` (the trajectory may start when its
    formation is formed); obstacles move on the common clock ``t``.
    """

    trajectory: Trajectory
    obstacles: list[Obstacle]
    params: LeaderParams
    lam: float
    batch_shape: tuple[int, ...] = ()
    position: Array = field(init=False)
    velocity: Array = field(init=False)
    #: The nominal trajectory's acceleration where the leader is now (for feed-forward;
    #: the obstacle and pull-back terms of eq. 35 are not fed forward).
    acceleration: Array = field(init=False)
    deadlocked: np.ndarray = field(init=False)
    _slow_for: Array = field(init=False)
    #: (trajectory, tau, x^r) of the last scalar ``nominal`` call: a tick asks for the
    #: same point up to three times (the step's error and pull-back, the logged nominal).
    _nominal_memo: tuple | None = field(init=False, default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.position = self.trajectory.position(np.zeros(self.batch_shape))
        self.velocity = np.zeros_like(self.position)
        self.acceleration = np.zeros_like(self.position)
        self.deadlocked = np.zeros(self.batch_shape, dtype=bool)
        self._slow_for = np.zeros(self.batch_shape)

    def nominal(self, tau: Array | float) -> Array:
        """``x^r`` at trajectory time ``tau``."""
        if np.ndim(tau) != 0:
            return self.trajectory.position(tau)
        key = float(tau)
        memo = self._nominal_memo
        if memo is None or memo[0] is not self.trajectory or memo[1] != key:
            memo = self._nominal_memo = (self.trajectory, key, self.trajectory.position(tau))
        return memo[2].copy()

    def step(
        self,
        tau: Array | float,
        t: float,
        dt: float,
        released: np.ndarray | bool = True,
        rate: float = 1.0,
        rate_dot: float = 0.0,
    ) -> Array:
        """Advance ``x^r*`` by ``dt`` (eq. 35) and return the ``ẋ^r*`` it moved with.

        Where ``released`` is false the nominal centre waits at the trajectory's start.
        ``rate``, ``rate_dot``: the route clock's rate and its change (formation feedback,
        swarmctl.control.pacing eq. P5); ``tau`` is then the route time σ.
        """
        p = self.params
        tau = np.where(released, np.maximum(tau, 0.0), 0.0)
        route_v = self.trajectory.velocity_at(tau) * np.asarray(released)[..., None]
        nominal_v = route_v * rate
        f_c = obstacle_force(self.position, self.obstacles, t, p.k_c, p.rho0, p.s0, self.lam)
        nominal = self.nominal(tau)
        v = saturate(nominal_v + f_c - p.k_t * (self.position - nominal), p.speed_cap)
        # Deadlock: the leader has (nearly) stopped while far from where it should be.
        lagging = norm(self.position - nominal) > self.lam
        slow = norm(v) < p.deadlock_ratio * p.speed_cap
        self._slow_for = np.where(slow & lagging, self._slow_for + dt, 0.0)
        self.deadlocked = self.deadlocked | (self._slow_for >= p.deadlock_time)
        self.velocity = v
        route_a = self.trajectory.acceleration_at(tau) * np.asarray(released)[..., None]
        self.acceleration = route_a * rate**2 + route_v * rate_dot
        self.position = self.position + v * dt
        return v

    def keep(self, mask: np.ndarray) -> None:
        """Drop finished swarms from the batch."""
        self.position, self.velocity = self.position[mask], self.velocity[mask]
        self.acceleration = self.acceleration[mask]
        self.deadlocked, self._slow_for = self.deadlocked[mask], self._slow_for[mask]
