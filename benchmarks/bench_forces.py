"""Per-tick cost of the formation controllers for one large swarm.

For each method and swarm size N this times one full control tick,
``ctrl.velocity(x, leader, leader_velocity, t)``, on a realistic state:

* Phase 2: agents at the N slots of a square-ish ``rectangle`` grid (spacing 4) plus
  Gaussian noise (σ = 0.5), the controller forced into Phase 2 (for ``mapf-assigned``
  with the identity assignment and no renewal due, so no assignment is solved).
* Phase 1: agents scattered uniformly over a disc of radius 1.25 λ about the formation
  centre (λ the formation's covering radius), the controller in Phase 1 (``fpf`` has no Phase 1; it is timed
  on the scattered state in its only phase).

Above ``DENSE_MAX`` agents the controllers sum over neighbour lists; ``--dense`` times
the straightforward all-pairs numpy path at the same sizes for comparison.
``--assign`` times the optimal assignment that ``mapf-assigned`` solves at the switch
and at each renewal (not a per-tick cost).

    python benchmarks/bench_forces.py
    python benchmarks/bench_forces.py --sizes 1000 --dense
    python benchmarks/bench_forces.py --assign 1000 10000
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from collections.abc import Callable

import numpy as np
import scipy

import swarmctl.control.methods as methods
from swarmctl.control.assignment import optimal_assignment
from swarmctl.control.formations import Formation, rectangle
from swarmctl.control.methods import ControlConfig, make_controller

SIZES = (4, 100, 1000, 10_000)
SPACING = 4.0
NOISE = 0.5


def grid(n: int) -> Formation:
    """A ``rows × cols`` grid of exactly ``n`` slots, as square as ``n`` allows."""
    rows = max(r for r in range(1, math.isqrt(n) + 1) if n % r == 0)
    return rectangle(rows, n // rows, SPACING)


def phase2_state(form: Formation, leader: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return form.slots(leader) + rng.normal(0.0, NOISE, form.offsets.shape)


def phase1_state(form: Formation, leader: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform on a disc of radius 1.25 λ about the centre: gathering, not yet gathered.

    (Inside λ ``mapf-assigned`` would switch, and solve an assignment, at once.)
    """
    n = form.n
    radius = 1.25 * form.covering_radius if n > 1 else 4.0
    r = radius * np.sqrt(rng.uniform(size=n))
    r[0] = 1.2 * form.covering_radius  # one straggler: the swarm is not gathered yet
    a = rng.uniform(0, 2 * np.pi, size=n)
    return leader + np.column_stack([r * np.cos(a), r * np.sin(a)])


def timeit(fn: Callable[[], object], min_time: float, min_repeats: int, max_repeats: int):
    """Per-call times (s) after one warm-up call."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_repeats and (
        len(times) < min_repeats or time.perf_counter() - start < min_time
    ):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.array(times)


#: Distinct states cycled through by the timed calls, so that no cache keyed on the
#: positions (the k-d trees of :mod:`swarmctl.control.neighbours`) is ever reused
#: across ticks, as in a real run where the agents and the leader move every tick.
STATES = 8


def tick(method: str, form: Formation, x: np.ndarray, leader: np.ndarray, phase: int):
    ctrl = make_controller(method, form, ControlConfig())
    vr = np.zeros(2)
    n = form.n
    rng = np.random.default_rng(1)
    xs = [x + rng.normal(0.0, 1e-3, x.shape) for _ in range(STATES)]
    leaders = [leader + rng.normal(0.0, 1e-3, 2) for _ in range(STATES)]
    count = 0

    def prepare() -> None:
        ctrl.phase = np.array(phase if method != "fpf" else 2, dtype=np.int8)
        if method == "mapf-assigned":
            ctrl.assigned = np.arange(n)
            ctrl.next_renewal = np.array(np.inf)

    def call() -> None:
        nonlocal count
        k = count % STATES
        count += 1
        prepare()
        ctrl.velocity(xs[k], leaders[k], vr, 1.0)

    prepare()
    ctrl.velocity(x, leader, vr, 1.0)
    switched = phase == 1 and method != "fpf" and int(ctrl.phase) == 2
    return call, switched


def exact_repulsion(x: np.ndarray, k_r2: float, chunk: int = 256) -> np.ndarray:
    """The all-pairs eq. 13 (1/r³, no cut-off) in row blocks, for any N."""
    out = np.empty_like(x)
    for a in range(0, x.shape[0], chunk):
        e = x[a : a + chunk, None, :] - x[None, :, :]
        q = np.einsum("...i,...i->...", e, e)
        np.fill_diagonal(q[:, a : a + chunk], np.inf)  # own term: zero weight
        out[a : a + chunk] = -k_r2 * np.einsum("ij,ijk->ik", -1.0 / (q * q), e)
    return out


def accuracy(sizes: list[int], seed: int) -> None:
    """Cut-off error of the sparse ``mapf`` forces against all pairs."""
    from swarmctl.control.forces import force_agent_repulsion, force_local_attraction
    from swarmctl.control.methods import LOCAL_WELL_RANGE
    from swarmctl.control.neighbours import agent_pairs, agent_slot_pairs

    print()
    print(
        "Cut-off error of the neighbour lists (mapf defaults) against all pairs; "
        "rep = eq. 13 (1/r³), LA = local wells (eq. 12); S_max = 0.1:"
    )
    print(
        f"{'state':6s} {'N':>6s} {'radius':>6s} {'rep: max|ΔF|/max|F|':>20s} "
        f"{'median |ΔF|/|F|':>16s} {'max|ΔF|/max|F_tot|':>18s} {'max|ΔF|':>9s} "
        f"{'LA max|ΔF|/max|F|':>18s}"
    )
    leader = np.array([3.0, -7.0])
    for n in sizes:
        if n <= methods.DENSE_MAX:
            continue
        form = grid(n)
        ctrl = make_controller("mapf", form, ControlConfig())
        g = ctrl.config.gains
        radius = ctrl.neighbour_radius
        for name, state in (("phase2", phase2_state), ("phase1", phase1_state)):
            x = state(form, leader, np.random.default_rng(seed))
            slots = form.slots(leader)
            sparse = force_agent_repulsion(x, g.k_r2, pairs=agent_pairs(x, radius))
            exact = exact_repulsion(x, g.k_r2)
            err = np.linalg.norm(sparse - exact, axis=1)
            mag = np.linalg.norm(exact, axis=1)
            la_sparse = force_local_attraction(
                x, slots, g.k_a2, pairs=agent_slot_pairs(x, slots, LOCAL_WELL_RANGE)
            )
            la_exact = np.empty_like(x)
            for a in range(0, n, 256):
                la_exact[a : a + 256] = force_local_attraction(x[a : a + 256], slots, g.k_a2)
            la_err = np.linalg.norm(la_sparse - la_exact, axis=1).max()
            total = np.linalg.norm(exact + la_exact, axis=1).max()
            print(
                f"{name:6s} {n:6d} {radius:6.1f} {err.max() / mag.max():20.2e} "
                f"{np.median(err / mag):16.2e} {err.max() / total:18.2e} {err.max():9.2e} "
                f"{la_err / np.linalg.norm(la_exact, axis=1).max():18.2e}",
                flush=True,
            )


def fmt_ms(times: np.ndarray) -> str:
    """Median, 95th percentile and minimum in ms (the minimum is the least disturbed by
    other load on the machine)."""
    return " ".join(
        f"{1e3 * v:9.3f}" for v in (np.median(times), np.percentile(times, 95), times.min())
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--methods", nargs="*", default=list(methods.METHODS))
    p.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    p.add_argument("--phases", nargs="+", type=int, default=[2, 1], choices=[1, 2])
    p.add_argument("--min-time", type=float, default=1.0, help="seconds of timing per cell")
    p.add_argument("--min-repeats", type=int, default=20)
    p.add_argument("--max-repeats", type=int, default=2000)
    p.add_argument("--dense", action="store_true", help="also time the all-pairs numpy path")
    p.add_argument("--dense-max-n", type=int, default=1000, help="largest N for --dense")
    p.add_argument(
        "--assign", nargs="*", type=int, default=None, help="time one optimal assignment at N"
    )
    p.add_argument(
        "--accuracy", action="store_true", help="report the cut-off error of the sparse forces"
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}")
    leader = np.array([3.0, -7.0])
    header = f"{'method':14s} {'phase':>5s} {'path':>6s} {'N':>6s} {'median ms':>9s} {'p95 ms':>9s} {'min ms':>9s} {'calls':>6s}"
    print(header)
    print("-" * len(header))
    paths = ["sparse"] + (["dense"] if args.dense else [])
    for method in args.methods:
        for phase in args.phases:
            for n in args.sizes:
                form = grid(n)
                rng = np.random.default_rng(args.seed)
                state = phase2_state if phase == 2 else phase1_state
                x = np.ascontiguousarray(state(form, leader, rng))
                for path in paths:
                    if path == "dense" and n > args.dense_max_n:
                        continue
                    if path == "dense" and n <= methods.DENSE_MAX:
                        continue
                    saved = methods.DENSE_MAX
                    if path == "dense":
                        methods.DENSE_MAX = 10**12
                    try:
                        call, switched = tick(method, form, x, leader, phase)
                        times = timeit(call, args.min_time, args.min_repeats, args.max_repeats)
                    finally:
                        methods.DENSE_MAX = saved
                    kind = "dense" if n <= methods.DENSE_MAX else path
                    note = "  (switched: includes an assignment)" if switched else ""
                    print(
                        f"{method:14s} {phase:5d} {kind:>6s} {n:6d} {fmt_ms(times)} {len(times):6d}{note}",
                        flush=True,
                    )

    if args.accuracy:
        accuracy(args.sizes, args.seed)

    if args.assign is not None:
        print()
        print("mapf-assigned optimal assignment (Phase-1 state -> N slots), one solve:")
        for n in args.assign or [1000]:
            form = grid(n)
            x = phase1_state(form, leader, np.random.default_rng(args.seed))
            slots = form.slots(leader)
            t0 = time.perf_counter()
            optimal_assignment(x, slots)
            print(f"  N = {n:6d}: {time.perf_counter() - t0:9.3f} s", flush=True)


if __name__ == "__main__":
    main()
