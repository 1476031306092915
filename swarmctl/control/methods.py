"""The three formation methods behind one interface.

* ``mapf``: the paper's Modified Artificial Potential Field, faithful to it as read in
  the paper notes, docs/paper-notes.md (two phases, nearest-slot local wells in Phase 2).
* ``fpf``: the baseline it improves on, modelled as Phase-2 forces plus a global
  attraction to the nearest slot, with no Phase 1 (paper notes, item 9:
  docs/paper-notes.md#item-9).
* ``mapf-assigned``: ours. The paper's Phase 1, then in Phase 2 each agent is drawn
  to the slot an optimal assignment gives it, with gains derived from the formation's
  geometry. Works for interior slots, many agents and 3D, where ``mapf`` does not.

A controller holds the swarm's phase (and, for ``mapf-assigned``, the assignment);
each call of :meth:`FormationController.velocity` is one control tick. All of them
accept positions shaped ``(..., n, d)`` so a Monte Carlo batch runs in one call.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.control.assignment import assignment_cost, optimal_assignment, squared_costs
from swarmctl.control.command import velocity_command
from swarmctl.control.disturbance import CommandHistory, model_response, observe
from swarmctl.control.forces import (
    force_agent_repulsion,
    force_assigned_slot,
    force_centre_repulsion,
    force_global_attraction,
    force_nearest_slot,
    force_phase1,
    force_phase2,
)
from swarmctl.control.formations import Formation
from swarmctl.control.neighbours import IndexPairs, NeighbourCache, agent_pairs, agent_slot_pairs
from swarmctl.control.switch import SwitchRule
from swarmctl.control.tasks import Array, norm
from swarmctl.control.tracking import (
    TrackingGains,
    feed_forward,
    integrate,
    predicted_error,
    prediction_weight,
    priority_sum,
)

#: Above this many agents an unbatched controller sums pairwise forces over a
#: neighbour list instead of all pairs.
DENSE_MAX = 64
#: exp(-r²/2) < 1e-6 beyond this distance: the local wells of eq. 12 are negligible.
LOCAL_WELL_RANGE = 5.3
#: Relative margin (far above rounding) of the bound that lets a renewal of the
#: assignment be skipped when no assignment can be better (MapfAssigned._none_better).
RENEW_MARGIN = 1e-9


@dataclass(frozen=True)
class Gains:
    """Potential-field gains (paper section 4 defaults) and the weight matrix K (eq. 6)."""

    k_a1: float = 0.99
    k_r1: float = 2.97
    k_a2: float = 0.99
    k_r2: float = 2.30
    #: FPF (model) global attraction to the nearest slot.
    k_g: float = 0.99
    K: Array | None = None


@dataclass(frozen=True)
class ControlConfig:
    """Everything a controller needs besides the formation."""

    gains: Gains = field(default_factory=Gains)
    s_max: float = 0.1
    sigma0: float = 0.01
    sigma_relative: bool = False
    #: ε of the switch rule's centroid condition (the paper's tolerance).
    switch_eps: float = 0.059
    #: λ for the switch and the obstacle term; None means the formation's covering radius.
    lam: float | None = None
    #: Radius of the neighbour list for large swarms; None derives one from the formation.
    neighbour_radius: float | None = None
    # mapf-assigned only:
    ring_ratio: float = 0.5
    repulsion_range_ratio: float = 0.5
    #: Also wait for the Phase-1 forces to fall below this fraction of S_max before the
    #: switch; None switches as soon as the swarm is gathered (faster, measured).
    settle_ratio: float | None = None
    renew_period: float | None = None
    renew_gain: float = 0.02
    #: The slot-tracking law of ``mapf-assigned`` (swarmctl.control.tracking); None: the
    #: proportional attraction of the paper-setup studies.
    tracking: TrackingGains | None = None


#: λ of a formation whose slots all sit at its centre (a lone vehicle's, or what a swarm
#: that lost all but one flies): the covering radius is 0 there, which leaves Phase 1 no
#: ring to gather on, the switch no radius to gather within, and the truncated repulsion
#: no range (a division by zero). One metre: the vehicle is gathered within 1 m of the
#: leader, as a 2 m formation's would be.
SINGLE_SLOT_LAMBDA = 1.0


def formation_lambda(formation: Formation) -> float:
    """λ, the paper's covering radius (paper notes, item 5), or :data:`SINGLE_SLOT_LAMBDA`
    when that is 0."""
    lam = formation.covering_radius
    return lam if lam > 0 else SINGLE_SLOT_LAMBDA


class FormationController(ABC):
    """One control method; ``phase`` is 1 or 2 per swarm in the batch."""

    name: ClassVar[str]

    def __init__(self, formation: Formation, config: ControlConfig) -> None:
        self.formation = formation
        self.config = config
        self.lam = config.lam if config.lam is not None else formation_lambda(formation)
        #: The k-d trees and slot grids of this controller's recent ticks (its own: no
        #: other controller, thread or test shares them).
        self.neighbours = NeighbourCache()
        self.reset()

    def reset(self, batch_shape: tuple[int, ...] = ()) -> None:
        """Start every swarm of the batch in Phase 1."""
        self.phase = np.ones(batch_shape, dtype=np.int8)

    @abstractmethod
    def velocity(
        self,
        x: Array,
        leader: Array,
        leader_velocity: Array,
        t: float,
        leader_acceleration: Array | None = None,
        measured: Array | None = None,
        age: Array | None = None,
        dt: float | None = None,
    ) -> Array:
        """The saturated velocity command ``v_i`` for every agent (one control tick).

        ``leader_acceleration``, ``measured`` (the agents' velocities, NaN where unknown),
        ``age`` (of the positions, s) and ``dt`` (the time this tick integrates; a pause
        is not integrated) feed the tracking law where it is configured; the paper's
        methods ignore them."""

    def keep(self, mask: np.ndarray) -> None:
        """Drop finished swarms from the batch state (the simulator compacts its batch)."""
        self.phase = self.phase[mask]

    def _pairs(self, x: Array, radius: float) -> IndexPairs | None:
        if x.ndim == 2 and x.shape[0] > DENSE_MAX:
            return agent_pairs(x, radius, self.neighbours)
        return None


class Mapf(FormationController):
    """The paper's method (eqs. 9–18, 25–28, 36) as read in the paper notes
    (docs/paper-notes.md)."""

    name = "mapf"

    def __init__(self, formation: Formation, config: ControlConfig) -> None:
        super().__init__(formation, config)
        self.rule = SwitchRule(config.sigma0, config.switch_eps, self.lam, config.sigma_relative)
        self.neighbour_radius = config.neighbour_radius or 3.0 * min(
            formation.min_spacing, 2 * self.lam
        )

    def _phase1(self, x: Array, leader: Array, pairs: IndexPairs | None) -> Array:
        g = self.config.gains
        return force_phase1(x, leader, g.k_a1, g.k_r1, g.k_r2, g.K, pairs)

    def _phase2(self, x: Array, leader: Array, pairs: IndexPairs | None) -> Array:
        g = self.config.gains
        slots = self.formation.slots(leader)
        slot_pairs = None
        if pairs is not None:
            slot_pairs = agent_slot_pairs(x, slots, LOCAL_WELL_RANGE, self.neighbours)
        return force_phase2(x, slots, g.k_a2, g.k_r2, g.K, pairs, slot_pairs)

    def _by_phase(self, x: Array, leader: Array, pairs: IndexPairs | None) -> Array:
        in2 = self.phase == 2
        if in2.all():
            return self._phase2(x, leader, pairs)
        if not in2.any():
            return self._phase1(x, leader, pairs)
        return np.where(
            in2[..., None, None], self._phase2(x, leader, pairs), self._phase1(x, leader, pairs)
        )

    def velocity(self, x, leader, leader_velocity, t, *_unused) -> Array:
        pairs = self._pairs(x, self.neighbour_radius)
        v = velocity_command(self._by_phase(x, leader, pairs), leader_velocity, self.config.s_max)
        # As in the pseudo-code, the switch is tested after the command: it acts next tick.
        # Once every swarm is in Phase 2 (latched) the test is skipped.
        if (self.phase == 1).any():
            ready = self.rule.ready(x, leader, self.neighbours)
            self.phase = np.where((self.phase == 1) & ready, 2, self.phase).astype(np.int8)
        return v


class Fpf(Mapf):
    """FPF (model): Phase-2 forces plus a global pull to the nearest slot, no Phase 1."""

    name = "fpf"

    def reset(self, batch_shape: tuple[int, ...] = ()) -> None:
        self.phase = np.full(batch_shape, 2, dtype=np.int8)

    def velocity(self, x, leader, leader_velocity, t, *_unused) -> Array:
        pairs = self._pairs(x, self.neighbour_radius)
        slots = self.formation.slots(leader)
        force = self._phase2(x, leader, pairs) + force_nearest_slot(
            x, slots, self.config.gains.k_g, self.neighbours
        )
        return velocity_command(force, leader_velocity, self.config.s_max)


def synchronised_saturation(v: Array, s_max: float) -> Array:
    """Scale all of a swarm's vectors by one factor so the longest has norm ``≤ s_max``.

    Per-agent saturation lets agents with short trips arrive first and park on other
    agents' paths; a common factor keeps everyone on the straight line to its slot
    and arriving together, which is what makes the optimal assignment collision-free.
    """
    norm = np.sqrt(np.einsum("...i,...i->...", v, v)).max(axis=-1)
    scale = np.minimum(1.0, s_max / np.maximum(norm, 1e-300))
    return v * scale[..., None, None]


class MapfAssigned(FormationController):
    """Ours: Phase 1 of the paper, then attraction to an optimally assigned slot.

    Gains come from the formation's geometry: the Phase-1 ring radius is
    ``ring_ratio · λ`` (so ``k_r1 = k_a1 (ring_ratio λ)⁴``, paper notes, item 4:
    docs/paper-notes.md#item-4; no hand scaling), and the inter-agent repulsion is the
    truncated eq. 8 with a range of ``repulsion_range_ratio`` times the smallest slot
    spacing and a gain at which it matches S_max at half that range. The repulsion is
    therefore exactly zero in the formed formation (no equilibrium offset) and is a
    safety net, not a shaping force.
    """

    name = "mapf-assigned"

    def __init__(self, formation: Formation, config: ControlConfig) -> None:
        super().__init__(formation, config)
        g = config.gains
        self.ring_radius = config.ring_ratio * self.lam
        self.k_r1 = g.k_a1 * self.ring_radius**4
        spacing = formation.min_spacing if formation.n > 1 else 2 * self.lam
        self.repulsion_range = config.repulsion_range_ratio * spacing
        # At r = range/2 the truncated force is k (8 - 1/2) / range³; make it S_max.
        self.k_rep = config.s_max * self.repulsion_range**3 / 7.5 if formation.n > 1 else 0.0
        self.q_cut = self.repulsion_range**2
        self.renew_period = config.renew_period or 0.1 * self.lam / config.s_max

    def reset(self, batch_shape: tuple[int, ...] = ()) -> None:
        super().reset(batch_shape)
        n, d = self.formation.n, self.formation.dim
        self.assigned = np.zeros(batch_shape + (n,), dtype=np.intp)
        self.next_renewal = np.zeros(batch_shape)
        # Tracking law state (eqs. T6, T2): the slot-error integral, the last command.
        self.integral = np.zeros(batch_shape + (n, d))
        self.last_command = np.zeros(batch_shape + (n, d))
        self.saturated = np.zeros(batch_shape + (n,), dtype=bool)
        self.windup = np.zeros(batch_shape + (n, d))
        # Disturbance observer (eqs. D1-D4): the loop model's response, the estimate.
        self.model = np.zeros(batch_shape + (n, d))
        self.disturbance = np.zeros(batch_shape + (n, d))
        g = self.config.tracking
        self.history = CommandHistory(2.0 + (0.0 if g is None else g.lookahead))
        self.t_prev: float | None = None

    def keep(self, mask: np.ndarray) -> None:
        super().keep(mask)
        self.assigned = self.assigned[mask]
        self.next_renewal = self.next_renewal[mask]
        self.integral = self.integral[mask]
        self.last_command = self.last_command[mask]
        self.saturated = self.saturated[mask]
        self.windup = self.windup[mask]
        self.model = self.model[mask]
        self.disturbance = self.disturbance[mask]
        self.history.keep(mask)

    def _repulsion(self, x: Array) -> Array:
        pairs = self._pairs(x, self.repulsion_range)
        return force_agent_repulsion(x, self.k_rep, self.config.gains.K, pairs, self.q_cut)

    def _phase1(self, x: Array, leader: Array, repulsion: Array) -> Array:
        g = self.config.gains
        return (
            force_global_attraction(x, leader, g.k_a1, g.K)
            + force_centre_repulsion(x, leader, self.k_r1, g.K)
            + repulsion
        )

    def _renew(self, x: Array, slots: Array, t: float, switching: np.ndarray) -> None:
        """Assign at the switch; later adopt a better assignment when it would help."""
        due = switching | ((self.phase == 2) & (t >= self.next_renewal))
        if not due.any():
            return
        if not switching.any() and self._none_better(x, slots):
            # No assignment can be better by renew_gain: the one kept is what the
            # Hungarian method's answer would have left (it is not computed).
            self.next_renewal[due] = t + self.renew_period
            return
        slots = np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:])[due]
        costs = squared_costs(x[due], slots)
        best = optimal_assignment(x[due], slots, costs)
        better = assignment_cost(costs, best) < (1 - self.config.renew_gain) * assignment_cost(
            costs, self.assigned[due]
        )
        take = better | switching[due]
        chosen = np.where(take[..., None], best, self.assigned[due])
        self.assigned[due] = chosen
        self.next_renewal[due] = t + self.renew_period

    def _none_better(self, x: Array, slots: Array) -> bool:
        """Whether no assignment of one large swarm can beat the current one by
        ``renew_gain`` (then a renewal keeps it, whatever the optimum is).

        Every assignment costs at least the sum over agents of the squared distance to
        the nearest slot (a k-d tree's); with margins far above rounding
        (:data:`RENEW_MARGIN`), when that bound is not below ``(1 - renew_gain)`` times
        the current cost, the renewal's test (optimal cost below it) is false. In doubt
        (small or batched swarms, non-finite positions), False: the renewal is computed.
        """
        if x.ndim != 2 or x.shape[0] <= DENSE_MAX or slots.shape[0] < 2:
            return False
        if not (np.isfinite(x).all() and np.isfinite(slots).all()):
            return False
        nearest, _ = cKDTree(slots, balanced_tree=False, compact_nodes=False).query(x, k=1)
        e = x - slots[self.assigned]
        current = float(np.einsum("ij,ij->", e, e))
        scale = 1.0 + max(float(np.abs(x).max()), float(np.abs(slots).max()))
        slack = x.shape[0] * (RENEW_MARGIN * scale) ** 2
        bound = float(np.dot(nearest, nearest)) * (1.0 - RENEW_MARGIN) - slack
        return bound >= (1.0 - self.config.renew_gain) * current * (1.0 + RENEW_MARGIN)

    def velocity(
        self,
        x: Array,
        leader: Array,
        leader_velocity: Array,
        t: float,
        leader_acceleration: Array | None = None,
        measured: Array | None = None,
        age: Array | None = None,
        dt: float | None = None,
    ) -> Array:
        cfg = self.config
        if dt is None:  # the time since the last call, unless the caller knows better
            dt = 0.0 if self.t_prev is None else max(t - self.t_prev, 0.0)
        self.t_prev = t
        slots = self.formation.slots(leader)
        vel = None if cfg.tracking is None else self._velocity_estimate(measured)
        if vel is not None:  # separation judged where the agents will be (eq. T8)
            repulsion = self._repulsion(self._ahead(x, vel, age))
        else:
            repulsion = self._repulsion(x)
        in_phase1 = self.phase == 1
        f1 = None
        if in_phase1.any():  # Phase-1 forces and the switch test only while some swarm needs them
            f1 = self._phase1(x, leader, repulsion)
            switching = in_phase1 & self._ready(x, leader, f1)
        else:
            switching = np.zeros_like(in_phase1)
        self._renew(x, slots, t, switching)
        self.phase = np.where(switching, 2, self.phase).astype(np.int8)

        targets = np.take_along_axis(
            np.broadcast_to(slots, x.shape[:-2] + slots.shape[-2:]),
            self.assigned[..., None],
            axis=-2,
        )
        if cfg.tracking is not None:
            v2 = self._track(x, targets, leader_velocity, leader_acceleration, vel, age, dt, t)
            v2 = self._tracked(v2, repulsion)
            if f1 is not None:
                v1 = velocity_command(f1, leader_velocity, cfg.s_max)
                v2 = np.where((self.phase == 2)[..., None, None], v2, v1)
            self.history.push(t, v2)
            return v2
        attraction = synchronised_saturation(
            force_assigned_slot(x, targets, cfg.gains.k_a2), cfg.s_max
        )
        f2 = attraction + repulsion
        force = f2 if f1 is None else np.where((self.phase == 2)[..., None, None], f2, f1)
        return velocity_command(force, leader_velocity, cfg.s_max)

    def _velocity_estimate(self, measured: Array | None) -> Array:
        """The agents' velocities: measured, or the last command as far as the loop
        delivers it (eq. T1) where unknown."""
        est = self.last_command * self.config.tracking.ratio
        return est if measured is None else np.where(np.isfinite(measured), measured, est)

    def _ahead(self, x: Array, vel: Array, age: Array | None) -> Array:
        """Eq. T8: the positions the loop's response time ``L + τ`` (plus the positions'
        age) from now, where the inter-agent repulsion is evaluated, so that it acts
        before two lagging vehicles meet rather than when they already have."""
        g = self.config.tracking
        ahead = np.asarray(0.0 if age is None else age, dtype=float)[..., None] + g.lead
        return x + vel * ahead

    def _track(
        self,
        x: Array,
        targets: Array,
        leader_velocity: Array,
        leader_acceleration: Array | None,
        vel: Array,
        age: Array | None,
        dt: float,
        t: float = 0.0,
    ) -> Array:
        """The tracking part of eq. T7, ``sat_sync(k_p e) + k_i I + u_ff``, and eq. T6;
        ``vel``: the agents' velocities (:meth:`_velocity_estimate`, once per tick)."""
        g = self.config.tracking
        acc = np.zeros_like(leader_velocity) if leader_acceleration is None else leader_acceleration
        # A command is held for a tick: on average it acts half a tick later (T2, T5).
        hold = 0.5 * dt
        w = prediction_weight(norm(targets - x), g.integral_radius, g.prediction_radius)
        e = predicted_error(
            x,
            vel * w[..., None],
            0.0 if age is None else age,
            targets,
            leader_velocity,
            acc,
            g.lookahead + hold,
        )
        in2 = (self.phase == 2)[..., None]
        frozen = np.broadcast_to(~in2, self.saturated.shape)
        closing = vel - np.asarray(leader_velocity)[..., None, :]
        self.integral = integrate(
            self.integral,
            e,
            dt,
            g.k_i,
            g.integral_limit,
            g.integral_radius,
            frozen,
            closing,
            g.k_p,
            self.windup,
            g.k_p / g.k_i if g.k_i > 0 else math.inf,  # T_t = T_i, the integral time
        )
        u_ff = feed_forward(leader_velocity, acc, g.lead + hold, g.ratio)
        pull = synchronised_saturation(g.k_p * e, self.config.s_max)
        track = pull + g.k_i * self.integral + np.asarray(u_ff)[..., None, :]
        if math.isfinite(g.disturbance_time) and dt > 0:
            track = track + self._compensation(vel, age, dt, t, w)
        return track

    def _compensation(self, vel: Array, age: Array | None, dt: float, t: float, w: Array) -> Array:
        """Eqs. D1-D4: what the loop delivered beyond its model, removed at the command."""
        g = self.config.tracking
        a = np.broadcast_to(np.asarray(0.0 if age is None else age, float), w.shape)
        sent = self.history.at(t - g.lookahead - a, self.last_command)
        self.model = model_response(self.model, sent, dt, g.lead - g.lookahead, g.max_accel)
        self.disturbance = observe(
            self.disturbance, vel, self.model, g.ratio, dt, g.disturbance_time, g.integral_limit
        )
        on = ((self.phase == 2)[..., None] * w)[..., None]
        return -on * self.disturbance / g.ratio

    def _tracked(self, track: Array, repulsion: Array) -> Array:
        """Eq. T7: the repulsion whole, the tracking scaled into what is left of S_max."""
        v, over = priority_sum(repulsion, track, self.config.s_max)
        self.saturated = over
        self.windup = v - (repulsion + track)  # u − ũ of eq. T6 (0 unless saturated)
        self.last_command = v
        return v

    def _ready(self, x: Array, leader: Array, f1: Array) -> np.ndarray:
        """Gathered: every agent within λ of the leader (and settled, if configured).

        The paper's σ test asks for an even spread so that nearest-slot descent works;
        with an assignment the spread does not matter, only that the agents arrived.
        """
        gathered = norm(x - leader[..., None, :]).max(axis=-1) < self.lam
        ratio = self.config.settle_ratio
        if ratio is None:
            return gathered
        return gathered & (norm(f1).max(axis=-1) < ratio * self.config.s_max)


METHODS: dict[str, type[FormationController]] = {cls.name: cls for cls in (Mapf, Fpf, MapfAssigned)}


def make_controller(
    method: str, formation: Formation, config: ControlConfig
) -> FormationController:
    """The controller called ``method`` (one of :data:`METHODS`)."""
    try:
        cls = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}") from None
    return cls(formation, config)
