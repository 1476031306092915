"""Does MQTT telemetry cost the control loop anything?

Flight mode (the default): the bridge flies N SITL vehicles (the SITL in its own
process, one shared UDP link) at 20 Hz, once without MQTT and once publishing telemetry
at ``--rate`` in payload schema ``--schema`` (1: swarm + one message per vehicle; 2: the
whole swarm in one message) through a real mosquitto (its own process), with a
subscriber process counting what arrives. For each run: the control tick's latency
(from the flight log: reading the positions to the last setpoint sent), the achieved
tick rate, the bridge's CPU, and the MQTT messages received per second. One MAVLink
network holds at most 254 vehicles: a larger N flies ``--networks`` networks (default
ceil(N / 250); the stand-in's ``--networks``, one shared port each, coalesced datagrams).

    python benchmarks/bench_mqtt.py --vehicles 100 --seconds 30 --schema 1
    python benchmarks/bench_mqtt.py --vehicles 1000 --control-rate 10 --rate 5 --schema 2

Isolated mode (``--isolated``): the publishing cost alone, for swarms the stand-in cannot
fly (or to see the publishing alone). For each case ``N:schema`` a fresh worker process runs the real
``MqttInterface`` on a synthetic status of N vehicles (refreshed at the telemetry rate,
as the bridge refreshes its own; ids ``"net:sysid"`` on ceil(N/254) networks), once
without MQTT and once publishing to a real mosquitto, side by side; its CPU (% of one
core) over the window, the difference, what a subscriber received, and the broker's CPU.

    python benchmarks/bench_mqtt.py --isolated --cases 1000:2,100:1 --rate 5 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from bench_bridge import network_layout  # noqa: E402  (the stand-in's layout of networks)
from mqtt_broker import Broker  # noqa: E402  (the tests' broker helper: a real mosquitto)
from udp_ports import free_udp_base  # noqa: E402

PREFIX = "swarmctl/bench"


def grid(n: int) -> tuple[int, int]:
    """rows × cols == n, as square as n allows (1000: 25 × 40)."""
    rows = max(d for d in range(1, int(np.sqrt(n)) + 1) if n % d == 0)
    return rows, n // rows


def mission(
    n: int,
    port: int,
    mqtt_port: int | None,
    rate: float,
    schema: int = 1,
    networks: int = 1,
    control_rate: float = 20.0,
) -> dict:
    """The flight; with ``networks`` > 1 the vehicles are that many MAVLink networks of
    n / networks, network j on UDP ``port + j``."""
    rows, cols = grid(n)
    formation = {"shape": "grid", "rows": rows, "cols": cols, "spacing": 5.0}
    if networks > 1:
        formation = {"offsets": network_layout(n, networks)}
    if networks == 1:
        vehicles: dict = {"links": [f"udpin:127.0.0.1:{port}"], "count": n}
    else:
        vehicles = {
            "networks": [
                {"links": [f"udpin:127.0.0.1:{port + j}"], "count": n // networks}
                for j in range(networks)
            ]
        }
    data = {
        "name": "bench-mqtt",
        "formation": formation,
        "method": "mapf-assigned",
        "limits": {"s_max": 3.0},
        "tolerance": 0.5,
        "plant": {"F": [0, 0], "G": [[1, 0], [0, 1]]},
        "leader": {"velocity": [0.5, 0.0], "start_when": "start"},
        "vehicles": {**vehicles, "connect_timeout": 60 + n / 10, "ready_timeout": 60 + n / 5},
        "flight": {
            "altitude": 10,
            "rate": control_rate,
            "telemetry_rate": control_rate,
            "max_time": 3600,
            "takeoff_timeout": 60 + n / 10,
        },
        "failsafe": {"min_separation": 0.5, "link_timeout": 5.0, "stale_after": 1.0},
        "log": {"tlog": False, "plots": False},
    }
    if mqtt_port is not None:
        data["mqtt"] = {
            "host": "127.0.0.1",
            "port": mqtt_port,
            "prefix": PREFIX,
            "telemetry_rate": rate,
            "schema": schema,
        }
    return data


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


SUBSCRIBER = """
import asyncio, sys, time, json, aiomqtt
port, prefix, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
async def main():
    count, vehicle, size, first = 0, 0, 0, None
    async with aiomqtt.Client("127.0.0.1", port, max_queued_incoming_messages=0) as c:
        await c.subscribe(prefix + "/vehicles/+")
        await c.subscribe(prefix + "/swarm")
        print("ready", flush=True)
        end = None
        async for m in c.messages:
            now = time.monotonic()
            if m.retain:
                continue  # the swarm state retained from before this window
            if first is None:  # the window opens at the first message (not counted)
                first = now
                end = now + seconds
                continue
            count += 1
            vehicle += "/vehicles/" in str(m.topic)
            size += len(m.payload)
            if now >= end:
                break
    span = max(now - first, 1e-9)
    print(json.dumps({"msgs_per_s": count / span, "vehicle_msgs_per_s": vehicle / span,
                      "kbytes_per_s": size / span / 1000}), flush=True)
asyncio.run(main())
"""


def start_subscriber(port: int, seconds: float) -> subprocess.Popen:
    """The subscriber process (SUBSCRIBER), once it is subscribed."""
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, str(port), PREFIX, str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    sub.stdout.readline()  # "ready"
    return sub


def run_once(
    n: int,
    seconds: float,
    rate: float,
    with_mqtt: bool,
    tmp: Path,
    schema: int = 1,
    networks: int = 1,
    control_rate: float = 20.0,
) -> dict:
    port = free_udp_base(networks)
    broker = Broker(tmp / ("broker" if with_mqtt else "none")).start() if with_mqtt else None
    argv = [sys.executable, "-m", "swarmctl_sitl", "--count", str(n // networks)]
    argv += ["--layout", "shared", "--shared-port", str(port), "--spacing", "5"]
    argv += ["--ready-after", "0.5", "--F", "0,0", "--G", "1"]
    argv += ["--position-rate", f"{control_rate:g}"]
    if networks > 1:
        argv += ["--networks", str(networks), "--coalesce"]
    sitl = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = tmp / f"mission-{'mqtt' if with_mqtt else 'plain'}.yaml"
    spec = mission(n, port, broker.port if broker else None, rate, schema, networks, control_rate)
    path.write_text(yaml.safe_dump(spec))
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
            sub = start_subscriber(broker.port, seconds)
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
        "mode": "flight",
        "vehicles": n,
        "networks": networks,
        "control_rate_hz": control_rate,
        "schema": schema,
        "rate_hz": rate,
        "mqtt": with_mqtt,
        "ticks_per_s": len(window) / (t_end - t_start),
        "latency_p50_ms": float(np.percentile(lat, 50)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "latency_max_ms": float(lat.max()),
        "cpu_percent": 100.0 * (c1 - c0) / (w1 - w0),
        **received,
    }


WORKER = """
import asyncio, json, math, sys, time
from swarmctl.mission.mqtt import MqttSpec
from swarmctl.mqtt.interface import MqttInterface
from swarmctl.mqtt.synthetic import SyntheticPort, advance, synthetic_status
n, schema, rate, seconds, port = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
async def main():
    status = synthetic_status(n, networks=math.ceil(n / 254), mission="bench")
    mi = None
    if port:
        spec = MqttSpec(port=port, prefix=sys.argv[6], telemetry_rate=rate, schema=schema)
        mi = MqttInterface(SyntheticPort(status), spec)
        mi.start()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    async def refresh():  # the bridge refreshes its status at the views' / MQTT's rate
        while True:
            advance(status, loop.time() - t0)
            await asyncio.sleep(1.0 / rate)
    task = asyncio.create_task(refresh())
    await asyncio.sleep(2.0)  # connect, settle
    if mi is not None and not mi.connected:
        raise SystemExit("not connected to the broker")
    print("measuring", flush=True)
    p0 = mi.counters["published"] if mi else 0
    w0, c0 = time.monotonic(), time.process_time()
    await asyncio.sleep(seconds)
    w1, c1 = time.monotonic(), time.process_time()
    out = {"cpu_percent": 100 * (c1 - c0) / (w1 - w0)}
    if mi is not None:
        out["published_per_s"] = (mi.counters["published"] - p0) / (w1 - w0)
        out["dropped"] = mi.counters["dropped"]
    print(json.dumps(out), flush=True)
    task.cancel()
    if mi is not None:
        await mi.stop()
asyncio.run(main())
"""


def isolated_once(n: int, schema: int, rate: float, seconds: float, mqtt: bool, tmp: Path):
    """One worker process: N synthetic vehicles, with or without the MQTT interface."""
    broker = Broker(tmp / f"broker-{n}-{schema}").start() if mqtt else None
    sub = None
    try:
        if broker is not None:
            sub = start_subscriber(broker.port, seconds)
        worker = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(n), str(schema), str(rate), str(seconds)]
            + [str(broker.port if broker else 0), PREFIX],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        assert worker.stdout.readline().strip() == "measuring", "the worker failed"
        b0, w0 = (cpu_seconds(broker.proc.pid) if broker else 0.0), time.monotonic()
        result = json.loads(worker.stdout.readline())
        b1, w1 = (cpu_seconds(broker.proc.pid) if broker else 0.0), time.monotonic()
        worker.wait(30)
        received = json.loads(sub.stdout.readline()) if sub is not None else {}
    finally:
        if sub is not None:
            sub.kill()
        if broker is not None:
            broker.stop()
    row = {
        "mode": "isolated",
        "vehicles": n,
        "schema": schema,
        "rate_hz": rate,
        "mqtt": mqtt,
        **result,
        **received,
    }
    if broker is not None:
        row["broker_cpu_percent"] = 100 * (b1 - b0) / (w1 - w0)
    return row


def isolated(cases: list[tuple[int, int]], rate: float, seconds: float) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-mqtt-") as d:
        for n, schema in cases:
            without = isolated_once(n, schema, rate, seconds, False, Path(d))
            with_ = isolated_once(n, schema, rate, seconds, True, Path(d))
            with_["cpu_delta_percent"] = with_["cpu_percent"] - without["cpu_percent"]
            rows += [without, with_]
    print(
        f"MQTT publishing cost in isolation: synthetic status at {rate:g} Hz, "
        f"{seconds:g} s window, CPU in % of one core"
    )
    head = ("vehicles", "schema", "MQTT", "CPU %", "Δ CPU %", "msg/s", "kB/s", "broker %")
    print(f"{head[0]:>9}{head[1]:>7}{head[2]:>6}" + "".join(f"{h:>10}" for h in head[3:]))
    for r in rows:
        cells = [
            r["cpu_percent"],
            r.get("cpu_delta_percent"),
            r.get("msgs_per_s"),
            r.get("kbytes_per_s"),
            r.get("broker_cpu_percent"),
        ]
        print(
            f"{r['vehicles']:>9}{r['schema']:>7}{'yes' if r['mqtt'] else 'no':>6}"
            + "".join(f"{'—' if c is None else f'{c:.1f}':>10}" for c in cells)
        )
    for r in rows:
        print(json.dumps(r))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=10.0, help="MQTT telemetry rate (Hz)")
    ap.add_argument("--schema", type=int, choices=(1, 2), default=1, help="mqtt.schema")
    ap.add_argument(
        "--isolated", action="store_true", help="the publishing cost alone (synthetic status)"
    )
    ap.add_argument(
        "--cases",
        default="1000:2,100:1",
        help="isolated mode: N:schema,... (default 1000:2,100:1)",
    )
    ap.add_argument(
        "--networks", type=int, help="flight mode: MAVLink networks (default: ceil(N / 250))"
    )
    ap.add_argument(
        "--control-rate", type=float, default=20.0, help="flight mode: control and position Hz"
    )
    args = ap.parse_args()
    if args.isolated:
        cases = [tuple(int(x) for x in c.split(":")) for c in args.cases.split(",")]
        if any(s not in (1, 2) for _, s in cases):
            raise SystemExit("--cases: schema 1 or 2")
        isolated(cases, args.rate, args.seconds)
        return
    networks = args.networks or math.ceil(args.vehicles / 250)
    if args.vehicles % networks or args.vehicles // networks > 254:
        raise SystemExit("flight mode: N / networks vehicles per network, at most 254 each")
    with tempfile.TemporaryDirectory(prefix="bench-mqtt-") as d:
        tmp = Path(d)
        rows = [
            run_once(
                args.vehicles,
                args.seconds,
                args.rate,
                m,
                tmp,
                args.schema,
                networks,
                args.control_rate,
            )
            for m in (False, True)
        ]
    print(
        f"bridge flying {args.vehicles} SITL vehicles on {networks} network(s) at "
        f"{args.control_rate:g} Hz, {args.seconds:g} s window, "
        f"MQTT schema {args.schema} at {args.rate:g} Hz"
    )
    print(
        f"{'':>14}{'ticks/s':>9}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'CPU %':>8}"
        f"{'MQTT msg/s':>12}{'kB/s':>8}"
    )
    for r in rows:
        print(
            f"{'with MQTT' if r['mqtt'] else 'without MQTT':>14}{r['ticks_per_s']:>9.1f}"
            f"{r['latency_p50_ms']:>9.2f}{r['latency_p99_ms']:>9.2f}{r['latency_max_ms']:>9.2f}"
            f"{r['cpu_percent']:>8.1f}{r.get('msgs_per_s', float('nan')):>12.0f}"
            f"{r.get('kbytes_per_s', float('nan')):>8.0f}"
        )
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
