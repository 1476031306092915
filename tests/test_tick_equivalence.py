"""The per-tick fast paths give the results of the plain computations, bit for bit.

Each fast path of the control tick (the supervisor's closest pair, the formation's
nearest slots, the skipped renewal of the assignment, the flight log's lists) is checked
against the dense or per-vehicle computation it replaces, and a whole flight's ticks
(``benchmarks/bench_tick.py``'s synthetic swarm) are flown both ways and compared.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from swarmctl.control import metrics
from swarmctl.control.assignment import assignment_cost, optimal_assignment, squared_costs
from swarmctl.control.formations import cube, rectangle
from swarmctl.control.methods import ControlConfig, MapfAssigned
from swarmctl.fly import supervisor as supervisor_mod
from swarmctl.fly.events import FlightStatus, VehicleStatus
from swarmctl.fly.recording import FlightRecorder, TickRecord
from swarmctl.fly.states import Phase, VehicleState
from swarmctl.fly.tracking_figures import TRACKED_PHASES, TrackingFigures
from swarmctl.record.flightlog import FlightLog

ROOT = Path(__file__).resolve().parent.parent


# --- the supervisor's closest pair ------------------------------------------------------
def dense_closest_pair(pts: np.ndarray) -> tuple[float, int, int]:
    """The supervisor's separation check as it was: the whole distance matrix."""
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    dist[np.diag_indices(len(pts))] = np.inf
    a, b = np.unravel_index(dist.argmin(), dist.shape)
    return float(dist.min()), int(a), int(b)


def point_sets(seed: int = 0):
    rng = np.random.default_rng(seed)
    for trial in range(120):
        m = int(rng.integers(2, 700))
        kind = trial % 4
        if kind == 0:  # an exact grid far from the origin: many exactly equal distances
            side = math.ceil(math.sqrt(m))
            k = np.arange(m)
            pts = np.column_stack([5.0 * (k // side), 5.0 * (k % side), np.full(m, 10.0)])
            pts = pts + rng.normal(0, 1000, 3) * (trial % 8 == 0)
        elif kind == 1:  # integer points: duplicates (zero distance) and ties
            pts = rng.integers(0, 30, (m, 3)).astype(float)
        else:
            pts = rng.normal(0, 3 * math.sqrt(m), (m, 3)) + rng.normal(0, 1e3, 3)
        yield pts[rng.permutation(m)]


def test_closest_pair_is_the_dense_matrix_min_and_its_first_cell() -> None:
    for pts in point_sets():
        got = supervisor_mod.closest_pair(pts)
        assert got == dense_closest_pair(pts)
        assert type(got[0]) is float


def test_closest_pair_with_a_missing_position_is_the_dense_answer() -> None:
    pts = np.random.default_rng(3).normal(0, 20, (200, 3))
    pts[17] = np.nan
    got, want = supervisor_mod.closest_pair(pts), dense_closest_pair(pts)
    assert math.isnan(got[0]) and math.isnan(want[0]) and got[1:] == want[1:]


# --- the formation's nearest slots --------------------------------------------------------
def dense_status(x: np.ndarray, slots: np.ndarray, eps: float):
    dist = metrics.slot_distances(x, slots)
    errors = dist.min(axis=-1)
    held = np.sort(dist.argmin(axis=-1), axis=-1)
    unique = np.all(held[..., 1:] != held[..., :-1], axis=-1)
    return errors, dist.argmin(axis=-1), np.all(errors <= eps, axis=-1) & unique


def swarms(seed: int = 1):
    rng = np.random.default_rng(seed)
    for trial in range(90):
        d = 3 if trial % 3 == 0 else 2
        if trial % 5 == 0:  # grid formations, agents on exact midpoints (ties)
            f = cube(5, 4.0) if d == 3 else rectangle(12, 15, 5.0)
            slots = f.offsets + rng.normal(0, 1000, d) * (trial % 2)
            x = slots[rng.permutation(len(slots))]
            x = x + (rng.integers(-2, 3, x.shape) * 1.25 if trial % 10 else 0.0)
        else:
            m = int(rng.integers(65, 900))
            slots = rng.normal(0, 40, (m, d)) + rng.normal(0, 1e4, d)
            x = slots + rng.normal(0, rng.choice([0.01, 1.0, 30.0]), (m, d))
        yield x, slots


def test_nearest_slot_distance_and_status_are_the_dense_ones() -> None:
    for x, slots in swarms():
        want_err, want_idx, want_reached = dense_status(x, slots, 0.5)
        err, idx = metrics.nearest_slot_distance(x, slots)
        assert np.array_equal(err, want_err) and np.array_equal(idx, want_idx)
        errors, reached = metrics.formation_status(x, slots, 0.5)
        assert np.array_equal(errors, want_err)
        assert bool(reached) == bool(want_reached)
        assert isinstance(reached, np.bool_)


def test_formation_status_reached_when_formed_and_not_when_two_share_a_slot() -> None:
    slots = rectangle(10, 10, 5.0).offsets
    x = slots + 0.01
    assert bool(metrics.formation_status(x, slots, 0.5)[1])
    x[1] = x[0]
    assert not bool(metrics.formation_status(x, slots, 0.5)[1])
    assert not bool(dense_status(x, slots, 0.5)[2])


# --- the skipped renewal ------------------------------------------------------------------
def test_a_skipped_renewal_is_one_whose_hungarian_answer_would_be_refused() -> None:
    rng = np.random.default_rng(5)
    f = rectangle(10, 12, 5.0)
    ctrl = MapfAssigned(f, ControlConfig(s_max=3.0))
    slots = f.slots(np.array([30.0, -20.0]))
    skipped = computed = 0
    for trial in range(60):
        ctrl.assigned = rng.permutation(f.n) if trial % 3 == 0 else np.arange(f.n)
        if trial % 4 == 1:  # two neighbours swapped: the optimum is better, by how much?
            a, b = rng.integers(0, f.n, 2)
            ctrl.assigned[[a, b]] = ctrl.assigned[[b, a]]
        x = slots[ctrl.assigned] + rng.normal(0, rng.choice([0.05, 0.5, 2.0]), (f.n, 2))
        costs = squared_costs(x, slots)
        best = optimal_assignment(x, slots)
        better = assignment_cost(costs, best) < (1 - ctrl.config.renew_gain) * assignment_cost(
            costs, ctrl.assigned
        )
        if ctrl._none_better(x, slots):
            skipped += 1
            assert not better
        else:
            computed += 1
    assert skipped and computed


# --- the flight log's lists -----------------------------------------------------------------
class Vehicle:
    def __init__(self, k: int) -> None:
        self.velocity = (0.1 * k, -0.2 * k, 0.0)
        self.telemetry = SimpleNamespace(
            mode="OFFBOARD",
            armed=True,
            geodetic=None,
            velocity=None,
            heading=None,
            battery=80.0,
            positions=k,
        )

    @property
    def mode(self) -> str:
        return self.telemetry.mode


def old_fields(ned, vehicles, commanded, step, phase, tracking: TrackingFigures):
    """The per-vehicle lists of a tick line as FlightRecorder.tick built them before."""
    n = len(vehicles)
    unknown = np.isnan(ned).any(axis=1)
    x = [None if u else p for u, p in zip(unknown, (ned * [1, 1, -1]).tolist(), strict=True)]
    v: list = [None] * n
    errors: list = [None] * n
    active = [False] * n
    for j, k in enumerate(commanded):
        v[k] = list(vehicles[k].velocity)
        active[k] = True
        if step is not None and j < len(step.errors):
            errors[k] = float(step.errors[j])
    if step is not None and phase in TRACKED_PHASES:
        tracking.add(str(phase), [e for e in errors if e is not None])
    return {"x": x, "v": v, "errors": errors, "active": active}


@pytest.mark.parametrize(
    "commanded",
    [list(range(6)), [0, 1, 2, 4, 5], [5, 3, 1], [], [2, 0, 1, 3, 4, 5]],
    ids=["all", "one-retired", "reordered", "none", "all-reordered"],
)
@pytest.mark.parametrize("with_step", [True, False])
def test_the_log_line_lists_are_as_before(tmp_path: Path, commanded, with_step) -> None:
    n = 6
    rng = np.random.default_rng(len(commanded))
    ned = rng.normal(0, 10, (n, 3))
    ned[4] = np.nan  # no position
    vehicles = [Vehicle(k) for k in range(n)]
    step = None
    if with_step:
        step = SimpleNamespace(
            errors=rng.uniform(0, 1, len(commanded) - (1 if len(commanded) > 3 else 0)),
            formation_error=1.5,
            leader=np.array([1.0, 2.0]),
            nominal=np.array([1.0, 2.5]),
            ctrl_phase=2,
            slots=None,
        )
    status = FlightStatus("t", vehicles=[VehicleStatus(k + 1, k) for k in range(n)])
    mission = SimpleNamespace(mqtt=None, flight=SimpleNamespace(telemetry_rate=10.0, rate=10.0))
    rec = FlightRecorder(mission, status, None)
    rec.log = FlightLog(
        tmp_path / "flight.jsonl",
        {
            "mission": "t",
            "method": "mapf-assigned",
            "units": "si",
            "sysids": list(range(1, n + 1)),
            "offsets": [[0.0, 0.0]] * n,
            "tolerance": 0.5,
            "origin": [0.0, 0.0, 0.0],
            "obstacles": [],
        },
    )
    states = [VehicleState.CONTROLLED] * n
    rec.tick(
        TickRecord(0.5, 1.0, Phase.TRAJECTORY, vehicles, states, commanded, ned, step, 1.0, 0.7)
    )
    rec.log.close()
    line = json.loads((tmp_path / "flight.jsonl").read_text().splitlines()[1])
    tracking = TrackingFigures()
    want = old_fields(ned, vehicles, commanded, step, Phase.TRAJECTORY, tracking)
    assert {k: line[k] for k in want} == json.loads(json.dumps(want))
    assert rec.tracking.summary() == tracking.summary()
    rows = status.vehicles
    assert rows[4].position is None
    assert rows[0].position == (float(ned[0, 0]), float(ned[0, 1]), float(-ned[0, 2]))
    for k, r in enumerate(rows):
        assert r.setpoint == (None if want["v"][k] is None else tuple(want["v"][k]))
        assert r.error == want["errors"][k]


# --- a whole flight both ways ---------------------------------------------------------------
@pytest.fixture
def bench_tick():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_tick

        yield bench_tick
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_a_flight_decides_and_logs_the_same_with_the_dense_computations(
    bench_tick, monkeypatch
) -> None:
    """The synthetic N = 100 flight (a stale tick, a lost vehicle, a pilot's takeover),
    once with the fast paths and once with the dense matrices and every renewal's
    Hungarian method: the same decisions, steps, status rows and log lines."""
    scenario = [(100, 20.0, 160)]
    fast = bench_tick.run_record(scenario, 0.5, 7)
    monkeypatch.setattr(supervisor_mod, "CLOSEST_PAIR_DENSE_MAX", 10**9)
    monkeypatch.setattr(metrics, "TREE_MIN", 10**9)
    monkeypatch.setattr(MapfAssigned, "_none_better", lambda self, x, slots: False)
    dense = bench_tick.run_record(scenario, 0.5, 7)
    assert bench_tick.compare(dense, fast) is None
    notices = [x[0] for d in fast["n100"]["decisions"] for x in d["notices"]]
    assert {"stale", "vehicle-lost", "takeover"} <= set(notices)
