"""The bridge's per-tick compute, without any I/O: supervisor, formation control, log line.

Builds the compute objects of a real flight exactly as ``swarmctl.fly.flight.Flight``
does (``build_plan``, ``FormationControl``, ``Supervisor`` with the flight's ``Policy``,
``FlightRecorder`` writing a temporary ``flight.jsonl``) for the mission of
``benchmarks/bench_bridge.py`` (copied here: a grid of N, ``mapf-assigned``, s_max 3,
the leader at a constant velocity; PX4's velocity loop), then flies it in closed loop on synthetic
snapshots: the vehicles follow their commands (an ideal velocity loop plus noise), are
all armed, in the velocity mode, with fresh ages. Each tick times
``Supervisor.decide`` (of which ``FormationControl.step``) and ``FlightRecorder.tick``
(of which the log line's JSON).

    python benchmarks/bench_tick.py                    # N = 100, 250, 1000: a table
    python benchmarks/bench_tick.py -n 100 -n 1000 --ticks 200 --json
    python benchmarks/bench_tick.py --record /tmp/tick_ref.pkl   # fixed-seed outputs
    python benchmarks/bench_tick.py --compare /tmp/tick_ref.pkl  # the same, exactly?

``--record`` / ``--compare`` run fixed-seed scenarios (N = 100 for 200 ticks with a
stale tick and a pilot's takeover, and N = 1000 for 100 ticks) with a deterministic
clock, and keep every output: each decision (targets, velocities, notices, phases,
separation, outcome), each control step, the status rows and every log line. A
compare fails on the first difference (bit for bit).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import pickle
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from bench_bridge import mission_dict

from swarmctl.fly import recording as recording_mod
from swarmctl.fly.events import FlightStatus, VehicleStatus
from swarmctl.fly.formation_control import FormationControl
from swarmctl.fly.plan import build_plan
from swarmctl.fly.recording import FlightRecorder, TickRecord
from swarmctl.fly.supervisor import Policy, Snapshot, Supervisor
from swarmctl.link.dialects import Px4
from swarmctl.link.frames import SharedFrame
from swarmctl.mission.load import parse_mission
from swarmctl.record import flightlog as flightlog_mod

ORIGIN = (47.397742, 8.545594, 488.0)


# --- the flight's compute objects ---------------------------------------------------------
class FakeTelemetry:
    def __init__(self) -> None:
        self.mode = Px4.velocity_mode
        self.armed = True
        self.geodetic: tuple[float, float, float] | None = None
        self.velocity: tuple[float, float, float] | None = None
        self.battery: float | None = 90.0
        self.heading: float | None = None
        self.positions = 0


class FakeVehicle:
    """What the recorder reads of a ``Vehicle``: the setpoint, the mode, the telemetry."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.id = sysid
        self.telemetry = FakeTelemetry()
        self.velocity = (0.0, 0.0, 0.0)

    @property
    def mode(self) -> str:
        return self.telemetry.mode

    def send_velocity(self, north: float, east: float, down: float) -> None:
        self.velocity = (float(north), float(east), float(down))


def launch_at_slots(offsets: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Launch spots: the formation's slots about a corner of the field, plus 0.3 m noise."""
    ne = offsets[:, :2] - offsets[:, :2].min(axis=0) + [10.0, 10.0]
    return ne + rng.normal(0.0, 0.3, ne.shape)


#: The most vehicles one MAVLink network holds (system ids 1..254, the schema's limit).
NETWORK_MAX = 250


def _mission(n: int, rate: float, min_separation: float):
    """bench_bridge's mission; above NETWORK_MAX vehicles, as that many networks of equal
    size as it takes (``vehicles.networks``: the links are never opened here)."""
    links = ["udpin:127.0.0.1:24550"]
    k = math.ceil(n / NETWORK_MAX)
    networks = None if k == 1 else [[f"udpin:127.0.0.1:{24550 + j}"] for j in range(k)]
    return parse_mission(mission_dict(n, rate, links, min_separation, networks))


class Bench:
    """One flight's compute objects and its synthetic swarm."""

    def __init__(
        self,
        n: int,
        rate: float,
        min_separation: float,
        seed: int,
        out_dir: Path,
        noise: float = 0.05,
    ) -> None:
        self.n, self.rate = n, rate
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        mission = _mission(n, rate, min_separation)
        self.mission = mission
        frame = SharedFrame(*ORIGIN)
        launch = launch_at_slots(mission.formation.build().offsets, self.rng)
        self.plan = plan = build_plan(mission, frame, launch.mean(axis=0), Px4.velocity_loop)
        fl, fs = mission.flight, mission.failsafe
        cap = plan.setup.leader.speed_cap
        policy = Policy(
            failsafe=fs,
            sysids=tuple(range(1, n + 1)),
            velocity_mode=(Px4.velocity_mode,) * n,
            setpoint_timeout=np.full(n, Px4.setpoint_timeout),
            altitudes=plan.altitudes,
            rate=fl.rate,
            max_time=fl.max_time,
            altitude_gain=fl.altitude_gain,
            max_climb=fl.max_climb,
            geofence=plan.geofence,
            dim=plan.dim,
            launch=launch.copy(),
            layout_speed=min(mission.leader.speed or cap, cap),
            tolerance=mission.tolerance,
        )
        self.supervisor = Supervisor(policy)
        self.control = FormationControl(plan.setup, fl.hold_at_end, max(fs.min_separation, 1.0))
        self.supervisor.start_control(self.control)
        self.vehicles = [FakeVehicle(k + 1) for k in range(n)]
        self.status = FlightStatus(mission.name)
        self.status.vehicles = [VehicleStatus(k + 1, k, "px4") for k in range(n)]
        self.recorder = FlightRecorder(mission, self.status, out_dir)
        self.recorder.open_log(
            {
                "mission": mission.name,
                "method": mission.method,
                "units": mission.units,
                "sysids": list(range(1, n + 1)),
                "offsets": plan.setup.formation.offsets.tolist(),
                "tolerance": mission.tolerance,
                "origin": list(ORIGIN),
                "obstacles": [],
                "rate": fl.rate,
                "started": "2026-01-01T00:00:00.000+00:00",
            }
        )
        alt = plan.altitudes
        self.ned = np.column_stack([launch, -alt + self.rng.normal(0, 0.05, n)])
        self.vel = np.zeros((n, 3))
        self.k = 0
        # Per-vehicle overrides for scripted events.
        self.mode = [Px4.velocity_mode] * n

    def snapshot(self) -> Snapshot:
        n, rng, period = self.n, self.rng, 1.0 / self.rate
        t = self.k * period
        measured = self.vel + rng.normal(0.0, 0.02, (n, 3))
        mode = tuple(self.mode)
        return Snapshot(
            t=t,
            since_last_tick=0.0 if self.k == 0 else period,
            rate=1.0,
            ned=self.ned.copy(),
            has_fix=np.ones(n, dtype=bool),
            position_age=rng.uniform(0.0, period, n),
            heard_age=rng.uniform(0.0, 0.5, n),
            armed=np.ones(n, dtype=bool),
            in_velocity_mode=np.array([m == Px4.velocity_mode for m in mode]),
            mode=mode,
            relative_altitude=-self.ned[:, 2] + rng.normal(0.0, 0.02, n),
            stream_gap=np.full(n, period) + rng.uniform(0.0, 0.01, n),
            velocity=measured,
        )

    def apply(self, d) -> None:
        """The shell's part of a tick: the setpoints go out (to the fake vehicles)."""
        for j, k in enumerate(d.targets):
            n, e, down = d.velocity[j]
            self.vehicles[k].send_velocity(n, e, down)

    def advance(self) -> None:
        """The swarm flies its setpoints for one period (ideal loop plus noise)."""
        period = 1.0 / self.rate
        cmd = np.array([v.velocity for v in self.vehicles])
        self.vel = cmd
        self.ned = self.ned + cmd * period + self.rng.normal(0.0, self.noise * period, (self.n, 3))
        for v, p in zip(self.vehicles, self.ned, strict=True):
            v.telemetry.positions += 1
            v.telemetry.geodetic = (float(p[0]), float(p[1]), float(-p[2]))
            v.telemetry.velocity = tuple(float(c) for c in v.velocity)
        self.k += 1

    def close(self) -> None:
        self.recorder.close({"ticks": self.recorder.ticks})


# --- timing -------------------------------------------------------------------------------
class Timed:
    """Wraps a callable and accumulates its time (per call) into a list."""

    def __init__(self, fn: Any, sink: list[float]) -> None:
        self.fn, self.sink = fn, sink

    def __call__(self, *a: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **kw)
        finally:
            self.sink.append(time.perf_counter() - t0)


def run_timed(n: int, rate: float, ticks: int, warmup: int, min_sep: float, seed: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-tick-") as tmp:
        b = Bench(n, rate, min_sep, seed, Path(tmp))
        step_t: list[float] = []
        dumps_t: list[float] = []
        b.control.step = Timed(b.control.step, step_t)  # type: ignore[method-assign]
        orig_dumps = flightlog_mod.dumps
        flightlog_mod.dumps = Timed(orig_dumps, dumps_t)
        decide_t, rec_t = [], []
        phases: dict[str, int] = {}
        try:
            for k in range(warmup + ticks):
                snap = b.snapshot()
                if k == warmup:
                    step_t.clear()
                    dumps_t.clear()
                t0 = time.perf_counter()
                d = b.supervisor.decide(snap)
                t1 = time.perf_counter()
                b.apply(d)
                t2 = time.perf_counter()
                if d.log_phase is not None:
                    b.recorder.tick(
                        TickRecord(
                            snap.t,
                            snap.t,
                            d.log_phase,
                            b.vehicles,
                            b.supervisor.states,
                            b.supervisor.commanded,
                            snap.ned,
                            d.step,
                            None,
                            d.separation,
                            snap.rate,
                        )
                    )
                t3 = time.perf_counter()
                if d.outcome is not None:
                    raise RuntimeError(f"N={n}: the flight ended at tick {k}: {d.outcome}")
                if k >= warmup:
                    decide_t.append(t1 - t0)
                    rec_t.append(t3 - t2)
                    phases[str(d.log_phase)] = phases.get(str(d.log_phase), 0) + 1
                b.advance()
        finally:
            flightlog_mod.dumps = orig_dumps
            b.close()
        size = (Path(tmp) / "flight.jsonl").stat().st_size
    us = 1e6

    def stats(x: list[float]) -> tuple[float, float, float]:
        return statistics.median(x) * us, min(x) * us, statistics.fmean(x) * us

    dec_med, dec_min, dec_mean = stats(decide_t)
    stp_med, stp_min, stp_mean = stats(step_t)
    rec_med, rec_min, rec_mean = stats(rec_t)
    js_med, js_min, js_mean = stats(dumps_t)
    total = dec_med + rec_med
    total_mean = dec_mean + rec_mean
    worst = max(a + b for a, b in zip(decide_t, rec_t, strict=True)) * us
    return {
        "n": n,
        "rate": rate,
        "ticks": ticks,
        "warmup": warmup,
        "phases": phases,
        "decide_us": round(dec_med, 1),
        "decide_min_us": round(dec_min, 1),
        "decide_mean_us": round(dec_mean, 1),
        "decide_max_us": round(max(decide_t) * us, 1),
        "step_us": round(stp_med, 1),
        "step_min_us": round(stp_min, 1),
        "step_mean_us": round(stp_mean, 1),
        "step_max_us": round(max(step_t) * us, 1),
        "supervisor_own_us": round(dec_med - stp_med, 1),
        "record_us": round(rec_med, 1),
        "record_min_us": round(rec_min, 1),
        "record_mean_us": round(rec_mean, 1),
        "record_max_us": round(max(rec_t) * us, 1),
        "json_us": round(js_med, 1),
        "json_min_us": round(js_min, 1),
        "json_mean_us": round(js_mean, 1),
        "total_us": round(total, 1),
        "total_mean_us": round(total_mean, 1),
        "worst_us": round(worst, 1),
        "core_pct": round(total * rate / 1e4, 2),
        "core_pct_mean": round(total_mean * rate / 1e4, 2),
        "log_bytes_per_tick": round(size / max(1, ticks + warmup)),
    }


# --- fixed-seed outputs for the equivalence check ------------------------------------------
class FakeTime:
    """A deterministic ``time`` for the recorder and the log (wall and latency fields)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def time(self) -> float:
        self.now += 0.001
        return self.now

    def monotonic(self) -> float:
        self.now += 0.001
        return self.now

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


def _decision_record(d) -> dict:
    step = d.step
    out = {
        "targets": np.asarray(d.targets).copy(),
        "velocity": np.asarray(d.velocity).copy(),
        "retired": list(d.retired),
        "notices": [(x.kind, x.message, x.level, x.sysid, repr(x.data)) for x in d.notices],
        "phase": None if d.phase is None else str(d.phase),
        "log_phase": None if d.log_phase is None else str(d.log_phase),
        "separation": d.separation,
        "outcome": None if d.outcome is None else str(d.outcome),
        "late": d.late,
        "step": None,
    }
    if step is not None:
        out["step"] = {
            "v": np.asarray(step.v).copy(),
            "errors": np.asarray(step.errors).copy(),
            "formation_error": step.formation_error,
            "reached": step.reached,
            "phase": step.phase,
            "ctrl_phase": step.ctrl_phase,
            "leader": np.asarray(step.leader).copy(),
            "nominal": np.asarray(step.nominal).copy(),
            "done": step.done,
        }
    return out


def _status_record(st: FlightStatus) -> tuple:
    rows = tuple(
        (r.state, r.mode, r.armed, r.position, r.setpoint, r.error, r.geodetic, r.velocity)
        for r in st.vehicles
    )
    return (st.t, st.ticks, st.formation_error, st.min_separation, st.leader, rows)


#: Scripted events of the N = 100 scenario: tick -> what happens.
def _script(b: Bench, k: int, snap: Snapshot) -> Snapshot:
    from dataclasses import replace

    if k == 30:  # one stale position: a stale hold for a tick
        age = snap.position_age.copy()
        age[3] = 1.0
        snap = replace(snap, position_age=age)
    if k == 60:  # a lost vehicle (no position for the link timeout), heard again after
        age = snap.position_age.copy()
        age[5] = 5.0
        snap = replace(snap, position_age=age)
    if k == (140 if b.n <= 250 else 80):  # a pilot takes vehicle 8 over: a foreign obstacle
        b.mode[7] = "POSCTL"
        snap = replace(
            snap,
            in_velocity_mode=np.array([m == Px4.velocity_mode for m in b.mode]),
            mode=tuple(b.mode),
        )
    return snap


def run_record(scenarios: list[tuple[int, float, int]], min_sep: float, seed: int) -> dict:
    fake = FakeTime()
    saved = (recording_mod.time, flightlog_mod.time, recording_mod.timebase)
    recording_mod.time = fake  # type: ignore[assignment]
    flightlog_mod.time = fake  # type: ignore[assignment]
    recording_mod.timebase = SimpleNamespace(now=fake.monotonic)  # type: ignore[assignment]
    out: dict[str, Any] = {}
    try:
        for n, rate, ticks in scenarios:
            with tempfile.TemporaryDirectory(prefix="bench-tick-rec-") as tmp:
                b = Bench(n, rate, min_sep, seed, Path(tmp))
                decisions, status = [], []
                for k in range(ticks):
                    snap = _script(b, k, b.snapshot())
                    d = b.supervisor.decide(snap)
                    b.apply(d)
                    if d.log_phase is not None:
                        b.recorder.tick(
                            TickRecord(
                                snap.t,
                                snap.t * 1.0001 + 5.0,
                                d.log_phase,
                                b.vehicles,
                                b.supervisor.states,
                                b.supervisor.commanded,
                                snap.ned,
                                d.step,
                                None if k % 7 == 3 else snap.t + 5.01,
                                d.separation,
                                snap.rate,
                            )
                        )
                    decisions.append(_decision_record(d))
                    status.append(_status_record(b.status))
                    if d.outcome is not None:
                        break
                    b.advance()
                summary = {
                    "tracking": b.recorder.tracking.summary(),
                    "states": [str(s) for s in b.supervisor.states],
                    "commanded": list(b.supervisor.commanded),
                }
                b.close()
                lines = (Path(tmp) / "flight.jsonl").read_text().splitlines()
            out[f"n{n}"] = {
                "decisions": decisions,
                "status": status,
                "lines": lines,
                "summary": summary,
            }
    finally:
        recording_mod.time, flightlog_mod.time, recording_mod.timebase = saved
    return out


def _equal(a: Any, b: Any, where: str) -> str | None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype:
            return f"{where}: shape/dtype {a.shape} {a.dtype} != {b.shape} {b.dtype}"
        if not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
            return f"{where}: arrays differ (max |diff| {np.nanmax(np.abs(a - b))})"
        return None
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            r = _equal(a[k], b[k], f"{where}.{k}")
            if r:
                return r
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return f"{where}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            r = _equal(x, y, f"{where}[{i}]")
            if r:
                return r
        return None
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return None
    if type(a) is not type(b) or a != b:
        return f"{where}: {a!r:.200} != {b!r:.200}"
    return None


def compare(ref: dict, new: dict) -> str | None:
    return _equal(ref, new, "run")


SCENARIOS = [(100, 20.0, 200), (1000, 10.0, 100)]


# --- command line -------------------------------------------------------------------------
def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("-n", type=int, action="append", help="swarm sizes (default 100 250 1000)")
    p.add_argument("--ticks", type=int, default=200, help="measured ticks per size")
    p.add_argument("--warmup", type=int, default=120, help="ticks flown before measuring")
    p.add_argument("--min-separation", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="only the JSON lines")
    p.add_argument("--record", type=Path, help="write the fixed-seed outputs here (pickle)")
    p.add_argument("--compare", type=Path, help="compare the fixed-seed outputs with these")
    a = p.parse_args()

    if a.record or a.compare:
        new = run_record(SCENARIOS, a.min_separation, a.seed)
        if a.record:
            a.record.write_bytes(pickle.dumps(new))
            ticks = {k: len(v["decisions"]) for k, v in new.items()}
            print(f"recorded {ticks} to {a.record}")
        if a.compare:
            ref = pickle.loads(a.compare.read_bytes())
            diff = compare(ref, new)
            if diff:
                print(f"DIFFERENT: {diff}")
                return 1
            print(f"identical to {a.compare}")
        return 0

    sizes = a.n or [100, 250, 1000]
    rows = []
    for n in sizes:
        rate = 20.0 if n <= 250 else 10.0
        rows.append(run_timed(n, rate, a.ticks, a.warmup, a.min_separation, a.seed))
    if not a.json:
        head = (
            f"{'N':>5} {'Hz':>4} {'decide':>9} {'(step)':>9} {'(own)':>9} {'record':>9} "
            f"{'(json)':>9} {'total':>9} {'mean':>9} {'worst':>9} {'core %':>7}  µs per tick "
            "(median; mean and worst decide+record: incl. renewals and status rebuilds)"
        )
        print(head)
        for r in rows:
            print(
                f"{r['n']:>5} {r['rate']:>4g} {r['decide_us']:>9.0f} {r['step_us']:>9.0f} "
                f"{r['supervisor_own_us']:>9.0f} {r['record_us']:>9.0f} {r['json_us']:>9.0f} "
                f"{r['total_us']:>9.0f} {r['total_mean_us']:>9.0f} {r['worst_us']:>9.0f} "
                f"{r['core_pct_mean']:>7.2f}"
            )
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
