"""The one port every interface plugs into: a flight's status, its events, the operator's verbs.

The live view, the ``--json`` printer and MQTT (and any later interface) see a flight
only through a :class:`FlightPort`; the CLI assembles them. ``swarmctl.fly`` imports no
interface, so an interface can never reach into the flight's internals, and the verbs
mean the same whichever interface sends them.

Each verb answers a :class:`Reply` ``(accepted, reason)`` and changes nothing when it is
refused. Verbs only set what the control loop reads on its next tick (or the operator
abort), so they are safe to call from any task on the flight's event loop.

Interfaces that live on the MAVLink side (ground-station forwarding, RTK corrections)
get the links through the same port: every checked frame the vehicles send
(:meth:`FlightPort.tap`), a frame or a message to send to them
(:meth:`FlightPort.send_frame`, :meth:`FlightPort.broadcast`), each network's signing
key, and a place to report their own figures (:meth:`FlightPort.report`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from swarmctl.control.formations import Formation
from swarmctl.control.frames import controller_frame
from swarmctl.fly.events import Event, EventBus, FlightStatus, Level
from swarmctl.fly.plan_view import route_of
from swarmctl.fly.states import CONTROL_PHASES, Outcome

if TYPE_CHECKING:
    from swarmctl.fly.connect import Links
    from swarmctl.fly.formation_control import FormationControl
    from swarmctl.fly.plan import FlightPlan
    from swarmctl.fly.supervisor import Supervisor
    from swarmctl.link.vehicle import Vehicle
    from swarmctl.mission.schema import Mission


class Reply(NamedTuple):
    accepted: bool
    reason: str


class Interface(Protocol):
    """What a plugged interface offers the flight: started on open, stopped on close
    (after the final state is known, so it can publish it)."""

    def start(self) -> None: ...

    async def stop(self) -> None: ...


class FlightSide(Protocol):
    """The port's contract with the flight: everything :class:`FlightPort` reads or
    calls of it, all public (:class:`~swarmctl.fly.flight.Flight` is the one
    implementation; a test may give a fake)."""

    mission: Mission
    status: FlightStatus
    bus: EventBus
    #: The formation's slots (the vehicles the flight expects).
    n: int
    vehicles: list[Vehicle]
    supervisor: Supervisor
    #: The links: networks, their connections, taps, signing keys, broadcast.
    links: Links
    #: Telemetry streams the interfaces want besides the bridge's (id → Hz).
    extra_streams: dict[int, float]
    #: The plan and the controller, once made (pre-flight, control start).
    plan: FlightPlan | None
    control: FormationControl | None

    @property
    def aborting(self) -> bool: ...

    def request_abort(self) -> int: ...

    def emit(
        self, kind: str, message: str, sysid: int | str | None = None, level: Level = "info", **data
    ) -> Event: ...

    def mission_time(self, wall: float | None = None) -> float: ...

    def positions(self) -> tuple[np.ndarray, np.ndarray]: ...


class FlightPort:
    """``port = flight.port``: read the status, follow the events, steer the flight."""

    def __init__(self, flight: FlightSide) -> None:
        self._flight = flight

    # --- what it shows ------------------------------------------------------------------
    @property
    def mission_name(self) -> str:
        return self._flight.mission.name

    @property
    def status(self) -> FlightStatus:
        return self._flight.status

    @property
    def events(self) -> list[Event]:
        """Every event so far, oldest first."""
        return self._flight.bus.history

    @property
    def commanded(self) -> list[int | str]:
        """The vehicles the controller flies now, by name (``sysid`` or ``"net:sysid"``)."""
        f = self._flight
        return [f.vehicles[k].id for k in f.supervisor.commanded] if f.vehicles else []

    def subscribe(self, listener: Callable[[Event], None]) -> None:
        """``listener(event)`` for every event from now on (it must not block)."""
        self._flight.bus.subscribe(listener)

    def note(self, kind: str, message: str, level: Level = "info", **data) -> None:
        """An interface's own event (e.g. its connection), logged with the flight's."""
        self._flight.emit(kind, message, level=level, **data)

    def report(self, name: str, figures: dict[str, Any]) -> None:
        """An interface's own figures (``status.interfaces[name]``), shown by every view
        and published over MQTT; replaced by the next report."""
        self._flight.status.interfaces[name] = figures

    # --- the links: for forwarding and corrections -------------------------------------
    @property
    def networks(self) -> list[str]:
        """The MAVLink networks' names, in mission order (one network: ``["1"]``)."""
        return [net.name for net in self._flight.links.networks]

    def signing_key(self, network: str) -> bytes | None:
        """The network's MAVLink 2 signing key (None: unsigned, or the links not open yet)."""
        keys = self._flight.links.signing_keys
        names = self.networks
        if network not in names or not keys:
            return None
        return keys[names.index(network)]

    def sysids(self, network: str) -> list[int]:
        """The system ids of the vehicles heard so far on ``network``."""
        return sorted({s for conn in self._flight.links.of(network) for s in conn.channels})

    def request_streams(self, streams: dict[int, float]) -> None:
        """Telemetry an interface needs from every vehicle besides what the bridge asks
        for (message id → Hz; the higher rate wins). Asked at pre-flight: call it from
        ``start()``. The bridge's hot path drops these unread; :meth:`tap` sees them."""
        ours = self._flight.extra_streams
        for msg_id, rate in streams.items():
            ours[msg_id] = max(rate, ours.get(msg_id, 0.0))

    def tap(self, listener: Callable[[str, bytes], None]) -> None:
        """``listener(network, frame)`` for every frame any vehicle sends: whole, CRC- and
        signature-checked, of every message id (those the bridge itself never reads
        too), our own echo excepted. It runs in the receive path: it must not block."""
        self._flight.links.add_tap(listener)

    def send_frame(self, network: str, frame: bytes, target: int | None = None) -> int:
        """Send a whole frame as it is to vehicle ``target`` of ``network`` (None: all of
        them); the number of destinations (0: not heard yet). The caller signs it for
        the network (:meth:`signing_key`)."""
        return sum(conn.send_raw(frame, target) for conn in self._flight.links.of(network))

    def broadcast(self, msg) -> int:
        """Send one message to every vehicle of every network, packed and signed per
        network by the bridge's own links; the number of links it went out on."""
        return self._flight.links.broadcast(msg)

    # --- the operator's verbs -----------------------------------------------------------
    def _not_controlling(self) -> str | None:
        f = self._flight
        if f.control is None or f.status.phase not in CONTROL_PHASES:
            return f"not in formation control (phase {f.status.phase})"
        if f.supervisor.requested is not None:
            return f"the flight is already ending ({f.supervisor.requested})"
        return None

    def pause(self) -> Reply:
        """Hold every vehicle where it is (still in OFFBOARD/GUIDED): pulled to a point it
        passes as it brakes (``supervisor.hold_at``), not left on a zero velocity."""
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        f = self._flight
        if f.supervisor.paused_at is not None:
            return Reply(False, "already paused")
        f.supervisor.pause(f.mission_time())
        f.emit("paused", "operator: paused (holding)")
        return Reply(True, "paused")

    def resume(self) -> Reply:
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        f = self._flight
        if f.supervisor.paused_at is None:
            return Reply(False, "not paused")
        began = f.supervisor.resume()
        f.control.pause_for(f.mission_time() - began)
        f.emit("resumed", "operator: resumed")
        return Reply(True, "resumed")

    def land(self) -> Reply:
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        self._flight.supervisor.request(Outcome.LAND_ALL)
        return Reply(True, "landing every vehicle")

    def return_to_launch(self) -> Reply:
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        self._flight.supervisor.request(Outcome.RTL_ALL)
        return Reply(True, "returning every vehicle to launch")

    def abort(self) -> Reply:
        """Hold every vehicle, then land (as the first Ctrl-C)."""
        if self._flight.aborting:
            return Reply(False, "already aborting")
        self._flight.request_abort()
        return Reply(True, "aborting: hold, then land")

    def retire(self, sysid: int | str) -> Reply:
        """Send one vehicle out of the formation (issue 24): it climbs to a free layer and
        lands in the landing's safe order, and a ready spare takes its slot (none left:
        the formation flies without it). Refused for a vehicle the flight does not know
        or does not fly in the formation now, and during the end."""
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        f = self._flight
        ks = [k for k, v in enumerate(f.vehicles) if str(v.id) == str(sysid)]
        if not ks:
            return Reply(False, f"no vehicle {sysid} in this flight")
        (k,) = ks
        if k not in f.supervisor.commanded or k in f.supervisor.healing.retiring:
            state = f.supervisor.states[k]
            return Reply(False, f"vehicle {sysid} is not flown in the formation ({state})")
        f.supervisor.request_retire(k)
        f.emit("retire", f"operator: retire vehicle {sysid}", f.vehicles[k].id, step="asked")
        return Reply(True, f"retiring vehicle {sysid}")

    def move_leader(
        self,
        waypoints: list[list[float]] | None = None,
        velocity: list[float] | None = None,
        speed: float | None = None,
    ) -> Reply:
        """A new route for the formation centre: waypoints (north, east) at ``speed``, or a velocity."""
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        f = self._flight
        cap = f.plan.setup.leader.speed_cap
        if waypoints is not None:
            speed = speed or f.mission.leader.speed or 0.5 * cap
            if speed > cap:
                return Reply(False, f"speed {speed:g} is above the leader's cap {cap:g} m/s")
            fence = f.plan.geofence
            if fence is not None:
                flat = fence.violations(np.array(waypoints), np.full(len(waypoints), np.nan))
                bad = [
                    p
                    for p, w in zip(waypoints, flat, strict=True)
                    if any(b.kind.horizontal for b in w)
                ]
                if bad:
                    return Reply(False, f"waypoint(s) {bad} outside the geofence")
        elif velocity is not None and float(np.linalg.norm(velocity)) > cap:
            return Reply(
                False,
                f"velocity {float(np.linalg.norm(velocity)):g} m/s is above the leader's cap {cap:g}",
            )
        if f.plan.dim == 3:  # a 3D route: 2D points at the formation centre's altitude
            up = float(f.control.leader.position[2])
            if waypoints is not None:
                waypoints = [list(w[:3]) if len(w) >= 3 else [*w[:2], up] for w in waypoints]
            if velocity is not None:
                velocity = list(velocity[:3]) + [0.0] * (3 - len(velocity))
        paused = f.supervisor.paused_at is not None
        f.control.set_route(f.mission_time(), waypoints, velocity, speed or 0.0, not paused)
        f.status.route = route_of(f.control.leader.trajectory)  # all of it still ahead
        what = (
            f"{len(waypoints)} waypoint(s) at {speed:g} m/s"
            if waypoints is not None
            else f"velocity {velocity}"
        )
        f.emit("route", f"operator: new leader route: {what}")
        return Reply(True, "new route")

    def change_formation(self, formation: Formation) -> Reply:
        if (why := self._not_controlling()) is not None:
            return Reply(False, why)
        f = self._flight
        dim = f.plan.dim
        if formation.dim > dim:
            return Reply(False, "this flight flies a planar (2D) formation: no 3D one")
        formation = formation.lifted(dim)  # a planar one in a 3D flight: at the centre's level
        if formation.n != f.n:
            return Reply(False, f"the formation has {formation.n} slots; this flight has {f.n}")
        ned = f.positions()[0]
        x = controller_frame(ned, dim)
        f.control.set_formation(formation, x[f.supervisor.commanded])
        f.emit("formation", f"operator: new formation of {formation.n} slots (reassigned)")
        return Reply(True, "new formation")
