"""How many vehicles fly through one shared SiK radio (issue 25).

N = 1, 2, 4, 8, 16 PX4 vehicles of the stand-in behind one shared simulated SiK radio
(``sitl.radio``, docs/sitl.md "A SiK radio") at 64 kbit/s with ECC, 64 kbit/s without,
and 250 kbit/s without; the bridge takes its budget from the radio
(:func:`swarmctl.link.budget.sik_budget`: half the usable air rate each way) and plans
its rates in 70 % of it (``swarmctl/fly/link_rates.py``). The flight is
``benchmarks/bench_tracking.py``'s (its mission, its ``TruthSpy``): a rectangle of
``rows × cols`` (1×1, 1×2, 2×2, 2×4, 4×4) at 8 m, ``mapf-assigned``, formed and flown
around the 30 m square at 1.5 m/s, held, landed; the vehicles stand in rows of four
4 m apart; layers 3 m apart, so the geofence's ceiling is raised to clear the top
layer by 10 m. On simulated time (``swarmctl.simtime.run``), PX4 flavour only.

Per flight: the rates chosen (setpoints, positions) or the refusal; the **true**
trajectory error p95 (the stand-in's true positions against the slots at each tick,
as bench_tracking measures it); the longest gap between two setpoints a vehicle
received (the stand-in's receive times, during formation control); the share of
frames the radio dropped each way during formation control; the radio's use each way
over its budget; failsafes; the outcome. Then, per radio, the most vehicles that flew
``done`` with a true p95 ≤ 1 m. A table, then one JSON line per flight.

    python benchmarks/bench_radio.py                       # the whole grid
    python benchmarks/bench_radio.py --radios 64e --counts 1 2 4
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.append(str(Path(__file__).resolve().parent.parent))

from bench_tracking import TruthSpy, analyse, figures, mission_data

from swarmctl import simtime
from swarmctl.cli import freeze_gc_at_control
from swarmctl.fly.errors import FlightError, LinkBudgetTooSmall
from swarmctl.fly.flight import Flight
from swarmctl.link.budget import sik_budget
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn

#: Radio name → (air kbit/s, ECC).
RADIOS = {"64e": (64.0, True), "64": (64.0, False), "250": (250.0, False)}
SHAPES = {1: (1, 1), 2: (1, 2), 4: (2, 2), 8: (2, 4), 16: (4, 4)}
SPEED = 1.5
CONTROL = ("gather", "form", "trajectory", "hold")


def radio_mission(radio: str, n: int, speedup: float) -> dict[str, Any]:
    """bench_tracking's PX4 mission at 1.5 m/s with ``n`` vehicles behind one radio."""
    d = mission_data("px4", SPEED, speedup)
    rows, cols = SHAPES[n]
    d["name"] = f"bench-radio-{radio}-{n}"
    d["formation"] = {"shape": "rectangle", "rows": rows, "cols": cols, "spacing": 8.0}
    d["start"] = {"positions": [[-4.0 * (k // 4), 5.0 * (k % 4)] for k in range(n)]}
    d["vehicles"]["sysids"] = list(range(1, n + 1))
    fl, fence = d["flight"], d["geofence"]
    fence["max_altitude"] = max(fence["max_altitude"], fl["altitude"] + fl["layer_step"] * n + 10)
    air, ecc = RADIOS[radio]
    d["sitl"]["radio"] = {"air_kbps": air, "ecc": ecc, "shared": True}
    return d


class SetpointGaps:
    """The longest gap between two setpoints any vehicle received during control, from
    the stand-in's own receive times (its vehicles' ``setpoint_times``)."""

    def __init__(self) -> None:
        self.last: dict[int, float] = {}
        self.worst = 0.0

    def sample(self, flight: Flight) -> None:
        for k, v in enumerate(flight.sitl.vehicles):
            times = list(v.setpoint_times)
            prev = self.last.get(k)
            for t in times:
                if prev is not None and t > prev:
                    self.worst = max(self.worst, t - prev)
                if prev is None or t > prev:
                    prev = t
            if prev is not None:
                self.last[k] = prev


async def _fly(mission, out: Path, keep: dict) -> None:
    flight = Flight(mission, out_dir=out, standin=BundledStandIn.of(mission))
    freeze_gc_at_control(flight.port)
    keep["flight"] = flight
    gaps = keep["gaps"] = SetpointGaps()

    async def watch() -> None:
        while flight.status.phase not in CONTROL:
            await asyncio.sleep(0.01)
        keep["start"] = (flight.mission_time(), _radio(flight))
        while flight.status.phase in CONTROL:
            gaps.sample(flight)
            keep["end"] = (flight.mission_time(), _radio(flight))
            await asyncio.sleep(0.02)

    with TruthSpy(flight) as spy:
        keep["spy"] = spy
        task = asyncio.create_task(watch())
        try:
            await flight.run()
        finally:
            task.cancel()


def _radio(flight: Flight) -> dict[str, tuple[int, int, int]]:
    """Per direction: frames carried, bytes carried, frames dropped."""
    ends = flight.sitl.radios[0].ends
    return {
        d.value: (e.counters.frames, e.counters.bytes, e.counters.dropped) for d, e in ends.items()
    }


def fly_one(radio: str, n: int, speedup: float, out: Path) -> dict[str, Any]:
    data = radio_mission(radio, n, speedup)
    out.mkdir(parents=True, exist_ok=True)
    m = parse_mission(data)
    keep: dict[str, Any] = {}
    wall = time.monotonic()
    row: dict[str, Any] = {"radio": radio, "n": n}
    try:
        simtime.run(_fly(m, out, keep))
    except LinkBudgetTooSmall as exc:
        row.update(refused=str(exc).split(": ", 1)[-1])
        return row
    except FlightError as exc:
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = round(time.monotonic() - wall, 1)
    flight = keep["flight"]
    row["setpoint_hz"] = flight.link.connections[0].plan.setpoint_hz
    row["position_hz"] = flight.link.connections[0].plan.position_hz
    log = analyse(out / "flight.jsonl")
    row.update(outcome=log["outcome"], landed=log["landed"], failsafes=log["failsafes"])
    row["true_p95"] = figures(keep["spy"].errors["trajectory"])["p95"]
    row["setpoint_gap_max"] = round(keep["gaps"].worst, 3)
    row["link_rate_changes"] = len(flight.link.changes)
    if "start" in keep and "end" in keep:
        row.update(_use(keep["start"], keep["end"], RADIOS[radio]))
    return row


def _use(start, end, radio) -> dict[str, Any]:
    """Loss and use per direction over formation control (truth: the radio's counters)."""
    (t0, a), (t1, b) = start, end
    budget = sik_budget(*radio)
    out: dict[str, Any] = {}
    for d, bps in (("up", budget.up_bps), ("down", budget.down_bps)):
        frames, nbytes, dropped = (b[d][i] - a[d][i] for i in range(3))
        out[f"loss_{d}"] = round(dropped / max(frames + dropped, 1), 4)
        out[f"use_{d}"] = round(8 * nbytes / max(t1 - t0, 1e-9) / bps, 3)
    return out


def _f(x, fmt: str = "5.2f") -> str:
    return "    -" if x is None else format(x, fmt)


def table(rows: list[dict]) -> None:
    print(
        f"{'radio':6s} {'N':>3s}  {'sp Hz':>5s} {'pos Hz':>6s}  {'outcome':8s} {'true p95':>8s} "
        f"{'sp gap s':>8s}  {'loss up/down':>12s}  {'use up/down':>11s}  failsafes"
    )
    for r in rows:
        if "refused" in r:
            print(f"{r['radio']:6s} {r['n']:3d}  refused: {r['refused']}")
            continue
        fs = ", ".join(f["kind"] for f in r.get("failsafes", [])) or "none"
        print(
            f"{r['radio']:6s} {r['n']:3d}  {r['setpoint_hz']:5g} {r['position_hz']:6g}  "
            f"{r.get('outcome') or r.get('error', '?')[:8]!s:8s} {_f(r.get('true_p95'), '8.2f')} "
            f"{_f(r.get('setpoint_gap_max'), '8.2f')}  "
            f"{_f(100 * r.get('loss_up', math.nan), '5.1f')}/{_f(100 * r.get('loss_down', math.nan), '5.1f')} %  "
            f"{_f(100 * r.get('use_up', math.nan), '4.0f')}/{_f(100 * r.get('use_down', math.nan), '4.0f')} %  {fs}"
        )


def most(rows: list[dict], radio: str) -> int:
    """The most vehicles that flew done with a true p95 ≤ 1 m on ``radio`` (0: none)."""
    ok = [
        r["n"]
        for r in rows
        if r["radio"] == radio
        and r.get("outcome") == "done"
        and r.get("true_p95") is not None
        and r["true_p95"] <= 1.0
    ]
    return max(ok, default=0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radios", nargs="+", default=list(RADIOS), choices=list(RADIOS))
    ap.add_argument("--counts", nargs="+", type=int, default=list(SHAPES), choices=list(SHAPES))
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the flight logs here")
    args = ap.parse_args(argv)
    base = args.keep or Path(tempfile.mkdtemp(prefix="bench-radio-"))
    rows = []
    for radio in args.radios:
        for n in args.counts:
            rows.append(fly_one(radio, n, args.speedup, base / f"{radio}-{n}"))
            print(json.dumps(rows[-1]), flush=True)
    print()
    table(rows)
    best = {radio: most(rows, radio) for radio in args.radios}
    print(
        "most vehicles with a true p95 <= 1 m: " + ", ".join(f"{k}: {v}" for k, v in best.items())
    )
    print(json.dumps({"bench": "radio", "rows": rows, "most_within_1m": best}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
