"""Fixed-step integration of a batch of swarms.

One call integrates ``B`` independent swarms (Monte Carlo trials) with the same
scenario: every array carries the batch as its first axis, swarms that are done are
dropped from the batch as the run goes, and a single swarm can record its full history
for plots and CSV.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarmctl.control.command import lti_control
from swarmctl.control.leader import ModifiedLeader
from swarmctl.control.methods import DENSE_MAX, FormationController, make_controller
from swarmctl.control.metrics import (
    formation_reached,
    formation_status,
    min_separation,
    slots_uniquely_held,
)
from swarmctl.control.obstacles import inside_any
from swarmctl.control.reference import smooth
from swarmctl.control.tasks import Array
from swarmctl.sim.scenario import Scenario

#: How often (in steps) finished swarms are dropped from the batch.
COMPACT_EVERY = 50

STALL_GAIN = 0.01

FAILURE_MODES = ("obstacle entry", "leader deadlock", "never switched", "shared slot", "stalled")


def _unbatched(n: int, batch: int) -> bool:
    """Whether a run steps its controller and metrics on one ``(n, d)`` swarm.

    The neighbour-list and k-d tree paths (``DENSE_MAX``, ``TREE_MIN``) serve unbatched
    calls only; a batch of one large swarm passed as ``(1, n, d)`` would take the
    all-pairs path, O(n²) a tick (~40 ms at n = 1000). Above ``DENSE_MAX`` agents the
    one swarm is therefore passed unbatched. For ``mapf-assigned`` the result is the
    all-pairs one to rounding (its repulsion is truncated inside the cut-off); for
    ``mapf``/``fpf`` it differs by the cut-off error of their untruncated repulsion
    (docs/performance.md, "Cut-off error"), which ``neighbour_radius`` controls.
    """
    return batch == 1 and n > DENSE_MAX


def _velocity(ctrl: FormationController, single: bool, x: Array, xr: Array, vr: Array, t, acc):
    """The controller's command for the batch (``single``: the one swarm unbatched)."""
    if not single:
        return ctrl.velocity(x, xr, vr, t, acc)
    return ctrl.velocity(x[0], xr[0], vr[0], t, None if acc is None else acc[0])[None]


def _status(single: bool, x: Array, slots: Array, eps: float) -> tuple[Array, np.ndarray]:
    if not single:
        return formation_status(x, slots, eps)
    errors, reached = formation_status(x[0], slots[0], eps)
    return errors[None], np.atleast_1d(reached)


def _min_separation(single: bool, x: Array) -> Array:
    return np.atleast_1d(min_separation(x[0])) if single else min_separation(x)


@dataclass
class History:
    """Per-step record of one swarm (row k is time ``t[k]``)."""

    t: list[float] = field(default_factory=list)
    x: list[Array] = field(default_factory=list)
    v: list[Array] = field(default_factory=list)
    leader: list[Array] = field(default_factory=list)
    nominal: list[Array] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)
    errors: list[Array] = field(default_factory=list)

    def arrays(self) -> dict[str, Array]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


@dataclass
class Outcome:
    """What happened to each swarm of a batch (arrays over the batch)."""

    method: str
    converged: np.ndarray
    converge_time: Array
    switch_time: Array
    end_time: Array
    final_errors: Array
    min_separation: Array
    obstacle_entry: np.ndarray
    deadlocked: np.ndarray
    failure: list[str]
    final_positions: Array
    history: History | None = None

    @property
    def success(self) -> np.ndarray:
        """Converged to the formation, leader not deadlocked, no obstacle ever entered."""
        return self.converged & ~self.obstacle_entry & ~self.deadlocked


def run(
    scenario: Scenario,
    starts: Array,
    method: str | None = None,
    record: bool = False,
    on_step: Callable[[int, int], None] | None = None,
    stop_stalled: bool = True,
    settle: float = 0.0,
) -> Outcome:
    """Integrate every swarm in ``starts`` (``(B, n, d)``) until done or the horizon.

    A swarm is done once it has reached the formation and its leader has finished its
    trajectory (at once for a still leader), or once it has stalled (see the stall rule
    below; ``stop_stalled=False`` runs every failure to the horizon instead).
    ``settle`` keeps a finished swarm flying that much longer, so that the record shows
    it holding the formation. ``on_step(done, total)`` reports progress.
    """
    method = method or scenario.method
    sc = scenario
    B, n, d = starts.shape
    formation = sc.formation
    ctrl = make_controller(method, formation, sc.control)
    single = _unbatched(n, B)
    ctrl.reset(() if single else (B,))
    trajectory = smooth(sc.trajectory, sc.setup.reference)
    leader = ModifiedLeader(trajectory, sc.obstacles, sc.leader, ctrl.lam, (B,))
    F, G, F_hat, G_pinv = sc.plant.F, sc.plant.G, sc.plant.F_hat, sc.plant.G_pinv
    eps = sc.tolerance
    finish = trajectory.duration

    idx = np.arange(B)  # batch index of each active swarm
    x = starts.astype(float).copy()
    release = np.zeros(B) if sc.leader_start == "start" else np.full(B, np.inf)
    converge_time = np.full(B, np.nan)
    switch_time = np.full(B, np.nan)
    end_time = np.full(B, np.nan)
    final_errors = np.full((B, n), np.nan)
    final_positions = np.full((B, n, d), np.nan)
    final_leader = np.full((B, d), np.nan)
    min_sep = _min_separation(single, x) if n > 1 else np.full(B, np.inf)
    entered = inside_any(x, sc.obstacles, 0.0).any(axis=-1)
    deadlocked = np.zeros(B, dtype=bool)
    final_phase = np.ones(B, dtype=np.int8)
    history = History() if record else None
    # Stall rule: a Phase-2 swarm whose formation error fell by less than STALL_GAIN
    # over a formation-crossing time λ/S_max is stuck at (or creeping towards) an
    # equilibrium that is not the formation; it is ended early as a failure.
    stall_window = max(1, round(ctrl.lam / sc.control.s_max / sc.dt))
    checkpoint_error = np.full(B, np.inf)
    stalled = np.zeros(B, dtype=bool)
    finished_at = np.full(B, np.nan)

    steps = round(sc.horizon / sc.dt)
    done_count = 0
    for k in range(steps):
        t = k * sc.dt
        released = release[idx] <= t
        tau = t - release[idx]
        xr = leader.position.copy()
        vr = leader.step(tau, t, sc.dt, released)
        v = _velocity(ctrl, single, x, xr, vr, t, leader.acceleration)
        phase = np.atleast_1d(ctrl.phase)  # (batch,) also for a single swarm
        u = lti_control(v, F_hat, G_pinv)
        x = x + (F + u @ G.T) * sc.dt
        t1 = t + sc.dt

        slots = formation.slots(leader.position)
        errors, reached = _status(single, x, slots, eps)
        newly = reached & np.isnan(converge_time[idx])
        converge_time[idx[newly]] = t1
        release[idx[newly & (release[idx] == np.inf)]] = t1
        switched = (phase == 2) & np.isnan(switch_time[idx])
        switch_time[idx[switched]] = t
        if n > 1:
            min_sep[idx] = np.minimum(min_sep[idx], _min_separation(single, x))
        if sc.obstacles:
            entered[idx] |= inside_any(x, sc.obstacles, t1).any(axis=-1)
        if history is not None:
            history.t.append(t1)
            history.x.append(x[0].copy())
            history.v.append(v[0].copy())
            history.leader.append(leader.position[0].copy())
            history.nominal.append(leader.nominal(np.maximum(t1 - release[0], 0.0)))
            history.phase.append(int(phase[0]))
            history.errors.append(errors[0].copy())

        trajectory_over = (t1 - release[idx] >= finish) & (
            np.linalg.norm(leader.velocity, axis=-1) < 1e-3 * sc.control.s_max
        )
        finished = reached & ~np.isnan(converge_time[idx]) & trajectory_over
        finished_at[idx[finished & np.isnan(finished_at[idx])]] = t1
        # Leave the batch only while in formation: an agent may drift briefly out of ε on
        # its way to the equilibrium after the first arrival.
        done = reached & (t1 >= finished_at[idx] + settle)
        if stop_stalled and k % stall_window == stall_window - 1:
            err = np.where(phase == 2, errors.sum(axis=-1), np.inf)
            stalled[idx] = ~reached & (err > (1 - STALL_GAIN) * checkpoint_error[idx])
            checkpoint_error[idx] = err
        done |= stalled[idx] | leader.deadlocked
        last = k == steps - 1
        if (k % COMPACT_EVERY == 0 and done.any()) or last:
            out = done | last
            ids = idx[out]
            end_time[ids] = t1
            final_errors[ids] = errors[out]
            final_positions[ids] = x[out]
            final_leader[ids] = leader.position[out]
            deadlocked[ids] = leader.deadlocked[out]
            final_phase[ids] = phase[out]
            keep = ~out
            idx, x = idx[keep], x[keep]
            if not single:  # a single swarm is kept whole or the run ends here
                ctrl.keep(keep)
            leader.keep(keep)
            done_count += int(out.sum())
            if on_step is not None:
                on_step(done_count, B)
            if idx.size == 0:
                break

    converged = ~np.isnan(converge_time)
    # A swarm that reached the formation but lost it again has not converged.
    final_slots = formation.slots(final_leader)
    converged &= formation_reached(final_positions, final_slots, eps)
    failure = _classify(
        converged, entered, deadlocked, final_phase, final_positions, final_slots, method
    )
    return Outcome(
        method=method,
        converged=converged,
        converge_time=np.where(converged, converge_time, np.nan),
        switch_time=switch_time,
        end_time=end_time,
        final_errors=final_errors,
        min_separation=min_sep,
        obstacle_entry=entered,
        deadlocked=deadlocked,
        failure=failure,
        final_positions=final_positions,
        history=history,
    )


def _classify(
    converged: np.ndarray,
    entered: np.ndarray,
    deadlocked: np.ndarray,
    final_phase: np.ndarray,
    final_positions: Array,
    final_slots: Array,
    method: str,
) -> list[str]:
    """Name why each swarm failed (``""`` for a success)."""
    unique = slots_uniquely_held(final_positions, final_slots)
    out = []
    for b in range(converged.size):
        if entered[b]:
            out.append("obstacle entry")
        elif deadlocked[b]:
            out.append("leader deadlock")
        elif converged[b]:
            out.append("")
        elif method != "fpf" and final_phase[b] == 1:
            out.append("never switched")
        elif not unique[b]:
            out.append("shared slot")
        else:
            out.append("stalled")
    return out
