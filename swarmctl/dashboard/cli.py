"""``swarmctl dashboard``: serve the page that shows a flight live from MQTT.

Registered by ``swarmctl.cli.build_parser`` through :func:`add_parser`. The page talks
to the broker's WebSockets listener itself; this command only tells it where that is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarmctl.dashboard.server import DashboardConfig, DashboardServer, is_loopback

EXIT_BAD_INPUT = 2
#: mosquitto's usual WebSockets port (docs/mqtt.md, "The dashboard").
DEFAULT_WS_PORT = 9001


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``dashboard`` on the CLI's subparsers."""
    p = sub.add_parser(
        "dashboard",
        help="serve a live web dashboard of a flight (MQTT over WebSockets)",
        description=(
            "Serve the dashboard page; the browser connects to the broker's WebSockets "
            "listener and shows the flight live. The broker's ACL decides who may command."
        ),
    )
    p.add_argument(
        "--mqtt",
        metavar="HOST[:PORT]",
        default=f"127.0.0.1:{DEFAULT_WS_PORT}",
        help=f"the broker's WebSockets listener (default port {DEFAULT_WS_PORT})",
    )
    p.add_argument(
        "--ws-url", help="the broker's WebSockets URL, e.g. ws://host:9001/ (overrides --mqtt)"
    )
    p.add_argument("--prefix", help="topic prefix (default: from --mission)")
    p.add_argument(
        "--mission",
        help="mission file: the prefix from its mqtt section, obstacles, geofence, route, formation",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to serve the page on")
    p.add_argument("--port", type=int, default=8080, help="port to serve the page on")
    p.add_argument("--username", help="MQTT user the page connects as (it asks for the password)")
    p.add_argument(
        "--password-file",
        help="hand this file's password to the page (served in config.json; loopback --host only)",
    )
    p.add_argument("--ack-timeout", type=float, default=10.0, help="seconds to wait for an ack")
    p.add_argument("--verbose", action="store_true", help="log every request's path")
    p.set_defaults(func=cmd_dashboard)
    return p


def ws_url(mqtt: str) -> str:
    """``HOST[:PORT]`` → ``ws://HOST:PORT/`` (an IPv6 address in brackets: ``[::1]:9001``)."""
    host, port = mqtt, DEFAULT_WS_PORT
    if mqtt.startswith("["):
        host, _, rest = mqtt[1:].partition("]")
        host = f"[{host}]"
        if rest.startswith(":"):
            port = int(rest[1:])
    elif mqtt.count(":") == 1:
        host, _, p = mqtt.partition(":")
        port = int(p)
    return f"ws://{host}:{port}/"


def _prefix_and_plan(args: argparse.Namespace) -> tuple[str | None, str | None, dict | None]:
    """The prefix (as ``swarmctl monitor --mission`` finds it), the mission's name and
    its plan view; the mission is loaded only when given."""
    if not args.mission:
        return args.prefix, None, None
    from swarmctl.dashboard.server import plan_from_mission
    from swarmctl.mission import load_mission

    m = load_mission(args.mission)
    prefix = args.prefix
    if m.mqtt is not None:
        prefix = prefix or m.mqtt.topic_prefix(m.name)
    return prefix or f"swarmctl/{m.name}", m.name, plan_from_mission(m)


def cmd_dashboard(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C; 2 on bad input (no prefix, a password for a non-local page)."""
    prefix, name, plan = _prefix_and_plan(args)
    if not prefix:
        print("swarmctl dashboard: give --prefix or --mission", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        url = args.ws_url or ws_url(args.mqtt)
    except ValueError:
        print(f"swarmctl dashboard: --mqtt {args.mqtt}: not HOST[:PORT]", file=sys.stderr)
        return EXIT_BAD_INPUT
    password = None
    if args.password_file:
        if not is_loopback(args.host):
            print(
                "swarmctl dashboard: --password-file hands the password to every browser "
                "that loads the page; allowed only with a loopback --host",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
        if not args.username:
            print("swarmctl dashboard: --password-file needs --username", file=sys.stderr)
            return EXIT_BAD_INPUT
        password = Path(args.password_file).read_text().strip()
    config = DashboardConfig(
        url, prefix, args.username, password, name, plan, ack_timeout=args.ack_timeout
    )
    try:
        server = DashboardServer(config, args.host, args.port, quiet=not args.verbose)
    except OSError as exc:
        print(
            f"swarmctl dashboard: cannot serve on {args.host}:{args.port}: {exc.strerror}",
            file=sys.stderr,
        )
        return 1
    print(f"swarmctl dashboard: {server.url} (broker {url}, prefix {prefix})", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.httpd.server_close()
    return 0
