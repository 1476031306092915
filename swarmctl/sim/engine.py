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
from swarmctl.control.neighbours import NeighbourCache
from swarmctl.control.obstacles import inside_any
from swarmctl.control.progress import MissionProgress
from swarmctl.control.reference import smooth
from swarmctl.control.tasks import Array, norm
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


def _min_separation(single: bool, x: Array, cache: NeighbourCache) -> Array:
    return np.atleast_1d(min_separation(x[0], cache)) if single else min_separation(x)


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
class BatchResult:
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


@dataclass
class _Run:
    """The state of one :func:`run`: the batch's controller, leader and plant, the active
    swarms (``idx``: their indices into the batch; ``x`` their positions) and what is
    recorded of each swarm over the whole batch (arrays of ``B``)."""

    sc: Scenario
    method: str
    ctrl: FormationController
    leader: ModifiedLeader
    single: bool
    progress: MissionProgress
    idx: np.ndarray
    x: Array
    switch_time: Array
    end_time: Array
    final_errors: Array
    final_positions: Array
    final_leader: Array
    min_sep: Array
    entered: np.ndarray
    deadlocked: np.ndarray
    final_phase: np.ndarray
    history: History | None
    #: Stall rule: a Phase-2 swarm whose formation error fell by less than STALL_GAIN
    #: over a formation-crossing time λ/S_max is stuck at (or creeping towards) an
    #: equilibrium that is not the formation; it is ended early as a failure.
    stall_window: int
    checkpoint_error: Array
    stalled: np.ndarray
    finished_at: Array
    done_count: int = 0


def run(
    scenario: Scenario,
    starts: Array,
    method: str | None = None,
    record: bool = False,
    on_step: Callable[[int, int], None] | None = None,
    stop_stalled: bool = True,
    settle: float = 0.0,
) -> BatchResult:
    """Integrate every swarm in ``starts`` (``(B, n, d)``) until done or the horizon.

    A swarm is done once it has reached the formation and its leader has finished its
    trajectory (at once for a still leader), or once it has stalled (see the stall rule
    of :class:`_Run`; ``stop_stalled=False`` runs every failure to the horizon instead).
    ``settle`` keeps a finished swarm flying that much longer, so that the record shows
    it holding the formation. ``on_step(done, total)`` reports progress.
    """
    r = _start(scenario, starts, method or scenario.method, record)
    sc = r.sc
    steps = round(sc.horizon / sc.dt)
    for k in range(steps):
        t = k * sc.dt
        v, phase = _advance(r, t)
        t1 = t + sc.dt
        errors, reached = _observe(r, t, t1, phase)
        if r.history is not None:
            _record(r, t1, v, phase, errors)
        done = _done(r, k, t1, reached, errors, phase, stop_stalled, settle)
        last = k == steps - 1
        if (k % COMPACT_EVERY == 0 and done.any()) or last:
            _retire(r, done | last, t1, errors, phase)
            if on_step is not None:
                on_step(r.done_count, len(starts))
            if r.idx.size == 0:
                break
    return _outcome(r)


def _start(sc: Scenario, starts: Array, method: str, record: bool) -> _Run:
    """Every swarm of the batch at t = 0, and the controller and leader that fly them."""
    B, n, d = starts.shape
    ctrl = make_controller(method, sc.formation, sc.control)
    single = _unbatched(n, B)
    ctrl.reset(() if single else (B,))
    trajectory = smooth(sc.trajectory, sc.setup.reference)
    x = starts.astype(float).copy()
    return _Run(
        sc=sc,
        method=method,
        ctrl=ctrl,
        leader=ModifiedLeader(trajectory, sc.obstacles, sc.leader, ctrl.lam, (B,)),
        single=single,
        progress=MissionProgress.start(B, sc.leader_start == "start"),
        idx=np.arange(B),
        x=x,
        switch_time=np.full(B, np.nan),
        end_time=np.full(B, np.nan),
        final_errors=np.full((B, n), np.nan),
        final_positions=np.full((B, n, d), np.nan),
        final_leader=np.full((B, d), np.nan),
        min_sep=_min_separation(single, x, ctrl.neighbours) if n > 1 else np.full(B, np.inf),
        entered=inside_any(x, sc.obstacles, 0.0).any(axis=-1),
        deadlocked=np.zeros(B, dtype=bool),
        final_phase=np.ones(B, dtype=np.int8),
        history=History() if record else None,
        stall_window=max(1, round(ctrl.lam / sc.control.s_max / sc.dt)),
        checkpoint_error=np.full(B, np.inf),
        stalled=np.zeros(B, dtype=bool),
        finished_at=np.full(B, np.nan),
    )


def _advance(r: _Run, t: float) -> tuple[Array, np.ndarray]:
    """One step of the active swarms from ``t``: the leader, the controller's command
    and the plant (``x`` moves on); the command and each swarm's phase."""
    sc, leader = r.sc, r.leader
    released = r.progress.released(t, r.idx)
    tau = t - r.progress.released_at[r.idx]
    xr = leader.position.copy()
    vr = leader.step(tau, t, sc.dt, released)
    v = _velocity(r.ctrl, r.single, r.x, xr, vr, t, leader.acceleration)
    phase = np.atleast_1d(r.ctrl.phase)  # (batch,) also for a single swarm
    u = lti_control(v, sc.plant.F_hat, sc.plant.G_pinv)
    r.x = r.x + (sc.plant.F + u @ sc.plant.G.T) * sc.dt
    return v, phase


def _observe(r: _Run, t: float, t1: float, phase: np.ndarray) -> tuple[Array, np.ndarray]:
    """What the step did: each agent's slot error, which swarms are in formation (their
    progress noted), the switch to Phase 2, the separation and any obstacle entered."""
    sc, idx, x = r.sc, r.idx, r.x
    slots = sc.formation.slots(r.leader.position)
    errors, reached = _status(r.single, x, slots, sc.tolerance)
    r.progress.formed(reached, t1, idx)
    switched = (phase == 2) & np.isnan(r.switch_time[idx])
    r.switch_time[idx[switched]] = t
    if x.shape[1] > 1:
        r.min_sep[idx] = np.minimum(r.min_sep[idx], _min_separation(r.single, x, r.ctrl.neighbours))
    if sc.obstacles:
        r.entered[idx] |= inside_any(x, sc.obstacles, t1).any(axis=-1)
    return errors, reached


def _record(r: _Run, t1: float, v: Array, phase: np.ndarray, errors: Array) -> None:
    """The first swarm's step, in its history."""
    h, leader = r.history, r.leader
    h.t.append(t1)
    h.x.append(r.x[0].copy())
    h.v.append(v[0].copy())
    h.leader.append(leader.position[0].copy())
    h.nominal.append(leader.nominal(np.maximum(t1 - r.progress.released_at[0], 0.0)))
    h.phase.append(int(phase[0]))
    h.errors.append(errors[0].copy())


def _done(
    r: _Run,
    k: int,
    t1: float,
    reached: np.ndarray,
    errors: Array,
    phase: np.ndarray,
    stop_stalled: bool,
    settle: float,
) -> np.ndarray:
    """Which active swarms are done after step ``k``: finished (formed, route over)
    and held ``settle`` in formation, stalled (the rule of :class:`_Run`), or with
    their leader deadlocked."""
    idx, sc, leader = r.idx, r.sc, r.leader
    speed = norm(leader.velocity)
    over = r.progress.trajectory_over(t1, idx, leader.trajectory.duration, speed, sc.control.s_max)
    finished = reached & ~np.isnan(r.progress.formed_at[idx]) & over
    r.finished_at[idx[finished & np.isnan(r.finished_at[idx])]] = t1
    # Leave the batch only while in formation: an agent may drift briefly out of ε on
    # its way to the equilibrium after the first arrival.
    done = reached & (t1 >= r.finished_at[idx] + settle)
    if stop_stalled and k % r.stall_window == r.stall_window - 1:
        err = np.where(phase == 2, errors.sum(axis=-1), np.inf)
        r.stalled[idx] = ~reached & (err > (1 - STALL_GAIN) * r.checkpoint_error[idx])
        r.checkpoint_error[idx] = err
    return done | r.stalled[idx] | leader.deadlocked


def _retire(r: _Run, out: np.ndarray, t1: float, errors: Array, phase: np.ndarray) -> None:
    """Record the final state of the active swarms ``out`` and drop them from the batch."""
    ids = r.idx[out]
    r.end_time[ids] = t1
    r.final_errors[ids] = errors[out]
    r.final_positions[ids] = r.x[out]
    r.final_leader[ids] = r.leader.position[out]
    r.deadlocked[ids] = r.leader.deadlocked[out]
    r.final_phase[ids] = phase[out]
    keep = ~out
    r.idx, r.x = r.idx[keep], r.x[keep]
    if not r.single:  # a single swarm is kept whole or the run ends here
        r.ctrl.keep(keep)
    r.leader.keep(keep)
    r.done_count += int(out.sum())


def _outcome(r: _Run) -> BatchResult:
    """Each swarm's outcome, once every one is done (or the horizon reached)."""
    converged = ~np.isnan(r.progress.formed_at)
    # A swarm that reached the formation but lost it again has not converged.
    final_slots = r.sc.formation.slots(r.final_leader)
    converged &= formation_reached(r.final_positions, final_slots, r.sc.tolerance)
    failure = _classify(
        converged,
        r.entered,
        r.deadlocked,
        r.final_phase,
        r.final_positions,
        final_slots,
        r.method,
    )
    return BatchResult(
        method=r.method,
        converged=converged,
        converge_time=np.where(converged, r.progress.formed_at, np.nan),
        switch_time=r.switch_time,
        end_time=r.end_time,
        final_errors=r.final_errors,
        min_separation=r.min_sep,
        obstacle_entry=r.entered,
        deadlocked=r.deadlocked,
        failure=failure,
        final_positions=r.final_positions,
        history=r.history,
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
