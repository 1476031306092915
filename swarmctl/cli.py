"""The ``swarmctl`` command line."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from swarmctl.control.methods import METHODS
from swarmctl.mission import MissionError, load_mission
from swarmctl.mission.schema import Mission

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


def _load(path: str, simulate: bool = False) -> Mission:
    mission = load_mission(path)
    if simulate:
        from swarmctl.mission.schema import simulation_errors

        problems = simulation_errors(mission)
        if problems:
            raise MissionError(path, problems)
    return mission


def _out_dir(arg: str | None, mission: Mission) -> Path:
    return Path(arg) if arg else Path("runs") / mission.name


def cmd_validate(args: argparse.Namespace) -> int:
    status = 0
    for path in args.missions:
        try:
            m = _load(path)
        except MissionError as exc:
            print(exc, file=sys.stderr)
            status = EXIT_BAD_INPUT
            continue
        f = m.formation.build()
        print(f"{path}: ok ({m.name}: {f.n} agents, {f.dim}D, method {m.method})")
    return status


def _fmt(value: float | None, digits: int = 2) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def cmd_simulate(args: argparse.Namespace) -> int:
    from swarmctl.sim.engine import run
    from swarmctl.sim.records import write_csv
    from swarmctl.sim.scenario import scenario_from_mission
    from swarmctl.sim.starts import random_starts

    mission = _load(args.mission, simulate=True)
    sc = scenario_from_mission(mission, args.method)
    seed = mission.sim.seed if args.seed is None else args.seed
    if sc.start_positions is not None:
        starts = sc.start_positions[None]
        start_text = "positions from the mission"
    else:
        starts = random_starts(sc.start_box, 1, sc.formation.n, np.random.default_rng(seed))
        start_text = f"random in the start box, seed {seed}"
    # Fly on for half a formation-crossing time after converging, to show the hold.
    settle = 0.5 * sc.formation.covering_radius / sc.control.s_max
    out = run(sc, starts, record=True, settle=settle)
    unit = "s" if mission.units == "si" else "time units"
    ok = bool(out.success[0])
    print(f"mission         {mission.name} ({sc.method}, {sc.formation.n} agents, {sc.dim}D)")
    print(f"start           {start_text}")
    switch = "— (no Phase 1)" if sc.method == "fpf" else f"{_fmt(out.switch_time[0])} {unit}"
    print(f"switch time     {switch}")
    if ok:
        print(f"converged       {_fmt(out.converge_time[0])} {unit} (tolerance {sc.tolerance})")
        print(f"run ended       {_fmt(out.end_time[0])} {unit}")
    else:
        print(f"NOT converged   {out.failure[0]} (run ended at {_fmt(out.end_time[0])} {unit})")
    print("final errors    " + " ".join(_fmt(e, 4) for e in out.final_errors[0]))
    print(f"min separation  {_fmt(out.min_separation[0], 3)}")
    if sc.obstacles:
        print(f"obstacle entry  {'YES' if out.obstacle_entry[0] else 'none'}")

    outdir = _out_dir(args.out, mission)
    written = [write_csv(out.history, outdir / "run.csv")]
    if not args.no_plots:
        written += _plots(out, sc, outdir, args.gif)
    print("wrote           " + ", ".join(str(p) for p in written))
    return 0 if ok else EXIT_FAILED


def _plots(out, sc, outdir: Path, gif: bool) -> list[Path]:
    try:
        from swarmctl import plots
    except ImportError as exc:  # matplotlib is an optional extra
        print(f"plots skipped: {exc} (pip install 'swarmctl[plots]')", file=sys.stderr)
        return []
    hist = out.history.arrays()
    switch = out.switch_time[0] if np.isfinite(out.switch_time[0]) else None
    title = f"{sc.method}"
    paths = [
        plots.plot_trajectories(
            hist, sc.formation, sc.obstacles, switch, outdir / "trajectories.png", title
        ),
        plots.plot_errors(hist, switch, sc.tolerance, outdir / "errors.png", title),
    ]
    if gif:
        paths.append(plots.animate(hist, sc.formation, sc.obstacles, outdir / "run.gif"))
    return paths


def cmd_compare(args: argparse.Namespace) -> int:
    from swarmctl.sim.scenario import scenario_from_mission
    from swarmctl.sim.study import compare
    from swarmctl.view import progress_bar

    mission = _load(args.mission, simulate=True)
    sc = scenario_from_mission(mission)
    seed = mission.sim.seed if args.seed is None else args.seed
    methods = args.methods or list(METHODS)
    with progress_bar(14, args.quiet) as bar:
        tasks = {m: bar.add_task(m, total=args.trials) for m in methods}
        report = compare(
            sc,
            args.trials,
            seed,
            methods,
            on_progress=lambda m, done, total: bar.update(tasks[m], completed=done),
        )
    report["mission"] = str(args.mission)
    report["command"] = " ".join(["swarmctl", *sys.argv[1:]]) if sys.argv else ""
    unit = "s" if mission.units == "si" else "t.u."
    print(
        f"{args.trials} trials, seed {seed}, horizon {sc.horizon} {unit}, tolerance {sc.tolerance}"
    )
    print(f"{'method':<15}{'success':>9}{'median':>9}{'p95':>9}{'min sep':>9}  failure modes")
    for m, r in report["methods"].items():
        modes = ", ".join(f"{k} {v}" for k, v in r["failure_modes"].items()) or "—"
        print(
            f"{m:<15}{100 * r['success_rate']:>8.1f}%{_fmt(r['converge_time_median'], 1):>9}"
            f"{_fmt(r['converge_time_p95'], 1):>9}{_fmt(r['min_separation_min'], 3):>9}  {modes}"
        )
    outdir = _out_dir(args.out, mission)
    outdir.mkdir(parents=True, exist_ok=True)
    json_path = outdir / "compare.json"
    json_path.write_text(json.dumps(report, indent=1))
    written = [json_path]
    if not args.no_plots:
        try:
            from swarmctl import plots

            written.append(
                plots.plot_compare(report["methods"], outdir / "compare.png", mission.name)
            )
        except ImportError as exc:
            print(f"plot skipped: {exc}", file=sys.stderr)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


EXIT_ABORTED = 3
EXIT_NO_VEHICLES = 4
#: A link could not be opened (host, port in use, device, refused): nothing was commanded.
EXIT_LINK = 5
#: Pre-flight failed: a vehicle never became ready (or refused to arm); nothing flew.
EXIT_PREFLIGHT = 6


def plug_interfaces(flight, mission: Mission, mission_path: Path | None) -> list:
    """The interfaces a mission asks for, plugged into the flight's port: MQTT, the
    ground stations (``gcs:``), the RTK corrections (``rtk:``)."""
    plugged = []
    base = None if mission_path is None else mission_path.parent
    if mission.mqtt is not None:
        from swarmctl.mqtt.interface import MqttInterface

        plugged.append(MqttInterface(flight.port, mission.mqtt, base))
    if mission.gcs is not None:
        from swarmctl.gcs.forwarder import GcsForwarder

        plugged.append(GcsForwarder(flight.port, mission.gcs, base))
    if mission.rtk is not None:
        try:
            from swarmctl.rtk.interface import RtkInterface
        except ImportError as exc:  # pyrtcm / pygnssutils: the rtk extra
            why = f"needs {exc.name}: pip install 'swarmctl[rtk]'"
            raise MissionError(mission_path or "mission", [("rtk", why)]) from None
        plugged.append(RtkInterface(flight.port, mission.rtk, base))
    for interface in plugged:
        flight.plug(interface)
    return plugged


def freeze_gc_at_control(port) -> None:
    """When formation control starts, move everything built so far (it lives for the
    whole flight) out of the garbage collector's generations, so its passes stay short
    and rare: a long pass stalls the event loop, and with it the setpoint stream."""
    import gc

    def on_event(event) -> None:
        if event.kind == "control":
            gc.freeze()

    port.subscribe(on_event)


def with_command_line(mission: Mission, args: argparse.Namespace) -> Mission:
    """The mission with ``--gcs`` (added to ``gcs.endpoints``) and ``--rtk`` (replaces
    ``rtk.source``); a bad value is a :class:`MissionError` naming the option."""
    from pydantic import ValidationError

    from swarmctl.mission.gcs import GcsSpec

    def build(option: str, make):
        try:
            return make()
        except ValidationError as exc:
            problems = [(option, e["msg"].removeprefix("Value error, ")) for e in exc.errors()]
        except ValueError as exc:
            problems = [(option, str(exc))]
        raise MissionError(args.mission, problems)

    update: dict = {}
    if getattr(args, "gcs", None):
        gcs = mission.gcs
        urls = list(dict.fromkeys([*(gcs.endpoints if gcs is not None else []), *args.gcs]))
        fields = gcs.model_dump(exclude={"endpoints"}) if gcs is not None else {}
        update["gcs"] = build("--gcs", lambda: GcsSpec(endpoints=urls, **fields))
    if getattr(args, "rtk", None):
        from swarmctl.mission.rtk import RtkSpec, rtk_from_cli

        def rtk() -> RtkSpec:
            spec = rtk_from_cli(args.rtk)
            if mission.rtk is None:
                return spec
            # The section's other settings (rate limit, credentials, GGA) stay.
            keep = mission.rtk.model_dump(exclude={"source"}, exclude_unset=True)
            if spec.password_env is not None:
                keep.update(password_env=spec.password_env, password_file=None)
            return RtkSpec.model_validate({**keep, "source": args.rtk})

        update["rtk"] = build("--rtk", rtk)
    return mission.model_copy(update=update) if update else mission


def simulated_time_problems(mission: Mission, args: argparse.Namespace) -> list[tuple[str, str]]:
    """Why ``--simulated-time`` cannot fly this mission (empty: it can).

    Simulated time moves only when every task of this process waits, so everything the
    flight talks to must be in the process: the bundled stand-in, and no outside peer
    (a real vehicle, a ground station, a broker, a caster) that keeps the wall's time
    and would see the flight race by."""
    problems = []
    if mission.sitl is None or args.no_sitl:
        problems.append(
            (
                "sitl",
                "--simulated-time flies the bundled stand-in: the mission needs a sitl: section (and no --no-sitl)",
            )
        )
    if args.link:
        problems.append(
            (
                "vehicles.links",
                "--simulated-time cannot fly --link: a vehicle outside the process keeps the wall's time",
            )
        )
    for section in ("gcs", "mqtt", "rtk"):
        if getattr(mission, section, None) is not None:
            problems.append(
                (
                    section,
                    f"--simulated-time cannot serve {section}: its peers outside the process keep the wall's time",
                )
            )
    return problems


def _flight_out(args: argparse.Namespace, mission: Mission) -> Path:
    """The flight's log folder: ``--out``, ``log.dir``, or one folder per flight (a
    flight's records are never overwritten by the next)."""
    if args.out or mission.log.dir:
        return Path(args.out or mission.log.dir)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path("runs") / mission.name / f"flight-{stamp}"


def build_flight(mission: Mission, args: argparse.Namespace, out: Path):
    """The flight of ``swarmctl fly`` with its plug-ins: the bundled stand-in (a mission
    with a ``sitl:`` section, unless ``--no-sitl``) and the interfaces it asks for."""
    from swarmctl.fly.flight import Flight

    standin = None
    if mission.sitl is not None and not args.no_sitl:
        from swarmctl.standin import BundledStandIn

        standin = BundledStandIn(mission)
    flight = Flight(
        mission, Path(args.mission), standin=standin, out_dir=out, links=args.link or None
    )
    plug_interfaces(flight, mission, Path(args.mission))
    freeze_gc_at_control(flight.port)
    return flight


def _run_flight(flight, args: argparse.Namespace):
    """Fly, with the live view or the JSON events; Ctrl-C aborts (twice: exits now)."""
    import asyncio
    import signal

    from swarmctl import simtime
    from swarmctl.view import JsonEvents, TerminalView

    port = flight.port

    def on_signal() -> None:
        if flight.request_abort() > 1:  # the second Ctrl-C: holds were sent; go now
            raise SystemExit(130)

    async def main():
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        return await flight.run()

    if args.json:
        port.subscribe(JsonEvents())
        view = contextlib.nullcontext()
    else:
        view = TerminalView(port.status, port.events)
    with view:
        if args.simulated_time:
            return simtime.run(main(), pace=args.pace)
        return asyncio.run(main())


def _flight_plots(mission: Mission, args: argparse.Namespace, out: Path) -> list[Path]:
    if not (mission.log.plots and not args.no_plots and (out / "flight.jsonl").exists()):
        return []
    try:
        from swarmctl.record.plot_flight import plot_flight

        return plot_flight(out / "flight.jsonl", out)
    except ImportError as exc:
        print(f"plots skipped: {exc} (pip install 'swarmctl[plots]')", file=sys.stderr)
    except ValueError as exc:  # nothing flown under control: no figure to draw
        print(f"plots skipped: {exc}", file=sys.stderr)
    return []


def _print_flight(mission: Mission, result, out: Path, written: list[Path], as_json: bool) -> None:
    """The flight's summary: one JSON line, or the summary line and what was written."""
    if as_json:
        summary = {
            **result.summary(),
            "log": str(out / "flight.jsonl"),
            "plots": [str(p) for p in written],
        }
        print(json.dumps({"kind": "summary", **summary}))
        return
    formed = f"formed at t = {result.formed_at:.1f} s" if result.formed else "formation NOT reached"
    down = (
        "landed"
        if result.landed
        else "NOT all landed: "
        + ", ".join(f"{e.sysid} {e.where}" for e in result.vehicles if not e.landed)
    )
    tracking = result.tracking.text()  # the trajectory phase's, else the last one's
    print(
        f"{mission.name}: {result.outcome}, {formed}, {down}"
        + (f", {tracking}" if tracking else "")
    )
    print("wrote " + ", ".join([str(out / "flight.jsonl"), *map(str, written)]))


def cmd_fly(args: argparse.Namespace) -> int:
    from swarmctl.fly.errors import (
        FlightError,
        LinkBudgetTooSmall,
        MissingVehicles,
        PreflightFailed,
    )
    from swarmctl.fly.plan import prepare_flight
    from swarmctl.fly.states import Outcome
    from swarmctl.link.errors import LinkOpenError

    mission = with_command_line(_load(args.mission), args)
    problems = prepare_flight(mission, Path(args.mission))
    if args.simulated_time:
        problems += simulated_time_problems(mission, args)
    if args.pace is not None and not (args.simulated_time and args.pace > 0):
        problems.append(
            ("--pace", f"--pace is a positive speed for --simulated-time, not {args.pace:g}")
        )
    if problems:
        raise MissionError(args.mission, problems)
    out = _flight_out(args, mission)
    flight = build_flight(mission, args, out)
    try:
        result = _run_flight(flight, args)
    except LinkOpenError as exc:
        print(f"swarmctl fly: link {exc}; nothing was commanded", file=sys.stderr)
        return EXIT_LINK
    except (MissingVehicles, PreflightFailed, FlightError) as exc:
        print(f"swarmctl fly: {exc}", file=sys.stderr)
        if isinstance(exc, MissingVehicles):
            return EXIT_NO_VEHICLES
        if isinstance(exc, LinkBudgetTooSmall):
            return EXIT_BAD_INPUT  # the mission asks more than its link carries
        return EXIT_PREFLIGHT if isinstance(exc, PreflightFailed) else EXIT_FAILED
    _print_flight(mission, result, out, _flight_plots(mission, args, out), args.json)
    if result.outcome == Outcome.ABORT:
        return EXIT_ABORTED
    return 0 if result.success else EXIT_FAILED


def cmd_plot(args: argparse.Namespace) -> int:
    from swarmctl.record.plot_flight import plot_flight

    log = Path(args.log)
    out = Path(args.out) if args.out else log.parent
    written = plot_flight(log, out, gif=args.gif)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    import asyncio
    import os

    import aiomqtt

    from swarmctl.mqtt.monitor import MonitorState, run_monitor
    from swarmctl.view import TerminalView

    prefix = args.prefix
    if args.mission:
        m = _load(args.mission)
        if m.mqtt is not None:
            prefix = prefix or m.mqtt.topic_prefix(m.name)
        prefix = prefix or f"swarmctl/{m.name}"
    if not prefix:
        print("swarmctl monitor: give --prefix or --mission", file=sys.stderr)
        return EXIT_BAD_INPUT
    password = None
    if args.password_file:
        password = Path(args.password_file).read_text().strip()
    elif args.password_env:
        password = os.environ.get(args.password_env)
    client_args = {
        "hostname": args.mqtt,
        "port": args.port,
        "username": args.username,
        "password": password,
        "protocol": aiomqtt.ProtocolVersion.V5,
    }
    if args.tls_ca:
        import ssl

        client_args["tls_context"] = ssl.create_default_context(cafile=args.tls_ca)
    state = MonitorState(prefix)

    def show(topic: str, payload: bytes) -> None:
        print(json.dumps({"topic": topic, "payload": json.loads(payload or b"null")}), flush=True)

    async def main() -> None:
        await run_monitor(
            client_args, prefix, show if args.json else None, args.until_offline, state
        )

    view = contextlib.nullcontext() if args.json else TerminalView(state.status, state.events)
    try:
        with view:
            asyncio.run(main())
    except KeyboardInterrupt:
        return 0
    except aiomqtt.MqttError as exc:
        print(f"swarmctl monitor: {args.mqtt}:{args.port}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def cmd_sitl(argv: Sequence[str]) -> int:
    """The stand-in's own command line (imported only when this command runs)."""
    from swarmctl_sitl.cli import main as sitl_main

    return sitl_main(list(argv), prog="swarmctl sitl")


def _add_offline_parsers(sub) -> None:
    """``validate``, ``simulate`` and ``compare``: the missions without vehicles."""
    v = sub.add_parser("validate", help="check mission files and report every problem")
    v.add_argument("missions", nargs="+", metavar="MISSION")
    v.set_defaults(func=cmd_validate)

    s = sub.add_parser("simulate", help="simulate one run offline and plot it")
    s.add_argument("--mission", required=True)
    s.add_argument("--method", choices=list(METHODS))
    s.add_argument("--seed", type=int, help="seed for a random start (default: the mission's)")
    s.add_argument("--out", help="output folder (default: runs/<mission name>)")
    s.add_argument("--gif", action="store_true", help="also write an animated GIF")
    s.add_argument("--no-plots", action="store_true")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("compare", help="Monte Carlo of all methods on the same random starts")
    c.add_argument("--mission", required=True)
    c.add_argument("--trials", type=int, default=1000)
    c.add_argument("--seed", type=int)
    c.add_argument("--methods", nargs="+", choices=list(METHODS))
    c.add_argument("--out")
    c.add_argument("--no-plots", action="store_true")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_compare)


def _add_fly_parser(sub) -> None:
    f = sub.add_parser(
        "fly", help="fly a mission over MAVLink (the bundled SITL if it has a sitl: section)"
    )
    f.add_argument("--mission", required=True)
    f.add_argument(
        "--no-sitl", action="store_true", help="ignore the sitl: section; fly what the links reach"
    )
    f.add_argument(
        "--link", action="append", metavar="URL", help="override vehicles.links (repeatable)"
    )
    f.add_argument("--out", help="log folder (default: log.dir or runs/<mission name>)")
    f.add_argument(
        "--json", action="store_true", help="print events as JSON lines instead of the live view"
    )
    f.add_argument("--no-plots", action="store_true")
    f.add_argument(
        "--simulated-time",
        action="store_true",
        help="a dry run on simulated time: the bundled stand-in and the bridge share one"
        " clock that moves only when both wait, so a long mission takes only the CPU time"
        " it needs (no outside peers: no --link, gcs, mqtt or rtk)",
    )
    f.add_argument(
        "--pace",
        type=float,
        metavar="K",
        help="with --simulated-time: an idle wait takes 1/K of the wall, so the flight runs"
        " at most K times as fast as in real time and, on a busy machine, slower rather"
        " than late (default: as fast as the CPU allows)",
    )
    f.add_argument(
        "--gcs",
        action="append",
        metavar="URL",
        help="forward to a ground station: udpout:|udpin:|tcp:|tcpin:HOST:PORT (repeatable)",
    )
    f.add_argument(
        "--rtk",
        metavar="SOURCE",
        help="RTCM 3 corrections to every vehicle: tcp:HOST:PORT, serial:DEV[:BAUD], ntrip://HOST[:PORT]/MOUNT",
    )
    f.set_defaults(func=cmd_fly)


def _add_watch_parsers(sub) -> None:
    """``plot`` and ``monitor``: a flight's figures, a flight followed over MQTT."""
    pl = sub.add_parser("plot", help="the paper-style figures of a flight log")
    pl.add_argument("log", metavar="LOG", help="a flight.jsonl written by swarmctl fly")
    pl.add_argument("--out", help="output folder (default: the log's)")
    pl.add_argument("--gif", action="store_true")
    pl.set_defaults(func=cmd_plot)

    mo = sub.add_parser("monitor", help="a live view of a flight, built only from MQTT")
    mo.add_argument("--mqtt", required=True, metavar="HOST", help="the broker")
    mo.add_argument("--port", type=int, default=1883)
    mo.add_argument("--prefix", help="topic prefix (default: from --mission)")
    mo.add_argument("--mission", help="take the prefix from this mission's mqtt section")
    mo.add_argument("--username")
    mo.add_argument("--password-file")
    mo.add_argument("--password-env")
    mo.add_argument("--tls-ca", metavar="FILE", help="CA certificate: connect with TLS")
    mo.add_argument("--json", action="store_true", help="print every message as a JSON line")
    mo.add_argument(
        "--until-offline", action="store_true", help="exit when the bridge goes offline"
    )
    mo.set_defaults(func=cmd_monitor)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarmctl", description="MAPF swarm formation control")
    sub = p.add_subparsers(dest="command", required=True)
    _add_offline_parsers(sub)
    _add_fly_parser(sub)
    _add_watch_parsers(sub)

    from swarmctl.dashboard.cli import add_parser as add_dashboard_parser
    from swarmctl.sweep.cli import add_parser as add_sweep_parser

    add_sweep_parser(sub)  # swarmctl sweep: a grid of Monte Carlo cells on Ray
    add_dashboard_parser(sub)  # swarmctl dashboard: the swarm in a browser, over MQTT

    # Listed here; its arguments are the stand-in's own (main() hands them over), so the
    # SITL is imported only when this command runs.
    sub.add_parser("sitl", help="run the bundled SITL stand-in (simulated PX4/ArduPilot swarm)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sitl"]:
        return cmd_sitl(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MissionError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
