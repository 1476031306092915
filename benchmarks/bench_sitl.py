"""CPU use and real-time capacity of the bundled SITL stand-in (``sitl``).

N simulated vehicles (default layout: vehicle i sends its API link to BASE + i) run in
this process at the given physics and position-telemetry rates; a receiver in a
separate process binds BASE .. BASE + N - 1 and counts the datagrams (and the
GLOBAL_POSITION_INT ones among them). Over a measurement window after a warm-up it
reports

* CPU: ``time.process_time()`` of this process over wall time (% of one core);
* sim/real: simulated seconds advanced over wall seconds × speedup (1.00: keeps up);
* position rate: GLOBAL_POSITION_INT received over the expected N · rate · speedup;
* loop lag: the worst overshoot of a 10 ms ``asyncio.sleep`` (event-loop stalls).

A run is real time when sim/real and the position rate are both ≥ ``--tolerance``.

    python benchmarks/bench_sitl.py                       # 100 vehicles, speedup 1, 25 s
    python benchmarks/bench_sitl.py --count 100 --gcs     # with the GCS link as well
    python benchmarks/bench_sitl.py --profile 25          # cProfile, the 25 top functions
    python benchmarks/bench_sitl.py --coalesce            # several frames per datagram
    python benchmarks/bench_sitl.py --find-max --speedups 1 10 --window 8
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import multiprocessing as mp
import os
import platform
import pstats
import selectors
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.link import Link
from swarmctl_sitl.server import Sitl

GLOBAL_POSITION_INT = 33


# --- the receiver (a separate process) --------------------------------------------------
def _count_frames(data: bytes, msg_id: int) -> int:
    """Frames of ``msg_id`` in a datagram of back-to-back MAVLink 2 frames."""
    n = i = 0
    while i + 10 <= len(data) and data[i] == 0xFD:
        if data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16 == msg_id:
            n += 1
        i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
    return n


def _receiver(base: int, n: int, conn, ready) -> None:
    """Bind base .. base+n-1, count datagrams; answer "snap" with (total, positions, t)."""
    sel = selectors.DefaultSelector()
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        socks.append(s)
    ready.set()
    total = positions = 0
    while True:
        for key, _ in sel.select(timeout=0.05):
            s = key.fileobj
            while True:
                try:
                    data = s.recv(2048)
                except BlockingIOError:
                    break
                total += 1
                # Every MAVLink 2 frame in the datagram (several if the sender batches).
                positions += _count_frames(data, GLOBAL_POSITION_INT)
        if conn.poll():
            cmd = conn.recv()
            if cmd == "snap":
                conn.send((total, positions, time.monotonic()))
            else:
                break
    for s in socks:
        s.close()


def free_port_range(n: int, start: int = 20000) -> int:
    """A base port with n consecutive free UDP ports (checked by binding them)."""
    base = start
    while base + n < 60000:
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            base += n + 7
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


@dataclass
class Result:
    count: int
    speedup: float
    window: float
    cpu: float  # fraction of one core
    sim_ratio: float
    pos_ratio: float
    datagrams_per_s: float
    lag_ms: float
    sent: int

    def realtime(self, tol: float) -> bool:
        return self.sim_ratio >= tol and self.pos_ratio >= tol

    def line(self) -> str:
        return (
            f"N={self.count:5d} speedup={self.speedup:5g}  CPU {100 * self.cpu:5.1f} % of a core"
            f"  sim/real {self.sim_ratio:5.3f}  position rate {self.pos_ratio:5.3f}"
            f"  {self.datagrams_per_s:8.0f} datagrams/s  worst loop lag {self.lag_ms:6.1f} ms"
        )


async def _lag_probe(box: list[float]) -> None:
    loop = asyncio.get_running_loop()
    while True:
        t = loop.time()
        await asyncio.sleep(0.01)
        box[0] = max(box[0], loop.time() - t - 0.01)


async def measure(
    count: int,
    speedup: float,
    window: float,
    warmup: float,
    *,
    physics_rate: float = 50.0,
    position_rate: float = 10.0,
    gcs: bool = False,
    profile: cProfile.Profile | None = None,
) -> Result:
    base = free_port_range(count)
    gcs_port = free_port_range(1, base + count + 10) if gcs else 0
    parent, child = mp.Pipe()
    ready = mp.Event()
    proc = mp.Process(target=_receiver, args=(base, count, child, ready), daemon=True)
    proc.start()
    gcs_sock = None
    if gcs:  # something must listen on the GCS port, or ICMP errors pile up
        gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs_sock.bind(("127.0.0.1", gcs_port))
    try:
        if not ready.wait(30):
            raise RuntimeError("receiver did not start")
        cfg = SitlConfig(
            count=count,
            autopilot="px4",
            api_port=base,
            api_bind=0,
            gcs_port=gcs_port,
            gcs_bind=0,
            speedup=speedup,
            physics_rate=physics_rate,
            position_rate=position_rate,
            ready_after=0.5,
        )
        lag = [0.0]
        async with Sitl(cfg) as sitl:
            probe = asyncio.create_task(_lag_probe(lag))
            await asyncio.sleep(warmup)
            loop = asyncio.get_running_loop()
            w0, c0, s0 = loop.time(), time.process_time(), sitl.sim_time
            parent.send("snap")
            total0, pos0, r0 = parent.recv()
            sent0 = sitl.counters().get("sent", 0)
            lag[0] = 0.0
            if profile is not None:
                profile.enable()
            await asyncio.sleep(window)
            if profile is not None:
                profile.disable()
            w1, c1, s1 = loop.time(), time.process_time(), sitl.sim_time
            sent1 = sitl.counters().get("sent", 0)
            parent.send("snap")
            total1, pos1, r1 = parent.recv()
            probe.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await probe
        wall = w1 - w0
        # The receiver's snapshots bracket its own counting interval (same monotonic clock).
        expected = count * position_rate * speedup * (r1 - r0)
        return Result(
            count=count,
            speedup=speedup,
            window=wall,
            cpu=(c1 - c0) / wall,
            sim_ratio=(s1 - s0) / (wall * speedup),
            pos_ratio=(pos1 - pos0) / expected if expected else 0.0,
            datagrams_per_s=(total1 - total0) / (r1 - r0),
            lag_ms=1000 * lag[0],
            sent=sent1 - sent0,
        )
    finally:
        parent.send("stop")
        proc.join(5)
        if proc.is_alive():
            proc.kill()
        if gcs_sock is not None:
            gcs_sock.close()


def find_max(args: argparse.Namespace, speedup: float) -> tuple[int, list[Result]]:
    """Largest N that stays real time: double until it fails, then bisect."""
    results: list[Result] = []

    def ok(n: int) -> bool:
        r = asyncio.run(measure(n, speedup, args.window, args.warmup, gcs=args.gcs))
        results.append(r)
        print(("  ok  " if r.realtime(args.tolerance) else "  SLOW") + " " + r.line(), flush=True)
        return r.realtime(args.tolerance)

    lo, n = 0, min(args.start, args.limit)
    while ok(n):
        lo = n
        if n >= args.limit:
            return lo, results
        n = min(n * 2, args.limit)
    hi = n
    while hi - lo > max(args.resolution, lo // 20):
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo, results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--count", "-n", type=int, default=100)
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--window", type=float, default=25.0, help="measured wall seconds")
    p.add_argument("--warmup", type=float, default=3.0, help="wall seconds before measuring")
    p.add_argument("--physics-rate", type=float, default=50.0)
    p.add_argument("--position-rate", type=float, default=10.0)
    p.add_argument("--gcs", action="store_true", help="also send every vehicle's GCS link")
    p.add_argument(
        "--coalesce",
        action="store_true",
        help="several frames per datagram (sitl.link.Link.coalesce), as PX4 batches",
    )
    p.add_argument("--profile", type=int, metavar="TOP", help="cProfile the window, print TOP")
    p.add_argument("--find-max", action="store_true", help="search the largest real-time N")
    p.add_argument("--speedups", type=float, nargs="+", default=[1.0, 10.0])
    p.add_argument("--start", type=int, default=100, help="find-max: first N")
    p.add_argument(
        "--limit",
        type=int,
        default=255,
        help="find-max: largest N tried (MAVLink system ids are 1..255)",
    )
    p.add_argument("--resolution", type=int, default=10, help="find-max: stop bisecting at")
    p.add_argument("--tolerance", type=float, default=0.97, help="real time: both ratios ≥ this")
    a = p.parse_args()
    Link.coalesce = a.coalesce

    import fastcrc  # noqa: F401  (the packing speed depends on it)
    import pymavlink

    print(
        f"python {platform.python_version()}, pymavlink {pymavlink.__version__}, "
        f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}); "
        f"{a.physics_rate:g} Hz physics, {a.position_rate:g} Hz position telemetry, "
        f"GCS link {'on' if a.gcs else 'off'}, coalescing {'on' if a.coalesce else 'off'}"
    )
    if a.find_max:
        summary = []
        for s in a.speedups:
            print(f"speedup {s:g}: searching the largest real-time N", flush=True)
            n, results = find_max(a, s)
            at_n = [r for r in results if r.count == n]
            summary.append((s, n, at_n[-1] if at_n else None))
        for s, n, r in summary:
            note = ""
            if n >= a.limit and r is not None:
                # Capped by the system-id range, not by CPU: what one core would carry.
                note = (
                    f" (the limit; {100 * r.cpu:.0f} % of a core there, so about"
                    f" {int(n / r.cpu)} vehicles' worth of one core)"
                )
            print(f"largest real-time N at speedup {s:g}: {n}{note}")
        return
    prof = cProfile.Profile() if a.profile else None
    r = asyncio.run(
        measure(
            a.count,
            a.speedup,
            a.window,
            a.warmup,
            physics_rate=a.physics_rate,
            position_rate=a.position_rate,
            gcs=a.gcs,
            profile=prof,
        )
    )
    print(r.line())
    print(f"real time: {'yes' if r.realtime(a.tolerance) else 'NO'} (tolerance {a.tolerance})")
    if prof is not None:
        st = pstats.Stats(prof).strip_dirs()
        st.sort_stats("tottime").print_stats(a.profile)
        st.sort_stats("cumulative").print_stats(a.profile)


if __name__ == "__main__":
    main()
