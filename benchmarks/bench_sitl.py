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

Several networks (``--networks K``): K networks of ``--count`` vehicles each, every
network on the ``shared`` layout (one port per network, ``SitlNetworks``), either all
in one stand-in process (the default) or one process per network (``--processes``).
A listener process binds every network's port and counts the frames of each network
and the GLOBAL_POSITION_INT of each (network, sysid). It reports the CPU of every
stand-in process (% of one core, from its own ``time.process_time()``), each network's
sim/real and the position rate received per vehicle (mean and worst vehicle):

    python benchmarks/bench_sitl.py --networks 4 --count 250 --coalesce
    python benchmarks/bench_sitl.py --networks 4 --count 250 --coalesce --processes
    python benchmarks/bench_sitl.py --networks 4 --count 250 --coalesce --per-message  # before
    # with a bridge's load: a velocity setpoint to every vehicle at 10 Hz
    python benchmarks/bench_sitl.py --networks 4 --count 250 --coalesce --setpoints 10
    # PX4's recorded unasked streams (~260 msg/s a vehicle) from the start, turned off
    # (SET_MESSAGE_INTERVAL -1, all but position and attitude) after 5 s: how long until
    # the stand-in is back in real time
    python benchmarks/bench_sitl.py --networks 4 --count 250 --coalesce \
        --px4-streams recorded --streams-off 5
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


# --- several networks --------------------------------------------------------------------
def _net_listener(
    base: int, k: int, conn, ready, setpoint_rate: float = 0.0, sysids: list | None = None
) -> None:
    """Bind base .. base+k-1 (network j's shared port is base + j) and count frames.

    With ``setpoint_rate``, also send every vehicle of every network a velocity
    SET_POSITION_TARGET_LOCAL_NED at that rate (one frame a datagram), as a bridge does.

    "snap" answers (t, [(datagrams, frames, positions, per-sysid positions)] per network);
    ("off", [msg ids]) sends every network SET_MESSAGE_INTERVAL -1 for each id (to all
    vehicles: target_system 0), from the port its vehicles send to.
    """
    from pymavlink.dialects.v20 import common as mavlink

    sel = selectors.DefaultSelector()
    socks = []
    for j in range(k):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", base + j))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, j)
        socks.append(s)
    ready.set()
    datagrams = [0] * k
    frames = [0] * k
    positions = [[0] * 256 for _ in range(k)]
    sources: list = [None] * k
    mav = mavlink.MAVLink(None, 255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
    setpoints = [
        mavlink.MAVLink_set_position_target_local_ned_message(
            0,
            s,
            1,
            mavlink.MAV_FRAME_LOCAL_NED,
            0b0000_1111_1100_0111,
            0,
            0,
            0,
            1,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        ).pack(mav)
        for s in (sysids or [])
    ]
    next_setpoints = time.monotonic()
    while True:
        if setpoint_rate and time.monotonic() >= next_setpoints:
            next_setpoints += 1.0 / setpoint_rate
            for j, s in enumerate(socks):
                if sources[j] is not None:
                    for frame in setpoints:
                        s.sendto(frame, sources[j])
        for key, _ in sel.select(timeout=0.01 if setpoint_rate else 0.02):
            s, j = key.fileobj, key.data
            pos = positions[j]
            while True:
                try:
                    data, addr = s.recvfrom(4096)
                except BlockingIOError:
                    break
                sources[j] = addr
                datagrams[j] += 1
                i, n = 0, len(data)
                while i + 10 <= n and data[i] == 0xFD:
                    frames[j] += 1
                    if data[i + 7] == GLOBAL_POSITION_INT and not data[i + 8] | data[i + 9]:
                        pos[data[i + 5]] += 1
                    i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        while conn.poll():
            cmd = conn.recv()
            if cmd == "snap":
                conn.send(
                    (
                        time.monotonic(),
                        [
                            (datagrams[j], frames[j], sum(positions[j]), list(positions[j]))
                            for j in range(k)
                        ],
                    )
                )
            elif isinstance(cmd, tuple) and cmd[0] == "off":
                for j, s in enumerate(socks):
                    if sources[j] is None:
                        continue
                    for msg_id in cmd[1]:
                        m = mavlink.MAVLink_command_long_message(
                            0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0
                        )
                        s.sendto(m.pack(mav), sources[j])
                conn.send("sent")
            else:
                for s in socks:
                    s.close()
                return


def _standin(cfgs: list, conn, ready, fast: bool = True) -> None:
    """Run ``SitlNetworks(configs=cfgs)`` in this process; answer "snap" until "stop".

    "snap" answers (process CPU s, wall s, [(sim_time, lag s, sent, setpoints received)
    per network]).
    ``fast`` False: every message through pymavlink (``Sitl.fast_telemetry``).
    """
    from swarmctl_sitl.networks import SitlNetworks

    Sitl.fast_telemetry = fast

    async def run() -> None:
        loop = asyncio.get_running_loop()
        async with SitlNetworks(configs=cfgs) as nets:
            ready.set()
            while True:
                await asyncio.sleep(0.02)
                while conn.poll():
                    if conn.recv() != "snap":
                        return
                    conn.send(
                        (
                            time.process_time(),
                            loop.time(),
                            [
                                (
                                    s.sim_time,
                                    s._target_time(loop) - s.sim_time,
                                    s.counters().get("sent", 0),
                                    sum(v.counters["setpoints"] for v in s.vehicles),
                                )
                                for s in nets
                            ],
                        )
                    )

    asyncio.run(run())


@dataclass
class NetworkResult:
    networks: int
    count: int
    processes: int
    window: float
    cpu: list[float]  # per stand-in process, fraction of one core
    sim_ratio: list[float]  # per network
    pos_mean: list[float]  # per network: received / expected, mean over vehicles
    pos_worst: list[float]  # per network: the worst vehicle's
    frames_per_s: float
    setpoints_per_s: float  # received by the stand-ins (all networks)
    recovery: float | None = None  # s from streams off to real time (lag < 2 steps)
    #: --streams-off: (worst sim/real, lag s, frames/s received) before the streams went off
    overload: tuple[float, float, float] | None = None

    def realtime(self, tol: float) -> bool:
        return min(self.sim_ratio) >= tol and min(self.pos_mean) >= tol

    def lines(self) -> list[str]:
        how = "1 process" if self.processes == 1 else f"{self.processes} processes"
        out = [
            f"{self.networks} networks x {self.count} vehicles, {how}: CPU "
            + " + ".join(f"{100 * c:.1f}" for c in self.cpu)
            + f" = {100 * sum(self.cpu):.1f} % of a core; sim/real min {min(self.sim_ratio):.3f};"
            f" position rate mean {sum(self.pos_mean) / len(self.pos_mean):.3f}, worst vehicle"
            f" {min(self.pos_worst):.3f}; {self.frames_per_s:.0f} frames/s received"
            + (f"; {self.setpoints_per_s:.0f} setpoints/s handled" if self.setpoints_per_s else "")
        ]
        for j in range(self.networks):
            out.append(
                f"  network {j}: sim/real {self.sim_ratio[j]:.3f}  position rate mean"
                f" {self.pos_mean[j]:.3f} worst {self.pos_worst[j]:.3f}"
            )
        if self.overload is not None:
            ratio, lag, fps = self.overload
            out.append(
                f"  recorded streams on: sim/real {ratio:.3f}, {lag:.1f} s behind when turned off,"
                f" {fps:.0f} frames/s received"
            )
        if self.recovery is not None:
            out.append(
                f"  back in real time {self.recovery:.1f} s after the streams were turned off"
            )
        return out


def measure_networks(a: argparse.Namespace) -> NetworkResult:
    k, n = a.networks, a.count
    base = free_port_range(k)
    cfg = SitlConfig(
        count=n,
        autopilot="px4",
        layout="shared",
        shared_port=base,
        speedup=a.speedup,
        physics_rate=a.physics_rate,
        position_rate=a.position_rate,
        ready_after=0.5,
        coalesce=a.coalesce,
        px4_streams=a.px4_streams,
    )
    from swarmctl_sitl.networks import network_configs

    cfgs = network_configs(cfg, k)
    groups = [[c] for c in cfgs] if a.processes else [cfgs]
    lconn, lchild = mp.Pipe()
    lready = mp.Event()
    listener = mp.Process(
        target=_net_listener,
        args=(base, k, lchild, lready, a.setpoints, cfg.sysids or list(range(1, n + 1))),
        daemon=True,
    )
    listener.start()
    procs = []
    try:
        if not lready.wait(30):
            raise RuntimeError("listener did not start")
        for g in groups:
            conn, child = mp.Pipe()
            ready = mp.Event()
            proc = mp.Process(
                target=_standin, args=(g, child, ready, not a.per_message), daemon=True
            )
            proc.start()
            procs.append((proc, conn, ready))
        for _proc, _c, ready in procs:
            if not ready.wait(60):
                raise RuntimeError("stand-in did not start")

        def snap() -> tuple:
            for _p, conn, _r in procs:
                conn.send("snap")
            lconn.send("snap")
            return [conn.recv() for _p, conn, _r in procs], lconn.recv()

        recovery = overload = None
        t_start = time.monotonic()
        if a.streams_off is not None:
            from swarmctl_sitl import telemetry as tm

            before, (q0, m0) = snap()
            time.sleep(a.streams_off)
            during, (q1, m1) = snap()
            overload = (
                min(
                    (y[0] - x[0]) / ((d1[1] - d0[1]) * a.speedup)
                    for d0, d1 in zip(before, during, strict=True)
                    for x, y in zip(d0[2], d1[2], strict=True)
                ),
                max(y[1] for d in during for y in d[2]),
                sum(m1[j][1] - m0[j][1] for j in range(k)) / (q1 - q0),
            )
            keep = {33, 32, 30, 0}  # position, local position, attitude, heartbeat
            lconn.send(("off", [m for m in tm.PX4_RECORDED_RATES if m not in keep]))
            lconn.recv()
            t_off = time.monotonic()
            while time.monotonic() - t_off < 120:
                time.sleep(0.1)
                stand, _l = snap()
                lag = max(x[1] for s in stand for x in s[2])
                if lag < 2.0 / a.physics_rate:
                    recovery = time.monotonic() - t_off
                    break
            warm = a.warmup
        else:
            warm = max(0.0, a.warmup - (time.monotonic() - t_start))
        time.sleep(warm)
        stand0, (r0, l0) = snap()
        time.sleep(a.window)
        stand1, (r1, l1) = snap()
        cpu = [(s1[0] - s0[0]) / (s1[1] - s0[1]) for s0, s1 in zip(stand0, stand1, strict=True)]
        sims = []
        for s0, s1 in zip(stand0, stand1, strict=True):
            wall = s1[1] - s0[1]
            sims += [
                (b[0] - a0[0]) / (wall * a.speedup) for a0, b in zip(s0[2], s1[2], strict=True)
            ]
        dt = r1 - r0
        expected = a.position_rate * a.speedup * dt
        mean, worst = [], []
        sysids = cfg.sysids or list(range(1, n + 1))
        for j in range(k):
            per = [(l1[j][3][s] - l0[j][3][s]) / expected for s in sysids]
            mean.append(sum(per) / len(per))
            worst.append(min(per))
        frames = sum(l1[j][1] - l0[j][1] for j in range(k)) / dt
        setpoints = sum(
            (y[3] - x[3]) / (s1[1] - s0[1])
            for s0, s1 in zip(stand0, stand1, strict=True)
            for x, y in zip(s0[2], s1[2], strict=True)
        )
        return NetworkResult(
            k, n, len(procs), dt, cpu, sims, mean, worst, frames, setpoints, recovery, overload
        )
    finally:
        for _proc, conn, _r in procs:
            with contextlib.suppress(Exception):
                conn.send("stop")
        for proc, _c, _r in procs:
            proc.join(10)
            if proc.is_alive():
                proc.kill()
        lconn.send("stop")
        listener.join(5)
        if listener.is_alive():
            listener.kill()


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
    p.add_argument(
        "--networks", type=int, metavar="K", help="K networks (shared layout, one port each)"
    )
    p.add_argument(
        "--processes", action="store_true", help="networks: one stand-in process per network"
    )
    p.add_argument(
        "--px4-streams",
        choices=["recorded", "minimal"],
        default="minimal",
        help="networks: PX4's unasked streams (recorded: ~260 msg/s a vehicle)",
    )
    p.add_argument(
        "--streams-off",
        type=float,
        metavar="S",
        help="networks: after S s turn all but the position streams off; time the recovery",
    )
    p.add_argument(
        "--per-message",
        action="store_true",
        help="networks: build every message with pymavlink (Sitl.fast_telemetry off)",
    )
    p.add_argument(
        "--setpoints",
        type=float,
        default=0.0,
        metavar="HZ",
        help="networks: the listener sends every vehicle a velocity setpoint at HZ, as a bridge",
    )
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
    if a.networks:
        r = measure_networks(a)
        for line in r.lines():
            print(line, flush=True)
        print(f"real time: {'yes' if r.realtime(a.tolerance) else 'NO'} (tolerance {a.tolerance})")
        return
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
