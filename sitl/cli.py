"""Command line of the SITL stand-in: ``python -m swarmctl_sitl`` and ``swarmctl sitl``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import signal
import subprocess
import sys
from collections.abc import Sequence

import numpy as np

from swarmctl_sitl.autopilots import AUTOPILOTS
from swarmctl_sitl.config import PX4_STREAMS, SitlConfig
from swarmctl_sitl.faults import apply_schedule
from swarmctl_sitl.fleet import Dynamics
from swarmctl_sitl.networks import network_configs
from swarmctl_sitl.radio import RadioConfig
from swarmctl_sitl.server import Sitl


def _floats(text: str, n: int) -> tuple[float, ...]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return tuple(parts)


def _float_list(text: str) -> list[float]:
    try:
        return [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Every option of the stand-in, one function per group (in --help order)."""
    _fleet_arguments(p)
    _time_arguments(p)
    _port_arguments(p)
    _boot_arguments(p)
    _dynamics_arguments(p)
    _link_fault_arguments(p)
    _radio_arguments(p)
    _vehicle_arguments(p)
    _network_arguments(p)


def _fleet_arguments(p: argparse.ArgumentParser) -> None:
    """The fleet: how many, which firmware, where and with which system ids."""
    p.add_argument("--count", "-n", type=int, default=4, help="number of vehicles")
    p.add_argument("--autopilot", choices=list(AUTOPILOTS), default="px4")
    p.add_argument(
        "--home",
        type=lambda s: _floats(s, 3),
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="geodetic home of the grid (AMSL metres)",
    )
    p.add_argument("--spacing", type=float, default=3.0, help="metres between homes on the grid")
    p.add_argument("--home-noise", type=float, default=0.0, help="std. dev. of home offsets (m)")


def _time_arguments(p: argparse.ArgumentParser) -> None:
    """Time: the speedup, the host-stall lockstep and the physics and stream rates."""
    p.add_argument("--sysid-base", type=int, default=1, help="system id of the first vehicle")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument(
        "--max-host-stall",
        type=float,
        default=0.05,
        help="wall seconds this process may be held up before the simulated world waits"
        " for the rest (lockstep; 0: never, a stall leaps speedup x its length)",
    )
    p.add_argument("--rate", type=float, default=50.0, help="physics rate (Hz, simulated)")
    p.add_argument(
        "--position-rate",
        type=float,
        help="PX4 position and attitude rate (Hz; default 10 with the minimal streams, as"
        " recorded with --px4-streams recorded)",
    )


def _port_arguments(p: argparse.ArgumentParser) -> None:
    """The ports: per-vehicle (the firmware's SITL conventions) or shared, and TCP."""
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


def _boot_arguments(p: argparse.ArgumentParser) -> None:
    """The boot timeline and MAVLink 2 signing."""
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


def _dynamics_arguments(p: argparse.ArgumentParser) -> None:
    """The velocity response: calibrated to the firmware, or the paper's plant."""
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


def _link_fault_arguments(p: argparse.ArgumentParser) -> None:
    """Faults of every link: loss, fades, latency; coalesced datagrams."""
    p.add_argument("--loss", type=float, default=0.0, help="packet loss on every link (%%)")
    p.add_argument(
        "--burst",
        type=float,
        default=0.0,
        help="the loss comes in fades of this mean length (simulated s; 0: independent)",
    )
    p.add_argument("--latency", type=float, default=0.0, help="one-way latency (ms)")
    p.add_argument("--jitter", type=float, default=0.0, help="latency jitter (ms)")
    p.add_argument(
        "--coalesce", action="store_true", help="pack each turn's frames into one datagram"
    )


def _radio_arguments(p: argparse.ArgumentParser) -> None:
    """A SiK telemetry radio between the vehicles and the bridge (off by default)."""
    p.add_argument(
        "--radio",
        type=float,
        metavar="AIR_KBPS",
        help="put the vehicles behind a SiK radio of this air rate (kbit/s; SiK's default"
        " 64): budget, TDM windows, a 2048 B buffer, RADIO_STATUS (docs/sitl.md)",
    )
    p.add_argument("--radio-ecc", action="store_true", help="radio: Golay ECC (halves the rate)")
    p.add_argument(
        "--radio-max-window",
        type=float,
        default=131.0,
        metavar="MS",
        help="radio: MAX_WINDOW, the longest transmit window (ms; default 131)",
    )
    p.add_argument(
        "--radio-per-vehicle",
        action="store_true",
        help="radio: one radio per vehicle (default: one for the network)",
    )


def _radio_config(a: argparse.Namespace) -> RadioConfig | None:
    if a.radio is None:
        return None
    return RadioConfig(
        air_kbps=a.radio,
        ecc=a.radio_ecc,
        max_window_ms=a.radio_max_window,
        shared=not a.radio_per_vehicle,
    )


def _vehicle_arguments(p: argparse.ArgumentParser) -> None:
    """Faults and differences of the vehicles: arming, schedules, power-on, ground, climb, PX4 quirks."""
    p.add_argument(
        "--arm-refused-for",
        type=float,
        default=0.0,
        metavar="S",
        help="every vehicle refuses arming for S simulated seconds from its first arm"
        " attempt although it reports ready (the fault arm_refused_for)",
    )
    p.add_argument(
        "--faults", metavar="FILE", help="JSON or YAML fault schedule (see docs/sitl.md)"
    )
    p.add_argument(
        "--power-on",
        type=_float_list,
        metavar="S,S,...",
        help="simulated second each vehicle is powered on (one value: all); silent before,"
        " its time_boot_ms and boot start there",
    )
    p.add_argument(
        "--home-altitudes",
        type=_float_list,
        metavar="M,M,...",
        help="metres added to each vehicle's home altitude (one value: all): uneven ground",
    )
    p.add_argument(
        "--climb-spread",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="take-off climb rates differ by up to this fraction (seeded; default 0)",
    )
    p.add_argument(
        "--battery-capacity",
        type=float,
        default=None,
        metavar="S",
        help="a battery that drains with flight time and load: S seconds of hover from"
        " full, reported as the firmware does (default: the old fixed drain)",
    )
    p.add_argument(
        "--px4-takeoff-race",
        type=float,
        default=0.0,
        metavar="S",
        help="PX4: a mode change accepted in AUTO_TAKEOFF applies S simulated seconds"
        " later, lost to AUTO_LOITER if the take-off completes first (0: off)",
    )
    p.add_argument(
        "--px4-streams",
        choices=list(PX4_STREAMS),
        help="PX4's unasked streams: recorded (what the recorded firmware sends, ~260 msg/s"
        " a vehicle) or minimal (default: recorded with the realistic boot, minimal with"
        " the fast one)",
    )


def _network_arguments(p: argparse.ArgumentParser) -> None:
    """Several MAVLink networks, in one process or one each."""
    p.add_argument(
        "--networks",
        type=int,
        default=1,
        metavar="K",
        help="serve K MAVLink networks of --count vehicles each (the same sysids in each;"
        " network j's ports are network 0's + j x --network-stride)",
    )
    p.add_argument(
        "--network-stride",
        type=int,
        metavar="S",
        help="ports between networks (default: 1 with --layout shared, 1000 for PX4's"
        " per-vehicle ports, 10 x count for ArduPilot's)",
    )
    p.add_argument(
        "--network-index",
        type=int,
        metavar="J",
        help="serve only network J of --networks (its ports, homes and seed): one process"
        " per network",
    )
    p.add_argument(
        "--processes",
        action="store_true",
        help="with --networks K: run each network in a process of its own"
        " (as K invocations with --network-index j)",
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
        max_host_stall=a.max_host_stall,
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
        px4_streams=a.px4_streams,
        power_on=a.power_on,
        home_altitudes=a.home_altitudes,
        climb_spread=a.climb_spread,
        px4_takeoff_race=a.px4_takeoff_race,
        radio=_radio_config(a),
        battery=None if a.battery_capacity is None else {"capacity_s": a.battery_capacity},
    )


async def serve(
    cfg: SitlConfig,
    loss: float = 0.0,
    latency: float = 0.0,
    jitter: float = 0.0,
    faults_file: str | None = None,
    *,
    burst: float = 0.0,
    arm_refused_for: float = 0.0,
    networks: int = 1,
    stride: int | None = None,
    index: int | None = None,
) -> None:
    """Serve ``networks`` networks (or only network ``index`` of them) until a signal."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    if index is None:
        configs = list(enumerate(network_configs(cfg, networks, stride)))
    else:
        configs = [(index, network_configs(cfg, networks, stride)[index])]
    sitls = _make_sitls([c for _j, c in configs], faults_file, arm_refused_for)
    try:
        for sitl in sitls:
            await sitl.start()
            for v in sitl.vehicles:
                v.faults.loss = loss / 100
                v.faults.burst = burst
                v.faults.latency = latency / 1000
                v.faults.jitter = jitter / 1000
        _announce(cfg, configs, sitls, networks, index)
        await stop.wait()
        for sitl in sitls:
            if (stalls := sitl.host_stall_summary()) is not None:
                _say(f"SITL: {stalls}")
        _say("SITL: stopping")
    finally:
        for sitl in sitls:
            await sitl.stop()


def _make_sitls(
    configs: list[SitlConfig], faults_file: str | None, arm_refused_for: float
) -> list[Sitl]:
    """One stand-in per configuration, with the fault schedule of ``faults_file``
    applied before anything starts (an unknown vehicle is an error, not a traceback)."""
    schedule = _read_schedule(faults_file) if faults_file else None
    sitls = [Sitl(c) for c in configs]
    for sitl in sitls:
        for v in sitl.vehicles:
            v.faults.arm_refused_for = arm_refused_for
        if schedule:
            try:
                apply_schedule(sitl.vehicles, schedule)
            except ValueError as exc:
                raise SystemExit(f"--faults {faults_file}: {exc}") from None
    return sitls


def _announce(
    cfg: SitlConfig,
    configs: list[tuple[int, SitlConfig]],
    sitls: list[Sitl],
    networks: int,
    index: int | None,
) -> None:
    """The stand-in's first lines: what runs and where each vehicle listens."""
    head = f"{cfg.count} {cfg.autopilot} vehicles, speedup {cfg.speedup}"
    if networks == 1 and index is None:
        _say(f"SITL: {head}")
        _print_vehicles(sitls[0])
        return
    if index is None:
        _say(f"SITL: {networks} networks of {head}")
    else:
        _say(f"SITL: network {index} of {networks}: {head}")
    few = len(sitls) * cfg.count <= PER_VEHICLE_LINES
    for (j, _c), sitl in zip(configs, sitls, strict=True):
        _say(f"  network {j}: {_network_summary(sitl)}")
        if few:
            _print_vehicles(sitl, indent="    ")


#: Several networks: per-vehicle port lines only up to this many vehicles in all.
PER_VEHICLE_LINES = 32


def _print_vehicles(sitl: Sitl, indent: str = "  ") -> None:
    for entry in sitl.ports():
        links = ", ".join(
            f"{b[0]}:{b[1]} -> {r[0]}:{r[1]}" for b, r in entry["links"] if r is not None
        )
        _say(f"{indent}sysid {entry['sysid']}: {links}")
    if sitl.tcp is not None:
        host, port = sitl.tcp.bind
        _say(f"{indent}every vehicle: TCP server on {host}:{port} (tcp:{host}:{port})")


def _span(values: list[int]) -> str:
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}..{hi}"


def _network_summary(sitl: Sitl) -> str:
    """One line of a network's ports: sysids, then each kind of link's port ranges."""
    sysids = [v.sysid for v in sitl.vehicles]
    kinds: dict[str, list] = {}
    for link in sitl.links:
        if link is sitl.tcp or link.remote is None:
            continue
        kinds.setdefault(re.sub(r"[\d-]+$", "", link.name), []).append(link)
    parts = []
    for kind, links in kinds.items():
        host = links[0].bind[0]
        binds = _span([lk.bind[1] for lk in links])
        remotes = _span([lk.remote[1] for lk in links])
        parts.append(f"{kind} {host}:{binds} -> {links[0].remote[0]}:{remotes}")
    if sitl.tcp is not None:
        host, port = sitl.tcp.bind
        parts.append(f"TCP server on {host}:{port}")
    return f"sysids {_span(sysids)}: " + ", ".join(parts)


def _say(line: str) -> None:
    """One line of the stand-in's report, in one write: with ``--processes`` the
    children share one stdout pipe, and ``print`` (unbuffered, as a test or a log
    reader runs it) writes the text and its newline apart, so two children's lines ran
    into one ("...speedup 4.0SITL: network 0 ...") and a reader waiting for each line
    waited for ever. A write of under PIPE_BUF bytes to a pipe is never interleaved."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _serve_processes(argv: list[str], networks: int) -> int:
    """Run network j of ``networks`` in child process j (``--network-index j``) until a signal."""
    children = [
        subprocess.Popen([sys.executable, "-m", "swarmctl_sitl", *argv, "--network-index", str(j)])
        for j in range(networks)
    ]

    def forward(signum: int, _frame: object) -> None:
        for c in children:
            if c.poll() is None:
                c.send_signal(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, forward)
    rc = 0
    for c in children:
        while True:
            try:
                rc = max(rc, c.wait())
                break
            except KeyboardInterrupt:  # pragma: no cover
                forward(signal.SIGINT, None)
    return rc


def _read_schedule(path: str) -> list:
    import yaml  # YAML is a superset of JSON

    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f)
    if not isinstance(data, list):
        raise SystemExit(f"{path}: a fault schedule is a list of {{t, sysid, ...changes}}")
    return data


def main(argv: Sequence[str] | None = None, prog: str = "python -m swarmctl_sitl") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Simulated PX4/ArduPilot swarm")
    add_arguments(p)
    a = p.parse_args(argv)
    if a.networks < 1:
        p.error("--networks must be at least 1")
    if a.network_index is not None and not 0 <= a.network_index < a.networks:
        p.error("--network-index must be in 0 .. --networks - 1")
    try:
        cfg = config_from_args(a)
    except ValueError as exc:
        p.error(str(exc))
    try:
        network_configs(cfg, a.networks, a.network_stride)
    except ValueError as exc:
        p.error(str(exc))
    if a.processes and a.network_index is None and a.networks > 1:
        args = list(sys.argv[1:] if argv is None else argv)
        args = [x for x in args if x != "--processes"]
        _say(f"SITL: {a.networks} networks, one process each")
        return _serve_processes(args, a.networks)
    asyncio.run(
        serve(
            cfg,
            a.loss,
            a.latency,
            a.jitter,
            a.faults,
            burst=a.burst,
            arm_refused_for=a.arm_refused_for,
            networks=a.networks,
            stride=a.network_stride,
            index=a.network_index,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
