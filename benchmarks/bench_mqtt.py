"""Does MQTT telemetry cost the control loop anything?

The bridge flies N SITL vehicles (the SITL in its own process, one shared UDP link) at
20 Hz, once without MQTT and once publishing swarm and per-vehicle telemetry at 10 Hz
through a real mosquitto (its own process), with a subscriber process counting what
arrives. For each run: the control tick's latency (from the flight log: reading the
positions to the last setpoint sent), the achieved tick rate, the bridge's CPU, and the
MQTT messages received per second.

    python benchmarks/bench_mqtt.py --vehicles 100 --seconds 30
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from mqtt_broker import Broker  # noqa: E402  (the tests' broker helper: a real mosquitto)

PREFIX = "swarmctl/bench"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mission(n: int, port: int, mqtt_port: int | None, rate: float) -> dict:
    side = int(np.ceil(np.sqrt(n)))
    data = {
        "name": "bench-mqtt",
        "formation": {
            "shape": "grid",
            "rows": side,
            "cols": int(np.ceil(n / side)),
            "spacing": 5.0,
        },
        "method": "mapf-assigned",
        "limits": {"s_max": 3.0},
        "tolerance": 0.5,
        "plant": {"F": [0, 0], "G": [[1, 0], [0, 1]]},
        "leader": {"velocity": [0.5, 0.0], "start_when": "start"},
        "vehicles": {
            "links": [f"udpin:127.0.0.1:{port}"],
            "count": n,
            "connect_timeout": 60,
            "ready_timeout": 60,
        },
        "flight": {"altitude": 10, "rate": 20, "telemetry_rate": 20, "max_time": 3600},
        "failsafe": {"min_separation": 0.5, "link_timeout": 5.0, "stale_after": 1.0},
        "log": {"tlog": False, "plots": False},
    }
    if side * int(np.ceil(n / side)) != n:
        raise SystemExit("--vehicles must fill a grid (e.g. 100, 64, 36)")
    if mqtt_port is not None:
        data["mqtt"] = {
            "host": "127.0.0.1",
            "port": mqtt_port,
            "prefix": PREFIX,
            "telemetry_rate": rate,
        }
    return data


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


SUBSCRIBER = """
import asyncio, sys, time, json, aiomqtt
port, prefix, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
async def main():
    count, first = 0, None
    async with aiomqtt.Client("127.0.0.1", port) as c:
        await c.subscribe(prefix + "/vehicles/+")
        print("ready", flush=True)
        end = None
        async for m in c.messages:
            now = time.monotonic()
            if first is None:
                first = now
                end = now + seconds
            count += 1
            if now >= end:
                break
    print(json.dumps({"vehicle_msgs_per_s": count / (now - first)}), flush=True)
asyncio.run(main())
"""


def run_once(n: int, seconds: float, rate: float, with_mqtt: bool, tmp: Path) -> dict:
    port = free_udp_port()
    broker = Broker(tmp / ("broker" if with_mqtt else "none")).start() if with_mqtt else None
    sitl = subprocess.Popen(
        [sys.executable, "-m", "swarmctl_sitl", "--count", str(n), "--layout", "shared"]
        + ["--shared-port", str(port), "--spacing", "5", "--ready-after", "0.5"]
        + ["--F", "0,0", "--G", "1", "--position-rate", "20"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    path = tmp / f"mission-{'mqtt' if with_mqtt else 'plain'}.yaml"
    path.write_text(yaml.safe_dump(mission(n, port, broker.port if broker else None, rate)))
    out = tmp / f"out-{'mqtt' if with_mqtt else 'plain'}"
    bridge = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--no-sitl", "--json"]
        + ["--out", str(out), "--no-plots"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    sub = None
    try:
        for line in bridge.stdout:
            if json.loads(line).get("kind") == "control":
                break
        time.sleep(3.0)  # settle
        if broker is not None:
            sub = subprocess.Popen(
                [sys.executable, "-c", SUBSCRIBER, str(broker.port), PREFIX, str(seconds)],
                stdout=subprocess.PIPE,
                text=True,
            )
            sub.stdout.readline()
        w0, c0 = time.monotonic(), cpu_seconds(bridge.pid)
        t_start = time.time()
        time.sleep(seconds)
        w1, c1 = time.monotonic(), cpu_seconds(bridge.pid)
        t_end = time.time()
        received = json.loads(sub.stdout.readline()) if sub is not None else {}
    finally:
        bridge.send_signal(signal.SIGINT)
        try:
            bridge.wait(120)
        except subprocess.TimeoutExpired:
            bridge.kill()
        sitl.terminate()
        sitl.wait(10)
        if sub is not None:
            sub.kill()
        if broker is not None:
            broker.stop()
    ticks = [
        json.loads(line)
        for line in (out / "flight.jsonl").read_text().splitlines()
        if '"type":"tick"' in line
    ]
    window = [k for k in ticks if t_start <= k["wall"] <= t_end]
    lat = np.array([k["latency_ms"] for k in window])
    return {
        "mqtt": with_mqtt,
        "ticks_per_s": len(window) / (t_end - t_start),
        "latency_p50_ms": float(np.percentile(lat, 50)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "latency_max_ms": float(lat.max()),
        "cpu_percent": 100.0 * (c1 - c0) / (w1 - w0),
        **received,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=10.0, help="MQTT telemetry rate (Hz)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-mqtt-") as d:
        tmp = Path(d)
        rows = [run_once(args.vehicles, args.seconds, args.rate, m, tmp) for m in (False, True)]
    print(f"bridge flying {args.vehicles} SITL vehicles at 20 Hz, {args.seconds:g} s window")
    print(
        f"{'':>14}{'ticks/s':>9}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'CPU %':>8}{'MQTT msg/s':>12}"
    )
    for r in rows:
        print(
            f"{'with MQTT' if r['mqtt'] else 'without MQTT':>14}{r['ticks_per_s']:>9.1f}"
            f"{r['latency_p50_ms']:>9.2f}{r['latency_p99_ms']:>9.2f}{r['latency_max_ms']:>9.2f}"
            f"{r['cpu_percent']:>8.1f}{r.get('vehicle_msgs_per_s', float('nan')):>12.0f}"
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
