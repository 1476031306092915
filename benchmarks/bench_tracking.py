"""Formation tracking error of ``swarmctl fly`` on the SITL stand-in (issue 11).

Flies, in this process, the route of ``configs/px4-4.yaml`` / ``configs/ardupilot-4.yaml``
on the bundled stand-in with its default ``dynamics: calibrated`` velocity response
(each flavour's response fitted to its real firmware, ``docs/sitl.md``): a 2 × 2
rectangle, spacing 8 m, ``mapf-assigned``, formed 10 m north of the launch row and flown
around the 30 m square (leader from (10, 7.5) to (40, 7.5), (40, 37.5), (10, 37.5) and
back), held 5 s, landed. Each mission is generated here (not read from ``configs/``, so
that the benchmark stays the same when those files change) with a ``sitl:`` section:
the autopilot of the flavour, ``boot: fast`` (armable after 0.5 simulated s, no 41 s
ArduCopter boot), ``--speedup`` (4), vehicles that differ (powered on up to 2 s apart,
take-off climbs up to 30 % slower, both drawn from the run's seed), the vehicles standing at the configs' ``start``
(0, 0), (0, 5), (0, 10), (0, 15). Only loopback: the bridge's in-process SITL link is a
UDP socket on 127.0.0.1; the configs' real links are replaced by a loopback one that is
never opened. No tlog, no plots.

Speeds: the leader's route speed ``--speeds`` (default 1.5 m/s, the configs', and 4 m/s).
Everything that bounds speed is scaled by k = speed / 1.5 from the configs' values:

* ``limits.leader_speed_cap`` = 1.5 k (= the route speed: the formation centre never
  outruns it), ``limits.s_max`` = 2.0 k (the vehicles keep the configs' 1/3 of headroom
  to catch up: 5.33 m/s at 4 m/s; the stand-in's ``max_speed`` is 12 m/s);
* ``geofence.lookahead`` stays 2.0 s: the predicted excursion, command × lookahead,
  already grows with the command (4 → 10.7 m), more than the stopping distance from
  5.33 m/s (ArduCopter, 2.36 m/s² after 0.2 s of dead time: about 7 m). The fence
  polygon and radius grow instead by that extra excursion, (s_max − 2.0) × lookahead
  rounded up (7 m at 4 m/s), so that the configs' 13 m of room beyond every slot
  remains beyond the prediction;
* everything else as in the configs (``min_separation`` 2.5 m with 3 m layers,
  ``tolerance`` 1 m, 20 Hz, ``max_time`` 300 s, ``hold_at_end`` 5 s; ArduPilot 10 Hz
  position telemetry and ``stale_after`` 1 s).

Per flight it reports the true trajectory error (``TruthSpy``: the stand-in's true
positions against the slots at each tick, the same quantity for any version of the
bridge), and from the flight log's ``tick`` lines (so the same script measures the code
before issue 11, whose summary has no ``tracking``): for the
phases ``form``, ``trajectory`` and ``hold`` (``gather`` in the JSON), p50 / p95 / max of
every commanded vehicle's distance to its slot (the ticks' ``errors``, nulls dropped,
ticks with a control step: ``ctrl_phase`` ≠ 0), nearest-rank percentiles
(numpy ``method="inverted_cdf"``); the time to form (the log's ``formed`` event, vehicle s
since control start); the smallest separation under control; every failsafe event
(``geofence``, ``separation``, ``stream-gap``, ``stale``, ``vehicle-lost``, ``takeover``,
``error``, ``not-landed``) and the outcome (the ``end`` event). A table, then one JSON
line per flight (and, with ``--repeat``, per flavour and speed the median over the runs).

    python benchmarks/bench_tracking.py                          # 2 flavours × 2 speeds
    python benchmarks/bench_tracking.py --repeat 3 --speeds 1.5 4 --speedup 4
    python benchmarks/bench_tracking.py --flavours px4 --keep runs/bench-tracking
    PYTHONPATH=/work/before python benchmarks/bench_tracking.py  # another checkout's swarmctl

The script prints the ``swarmctl`` package it imported: run it from the repository root
with the checkout to measure first on ``PYTHONPATH`` (the installed editable package
comes after ``PYTHONPATH``; ``python -c`` or ``-m`` from the root would put the root first).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

# Last, not first: a checkout on PYTHONPATH (the "before" code) must win over this one.
sys.path.append(str(Path(__file__).resolve().parent.parent))

import swarmctl
from swarmctl import simtime
from swarmctl.cli import freeze_gc_at_control
from swarmctl.fly.errors import FlightError
from swarmctl.fly.flight import Flight
from swarmctl.fly.plan import prepare_flight
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn

PHASES = ("gather", "form", "trajectory", "hold")
SHOWN = ("form", "trajectory", "hold")
FAILSAFES = (
    "geofence",
    "separation",
    "stream-gap",
    "stale",
    "vehicle-lost",
    "takeover",
    "error",
    "not-landed",
)
BASE_SPEED = 1.5  # m/s: the configs' leader speed
BASE_S_MAX = 2.0  # m/s: the configs' limits.s_max

#: configs/px4-4.yaml and configs/ardupilot-4.yaml, as far as a SITL flight reads them.
BASE: dict[str, Any] = {
    "name": "bench-tracking",
    "units": "si",
    "formation": {"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0},
    "method": "mapf-assigned",
    "limits": {"s_max": BASE_S_MAX, "leader_speed_cap": BASE_SPEED},
    "tolerance": 1.0,
    "plant": {"F": [0, 0], "G": [[1, 0], [0, 1]]},
    "leader": {
        "start": [10, 7.5],
        "waypoints": [[40, 7.5], [40, 37.5], [10, 37.5], [10, 7.5]],
        "speed": BASE_SPEED,
        "start_when": "formed",
    },
    "start": {"positions": [[0, 0], [0, 5], [0, 10], [0, 15]]},
    "vehicles": {
        "links": ["udpin:127.0.0.1:14550"],  # never opened: the flight uses its in-process SITL
        "sysids": [1, 2, 3, 4],
        "connect_timeout": 30,
        "ready_timeout": 120,
    },
    "flight": {
        "altitude": 15.0,
        "layer_step": 3.0,
        "rate": 20,
        "max_climb": 1.0,
        "takeoff_timeout": 60,
        "max_time": 300,
        "hold_at_end": 5.0,
        "end": "land",
    },
    "geofence": {
        "polygon": [[-15, -15], [-15, 55], [60, 55], [60, -15]],
        "radius": 75,
        "min_altitude": 5.0,
        "max_altitude": 35.0,
        "lookahead": 2.0,
    },
    "failsafe": {
        "link_timeout": 3.0,
        "on_link_loss": "hold",
        "stale_after": 0.5,
        "min_separation": 2.5,
        "after_hold": "land",
        "hold_time": 5.0,
        "min_battery": 50,
        "max_home_distance": 20,
    },
    "log": {"tlog": False, "plots": False},
}


def power_on(seed: int, n: int) -> list[float]:
    """Each vehicle's power-on second: up to 2 s apart, drawn from ``seed``."""
    return [round(float(x), 2) for x in np.random.default_rng(seed).uniform(0, 2, n)]


def mission_data(
    flavour: str, speed: float, speedup: float, tracking: dict | None = None, seed: int = 0
) -> dict[str, Any]:
    """The mission of one flight (see the module docstring for the scaling)."""
    d = copy.deepcopy(BASE)
    d["name"] = f"bench-tracking-{flavour}-{speed:g}"
    d["vehicles"]["autopilot"] = flavour
    if flavour == "ardupilot":  # as configs/ardupilot-4.yaml
        d["flight"]["telemetry_rate"] = 10
        d["failsafe"]["stale_after"] = 1.0
    k = speed / BASE_SPEED
    d["leader"]["speed"] = speed
    d["limits"]["leader_speed_cap"] = BASE_SPEED * k
    d["limits"]["s_max"] = s_max = BASE_S_MAX * k
    g = d["geofence"]
    grow = max(0.0, math.ceil((s_max - BASE_S_MAX) * g["lookahead"]))
    # The fence is a rectangle about the origin: each corner moves `grow` further out.
    g["polygon"] = [
        [n + math.copysign(grow, n), e + math.copysign(grow, e)] for n, e in g["polygon"]
    ]
    g["radius"] = g["radius"] + grow
    d["sitl"] = {
        "autopilot": flavour,
        "speedup": speedup,
        "boot": "fast",
        "ready_after": 0.5,
        "seed": seed,  # the stand-in's draws (PX4's estimator error): one per run
        # Vehicles that differ (no clones): powered on up to 2 s apart and climbing at up
        # to 30 % below the model's rate, both drawn from the seed, so that every run is
        # another flight on both flavours (ArduCopter's loop has no random part).
        "power_on": power_on(seed, len(d["vehicles"]["sysids"])),
        "climb_spread": 0.3,
    }
    if tracking:  # e.g. {"velocity_filter": False}: issue 23's parts one at a time
        d["tracking"] = dict(tracking)
    return d


# --- reading a flight log (only what every version of it has) ---------------------------
def read_log(path: Path) -> tuple[list[dict], list[dict], dict | None]:
    """The tick and event lines and the summary of a flight log (a cut-short last line
    is dropped). Of the summary only keys every version has are read (``late_ticks``)."""
    ticks, events, summary = [], [], None
    lines = path.read_text().splitlines() if path.exists() else []
    for i, line in enumerate(lines):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise
        if obj.get("type") == "tick":
            ticks.append(obj)
        elif obj.get("type") == "event":
            events.append(obj)
        elif obj.get("type") == "summary":
            summary = obj
    return ticks, events, summary


def figures(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None, "samples": 0}
    a = np.asarray(values, dtype=float)
    p50, p95 = np.percentile(a, [50, 95], method="inverted_cdf")
    return {"p50": float(p50), "p95": float(p95), "max": float(a.max()), "samples": len(a)}


def analyse(path: Path) -> dict[str, Any]:
    """Tracking figures per phase, time to form, failsafes and outcome of one log."""
    ticks, events, summary = read_log(path)
    errors: dict[str, list[float]] = {p: [] for p in PHASES}
    seps = []
    for t in ticks:
        if t.get("ctrl_phase") and t.get("phase") in errors:
            errors[t["phase"]].extend(e for e in t["errors"] if e is not None)
            if t.get("min_separation") is not None:
                seps.append(t["min_separation"])
    formed = next((e for e in events if e["kind"] == "formed"), None)
    end = next((e for e in reversed(events) if e["kind"] == "end"), None)
    failsafes = [
        {"kind": e["kind"], "t": e.get("t"), "message": e.get("message", "")}
        for e in events
        if e["kind"] in FAILSAFES
    ]
    return {
        "phases": {p: figures(v) for p, v in errors.items()},
        "formed_at": None if formed is None else formed.get("t"),
        "min_separation": min(seps) if seps else None,
        "failsafes": failsafes,
        "outcome": None if end is None else end.get("outcome"),
        "landed": None if end is None else end.get("landed"),
        "ticks": len(ticks),
        "late_ticks": None if summary is None else summary.get("late_ticks"),
        # the route's flown over nominal time (formation feedback; absent before issue 23)
        "route": None if summary is None else (summary.get("tracking") or {}).get("route"),
    }


# --- the true error ------------------------------------------------------------------------
class TruthSpy:
    """The stand-in's true positions against the slots, at each control tick.

    The logged ``errors`` are the bridge's own view: a position ``age`` old compared with
    slots whose timing changed with issue 11 (before it: the slots of the leader already
    stepped a tick ahead). To compare two versions of the bridge on one quantity, this
    spy wraps ``FormationControl.step`` (the same in both) and, as each tick runs,
    measures every commanded vehicle's distance from its true position in the in-process
    stand-in (``Fleet.pos`` about its home) to the nearest slot of the leader at that
    tick. The stand-in runs in the same event loop, so its state is the tick's instant.
    """

    def __init__(self, flight: Flight) -> None:
        self.flight = flight
        self.errors: dict[str, list[float]] = {p: [] for p in PHASES}
        self.homes: np.ndarray | None = None
        self.worst_offset = 0.0  # truth vs the position the tick used: checks the mapping

    def __enter__(self) -> TruthSpy:
        from swarmctl.fly import formation_control as fcm

        self._cls, self._orig, spy = fcm.FormationControl, fcm.FormationControl.step, self

        def step(fc, t, x, *args, **kwargs):
            leader = fc.leader.position.copy()
            out = spy._orig(fc, t, x, *args, **kwargs)
            spy.record(fc, leader, x, out.phase)
            return out

        self._cls.step = step
        return self

    def __exit__(self, *exc) -> None:
        self._cls.step = self._orig

    def record(self, fc, leader: np.ndarray, x: np.ndarray, phase: str) -> None:
        f = self.flight
        if f.sitl is None or f.plan is None or phase not in self.errors:
            return
        if self.homes is None:
            h = f.sitl.homes
            self.homes = np.asarray(f.plan.frame.to_ned(h[:, 0], h[:, 1], h[:, 2]))[:, :2]
        idx = [f.vehicles[k].sysid - 1 for k in f.supervisor.commanded]
        truth = self.homes[idx] + f.sitl.fleet.pos[idx, :2]
        self.worst_offset = max(self.worst_offset, float(np.abs(truth - x).max()))
        slots = fc.formation.slots(leader)
        d = np.linalg.norm(truth[:, None, :] - slots[None, :, :], axis=-1).min(axis=1)
        self.errors[phase].extend(d.tolist())


# --- flying -------------------------------------------------------------------------------
async def _fly(mission, out: Path, truth: dict):
    flight = Flight(mission, out_dir=out, standin=BundledStandIn.of(mission))
    freeze_gc_at_control(flight.port)  # as swarmctl fly does
    with TruthSpy(flight) as spy:
        truth["spy"] = spy
        return await flight.run()


def fly_one(
    flavour: str,
    speed: float,
    speedup: float,
    out: Path,
    run: int = 1,
    tracking: dict | None = None,
) -> dict[str, Any]:
    data = mission_data(flavour, speed, speedup, tracking, seed=run - 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mission.json").write_text(json.dumps(data, indent=1))
    m = parse_mission(data)
    problems = prepare_flight(m, out / "mission.json")
    if problems:
        raise SystemExit(f"generated mission invalid: {problems}")
    wall = time.monotonic()
    error = None
    truth: dict = {}
    try:
        simtime.run(_fly(m, out, truth))  # the same flight on any machine
    except FlightError as exc:  # pre-flight, missing vehicles: the log says the rest
        error = f"{type(exc).__name__}: {exc}"
    row = {
        "flavour": flavour,
        "speed": speed,
        "run": run,
        "wall_s": round(time.monotonic() - wall, 1),
    }
    row.update(analyse(out / "flight.jsonl"))
    spy = truth.get("spy")
    if spy is not None:
        row["truth"] = {p: figures(v) for p, v in spy.errors.items()}
        # Truth and the bridge's position differ by the telemetry's age (and noise): a
        # large offset would mean the vehicles were matched to the wrong stand-in index.
        row["truth_offset_max"] = round(spy.worst_offset, 3)
    if error is not None:
        row["error"] = error
    headline(row)
    row["log"] = str(out / "flight.jsonl")
    return row


def headline(row: dict) -> None:
    """The figures of issue 23 side by side: the true trajectory error (the stand-in's
    true positions against the slots) and the bridge's logged one, and the route's
    flown over nominal time (None: a bridge without formation feedback)."""
    t = row.get("truth", {}).get("trajectory", {})
    row["true_p50"], row["true_p95"], row["true_max"] = t.get("p50"), t.get("p95"), t.get("max")
    lg = row["phases"]["trajectory"]
    row["logged_p50"], row["logged_p95"], row["logged_max"] = lg["p50"], lg["p95"], lg["max"]
    route = row.get("route")
    row["route_time_ratio"] = None if not route else route.get("ratio")


def _f(x: float | None, fmt: str = "5.2f") -> str:
    return "    -" if x is None else format(x, fmt)


def _triple(f: dict) -> str:
    return f"{_f(f['p50'])} {_f(f['p95'])} {_f(f['max'])}"


HEADER = (
    f"{'flavour':9s} {'v m/s':>5s} {'run':>3s}  {'outcome':13s} {'landed':6s} {'formed s':>8s}  "
    + "  ".join(f"{p + ' p50 p95 max (m)':>23s}" for p in SHOWN)
    + f"  {'true traj p50 p95 max':>21s}  {'route':>5s}  {'min sep':>7s} {'late':>4s}  failsafes"
)


def line(row: dict) -> str:
    fs = ", ".join(f"{f['kind']}@{_f(f['t'], '.1f').strip()}" for f in row["failsafes"]) or "none"
    return (
        f"{row['flavour']:9s} {row['speed']:5g} {row.get('run', '-')!s:>3s}  "
        f"{row['outcome'] or row.get('error', '?')[:13]!s:13s} {row['landed']!s:6s} "
        f"{_f(row['formed_at'], '8.1f')}  "
        + "  ".join(f"{_triple(row['phases'][p]):>23s}" for p in SHOWN)
        + f"  {_triple(row['truth']['trajectory']) if 'truth' in row else '-':>21s}"
        + f"  {_f(row.get('route_time_ratio'), '5.2f')}"
        + f"  {_f(row['min_separation'], '7.2f')} {row.get('late_ticks')!s:>4s}  {fs}"
    )


def medians(rows: list[dict]) -> dict[str, Any]:
    """The median of each figure over repeated runs of one flavour and speed."""

    def med(xs):
        xs = [x for x in xs if x is not None]
        return float(np.median(xs)) if xs else None

    return {
        "flavour": rows[0]["flavour"],
        "speed": rows[0]["speed"],
        "run": f"med{len(rows)}",
        "outcome": "/".join(sorted({str(r["outcome"]) for r in rows})),
        "landed": all(r["landed"] for r in rows),
        "late_ticks": sum(r["late_ticks"] or 0 for r in rows),
        "formed_at": med([r["formed_at"] for r in rows]),
        "min_separation": min(
            (r["min_separation"] for r in rows if r["min_separation"]), default=None
        ),
        "failsafes": [f for r in rows for f in r["failsafes"]],
        "phases": {
            p: {k: med([r["phases"][p][k] for r in rows]) for k in ("p50", "p95", "max", "samples")}
            for p in PHASES
        },
        "truth": {
            p: {
                k: med([r["truth"][p][k] for r in rows if "truth" in r])
                for k in ("p50", "p95", "max", "samples")
            }
            for p in PHASES
        },
        **{
            k: med([r.get(k) for r in rows])
            for k in (
                "true_p50",
                "true_p95",
                "true_max",
                "logged_p50",
                "logged_p95",
                "logged_max",
                "route_time_ratio",
            )
        },
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--flavours", nargs="+", default=["px4", "ardupilot"], choices=["px4", "ardupilot"]
    )
    p.add_argument("--speeds", nargs="+", type=float, default=[1.5, 4.0], help="leader m/s")
    p.add_argument("--speedup", type=float, default=4.0, help="SITL speedup (vehicle/wall time)")
    p.add_argument("--repeat", type=int, default=1, help="flights per flavour and speed")
    p.add_argument("--keep", metavar="DIR", help="keep the flight logs under DIR")
    p.add_argument(
        "--no-velocity-filter",
        action="store_true",
        help="the tracking law takes the reported velocity as it is (tracking.velocity_filter)",
    )
    p.add_argument(
        "--no-pacing", action="store_true", help="the route keeps its speed (tracking.pacing)"
    )
    p.add_argument(
        "--tracking",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="other tracking: fields of the mission, e.g. ratio=0.78",
    )
    a = p.parse_args()
    tracking: dict[str, Any] = {
        k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.tracking)
    }
    if a.no_velocity_filter:
        tracking["velocity_filter"] = False
    if a.no_pacing:
        tracking["pacing"] = False

    import pymavlink

    print(
        f"swarmctl from {Path(swarmctl.__file__).parent}; python {platform.python_version()}, "
        f"numpy {np.__version__}, pymavlink {pymavlink.__version__}, {os.cpu_count()} CPUs; "
        f"SITL calibrated dynamics, boot fast, speedup {a.speedup:g}",
        flush=True,
    )
    tmp = None
    if a.keep:
        root = Path(a.keep)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bench-tracking-")
        root = Path(tmp.name)
    rows: list[dict] = []
    groups: list[list[dict]] = []
    print(HEADER, flush=True)
    try:
        for flavour in a.flavours:
            for speed in a.speeds:
                group = []
                for run in range(1, a.repeat + 1):
                    out = root / f"{flavour}-{speed:g}-{run}"
                    row = fly_one(flavour, speed, a.speedup, out, run, tracking)
                    group.append(row)
                    rows.append(row)
                    print(line(row), flush=True)
                groups.append(group)
        if a.repeat > 1:
            print("medians over the runs:")
            for g in groups:
                print(line(medians(g)))
        for row in rows:
            print(json.dumps({"swarmctl": str(Path(swarmctl.__file__).parent), **row}))
        print("headline (issue 23): one line per flight")
        keys = ("flavour", "speed", "run", "true_p50", "true_p95", "true_max", "logged_p95")
        for row in rows:
            print(json.dumps({k: row.get(k) for k in (*keys, "route_time_ratio")}))
        if a.repeat > 1:
            for g in groups:
                print(json.dumps({"swarmctl": str(Path(swarmctl.__file__).parent), **medians(g)}))
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    main()
