"""The connect phase: open each network's links (and the stand-in on them, if one is
plugged), then wait until every expected vehicle is heard and name the slots.

The stand-in is a plug-in (:class:`StandIn`), started by whoever builds the flight
(``swarmctl fly``: :class:`swarmctl.standin.BundledStandIn`), so ``swarmctl.fly``
imports neither the simulator nor the stand-in.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from swarmctl.fly.errors import MissingVehicles, WrongAutopilot
from swarmctl.fly.events import VehicleStatus, vehicle_id
from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.telemetry import USED_MESSAGES
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission


class StandIn(Protocol):
    """A simulated swarm the flight's links open onto: one server per network, started
    once that network's link listens, stopped when the flight closes."""

    #: Each network's server, in network order (tests read its truth).
    servers: list[Any]

    async def start(
        self, port: int, key: bytes | None, first: int, count: int, sysids: list[int] | None
    ) -> str:
        """Start the server of slots ``first`` .. ``first + count - 1`` sending to
        127.0.0.1:``port``; a line for the ``sitl`` event."""
        ...

    def stall_reports(self) -> list[str]:
        """What each server says of host stalls it waited out (empty: none)."""
        ...

    async def stop(self) -> None: ...


class Links:
    """Every network's connections, and the vehicles heard on them."""

    def __init__(self, mission: Mission, links: list[str] | None) -> None:
        self.mission = mission
        #: The MAVLink networks (one unless ``vehicles.networks`` lists several);
        #: ``links`` (the command line's ``--link``) replaces the links of a single one.
        self.networks = mission.vehicles.network_list()
        if links:
            if len(self.networks) > 1:
                raise ValueError(
                    "--link replaces the links of one network; the mission has several"
                )
            self.networks = [self.networks[0].model_copy(update={"links": list(links)})]
        self.multi = len(self.networks) > 1
        self.n = mission.formation.build().n
        #: The spares' system ids (one network): heard and identified after the slots'.
        self.spares = list(mission.vehicles.spares)
        self.connections: list[Connection] = []
        #: The connections of each network, in network order.
        self.per_network: list[list[Connection]] = []
        #: ``tap(network, frame)`` on every connection.
        self.taps: list[Callable[[str, bytes], None]] = []
        #: Each network's signing key (None: unsigned), once the links are open.
        self.signing_keys: list[bytes | None] = []

    def sizes(self) -> list[int]:
        """How many vehicles each network holds: the slots' and the spares'."""
        return [net.size if self.multi else self.n + len(self.spares) for net in self.networks]

    async def open(
        self,
        keys: list[bytes | None],
        tlog: Callable[[str], Any],
        standin: StandIn | None,
        emit: Callable[..., Any],
    ) -> None:
        """Open every network's links; with a stand-in, one listening link per network
        that its server sends to."""
        self.signing_keys = keys
        first = 0
        for net, key, size in zip(self.networks, keys, self.sizes(), strict=True):
            log = tlog(net.name)
            conns: list[Connection] = []
            if standin is not None:
                conn = self._connection(Endpoint("udpin", "127.0.0.1", 0), key, log, net.name)
                await conn.open()
                conns.append(conn)
                # One network: the stand-in's ids are 1..n, whatever the mission expects
                # (a test of a missing vehicle relies on it).
                ids = net.sysids if self.multi else None
                emit("sitl", await standin.start(conn.local_address[1], key, first, size, ids))
                first += size
            else:
                for url in net.links:
                    conn = self._connection(Endpoint.parse(url), key, log, net.name)
                    await conn.open(must_connect=True)
                    conns.append(conn)
                    where = f"listening on {url}" if url.startswith("udpin") else url
                    emit("link", where if not self.multi else f"{net.name}: {where}")
            self.connections += conns
            self.per_network.append(conns)

    def _connection(
        self, endpoint: Endpoint, key: bytes | None, tlog: Any, network: str
    ) -> Connection:
        """A connection on the bridge's hot path: frames of ids the bridge does not read
        are dropped by their header, positions skip pymavlink (docs/link.md); the
        interfaces' frame taps are on it."""
        conn = Connection(
            endpoint, signing_key=key, tlog=tlog, accept=USED_MESSAGES, fast_positions=True
        )
        conn.taps = [functools.partial(tap, network) for tap in self.taps]
        return conn

    def add_tap(self, listener: Callable[[str, bytes], None]) -> None:
        """``listener(network, frame)`` on every connection, open or still to open."""
        self.taps.append(listener)
        for net, conns in zip(self.networks, self.per_network, strict=False):
            for conn in conns:
                conn.taps.append(functools.partial(listener, net.name))

    def of(self, network: str) -> list[Connection]:
        """The connections of ``network`` (empty: none such, or not open yet)."""
        for net, conns in zip(self.networks, self.per_network, strict=False):
            if net.name == network:
                return conns
        return []

    def broadcast(self, msg) -> int:
        """Send ``msg`` on every open link, packed and signed per network; how many."""
        sent = 0
        for conn in self.connections:
            if conn.transport is not None or conn.stream is not None:
                conn.send(msg)
                sent += 1
        return sent

    def counters(self) -> dict[str, int]:
        """Each link counter summed over the flight's connections."""
        total: dict[str, int] = {}
        for conn in self.connections:
            for name, value in dataclasses.asdict(conn.counters).items():
                total[name] = total.get(name, 0) + value
        return total

    async def close(self) -> None:
        for conn in self.connections:
            await conn.close()

    # --- connect and identify -----------------------------------------------------------
    async def connect(
        self, streamer: SetpointStreamer, vehicles: list[Vehicle], rows: list[VehicleStatus]
    ) -> None:
        """Wait for every network's vehicles; ``vehicles`` and their status ``rows`` are
        filled network by network (those before a wrong autopilot stay)."""
        timeout = self.mission.vehicles.connect_timeout
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            found = [
                _channels(conns, net.sysids, size, self.spares)
                for net, conns, size in zip(
                    self.networks, self.per_network, self.sizes(), strict=True
                )
            ]
            if all(channels is not None for channels, _seen in found):
                break
            if loop.time() > deadline:
                raise MissingVehicles(self._missing(found, timeout))
            await asyncio.sleep(0.05)
        for net, (channels, _seen) in zip(self.networks, found, strict=True):
            owner = net.name if self.multi else None
            for ch in channels:
                v = Vehicle(ch, streamer)
                v.id = vehicle_id(owner, v.sysid)
                v.poll = Vehicle.poll_for(self.n)
                self._check_autopilot(v, net.autopilot)
                rows.append(VehicleStatus(v.sysid, len(vehicles), v.dialect.name, network=owner))
                vehicles.append(v)

    def _check_autopilot(self, v: Vehicle, expect: str) -> None:
        if expect != "auto" and v.dialect.name != expect:
            field = (
                "vehicles.autopilot"
                if self.mission.vehicles.networks is None
                else "its network's autopilot"
            )
            raise WrongAutopilot(f"vehicle {v.id} is {v.dialect.name}, but {field} is {expect}")

    def _missing(self, found: list[tuple[list | None, dict]], timeout: float) -> str:
        parts = []
        for net, conns, (channels, seen), size in zip(
            self.networks, self.per_network, found, self.sizes(), strict=True
        ):
            if channels is not None:
                continue
            links = ", ".join(str(c.endpoint) for c in conns)
            heard = ", ".join(map(str, sorted(seen))) or "none"
            where = f"network {net.name}: " if self.multi else ""
            if net.sysids is not None:
                missing = ", ".join(str(s) for s in net.sysids if s not in seen)
                parts.append(
                    f"{where}vehicle(s) {missing} not heard within {timeout:g} s on {links} "
                    f"(heard: {heard})"
                )
            else:
                parts.append(
                    f"{where}{len(seen)} of {size} vehicles heard within {timeout:g} s on "
                    f"{links} (heard: {heard})"
                )
        return "; ".join(parts) + "; nothing was commanded"

    def network_rows(self, rows: list[VehicleStatus]) -> list[dict[str, Any]]:
        """Each network's name and vehicles (in slot order), for the log header."""
        only = None if self.multi else self.networks[0].name
        return [
            {
                "name": net.name,
                "vehicles": [r.id for r in rows if (r.network or only) == net.name],
            }
            for net in self.networks
        ]


def _channels(
    conns: list[Connection], want: list[int] | None, size: int, spares: list[int] | None = None
) -> tuple[list | None, dict]:
    """The channels of one network's expected vehicles once all are heard (else None),
    and every vehicle heard on it so far; the ``spares`` come last, after the slots'."""
    seen: dict[int, Any] = {}
    for conn in conns:
        for sysid, ch in conn.channels.items():
            seen.setdefault(sysid, ch)
    if spares:
        if want is None:
            want = sorted(s for s in seen if s not in spares)[: size - len(spares)]
            if len(want) < size - len(spares):
                return None, seen
        want = [*want, *spares]
    if want is not None:
        return ([seen[s] for s in want] if all(s in seen for s in want) else None), seen
    return ([seen[s] for s in sorted(seen)[:size]] if len(seen) >= size else None), seen


def tlog_opener(out_dir: Path | None, enabled: bool, multi: bool, opened: list) -> Callable:
    """``open(network)``: the tlog of one network (``flight.tlog``; ``flight-<net>.tlog``
    with several), appended to ``opened``; None without a log folder or tlogs."""

    def open_tlog(network: str) -> Any:
        if out_dir is None or not enabled:
            return None
        from swarmctl.link.tlog import Tlog

        out_dir.mkdir(parents=True, exist_ok=True)
        tlog = Tlog(out_dir / (f"flight-{network}.tlog" if multi else "flight.tlog"))
        opened.append(tlog)
        return tlog

    return open_tlog
