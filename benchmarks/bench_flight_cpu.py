"""CPU of seeded in-process flights on simulated time, and whether two runs flew the same.

Most of the test suite's time is flights of the bridge against the bundled stand-in on
one simulated-time loop (``swarmctl.simtime``): time moves only when every task waits,
so every microsecond of CPU a tick takes is suite time. This flies a few seeded
missions as the suite does (``Flight`` with ``BundledStandIn``, the garbage collector
frozen as ``swarmctl fly`` does) and prints each flight's ``time.process_time()``.
One flight first warms the process up (imports, caches) and is not counted.

The flights (``--flights``; default all):

* ``rect4``: configs/rect4.yaml as it is (PX4, 20 Hz, no link faults);
* ``rect4-loss``: the same, seeded, with 5 % loss on every link (the per-message
  paths of a faulted link);
* ``rect4-apm``: ArduCopter, seeded, 5 % loss.

``--out DIR`` keeps each flight's log folder (``DIR/<flight>/flight.jsonl``, ``.tlog``);
``--compare A B`` then says whether two such folders hold the same flights: the logs
line by line without their wall-clock fields, the tlogs frame by frame without their
wall-clock stamps. A change meant to make flights cheaper must leave them identical:

    python benchmarks/bench_flight_cpu.py --out /tmp/before      # on the old commit
    python benchmarks/bench_flight_cpu.py --out /tmp/after       # on the new one
    python benchmarks/bench_flight_cpu.py --compare /tmp/before /tmp/after

The machine's load moves the figures by tens of per cent: compare two commits in
alternation (``farm-bench`` A B A B), not one run against an old figure.
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from swarmctl.cli import freeze_gc_at_control
from swarmctl.fly.flight import Flight
from swarmctl.mission.load import parse_mission
from swarmctl.simtime import SimulatedTimePolicy
from swarmctl.standin import BundledStandIn

ROOT = Path(__file__).resolve().parent.parent
RECT4 = yaml.safe_load((ROOT / "configs" / "rect4.yaml").read_text())
LOSS = {"seed": 5, "faults": {"loss": 0.05}}
#: name -> changes to configs/rect4.yaml's sitl section.
FLIGHTS: dict[str, dict[str, Any]] = {
    "rect4": {},
    "rect4-loss": LOSS,
    "rect4-apm": {**LOSS, "autopilot": "ardupilot"},
}
#: Log fields that are the wall's time (or where the log is), not the flight's.
WALL_FIELDS = {"wall", "started", "log", "traceback"}


def mission(name: str):
    data = copy.deepcopy(RECT4)
    data["sitl"].update(FLIGHTS[name])
    return parse_mission(data, f"rect4:{name}")


def fly(name: str, out: Path) -> tuple[float, str]:
    """One flight into ``out``: its CPU seconds and outcome."""
    m = mission(name)

    async def main():
        flight = Flight(m, out_dir=out, standin=BundledStandIn.of(m))
        freeze_gc_at_control(flight.port)
        return await flight.run()

    asyncio.set_event_loop_policy(SimulatedTimePolicy(None))
    try:
        start = time.process_time()
        result = asyncio.run(main())
        return time.process_time() - start, result.outcome.value
    finally:
        asyncio.set_event_loop_policy(None)


def _log_lines(path: Path) -> list[Any]:
    def strip(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in WALL_FIELDS}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return [strip(json.loads(line)) for line in path.read_text().splitlines()]


def _tlog_frames(path: Path) -> list[bytes]:
    """The MAVLink frames of a tlog, without the 8-byte wall-clock stamp before each."""
    data, frames, i = path.read_bytes(), [], 0
    while i < len(data):
        i += 8
        if data[i] == 0xFD:  # MAVLink 2: 10-byte header, CRC, signature when flagged
            n = 10 + data[i + 1] + 2 + (13 if data[i + 2] & 1 else 0)
        else:
            n = 6 + data[i + 1] + 2
        frames.append(data[i : i + n])
        i += n
    return frames


def compare(a: Path, b: Path) -> int:
    """Print which logs differ (and where first); the number that differ."""
    bad = 0
    files = sorted(p for p in a.rglob("*") if p.suffix in (".jsonl", ".tlog"))
    for pa in files:
        pb = b / pa.relative_to(a)
        if not pb.exists():
            print(f"{pa.relative_to(a)}: missing in {b}")
            bad += 1
            continue
        read = _tlog_frames if pa.suffix == ".tlog" else _log_lines
        xa, xb = read(pa), read(pb)
        if xa != xb:
            first = next(
                (k for k, (x, y) in enumerate(zip(xa, xb, strict=False)) if x != y),
                min(len(xa), len(xb)),
            )
            print(f"{pa.relative_to(a)}: differs from entry {first} ({len(xa)} vs {len(xb)})")
            bad += 1
    print(f"{len(files)} logs compared, {bad} differ")
    return bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", nargs="+", choices=list(FLIGHTS), default=list(FLIGHTS))
    ap.add_argument("--out", type=Path, help="keep each flight's log folder here")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    args = ap.parse_args()
    if args.compare:
        sys.exit(1 if compare(*args.compare) else 0)
    with tempfile.TemporaryDirectory() as tmp:
        fly(args.flights[0], Path(tmp) / "warm-up")
        total = 0.0
        for name in args.flights:
            out = (args.out or Path(tmp)) / name
            cpu, outcome = fly(name, out)
            total += cpu
            print(f"{name:12s} {cpu:6.2f} s CPU  {outcome}")
        print(f"{'total':12s} {total:6.2f} s CPU")


if __name__ == "__main__":
    main()
