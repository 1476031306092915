"""The bridge (``swarmctl fly``) against MAVSDK flying N SITL vehicles at 20 Hz.

For each client a fresh SITL stand-in (``python -m swarmctl_sitl``, PX4 dialect, its own process)
is started, then the client as another process:

* ``bridge``: ``swarmctl fly --mission M --no-sitl --json --no-plots --out DIR`` on a
  generated mission (a grid formation of N, ``mapf-assigned``, s_max 3, 20 Hz control
  and telemetry, layer_step 0, no geofence, the leader flying at a constant velocity so
  that the control loop runs through the window, no tlog, no plots);
* ``mavsdk``: ``benchmarks/mavsdk_peer.py`` with one MAVSDK instance, the same
  controller on the same mission, telemetry position subscriptions and
  ``offboard.set_velocity_ned`` to every vehicle at the same rate (``--mavsdk-api``:
  the ``mavsdk.asyncio`` wrapper, and/or the same C++ calls made directly).

Once the client reports formation control (its JSON event ``control``), after
``--warmup`` wall seconds, a window of ``--seconds`` is measured:

* CPU: the client process's user + system time (``/proc/PID/stat``, every thread, so
  MAVSDK's C++ threads count) over the wall time, in % of one core;
* RSS: the largest VmRSS sampled every 0.2 s in the window, and VmHWM (the peak over
  the whole life of the process, start-up and take-off included) at its end;
* latency: p50 / p99 / max of the ticks whose wall time falls in the window (bridge:
  ``latency_ms`` of ``flight.jsonl``, from reading the latest positions at the start of
  a tick to the last setpoint sent; MAVSDK: the same span, to the last
  ``set_velocity_ned`` returned), and the achieved tick rate in vehicle Hz.

The SITL's vehicles send what a real PX4 sends on its API link (``--px4-streams
recorded``: ~260 messages a second each until the client turns them off; ``--quiet``:
only what is asked for). With ``--networks K`` the N vehicles are K MAVLink networks
of N/K (the same system ids in each), network j on UDP ``BASE + j`` (one shared port per
network, as a radio or router), and the bridge flies them as ``vehicles.networks``;
MAVSDK has no notion of networks and is not run then.

After the table comes one JSON line per client: ``{"client", "vehicles", "networks",
"rate_hz", "cpu_percent", "rss_mb", "p50_ms", "p99_ms", "max_setpoint_gap_s",
"failsafes", ...}``.

With ``--gcs`` the bridge is run a second time forwarding to a ground station
(``bridge-gcs``: ``--gcs udpout:127.0.0.1:PORT``, a socket in this script that counts
the frames and bytes it receives, as a QGroundControl would get them), so the cost of
forwarding is read side by side with the plain bridge, in the same run.

Then the client gets SIGINT (the bridge holds, then lands) and everything is stopped.
Also shown, to check that both flew the same flight: the mean distance of a vehicle to
its slot, the failsafes before the window's end (bridge: its failsafe events; MAVSDK:
the vehicles' "Failsafe: offboard signal lost", which MAVSDK logs on stderr), the SITL's
CPU and its simulated over wall time, and, unless ``--no-probe``, what the SITL received
(it runs through this script, which records the arrival of every setpoint): setpoints
per vehicle and second, the longest time any vehicle went without one (PX4 leaves
OFFBOARD after COM_OF_LOSS_T = 1 s) and the SITL's worst event-loop lag.

    python benchmarks/bench_bridge.py --vehicles 100 --seconds 30
    python benchmarks/bench_bridge.py --vehicles 1000 --networks 4 --rate 10 --only bridge
    python benchmarks/bench_bridge.py --only mavsdk --mavsdk-api direct --layout shared
    python benchmarks/bench_bridge.py --only bridge --profile timers   # where its time goes
    python benchmarks/bench_bridge.py --only bridge --profile cprofile --top 40
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import queue
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from bench_sitl import free_port_range

ROOT = Path(__file__).resolve().parent.parent
PEER = Path(__file__).resolve().parent / "mavsdk_peer.py"
CLK_TCK = os.sysconf("SC_CLK_TCK")
CONTROL_PHASES = {"gather", "form", "trajectory", "hold"}
#: Issue 12's targets: (% of one core, RSS MB, p99 ms, longest setpoint gap s) by size.
TARGETS = {
    "small": {"cpu": 10.0, "rss": 120.0, "p99": 10.0, "gap": math.inf},  # N ≤ 100, 20 Hz
    "large": {"cpu": 80.0, "rss": 300.0, "p99": 25.0, "gap": 0.3},  # N = 1000, 10 Hz, 4 nets
}


def targets_for(n: int) -> dict[str, float]:
    return TARGETS["small" if n <= 100 else "large"]


# --- /proc -------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of every thread of ``pid`` so far."""
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def status(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (kB) and Threads of ``pid``."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "Threads"):
                out[key] = int(value.split()[0])
    return out


class RssSampler(threading.Thread):
    def __init__(self, pid: int, period: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.peak_kb = 0
        self.threads = 0
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            with contextlib.suppress(OSError, ValueError):
                st = status(self.pid)
                self.peak_kb = max(self.peak_kb, st["VmRSS"])
                self.threads = max(self.threads, st["Threads"])
            self._halt.wait(self.period)

    def stop(self) -> None:
        self._halt.set()
        self.join()


# --- processes ---------------------------------------------------------------------------
class Proc:
    """A child process whose stdout lines are read by a thread (JSON ones parsed)."""

    def __init__(self, name: str, argv: list[str], log_dir: Path) -> None:
        self.name = name
        self.argv = argv
        self.stderr = open(log_dir / f"{name}.stderr", "w")  # noqa: SIM115
        self.lines: list[str] = []
        self.events: queue.Queue = queue.Queue()
        self.p = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=self.stderr,
            text=True,
            bufsize=1,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.p.pid

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            with contextlib.suppress(ValueError):
                ev = json.loads(line)
                if isinstance(ev, dict):
                    self.events.put(ev)
        self.events.put(None)  # end of output

    def wait_line(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in s for s in self.lines):
            if self.p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: no {text!r} within {timeout:g} s{self.tail()}")
            time.sleep(0.05)

    def wait_event(self, kind: str, timeout: float, bad: set[str] = frozenset()) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                ev = self.events.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise RuntimeError(f"{self.name}: no {kind!r} event within {timeout:g} s") from None
            if ev is None:
                raise RuntimeError(f"{self.name} exited before {kind!r}{self.tail()}")
            if ev.get("kind") == kind:
                return ev
            if ev.get("kind") in bad or ev.get("level") == "error":
                raise RuntimeError(f"{self.name}: {ev.get('kind')}: {ev.get('message')}")

    def events_so_far(self) -> list[dict]:
        out = []
        for line in self.lines:
            with contextlib.suppress(ValueError):
                ev = json.loads(line)
                if isinstance(ev, dict):
                    out.append(ev)
        return out

    def tail(self, n: int = 15) -> str:
        self.stderr.flush()
        err = Path(self.stderr.name).read_text().splitlines()[-n:]
        return "\n  stdout: " + "\n  ".join(self.lines[-n:]) + "\n  stderr: " + "\n  ".join(err)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 60.0) -> int | None:
        """Send ``sig``, wait; then SIGTERM, then SIGKILL (this process only)."""
        for s, t in ((sig, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.p.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                self.p.send_signal(s)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.p.wait(t)
        self._reader.join(5)
        self.stderr.close()
        return self.p.returncode


# --- the mission -------------------------------------------------------------------------
def grid_shape(n: int) -> tuple[int, int]:
    rows = math.isqrt(n)
    while n % rows:
        rows -= 1
    return rows, n // rows


def network_layout(n: int, k: int, spacing: float = 5.0) -> list[list[float]]:
    """Formation offsets that are the stand-in's layout of ``k`` networks of n/k
    (sitl/networks.py): each network's grid of homes (ceil √(n/k) columns) north of the
    previous one's, re-centred. The vehicles then gather where they stand: a gather
    across a thousand paths would measure the repulsion (and trip the separation
    failsafe), not the link."""
    each = n // k
    side = math.ceil(math.sqrt(each))
    spots = np.array(
        [
            [spacing * (j * side + i // side), spacing * (i % side)]
            for j in range(k)
            for i in range(each)
        ]
    )
    return (spots - spots.mean(axis=0)).tolist()


def mission_dict(
    n: int,
    rate: float,
    links: list[str],
    min_separation: float,
    networks: list[list[str]] | None = None,
) -> dict:
    """The benchmark's mission; with ``networks`` (each network's links) the N vehicles are
    split evenly over them as ``vehicles.networks``."""
    rows, cols = grid_shape(n)
    if networks is not None:
        formation = {"offsets": network_layout(n, len(networks))}
    elif rows == 1 and n > 3:  # a prime N: the first N slots of a near-square grid
        side = math.ceil(math.sqrt(n))
        offsets = [[5.0 * (k // side), 5.0 * (k % side)] for k in range(n)]
        c = np.mean(offsets, axis=0)
        formation = {"offsets": [[a - c[0], b - c[1]] for a, b in offsets]}
    else:
        formation = {"shape": "grid", "rows": rows, "cols": cols, "spacing": 5.0}
    vehicles: dict = {"connect_timeout": 60 + n / 10, "ready_timeout": 120 + n / 5}
    if networks is None:
        vehicles.update(links=links, count=n)
    else:
        each = n // len(networks)
        vehicles["networks"] = [{"links": ls, "count": each} for ls in networks]
    return {
        "name": f"bench-bridge-{n}",
        "description": "bench_bridge.py: a grid of N flies north-east at constant velocity",
        "units": "si",
        "formation": formation,
        "method": "mapf-assigned",
        "limits": {"s_max": 3.0},
        "tolerance": 0.5,
        "plant": {"F": [0.0, 0.0], "G": [[1.0, 0.0], [0.0, 1.0]]},  # as the SITL (--F 0,0 --G 1)
        # No leader.start: the formation forms about the vehicles' centroid, then the
        # leader flies at 1 m/s for as long as the benchmark runs (max_time below).
        "leader": {"velocity": [0.8, 0.6], "start_when": "start"},
        "vehicles": vehicles,
        "flight": {
            "altitude": 10.0,
            "layer_step": 0.0,
            "rate": rate,
            "telemetry_rate": rate,
            "takeoff_timeout": 120.0 + n / 10,
            "max_time": 3600.0,
            "hold_at_end": 1.0,
            "end": "land",
        },
        "failsafe": {"min_separation": min_separation, "min_battery": 0},
        "log": {"tlog": False, "plots": False},
    }


# --- one measured run --------------------------------------------------------------------
@dataclass
class Run:
    client: str  # "bridge", "mavsdk" (asyncio API) or "mavsdk-direct"
    n: int
    layout: str
    window: float = 0.0
    cpu: float = 0.0  # % of one core
    rss_mb: float = 0.0  # peak VmRSS sampled in the window
    hwm_mb: float = 0.0  # VmHWM at the end of the window
    threads: int = 0
    p50: float = math.nan
    p99: float = math.nan
    pmax: float = math.nan
    tick_hz: float = 0.0  # vehicle Hz
    formation_error: float = math.nan  # mean distance of a vehicle to its slot (m)
    sim_real: float = math.nan  # the SITL's vehicle time over wall time × speedup
    failsafes: int = 0  # bridge: failsafe events; MAVSDK: vehicles that lost offboard
    # At the SITL (--probe): setpoints received per vehicle and second, the longest time
    # any vehicle went without one, and the SITL's worst event-loop lag, in the window.
    setpoint_rate: float = math.nan
    setpoint_gap: float = math.nan  # s
    sitl_lag: float = math.nan  # ms
    ticks: int = 0
    phases: dict = field(default_factory=dict)
    sitl_cpu: float = 0.0
    load: tuple = ()
    command: str = ""
    error: str | None = None

    networks: int = 1
    rate: float = 20.0
    #: bridge-gcs: what the ground-station socket received in the window, per second.
    gcs_frames: float = math.nan
    gcs_kbytes: float = math.nan

    def meets(self) -> dict[str, bool]:
        t = targets_for(self.n)
        return {
            "cpu": self.cpu <= t["cpu"],
            "rss": max(self.rss_mb, self.hwm_mb) <= t["rss"],
            "p99": self.p99 <= t["p99"],
            "gap": not self.setpoint_gap > t["gap"],
            "failsafes": self.failsafes == 0,
        }

    def json_line(self) -> str:
        """The run as one JSON line (the issue's fields first)."""
        return json.dumps(
            {
                "client": self.client,
                "vehicles": self.n,
                "networks": self.networks,
                "rate_hz": self.rate,
                "cpu_percent": round(self.cpu, 2),
                "rss_mb": round(max(self.rss_mb, self.hwm_mb), 1),
                "p50_ms": _num(self.p50),
                "p99_ms": _num(self.p99),
                "max_setpoint_gap_s": _num(self.setpoint_gap),
                "failsafes": self.failsafes,
                "max_ms": _num(self.pmax),
                "tick_hz": round(self.tick_hz, 3),
                "sitl_cpu_percent": round(self.sitl_cpu, 1),
                "sitl_sim_real": _num(self.sim_real),
                "gcs_frames_per_s": _num(self.gcs_frames, 1),
                "gcs_kbytes_per_s": _num(self.gcs_kbytes, 1),
                "error": self.error,
            }
        )


def _num(x: float, d: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), d)


def start_sitl(a: argparse.Namespace, n: int, log_dir: Path) -> tuple[Proc, list[str], list[str]]:
    """The SITL process and the links for the bridge (pymavlink style) and for MAVSDK."""
    argv = [sys.executable]
    if (
        a.probe
    ):  # python -m swarmctl_sitl, recording when each setpoint arrives (see run_sitl_probed)
        argv += [__file__, SITL_CHILD, str(log_dir / "sitl-probe.json"), "--"]
    else:
        argv += ["-m", "swarmctl_sitl"]
    k = a.networks
    argv += ["--count", str(n // k), "--autopilot", "px4", "--spacing", "5"]
    argv += ["--ready-after", "0.5", "--speedup", f"{a.speedup:g}", "--F", "0,0", "--G", "1"]
    argv += ["--gcs-port", "0", "--px4-streams", "minimal" if a.quiet else "recorded"]
    if a.coalesce:
        argv += ["--coalesce"]
    if k > 1:
        # One shared port per network (a radio, a router); network j on BASE + j.
        port = free_port_range(k, 24550)
        argv += ["--networks", str(k), "--layout", "shared", "--shared-port", str(port)]
        if a.sitl_processes:
            argv += ["--processes"]
        bridge = [f"udpin:127.0.0.1:{port + j}" for j in range(k)]
        mavsdk = [f"udpin://127.0.0.1:{port + j}" for j in range(k)]
    elif a.layout == "shared":
        port = free_port_range(1, 24550)
        argv += ["--layout", "shared", "--shared-port", str(port)]
        bridge = [f"udpin:127.0.0.1:{port}"]
        mavsdk = [f"udpin://127.0.0.1:{port}"]
    else:
        # The SITL binds 14580 + i for the API links (PX4's layout); they must be free.
        if free_port_range(n, 14580) != 14580:
            raise RuntimeError("UDP 14580 .. 14580 + N - 1 (the SITL's API links) are in use")
        base = free_port_range(n, 24000)
        argv += ["--api-port", str(base)]
        bridge = [f"udpin:127.0.0.1:{base + i}" for i in range(n)]
        mavsdk = [f"udpin://127.0.0.1:{base + i}" for i in range(n)]
    sitl = Proc("sitl", argv, log_dir)
    sitl.wait_line("SITL:", 30)
    time.sleep(0.5)
    return sitl, bridge, mavsdk


def percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else math.nan


def measure(a: argparse.Namespace, client: str, n: int, tmp: Path) -> Run:
    run_dir = Path(tempfile.mkdtemp(prefix=f"{client}-", dir=tmp))
    sitl, bridge_links, mavsdk_links = start_sitl(a, n, run_dir)
    r = Run(client, n, a.layout if a.networks == 1 else "shared per network")
    r.networks, r.rate = a.networks, a.rate
    proc: Proc | None = None
    gcs: GcsSink | None = None
    m0 = m1 = 0.0
    try:
        out = run_dir / "out"
        mission = run_dir / "mission.yaml"
        bridge = client.startswith("bridge")
        links = bridge_links if bridge else ["udpin:127.0.0.1:14550"]
        nets = [[x] for x in bridge_links] if a.networks > 1 and bridge else None
        mission.write_text(yaml.safe_dump(mission_dict(n, a.rate, links, a.min_separation, nets)))
        if bridge:
            argv = [sys.executable]
            if a.profile:  # this script runs the bridge, profiling only the window
                argv += [__file__, CHILD, a.profile, str(run_dir / "profile.out"), "--"]
            else:
                argv += ["-m", "swarmctl"]
            argv += ["fly", "--mission", str(mission), "--no-sitl", "--json"]
            argv += ["--no-plots", "--out", str(out)]
            if client == "bridge-gcs":
                gcs = GcsSink()
                argv += ["--gcs", f"udpout:127.0.0.1:{gcs.port}"]
        else:
            api = "direct" if client == "mavsdk-direct" else "asyncio"
            argv = [sys.executable, str(PEER), "--mission", str(mission), "--urls", *mavsdk_links]
            argv += [
                "--speedup",
                f"{a.speedup:g}",
                "--api",
                api,
                "--out",
                str(run_dir / "ticks.json"),
            ]
        shown = argv if bridge or a.layout == "shared" else argv[:5] + ["..."] + argv[-7:]
        r.command = shlex.join(
            os.path.relpath(x, ROOT) if x.startswith(str(ROOT)) else x for x in shown
        )
        proc = Proc(client, argv, run_dir)
        proc.wait_event(
            "control", a.startup_timeout, bad={"geofence", "separation", "vehicle-lost"}
        )
        time.sleep(a.warmup)
        sampler = RssSampler(proc.pid)
        sampler.start()
        if a.profile and client == "bridge":
            os.kill(proc.pid, signal.SIGUSR1)
        load0 = os.getloadavg()[0]
        w0, c0, s0 = time.time(), cpu_seconds(proc.pid), cpu_seconds(sitl.pid)
        m0 = time.monotonic()
        g0 = gcs.counts() if gcs is not None else (0, 0)
        time.sleep(a.seconds)
        c1, s1 = cpu_seconds(proc.pid), cpu_seconds(sitl.pid)
        m1, w1 = time.monotonic(), time.time()
        if gcs is not None:
            g1 = gcs.counts()
            r.gcs_frames = (g1[0] - g0[0]) / (m1 - m0)
            r.gcs_kbytes = (g1[1] - g0[1]) / (m1 - m0) / 1000.0
        st = status(proc.pid)
        if a.profile and client == "bridge":
            os.kill(proc.pid, signal.SIGUSR2)
            prof = run_dir / "profile.out"
            deadline = time.monotonic() + 30
            while not prof.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
        sampler.stop()
        r.window = m1 - m0
        r.cpu = 100.0 * (c1 - c0) / r.window
        r.sitl_cpu = 100.0 * (s1 - s0) / r.window
        r.rss_mb = max(sampler.peak_kb, st["VmRSS"]) / 1024.0
        r.hwm_mb = st["VmHWM"] / 1024.0
        r.threads = max(sampler.threads, st["Threads"])
        r.load = (round(load0, 2), round(os.getloadavg()[0], 2))
        failsafes = [
            e
            for e in proc.events_so_far()
            if e.get("kind") in ("geofence", "separation", "stale", "takeover", "vehicle-lost")
        ]
        if bridge:
            r.failsafes = len(failsafes)
        else:  # what the vehicles said (MAVSDK logs every STATUSTEXT on stderr)
            proc.stderr.flush()
            text = Path(proc.stderr.name).read_text(errors="replace")
            r.failsafes = text.count("offboard signal lost")
        code = proc.stop(signal.SIGINT, a.stop_timeout)
        if bridge:
            ticks = []
            with open(out / "flight.jsonl") as f:
                for line in f:
                    rec = json.loads(line)
                    if rec.get("type") == "tick" and w0 <= rec["wall"] <= w1:
                        err = rec.get("formation_error")
                        ticks.append((rec["wall"], rec["latency_ms"], rec["phase"], err, rec["t"]))
        else:
            ticks = [tuple(t) for t in json.loads((run_dir / "ticks.json").read_text())["ticks"]]
            ticks = [t for t in ticks if w0 <= t[0] <= w1]
        lat = np.array([t[1] for t in ticks], dtype=float)
        r.ticks = len(ticks)
        r.tick_hz = len(ticks) / r.window / a.speedup
        r.p50, r.p99, r.pmax = percentile(lat, 50), percentile(lat, 99), float(lat.max(initial=0))
        if len(ticks) > 1:  # vehicle seconds over wall seconds × speedup (1: kept up)
            span = (ticks[-1][4] - ticks[0][4]) / (ticks[-1][0] - ticks[0][0])
            r.sim_real = span / a.speedup
        errs = [t[3] for t in ticks if t[3] is not None]
        r.formation_error = float(np.mean(errs)) / n if errs else math.nan
        r.phases = {p: sum(1 for t in ticks if t[2] == p) for p in sorted({t[2] for t in ticks})}
        bad = [p for p in r.phases if p not in CONTROL_PHASES]
        if failsafes or bad:
            r.error = f"not in formation control: phases {r.phases}, events {failsafes[:3]}"
        if r.failsafes and not bridge:
            print(
                f"  WARNING: {r.failsafes} vehicles reported 'Failsafe: offboard signal lost' "
                "(no setpoint for COM_OF_LOSS_T = 1 s) before the end of the window",
                flush=True,
            )
        if code not in (0, None) and bridge:
            # The bridge's exit code after an operator abort is informational only.
            pass
        if a.profile and bridge:
            print_profile(run_dir / "profile.out", a.profile, a.top, r.cpu)
    except Exception as exc:
        r.error = str(exc)
    finally:
        if proc is not None:
            proc.stop(signal.SIGINT, a.stop_timeout)
        if gcs is not None:
            gcs.close()
        sitl.stop(signal.SIGINT, 10)
        probe = run_dir / "sitl-probe.json"
        if a.probe and r.window and probe.exists():
            setpoint_stats(r, json.loads(probe.read_text()), m0, m1)
        if a.keep:
            print(f"  (files of this run: {run_dir})")
    return r


class GcsSink:
    """A ground station's UDP socket (on 127.0.0.1) that counts the frames and bytes the
    bridge forwards to it, in a thread (it never answers: a watching QGroundControl)."""

    def __init__(self) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.frames = self.bytes = 0
        self._lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except OSError:
                continue
            # Frames by their start bytes and lengths (MAVLink 2: 12 + payload + 13 if signed).
            i, n, frames = 0, len(data), 0
            while i + 10 <= n and data[i] == 0xFD:
                i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
                frames += 1
            with self._lock:
                self.frames += frames
                self.bytes += n

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return self.frames, self.bytes

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.sock.close()


def setpoint_stats(r: Run, probe: dict, m0: float, m1: float) -> None:
    gaps, counts = [], []
    for times in probe["arrivals"].values():
        t = np.array([x for x in times if m0 <= x <= m1])
        counts.append(len(t))
        # From the window's start to the first, between them, and from the last to its end.
        edges = np.concatenate([[m0], t, [m1]])
        gaps.append(np.diff(edges).max())
    r.setpoint_rate = float(np.mean(counts)) / (m1 - m0) if counts else 0.0
    r.setpoint_gap = float(max(gaps)) if len(gaps) == r.n else m1 - m0
    lags = [lag for t, lag in probe["lags"] if m0 <= t <= m1]
    r.sitl_lag = 1000.0 * max(lags, default=math.nan)


def print_profile(path: Path, mode: str, top: int, cpu: float) -> None:
    if not path.exists():
        print(f"  no profile at {path}")
        return
    if mode == "cprofile":
        import pstats

        st = pstats.Stats(str(path)).strip_dirs()
        st.sort_stats("tottime").print_stats(top)
        st.sort_stats("cumulative").print_stats(top)
        return
    d = json.loads(path.read_text())
    wall, cpu_s = d["wall"], d["cpu"]
    print(
        f"  time inside the bridge's functions over the window ({wall:.1f} s wall, process "
        f"CPU {100 * cpu_s / wall:.1f} % of a core); calls nest (an outer row includes the "
        "rows under it); CPU is the main thread's (time.thread_time), wall includes time "
        "the process was not running:"
    )
    head = ("CPU % core", "wall % core", "calls/s", "CPU µs/call", "worst ms")
    print("    " + " ".join(f"{h:>11}" for h in head) + "  function")
    for name, (calls, sec, cpu, worst) in d["spent"].items():
        if calls:
            cols = (100 * cpu / wall, 100 * sec / wall, calls / wall, 1e6 * cpu / calls)
            print("    " + " ".join(f"{x:11.2f}" for x in cols) + f" {1e3 * worst:11.2f}  {name}")
    if d["gc"]:
        for gen, (calls, sec, worst) in sorted(d["gc"].items()):
            print(
                f"    gc generation {gen}: {calls} collections, {1e3 * sec / calls:.2f} ms "
                f"mean, {1e3 * worst:.2f} ms worst"
            )
    else:
        print("    the cyclic garbage collector did not run in the window")
    if d["ticks"]:
        w, c = (1e3 * np.array(x) for x in zip(*d["ticks"], strict=True))
        print(
            f"    ControlLoop.tick wall ms p50/p99/max {np.median(w):.2f}/{np.percentile(w, 99):.2f}/"
            f"{w.max():.2f}; its CPU ms p50/p99/max {np.median(c):.2f}/"
            f"{np.percentile(c, 99):.2f}/{c.max():.2f}"
        )


# --- the SITL with a probe (this script, run as the child) --------------------------------
SITL_CHILD = "--run-sitl-probed"


def run_sitl_probed(argv: list[str]) -> int:
    """``SITL_CHILD OUT -- sitl-args``: ``python -m swarmctl_sitl`` that writes to OUT, when it stops,
    the monotonic arrival time of every SET_POSITION_TARGET_LOCAL_NED per system id and
    the lag of a 10 ms ``asyncio.sleep`` (its event loop's stalls)."""
    import asyncio

    out, sep, *rest = argv
    assert sep == "--"
    sys.path.insert(0, str(ROOT))
    from swarmctl_sitl import cli
    from swarmctl_sitl.vehicle import Vehicle

    arrivals: dict[str, list[float]] = {}  # per vehicle (its id: sysids repeat across networks)
    lags: list[tuple[float, float]] = []
    on_local_target = Vehicle.on_local_target

    def probed_target(self, m, t):
        arrivals.setdefault(f"{id(self)}", []).append(time.monotonic())
        return on_local_target(self, m, t)

    Vehicle.on_local_target = probed_target
    serve = cli.serve

    async def probed_serve(*args, **kwargs):
        async def lag():
            while True:
                t = time.monotonic()
                await asyncio.sleep(0.01)
                lags.append((t, time.monotonic() - t - 0.01))

        task = asyncio.create_task(lag())
        try:
            await serve(*args, **kwargs)
        finally:
            task.cancel()
            Path(out).write_text(json.dumps({"arrivals": arrivals, "lags": lags}))

    cli.serve = probed_serve
    return cli.main(rest)


# --- profiling the bridge in its own process (this script, run as the child) ------------
CHILD = "--run-bridge-profiled"


#: Functions timed by ``--profile timers`` (module, attribute path), outermost first.
TIMED = [
    ("swarmctl.link.connection", "Connection.datagram_received"),
    ("swarmctl.link.codec", "split"),
    ("swarmctl.link.connection", "Connection._route"),
    ("swarmctl.link.connection", "Connection._route_position"),
    ("swarmctl.link.channel", "Channel.deliver"),
    ("swarmctl.link.telemetry", "Telemetry.update"),
    ("swarmctl.fly.control_loop", "ControlLoop.tick"),
    ("swarmctl.fly.sensing", "SwarmSensor.observe_clock"),
    ("swarmctl.fly.sensing", "SwarmSensor.snapshot"),
    ("swarmctl.fly.sensing", "SwarmSensor.positions"),
    ("swarmctl.fly.supervisor", "Supervisor.decide"),
    ("swarmctl.fly.supervisor", "Supervisor._judge_links"),
    ("swarmctl.fly.formation_control", "FormationControl.step"),
    ("swarmctl.control.methods", "MapfAssigned.velocity"),
    ("swarmctl.fly.formation_control", "formation_status"),
    ("swarmctl.link.streamer", "SetpointStreamer.send_many"),
    ("swarmctl.link.connection", "Connection.send_setpoints"),
    ("swarmctl.link.vehicle", "Vehicle.send_velocity"),
    ("swarmctl.link.connection", "Connection.send"),
    ("swarmctl.fly.recording", "FlightRecorder.tick"),
    ("swarmctl.fly.recording", "min_separation"),
    ("swarmctl.fly.recording", "FlightRecorder.vehicle_rows"),
    ("swarmctl.record.flightlog", "FlightLog.tick"),
    ("swarmctl.record.flightlog", "dumps"),
    ("swarmctl.link.streamer", "SetpointStreamer.service"),
]


class Timers:
    """Wall time spent inside each :data:`TIMED` function while ``on`` (calls nest), and
    the pauses of the cyclic garbage collector (``gc.callbacks``)."""

    def __init__(self) -> None:
        import gc

        self.on = False
        self.t0 = self.t1 = 0.0
        self.cpu0 = 0.0
        self.spent: dict[str, list] = {}
        self.ticks: list[tuple[float, float]] = []  # (wall, CPU) seconds of each tick
        for module, attr in TIMED:
            self._wrap(module, attr)
        self.gc: dict[int, list] = {}
        self._gc_start = 0.0
        gc.callbacks.append(self._gc)

    def _wrap(self, module: str, attr: str) -> None:
        import importlib

        try:  # the bridge's code moves; a function no longer there is left out
            owner = importlib.import_module(module)
            *path, name = attr.split(".")
            for part in path:
                owner = getattr(owner, part)
            fn = getattr(owner, name)
        except (ImportError, AttributeError):
            print(f"--profile timers: {module}.{attr} not found, not timed", file=sys.stderr)
            return
        entry = self.spent.setdefault(attr, [0, 0.0, 0.0, 0.0])  # calls, wall, CPU, worst
        per_call = self.ticks if attr == "ControlLoop.tick" else None
        clock, cpu = time.perf_counter, time.thread_time

        def timed(*args, **kwargs):
            if not self.on:
                return fn(*args, **kwargs)
            t, c = clock(), cpu()
            try:
                return fn(*args, **kwargs)
            finally:
                dt, dc = clock() - t, cpu() - c
                entry[0] += 1
                entry[1] += dt
                entry[2] += dc
                if dt > entry[3]:
                    entry[3] = dt
                if per_call is not None:
                    per_call.append((dt, dc))

        setattr(owner, name, timed)

    def _gc(self, phase: str, info: dict) -> None:
        if not self.on:
            return
        if phase == "start":
            self._gc_start = time.perf_counter()
        else:
            dt = time.perf_counter() - self._gc_start
            e = self.gc.setdefault(info["generation"], [0, 0.0, 0.0])
            e[0] += 1
            e[1] += dt
            e[2] = max(e[2], dt)

    def start(self) -> None:
        self.t0, self.cpu0 = time.perf_counter(), time.process_time()
        self.on = True

    def dump(self, path: str) -> None:
        self.on = False
        d = {"wall": time.perf_counter() - self.t0, "cpu": time.process_time() - self.cpu0}
        d["spent"] = self.spent
        d["ticks"] = self.ticks
        d["gc"] = {str(k): v for k, v in self.gc.items()}
        Path(path).write_text(json.dumps(d))


def run_bridge_profiled(argv: list[str]) -> int:
    """``CHILD MODE OUT -- swarmctl-args``: SIGUSR1 starts profiling, SIGUSR2 writes OUT."""
    mode, out, sep, *rest = argv
    assert sep == "--"
    sys.path.insert(0, str(ROOT))
    from swarmctl.cli import main as swarmctl_main

    if mode == "cprofile":
        import cProfile

        prof = cProfile.Profile()
        signal.signal(signal.SIGUSR1, lambda *_: prof.enable())

        def stop(*_):
            prof.disable()
            prof.dump_stats(out)

        signal.signal(signal.SIGUSR2, stop)
    else:
        timers = Timers()
        signal.signal(signal.SIGUSR1, lambda *_: timers.start())
        signal.signal(signal.SIGUSR2, lambda *_: timers.dump(out))
    return swarmctl_main(rest)


# --- the report --------------------------------------------------------------------------
def fmt(x: float, d: int = 1) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}"


def table(runs: list[Run]) -> str:
    cols = [
        ("CPU % of a core", lambda r: fmt(r.cpu)),
        ("RSS MB (window peak)", lambda r: fmt(r.rss_mb)),
        ("VmHWM MB", lambda r: fmt(r.hwm_mb)),
        ("latency p50 ms", lambda r: fmt(r.p50, 2)),
        ("latency p99 ms", lambda r: fmt(r.p99, 2)),
        ("latency max ms", lambda r: fmt(r.pmax, 2)),
        ("tick rate Hz", lambda r: fmt(r.tick_hz, 2)),
        ("mean slot error m", lambda r: fmt(r.formation_error, 2)),
        ("failsafes by window end", lambda r: str(r.failsafes)),
        ("setpoints/s per vehicle at SITL", lambda r: fmt(r.setpoint_rate)),
        ("longest setpoint gap s", lambda r: fmt(r.setpoint_gap, 2)),
        ("threads", lambda r: str(r.threads)),
        ("SITL CPU %", lambda r: fmt(r.sitl_cpu)),
        ("SITL sim/real", lambda r: fmt(r.sim_real, 3)),
        ("SITL worst loop lag ms", lambda r: fmt(r.sitl_lag, 0)),
        ("frames/s to the ground station", lambda r: fmt(r.gcs_frames, 0)),
        ("kB/s to the ground station", lambda r: fmt(r.gcs_kbytes, 1)),
    ]
    names = [f"{r.client} (N={r.n})" for r in runs]
    base = next((r for r in runs if r.client == "bridge" and r.error is None), None)
    ratio_cols = []
    if base is not None:
        for r in runs:
            if r.client != "bridge" and r.error is None:
                ratio_cols.append((f"{r.client} / bridge", r))
    head = ["", *names, *[c for c, _ in ratio_cols]]
    rows = [head, ["---"] * len(head)]
    keys = ["cpu", "rss_mb", "hwm_mb", "p50", "p99", "pmax", "tick_hz", "formation_error"]
    keys += ["failsafes", "setpoint_rate", "setpoint_gap", "threads", "sitl_cpu", "sim_real"]
    keys += ["sitl_lag", "gcs_frames", "gcs_kbytes"]
    for (label, f), key in zip(cols, keys, strict=True):
        row = [label, *[f(r) if r.error is None else "failed" for r in runs]]
        for _, r in ratio_cols:
            b, x = getattr(base, key), getattr(r, key)
            row.append(f"{x / b:.2f}×" if b and math.isfinite(b) else "—")
        rows.append(row)
    return "\n".join("| " + " | ".join(map(str, row)) + " |" for row in rows)


def verdict(r: Run) -> str:
    m, t = r.meets(), targets_for(r.n)
    parts = [
        f"CPU ≤ {t['cpu']:g} %: {'yes' if m['cpu'] else 'NO'} ({r.cpu:.1f})",
        f"RSS ≤ {t['rss']:g} MB: {'yes' if m['rss'] else 'NO'} ({max(r.rss_mb, r.hwm_mb):.1f})",
        f"p99 ≤ {t['p99']:g} ms: {'yes' if m['p99'] else 'NO'} ({r.p99:.2f})",
    ]
    if math.isfinite(t["gap"]):
        parts.append(
            f"setpoint gap ≤ {t['gap']:g} s: {'yes' if m['gap'] else 'NO'} ({r.setpoint_gap:.2f})"
        )
    parts.append(f"no failsafe: {'yes' if m['failsafes'] else 'NO'} ({r.failsafes})")
    return f"{r.client} (N={r.n}): " + "; ".join(parts)


def git_state() -> str:
    """HEAD and whether the bridge's or the SITL's files differ from it (others' edits)."""
    try:
        head = subprocess.run(
            ["git", "log", "-1", "--format=%h %s"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "swarmctl", "sitl"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.split("\n")
    except OSError:
        return "unknown"
    changed = [line[3:] for line in dirty if line.strip()]
    return head[:72] + (f" (+ uncommitted: {', '.join(changed)})" if changed else "")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == CHILD:
        sys.exit(run_bridge_profiled(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == SITL_CHILD:
        sys.exit(run_sitl_probed(sys.argv[2:]))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--vehicles", "-n", type=int, default=100)
    p.add_argument("--seconds", type=float, default=30.0, help="measured wall seconds")
    p.add_argument("--rate", type=float, default=20.0, help="control and telemetry rate (Hz)")
    p.add_argument("--speedup", type=float, default=1.0, help="the SITL's speedup")
    p.add_argument("--only", choices=["bridge", "mavsdk", "both"], default="both")
    p.add_argument(
        "--mavsdk-api",
        choices=["asyncio", "direct", "both"],
        default="both",
        help="MAVSDK peer: the mavsdk.asyncio wrapper, the same calls made directly, or both",
    )
    p.add_argument(
        "--layout",
        choices=["px4", "shared"],
        default="px4",
        help="px4: vehicle i on UDP port BASE + i, one link (MAVSDK connection) each;"
        " shared: every vehicle on one port",
    )
    p.add_argument(
        "--networks",
        type=int,
        default=1,
        metavar="K",
        help="K MAVLink networks of N/K vehicles, one shared UDP port each (bridge only)",
    )
    p.add_argument(
        "--sitl-processes",
        action="store_true",
        help="with --networks: the SITL runs one process per network (no --probe then)",
    )
    p.add_argument(
        "--coalesce",
        action="store_true",
        help="the SITL packs each turn's frames into one datagram per peer, as PX4's MAVLink"
        " UDP does (default: a datagram per frame, as the earlier tables)",
    )
    p.add_argument(
        "--quiet",
        action="store_true",
        help="the SITL's vehicles send only what is asked (default: PX4's recorded streams)",
    )
    p.add_argument("--mavsdk-vehicles", type=int, help="N for MAVSDK if it cannot fly --vehicles")
    p.add_argument("--warmup", type=float, default=5.0, help="wall s after control starts")
    p.add_argument("--min-separation", type=float, default=0.5, help="failsafe; 0 disables")
    p.add_argument("--startup-timeout", type=float, default=240.0)
    p.add_argument("--stop-timeout", type=float, default=90.0)
    p.add_argument(
        "--profile",
        choices=["cprofile", "timers"],
        help="profile the bridge over the window: cProfile, or timers around its main"
        " functions and the garbage collector (low overhead)",
    )
    p.add_argument("--top", type=int, default=30, help="--profile: rows to print")
    p.add_argument(
        "--no-probe",
        dest="probe",
        action="store_false",
        help="plain python -m swarmctl_sitl (default: also record when setpoints reach the SITL)",
    )
    p.add_argument(
        "--gcs",
        action="store_true",
        help="also run the bridge forwarding to a ground station (bridge-gcs), side by side",
    )
    p.add_argument("--keep", action="store_true", help="keep (and name) each run's files")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    a = p.parse_args()
    if a.networks > 1:
        if a.vehicles % a.networks:
            p.error("--vehicles must be a multiple of --networks")
        if a.only != "bridge":
            print("--networks: MAVSDK has no networks; only the bridge is run", flush=True)
            a.only = "bridge"
        if a.sitl_processes:
            a.probe = False

    cpu_model = "?"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        cpu_model = next(
            (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?"
        )
    import mavsdk
    import pymavlink

    print(
        f"python {platform.python_version()}, pymavlink {pymavlink.__version__}, "
        f"mavsdk {mavsdk.__version__}; nproc {os.cpu_count()} ({cpu_model}); "
        f"N={a.vehicles}, {a.rate:g} Hz, speedup {a.speedup:g}, layout {a.layout}, "
        f"networks {a.networks}, PX4 streams {'minimal' if a.quiet else 'recorded'}, "
        f"{'coalesced' if a.coalesce else 'one frame per'} datagram, "
        f"window {a.seconds:g} s after {a.warmup:g} s; load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    print("command: " + shlex.join([os.path.relpath(sys.argv[0]), *sys.argv[1:]]), flush=True)
    print(f"commit: {git_state()}", flush=True)
    clients = []
    if a.only in ("bridge", "both"):
        clients.append(("bridge", a.vehicles))
        if a.gcs:
            clients.append(("bridge-gcs", a.vehicles))
    if a.only in ("mavsdk", "both"):
        nm = a.mavsdk_vehicles or a.vehicles
        if a.mavsdk_api in ("asyncio", "both"):
            clients.append(("mavsdk", nm))
        if a.mavsdk_api in ("direct", "both"):
            clients.append(("mavsdk-direct", nm))
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-bridge-") as tmp:
        if a.keep:
            tmp = tempfile.mkdtemp(prefix="bench-bridge-")
        for client, n in clients:
            print(f"{client}: N={n} ...", flush=True)
            r = measure(a, client, n, Path(tmp))
            runs.append(r)
            if r.error:
                print(f"  FAILED: {r.error}", flush=True)
            else:
                print(
                    f"  CPU {r.cpu:.1f} %, RSS {r.rss_mb:.1f} MB (HWM {r.hwm_mb:.1f}), latency "
                    f"p50/p99/max {r.p50:.2f}/{r.p99:.2f}/{r.pmax:.2f} ms, {r.tick_hz:.2f} Hz, "
                    f"{r.ticks} ticks {r.phases}, slot error {r.formation_error:.2f} m, "
                    f"longest setpoint gap {r.setpoint_gap:.2f} s, SITL CPU {r.sitl_cpu:.1f} % "
                    f"(sim/real {r.sim_real:.3f}), load {r.load}",
                    flush=True,
                )
            print(f"  client: {r.command}", flush=True)
    print()
    print(table(runs))
    print()
    for r in runs:
        if r.error is None:
            print(verdict(r))
    print()
    for r in runs:
        print(r.json_line(), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps([r.__dict__ for r in runs], indent=1, default=str))


if __name__ == "__main__":
    main()
