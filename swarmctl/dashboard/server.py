"""The dashboard's web server: the static page and its ``config.json``, nothing else.

Standard library only (``http.server`` in a thread) so the dashboard adds no dependency
and no build step: the page, its script and the vendored MQTT client are plain files
shipped in the package. Every path is resolved inside the static folder and anything
else is a 404, so the server can never hand out another file of the machine.
"""

from __future__ import annotations

import ipaddress
import json
import mimetypes
import threading
from dataclasses import asdict, dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import unquote, urlsplit

if TYPE_CHECKING:
    from swarmctl.mission.schema import Mission

#: The shipped page (package data ``static/*`` and ``static/vendor/*``).
STATIC = Path(__file__).resolve().parent / "static"

#: Content types by suffix: fixed here rather than taken from the machine's mime.types,
#: so that an ES module is always served as JavaScript (browsers refuse it otherwise).
TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".json": "application/json",
    ".md": "text/plain; charset=utf-8",
    "": "text/plain; charset=utf-8",  # vendor/LICENSE
}


@dataclass
class DashboardConfig:
    """What the page is told in ``config.json``.

    ``password`` is None unless the operator explicitly asked for it to be handed to the
    page (``--password-file``): otherwise the page asks for it and keeps it in memory.
    """

    ws_url: str
    prefix: str
    username: str | None = None
    password: str | None = None
    mission: str | None = None
    #: What the mission file says about the plan view (obstacles, geofence, route,
    #: formation offsets), for what the telemetry does not carry; None without --mission.
    plan: dict[str, Any] | None = None
    #: Seconds the page waits for the bridge's ack before showing a timeout.
    ack_timeout: float = 10.0

    def to_json(self) -> bytes:
        body = asdict(self)
        body["ask_password"] = self.username is not None and self.password is None
        return json.dumps(body).encode()


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost' (where a served password stays local)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _xy(v: list[float]) -> list[float]:
    """A mission vector on the plan view: [north, east] (a 3D vector loses its 'up')."""
    return [float(v[0]), float(v[1])]


def _obstacle(spec: Any) -> dict[str, Any]:
    """A mission obstacle in the plan view's terms (the mission's own field names)."""
    if spec.type in ("circle", "sphere", "ball"):
        return {"type": "circle", "center": _xy(spec.center), "radius": spec.radius}
    if spec.type == "box":
        return {"type": "box", "lower": _xy(spec.lower), "upper": _xy(spec.upper)}
    return {"type": "polygon", "vertices": [_xy(p) for p in spec.vertices]}


def plan_from_mission(mission: Mission) -> dict[str, Any]:
    """The static part of the plan view from the mission file.

    The telemetry carries the leader's position but not its route, the obstacles, the
    geofence or the slots' places, so the page draws these from the mission (a
    ``move_leader`` the page sends and the bridge accepts replaces the route there).
    Geodetic polygons and waypoints need the flight's origin, which only the flight
    knows: they are left out.
    """
    plan: dict[str, Any] = {"obstacles": [_obstacle(o) for o in mission.obstacles]}
    g = mission.geofence
    if g is not None:
        plan["geofence"] = {
            "polygon": None if g.polygon is None else [_xy(p) for p in g.polygon],
            "radius": g.radius,
        }
    ld = mission.leader
    plan["route"] = [] if ld.waypoints is None else [_xy(w) for w in ld.waypoints]
    plan["route_start"] = None if ld.start is None else _xy(ld.start)
    try:
        offsets = mission.formation.build().offsets
        plan["formation"] = [_xy(o) for o in offsets.tolist()]
    except ValueError:
        plan["formation"] = None
    return plan


class _Handler(BaseHTTPRequestHandler):
    """GET/HEAD of the static files and ``/config.json``; every other path is a 404."""

    server_version = "swarmctl-dashboard"
    static: Path = STATIC
    config: DashboardConfig
    quiet = True

    def do_GET(self) -> None:
        self._serve(body=True)

    def do_HEAD(self) -> None:
        self._serve(body=False)

    def _serve(self, body: bool) -> None:
        path = unquote(urlsplit(self.path).path)
        if path == "/config.json":
            self._send(HTTPStatus.OK, "application/json", self.config.to_json(), body)
            return
        file = self._resolve(path)
        if file is None:
            self._send(HTTPStatus.NOT_FOUND, TYPES[""], b"not found\n", body)
            return
        kind = TYPES.get(file.suffix) or mimetypes.guess_type(file.name)[0]
        self._send(HTTPStatus.OK, kind or "application/octet-stream", file.read_bytes(), body)

    def _resolve(self, path: str) -> Path | None:
        """The file ``path`` names inside the static folder, or None (outside, missing,
        a folder, a dotfile): resolved first, so neither '..' nor a symlink gets out."""
        relative = path.lstrip("/") or "index.html"
        if any(part.startswith(".") for part in relative.split("/")):
            return None
        root = self.static.resolve()
        try:
            file = (root / relative).resolve()
            found = file.is_relative_to(root) and file.is_file()
        except (OSError, ValueError):  # a NUL byte, a name too long, ...
            return None
        return file if found else None

    def _send(self, status: HTTPStatus, kind: str, data: bytes, body: bool) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(data)))
        # config.json may hold a password the operator chose to hand over: never cached.
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        # Only this server's files, and WebSockets to a broker: nothing from elsewhere.
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
            "object-src 'none'; base-uri 'none'; frame-ancestors 'none'",
        )
        self.end_headers()
        if body:
            self.wfile.write(data)

    def log_message(self, format: str, *args: Any) -> None:
        # Paths only (never a query string, which could carry anything a user pasted).
        if not self.quiet:
            super().log_message("%s", urlsplit(self.path).path)


class DashboardServer:
    """The page served on ``host:port`` from a daemon thread (``port=0``: a free one).

    A thread, not asyncio: the server shares nothing with a flight, and a test or the
    CLI can start and stop it around whatever else it runs.
    """

    def __init__(
        self,
        config: DashboardConfig,
        host: str = "127.0.0.1",
        port: int = 8080,
        static: Path = STATIC,
        quiet: bool = True,
    ) -> None:
        handler = type("Handler", (_Handler,), {"config": config, "static": static, "quiet": quiet})
        self.config = config
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self.thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    @property
    def url(self) -> str:
        host = self.httpd.server_address[0]
        return f"http://{host}:{self.port}/"

    def start(self) -> DashboardServer:
        # A short poll: stop() (shutdown) waits up to one poll interval.
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, args=(0.1,), name="dashboard", daemon=True
        )
        self.thread.start()
        return self

    def serve_forever(self) -> None:
        """In the calling thread, until interrupted (the CLI)."""
        self.httpd.serve_forever()

    def stop(self) -> None:
        if self.thread is not None:
            self.httpd.shutdown()
            self.thread.join(5)
            self.thread = None
        self.httpd.server_close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
