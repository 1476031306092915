"""Ground-station forwarding: QGroundControl, Mission Planner or MAVProxy see the swarm
through the bridge, and can take a vehicle over.

An interface on the flight's port like any other (the flight imports nothing of it):
every checked frame the vehicles send (:meth:`FlightPort.tap`) goes to each endpoint of
the ``gcs:`` section, joined into datagrams once per event-loop turn; what a ground
station sends is cut into frames, checked (CRC; signature with a key) and routed by
:class:`~swarmctl.gcs.routing.Router` to the vehicles it addresses
(:meth:`FlightPort.send_frame`). A ground station that changes a vehicle's mode takes
it over: the supervisor's takeover failsafe releases it, and the bridge commands it no
more (``docs/operators.md``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.fly.events import VehicleId
from swarmctl.fly.port import FlightPort
from swarmctl.gcs.peers import Peer, open_peer
from swarmctl.gcs.routing import NetworkLinks, Router
from swarmctl.link import codec
from swarmctl.mission.gcs import GcsSpec, parse_gcs_endpoint

#: Wall seconds between two reports of the counters (``status.interfaces["gcs"]``).
REPORT_PERIOD = 1.0
#: What a ground station shows besides what the bridge reads (which turns off every
#: stream it does not use): the attitude and heading on its map and HUD, the GPS fix
#: (RTK included) and satellites, speeds and altitude, the battery. Hz, per vehicle:
#: QGroundControl's own defaults for ArduPilot are of this order.
GCS_STREAMS = {
    M.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}


class GcsForwarder:
    """``flight.plug(GcsForwarder(flight.port, mission.gcs, base))``."""

    def __init__(self, port: FlightPort, spec: GcsSpec, base: Path | None = None) -> None:
        self.port = port
        self.spec = spec
        key = spec.signing.load_key(base) if spec.signing is not None else None
        self.router = Router(key, spec.allow_unsigned)
        self.peers: list[Peer] = [
            open_peer(parse_gcs_endpoint(url), self._from_gcs_bytes(i), self._state(i))
            for i, url in enumerate(spec.endpoints)
        ]
        #: Decodes (CRC, payload) the ground stations' frames; never has signing set.
        self._parser = M.MAVLink(None, 0, 0)
        #: Per byte stream from a ground station: (bytes kept for the next read, junk).
        self._partial: dict[Any, tuple[bytes, bool]] = {}
        self._pending: list[bytes] = []
        self._flush_scheduled = False
        self._tasks: list[asyncio.Task] = []
        self._seen: set[tuple[int, int, int]] = set()

    # --- the interface ------------------------------------------------------------------
    def start(self) -> None:
        self.port.request_streams(GCS_STREAMS)
        self.port.tap(self._from_vehicle)
        self._tasks.append(asyncio.create_task(self._open(), name="gcs open"))
        self._tasks.append(asyncio.create_task(self._report(), name="gcs report"))

    async def stop(self) -> None:
        self._flush()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for peer in self.peers:
            with contextlib.suppress(Exception):
                await peer.close()
        self._publish()

    async def _open(self) -> None:
        for peer in self.peers:
            try:
                await peer.open()
            except OSError as exc:
                self.port.note("gcs", f"ground station {peer}: cannot open: {exc}", "warning")
                continue
            self.port.note("gcs", f"forwarding to ground station {peer}", endpoint=str(peer))

    async def _report(self) -> None:
        while True:
            self._publish()
            await asyncio.sleep(REPORT_PERIOD)

    def _publish(self) -> None:
        figures: dict[str, Any] = dataclasses.asdict(self.router.counters)
        figures["endpoints"] = list(self.spec.endpoints)
        figures["unsent_bytes"] = sum(p.unsent for p in self.peers)
        self.port.report("gcs", figures)

    def _state(self, i: int):
        def on_state(what: str) -> None:
            self.port.note("gcs", f"{self.peers[i]}: {what}", endpoint=str(self.peers[i]))

        return on_state

    # --- vehicles -> ground stations ----------------------------------------------------
    def _from_vehicle(self, network: str, frame: bytes) -> None:
        out = self.router.to_gcs(frame)
        if out is None:
            return
        self._pending.append(out)
        if not self._flush_scheduled:
            self._flush_scheduled = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _flush(self) -> None:
        """This loop turn's frames, in datagrams below the MTU, to every ground station."""
        self._flush_scheduled = False
        frames, self._pending = self._pending, []
        if not frames:
            return
        for datagram in codec.datagrams(frames):
            for peer in self.peers:
                peer.send(datagram)

    # --- ground stations -> vehicles ----------------------------------------------------
    def _from_gcs_bytes(self, i: int):
        def on_bytes(data: bytes, source: Any) -> None:
            self._received(data, (i, source))

        return on_bytes

    def _received(self, data: bytes, source: Any) -> None:
        """Bytes from one ground station (a datagram, or a read of its stream)."""
        stream = not isinstance(source[1], tuple)  # a TCP stream, not a UDP address
        if stream and not data:
            self._partial.pop(source, None)  # its stream ended: a partial frame is none
            return
        if stream:
            kept, junk = self._partial.get(source, (b"", False))
            data = kept + data
        else:
            junk = False
        frames, used, junk, garbage = codec.split(
            data, self._decode, stream=stream, junk=junk, unknown_ids=False
        )
        if stream:
            self._partial[source] = (data[used:], junk)
        self.router.counters.garbage += garbage
        if not frames:
            return
        networks = self._networks()
        for frame, m in frames:
            self._first_frame(m, source)
            for send in self.router.from_gcs(frame, m, networks):
                self.port.send_frame(send.network, send.frame, send.target)

    def _decode(self, frame: bytes) -> M.MAVLink_message | None:
        return self._parser.decode(bytearray(frame))

    def _networks(self) -> list[NetworkLinks]:
        port = self.port
        flown: set[VehicleId] = set(port.commanded)
        names = port.networks
        single = len(names) == 1
        out = []
        for name in names:
            sysids = port.sysids(name)
            commanded = frozenset(s for s in sysids if (s if single else f"{name}:{s}") in flown)
            out.append(NetworkLinks(name, port.signing_key(name), frozenset(sysids), commanded))
        return out

    def _first_frame(self, m: M.MAVLink_message, source: Any) -> None:
        """An event the first time a ground station (system, component) is heard."""
        who = (source[0], m.get_srcSystem(), m.get_srcComponent())
        if who in self._seen or m.get_type() != "HEARTBEAT":
            return
        self._seen.add(who)
        self.port.note(
            "gcs",
            f"ground station {who[1]}:{who[2]} heard on {self.peers[source[0]]}",
            sysid_gcs=who[1],
            endpoint=str(self.peers[source[0]]),
        )
