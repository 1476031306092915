"""Flight cells: a cell of ``swarmctl sweep --flight`` is K flights of its mission on the
in-process SITL stand-in, each a row; the cell's figures aggregate the rows.

* **A flight** is :class:`swarmctl.fly.flight.Flight` on the cell's mission (its
  ``sitl.faults`` as swept), in a fresh event loop on simulated time
  (:func:`swarmctl.simtime.run`: the flight and its stand-in share one clock that
  moves only when both wait, so a cell's figures do not depend on how busy the
  workers are), with its own
  ``sitl.seed`` (:func:`flight_seed`: the stand-in's loss and delay draws), its log in
  ``<out>/flight-<k>/`` (``flight.jsonl``; no tlog, no figures).
* **Its row** (:func:`flight_row`, pure): success is ``formed and outcome == done and
  landed`` (the outcome ``done`` is "flew the route": the leader's trajectory ran out
  and the hold at its end was held), the failsafes that fired, the minimum separation
  over its control ticks, the time the bridge took to declare the cut vehicle lost, and
  whether a failure was *safe*: every armed vehicle ended on the ground or held by us,
  and no two vehicles came closer than ``failsafe.min_separation``.
* **A cell** (:func:`aggregate`, pure) counts them: success rate, failure reasons,
  the worst separation, detection time p50 and max, unsafe failures.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl import simtime

#: Event kinds that are a failsafe or a safety finding (swarmctl/fly/supervisor.py and
#: flight.py): the row lists the ones that fired, in the order they first did.
FAILSAFE_KINDS = (
    "vehicle-lost",
    "stale",
    "separation",
    "geofence",
    "stream-gap",
    "takeover",
    "max-time",
    "landing-layout",
    "held",
    "not-landed",
    "command-failed",
    "error",
)
#: Vehicle states at the end that are safe for a vehicle still in the air: ours, held.
HELD_STATES = ("holding",)
#: Default flights per cell and stand-in speedup of a flight cell.
DEFAULT_FLIGHTS = 10
DEFAULT_SPEEDUP = 10.0


def flight_seed(cell_seed: int, k: int) -> int:
    """Flight ``k``'s ``sitl.seed``: a stream of its own per (cell, flight), an int32."""
    state = np.random.SeedSequence([cell_seed, k]).generate_state(1, np.uint32)[0]
    return int(state) & 0x7FFFFFFF


def flight_mission(data: Mapping[str, Any], seed: int, speedup: float | None) -> dict:
    """The mapping of one flight: the cell's mission, its seed, the speedup, lean logs."""
    m = json.loads(json.dumps(dict(data)))
    sitl = m.setdefault("sitl", {})
    sitl["seed"] = seed
    if speedup is not None:
        sitl["speedup"] = speedup
    log = m.setdefault("log", {})
    log.update(tlog=False, plots=False)
    log.pop("dir", None)
    return m


@dataclass(frozen=True)
class FlightFacts:
    """What one flight produced, as plain data (what :func:`flight_row` judges)."""

    outcome: str
    formed: bool
    landed: bool
    #: Events as ``{"kind", "message", "sysid", "t"}`` in order.
    events: list[dict]
    #: Each armed vehicle at the end: ``{"sysid", "state", "landed", "where", ...}``.
    vehicles: list[dict]
    #: Over the control ticks (m); None if control never ticked.
    min_separation: float | None
    #: failsafe.min_separation of the mission (m; 0: off).
    separation_limit: float
    #: The cut: ``(vehicle, when it began in stand-in simulated s)``, the time None if it
    #: never began (control never started); None without a cut.
    cut: tuple[int, float | None] | None = None
    #: Stand-in simulated time (s) of each "vehicle-lost" event, by its vehicle.
    lost_at: dict[int, float] = field(default_factory=dict)
    #: Stand-in simulated time (s) when formation control started.
    control_at: float | None = None
    wall_s: float = 0.0
    #: Control ticks, and those that ran late (an overloaded machine shows here first).
    ticks: int = 0
    late_ticks: int = 0


def flight_row(f: FlightFacts) -> dict:
    """One flight's row: success, the failsafes, separation, detection, safe or not."""
    success = f.outcome == "done" and f.formed and f.landed
    fired = list(dict.fromkeys(e["kind"] for e in f.events if e["kind"] in FAILSAFE_KINDS))
    first = next((e for e in f.events if e["kind"] in FAILSAFE_KINDS), None)
    breach = any(e["kind"] == "separation" for e in f.events) or (
        f.separation_limit > 0
        and f.min_separation is not None
        and f.min_separation < f.separation_limit
    )
    unsafe_vehicles = [
        v["sysid"] for v in f.vehicles if not v["landed"] and v["state"] not in HELD_STATES
    ]
    detection = None
    if f.cut is not None and f.cut[1] is not None and f.cut[0] in f.lost_at:
        detection = round(f.lost_at[f.cut[0]] - f.cut[1], 3)
    reason = None
    if not success:
        why = f.outcome if f.formed else f"{f.outcome}, formation not reached"
        if f.outcome == "done" and not f.landed:
            why = "done, not all landed"
        reason = why if first is None else f"{why}: {first['kind']}: {first['message']}"
    return {
        "success": success,
        "outcome": f.outcome,
        "formed": f.formed,
        "landed": f.landed,
        "failsafes": fired,
        "reason": reason,
        "min_separation": None if f.min_separation is None else round(f.min_separation, 3),
        "separation_breach": breach,
        "detection_s": detection,
        "control_at": _round(f.control_at, 2),
        "cut_at": None if f.cut is None else _round(f.cut[1], 2),
        "not_down": unsafe_vehicles,
        "failed_safe": None if success else (not breach and not unsafe_vehicles),
        "ticks": f.ticks,
        "late_ticks": f.late_ticks,
        "wall_s": round(f.wall_s, 2),
    }


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None else round(x, digits)


def reason_key(row: Mapping[str, Any]) -> str:
    """A failure's reason without the particulars (counted per cell): the outcome and
    the first failsafe's kind."""
    if row["success"]:
        return "success"
    first = row["failsafes"][0] if row["failsafes"] else None
    return row["outcome"] if first is None else f"{row['outcome']}: {first}"


def _percentile(xs: Sequence[float], q: float) -> float | None:
    return None if not xs else round(float(np.percentile(xs, q)), 3)


def aggregate(rows: Sequence[Mapping[str, Any]]) -> dict:
    """A cell's figures over its flights."""
    n = len(rows)
    ok = sum(bool(r["success"]) for r in rows)
    seps = [r["min_separation"] for r in rows if r["min_separation"] is not None]
    det = [r["detection_s"] for r in rows if r["detection_s"] is not None]
    failed = [r for r in rows if not r["success"]]
    reasons = Counter(reason_key(r) for r in failed)
    return {
        "flights": n,
        "successes": ok,
        "success_rate": ok / n if n else None,
        "failure_reasons": dict(reasons.most_common()),
        "failed_safe": sum(bool(r["failed_safe"]) for r in failed),
        "failed_unsafe": sum(not r["failed_safe"] for r in failed),
        "separation_breaches": sum(bool(r["separation_breach"]) for r in rows),
        "min_separation_min": min(seps) if seps else None,
        "detection_p50": _percentile(det, 50),
        "detection_max": max(det) if det else None,
        "detected": len(det),
        "late_ticks": sum(r.get("late_ticks", 0) for r in rows),
        "wall_time_s": round(sum(r["wall_s"] for r in rows), 2),
    }


# --- flying -------------------------------------------------------------------------


def min_separation_of(log: Path) -> float | None:
    """The smallest ``min_separation`` of the control ticks in ``flight.jsonl``."""
    if not log.exists():
        return None
    best = None
    with open(log, encoding="utf-8") as f:
        for line in f:
            if '"tick"' not in line:
                continue
            rec = json.loads(line)
            sep = rec.get("min_separation")
            if rec.get("type") == "tick" and sep is not None:
                best = sep if best is None else min(best, sep)
    return best


def _events(events: Iterable[Any]) -> list[dict]:
    return [{"kind": e.kind, "message": e.message, "sysid": e.sysid, "t": e.t} for e in events]


async def _fly(mission: Any, source: str, out_dir: Path) -> FlightFacts:
    from swarmctl.fly.events import EventBus
    from swarmctl.fly.flight import Flight
    from swarmctl.standin import BundledStandIn

    bus = EventBus()
    standin = BundledStandIn.of(mission)
    flight = Flight(mission, Path(source), standin=standin, out_dir=out_dir, bus=bus)
    lost_at: dict[int, float] = {}
    control_at: list[float] = []

    def on_event(e: Any) -> None:
        """The stand-in's clock when it happened: the cut is on that clock."""
        sitl = flight.sitl
        if sitl is None:
            return
        if e.kind == "vehicle-lost" and isinstance(e.sysid, int):
            lost_at.setdefault(e.sysid, sitl.sim_time)
        elif e.kind == "control" and not control_at:
            control_at.append(sitl.sim_time)

    bus.subscribe(on_event)
    t0 = time.perf_counter()
    result = await flight.run()
    wall = time.perf_counter() - t0
    faults = mission.sitl.faults
    cut = (
        None if faults.cut is None else (faults.cut.vehicle, _cut_began(flight, faults.cut.vehicle))
    )
    return FlightFacts(
        outcome=str(result.outcome),
        formed=result.formed,
        landed=result.landed,
        events=_events(result.events),
        vehicles=[v.to_dict() for v in result.vehicles],
        min_separation=min_separation_of(out_dir / "flight.jsonl"),
        separation_limit=mission.failsafe.min_separation,
        cut=cut,
        lost_at=lost_at,
        control_at=control_at[0] if control_at else None,
        wall_s=wall,
        ticks=result.ticks,
        late_ticks=result.late_ticks,
    )


def _cut_began(flight: Any, vehicle: int) -> float | None:
    """When the stand-in cut ``vehicle`` (1-based, mission order), on its clock: the
    window it anchored at the vehicle's first setpoint; None if it never did."""
    k = vehicle - 1
    for sitl in flight.sitls:
        if k < len(sitl.vehicles):
            cuts = sitl.vehicles[k].faults.cuts
            return float(cuts[-1][0]) if cuts else None
        k -= len(sitl.vehicles)
    return None


def fly_once(data: Mapping[str, Any], source: str, out_dir: Path) -> dict:
    """Fly the mission mapping ``data`` once, in a fresh event loop; its row.

    A flight that raises (no vehicles, a refused pre-flight) is a failed row with the
    error as its reason, not a failed cell: the other flights still count."""
    from swarmctl.fly.plan import prepare_flight
    from swarmctl.mission.load import parse_mission

    mission = parse_mission(dict(data), source)
    problems = prepare_flight(mission, Path(source))
    if problems:
        raise ValueError(f"{source}: " + "; ".join(f"{k}: {m}" for k, m in problems))
    t0 = time.perf_counter()
    try:
        facts = simtime.run(_fly(mission, source, out_dir))
    except Exception as exc:  # the flight's own errors (MissingVehicles, PreflightFailed)
        facts = FlightFacts(
            outcome="error",
            formed=False,
            landed=True,
            events=[{"kind": "error", "message": f"{type(exc).__name__}: {exc}"}],
            vehicles=[],
            min_separation=None,
            separation_limit=mission.failsafe.min_separation,
            wall_s=time.perf_counter() - t0,
        )
    return flight_row(facts)


def fly_cell(
    data: Mapping[str, Any],
    seed: int,
    flights: int,
    speedup: float | None,
    out: Path,
    source: str,
) -> dict:
    """K flights of one cell, one after the other; the aggregate and every row."""
    rows = []
    for k in range(flights):
        s = flight_seed(seed, k)
        row = fly_once(flight_mission(data, s, speedup), source, out / f"flight-{k}")
        rows.append({"flight": k, "seed": s, **row})
    return {**aggregate(rows), "rows": rows}


__all__ = [
    "DEFAULT_FLIGHTS",
    "DEFAULT_SPEEDUP",
    "FlightFacts",
    "aggregate",
    "flight_row",
    "flight_seed",
    "fly_cell",
]
