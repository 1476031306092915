"""Command line of the SITL stand-in: ``python -m swarmctl_sitl`` and ``swarmctl sitl``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Sequence

import numpy as np

from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.faults import apply_schedule
from swarmctl_sitl.fleet import Dynamics
from swarmctl_sitl.server import Sitl


def _floats(text: str, n: int) -> tuple[float, ...]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return tuple(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--count", "-n", type=int, default=4, help="number of vehicles")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument(
        "--home",
        type=lambda s: _floats(s, 3),
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="geodetic home of the grid (AMSL metres)",
    )
    p.add_argument("--spacing", type=float, default=3.0, help="metres between homes on the grid")
    p.add_argument("--home-noise", type=float, default=0.0, help="std. dev. of home offsets (m)")
    p.add_argument("--sysid-base", type=int, default=1, help="system id of the first vehicle")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--rate", type=float, default=50.0, help="physics rate (Hz, simulated)")
    p.add_argument(
        "--position-rate",
        type=float,
        help="PX4 position and attitude rate (Hz; default 10 fast, as recorded realistic)",
    )
    p.add_argument(
        "--layout",
        choices=["default", "shared"],
        default="default",
        help="per-vehicle ports (PX4/ArduPilot SITL conventions) or one shared link",
    )
    p.add_argument(
        "--api-port", type=int, default=14540, help="PX4: API link of vehicle i goes to this + i"
    )
    p.add_argument("--gcs-port", type=int, default=14550, help="PX4: GCS link port (0: none)")
    p.add_argument(
        "--ardupilot-port",
        type=int,
        default=14550,
        help="ArduPilot: vehicle i sends to this + 10 i",
    )
    p.add_argument("--shared-port", type=int, default=14550, help="shared layout: the GCS port")
    p.add_argument(
        "--tcp",
        type=int,
        metavar="PORT",
        help="also serve every vehicle on this TCP server port (as ArduPilot SITL's 5760)",
    )
    p.add_argument(
        "--boot",
        choices=["realistic", "fast"],
        help="realistic (default): the recorded firmware's boot and arming delays and PX4's"
        " unasked streams; fast: armable after --ready-after (given alone, it means fast)",
    )
    p.add_argument(
        "--ready-after",
        type=float,
        help="fast boot: simulated seconds until armable (default 2; GPS fix at half)",
    )
    p.add_argument("--signing-key", help="MAVLink 2 signing key: 64 hex digits (32 bytes)")
    p.add_argument(
        "--F", type=lambda s: _floats(s, 2), default=(2.0, 4.0), help="plant drift F (N,E)"
    )
    p.add_argument("--G", type=float, default=2.0, help="plant input gain (G = g·I)")
    p.add_argument(
        "--F-estimate", type=lambda s: _floats(s, 2), help="the inner loop's F̂ (default F)"
    )
    p.add_argument(
        "--wind", type=lambda s: _floats(s, 2), default=(0.0, 0.0), help="wind (N,E m/s)"
    )
    p.add_argument(
        "--dynamics",
        choices=["calibrated", "plant"],
        default="calibrated",
        help="calibrated (default): the velocity response fitted to the real firmware of"
        " --autopilot; plant: the paper's LTI plant (--F, --G, --F-estimate, --multicopter)",
    )
    p.add_argument(
        "--multicopter",
        action="store_true",
        help="plant dynamics: first-order multicopter velocity response",
    )
    p.add_argument("--loss", type=float, default=0.0, help="packet loss on every link (%%)")
    p.add_argument("--latency", type=float, default=0.0, help="one-way latency (ms)")
    p.add_argument("--jitter", type=float, default=0.0, help="latency jitter (ms)")
    p.add_argument(
        "--coalesce", action="store_true", help="pack each turn's frames into one datagram"
    )
    p.add_argument(
        "--faults", metavar="FILE", help="JSON or YAML fault schedule (see docs/sitl.md)"
    )


def config_from_args(a: argparse.Namespace) -> SitlConfig:
    key = None
    if a.signing_key:
        key = bytes.fromhex(a.signing_key)
        if len(key) != 32:
            raise SystemExit("--signing-key must be 32 bytes (64 hex digits)")
    dyn = Dynamics(
        F=np.array(a.F),
        G=a.G * np.eye(2),
        F_estimate=None if a.F_estimate is None else np.array(a.F_estimate),
        wind=np.array(a.wind),
        multicopter=a.multicopter,
    )
    return SitlConfig(
        count=a.count,
        autopilot=a.autopilot,
        home=a.home,
        spacing=a.spacing,
        home_noise=a.home_noise,
        sysids=list(range(a.sysid_base, a.sysid_base + a.count)),
        speedup=a.speedup,
        physics_rate=a.rate,
        position_rate=a.position_rate,
        layout=a.layout,
        api_port=a.api_port,
        gcs_port=a.gcs_port,
        ardupilot_port=a.ardupilot_port,
        shared_port=a.shared_port,
        tcp_port=a.tcp,
        boot=a.boot,
        ready_after=a.ready_after,
        signing_key=key,
        dynamics=dyn,
        dynamics_model=a.dynamics,
        coalesce=a.coalesce,
    )


async def serve(
    cfg: SitlConfig,
    loss: float = 0.0,
    latency: float = 0.0,
    jitter: float = 0.0,
    faults_file: str | None = None,
) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    async with Sitl(cfg) as sitl:
        for v in sitl.vehicles:
            v.faults.loss = loss / 100
            v.faults.latency = latency / 1000
            v.faults.jitter = jitter / 1000
        if faults_file:
            apply_schedule(sitl.vehicles, _read_schedule(faults_file))
        print(f"SITL: {cfg.count} {cfg.autopilot} vehicles, speedup {cfg.speedup}", flush=True)
        for entry in sitl.ports():
            links = ", ".join(
                f"{b[0]}:{b[1]} -> {r[0]}:{r[1]}" for b, r in entry["links"] if r is not None
            )
            print(f"  sysid {entry['sysid']}: {links}", flush=True)
        if sitl.tcp is not None:
            host, port = sitl.tcp.bind
            print(f"  every vehicle: TCP server on {host}:{port} (tcp:{host}:{port})", flush=True)
        await stop.wait()
        print("SITL: stopping", flush=True)


def _read_schedule(path: str) -> list:
    import yaml  # YAML is a superset of JSON

    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f)
    if not isinstance(data, list):
        raise SystemExit(f"{path}: a fault schedule is a list of {{t, vehicle, ...changes}}")
    return data


def main(argv: Sequence[str] | None = None, prog: str = "python -m swarmctl_sitl") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Simulated PX4/ArduPilot swarm")
    add_arguments(p)
    a = p.parse_args(argv)
    asyncio.run(serve(config_from_args(a), a.loss, a.latency, a.jitter, a.faults))
    return 0


if __name__ == "__main__":
    sys.exit(main())
