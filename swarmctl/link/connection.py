"""One MAVLink connection carrying one or many vehicles, told apart by system id.

The connection owns the socket, the pymavlink codec (MAVLink 2, optionally signed),
the GCS heartbeat and the counters; each vehicle seen on it gets a
:class:`~swarmctl.link.channel.Channel` that collects its messages.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.channel import Channel
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import DuplicateSystemId

M = mavlink
Address = tuple[str, int]

#: Our identity on the link: a ground station (255 is what ArduPilot's SYSID_MYGCS expects).
GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER
#: A HEARTBEAT from another address with a known sysid within this many seconds of the
#: last one from the first address means two vehicles share the id.
DUPLICATE_WINDOW = 3.0


@dataclass
class Counters:
    received: int = 0
    sent: int = 0
    garbage: int = 0
    rejected_signature: int = 0


class Connection(asyncio.DatagramProtocol):
    """``async with Connection(Endpoint.parse("udpin:127.0.0.1:14540")) as link:``."""

    def __init__(
        self, endpoint: Endpoint, signing_key: bytes | None = None, heartbeat_period: float = 1.0
    ):
        self.endpoint = endpoint
        self.signing_key = signing_key
        self.heartbeat_period = heartbeat_period
        self.counters = Counters()
        self.channels: dict[int, Channel] = {}
        self.conflicts: set[int] = set()
        self.transport: asyncio.DatagramTransport | None = None
        self._tasks: list[asyncio.Task] = []
        self._new_vehicle = asyncio.Event()
        self.codec = mavlink.MAVLink(None, GCS_SYSID, GCS_COMPID)
        self.parser = mavlink.MAVLink(None, 0, 0)
        self.parser.robust_parsing = True
        if signing_key is not None:
            for m in (self.codec, self.parser):
                m.signing.secret_key = signing_key
                m.signing.link_id = 2
                m.signing.timestamp = int((time.time() - 1420070400) * 100_000)
                m.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            self.codec.signing.sign_outgoing = True

    # --- lifecycle ----------------------------------------------------------------------
    async def __aenter__(self) -> Connection:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.kind == "udpin":
            await loop.create_datagram_endpoint(lambda: self, local_addr=(ep.host, ep.port))
        else:
            await loop.create_datagram_endpoint(lambda: self, remote_addr=(ep.host, ep.port))
        self._tasks.append(asyncio.create_task(self._heartbeat(), name=f"gcs-heartbeat {ep}"))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self.transport is not None:
            self.transport.close()

    @property
    def local_address(self) -> Address:
        return self.transport.get_extra_info("sockname")[:2]

    # --- receiving ----------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:  # ICMP unreachable while nobody listens
        pass

    def datagram_received(self, data: bytes, addr: Address) -> None:
        p = self.parser
        before = p.signing.reject_count + p.signing.badsig_count
        try:
            messages = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some corrupt frames even when robust
            messages = []
            self.counters.garbage += 1
        if p.buf_len() > 0:  # truncated frame: never let it swallow the next datagram
            self.counters.garbage += 1
            p.buf, p.buf_index = bytearray(), 0
            p.expected_length = mavlink.HEADER_LEN_V1 + 2
        rejected = p.signing.reject_count + p.signing.badsig_count - before
        self.counters.rejected_signature += rejected
        for m in messages:
            if m.get_type() == "BAD_DATA":
                if not rejected:
                    self.counters.garbage += 1
                continue
            self.counters.received += 1
            self._route(m, addr)

    def _route(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        sysid = m.get_srcSystem()
        if sysid == GCS_SYSID and m.get_srcComponent() == GCS_COMPID:
            return  # our own echo
        ch = self.channels.get(sysid)
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1:
            now = time.monotonic()
            if ch is None:
                ch = self.channels[sysid] = Channel(self, sysid, addr)
                self._new_vehicle.set()
            elif addr != ch.address and now - ch.last_heartbeat_wall < DUPLICATE_WINDOW:
                self.conflicts.add(sysid)
                ch.conflict = DuplicateSystemId(
                    f"system id {sysid} is used by two vehicles on {self.endpoint} "
                    f"({ch.address[0]}:{ch.address[1]} and {addr[0]}:{addr[1]})"
                )
            ch.last_heartbeat_wall = now
        if ch is not None and addr == ch.address:
            ch.deliver(m)

    async def vehicles(self, count: int, timeout: float = 10.0) -> list[Channel]:
        """Wait until ``count`` vehicles have sent a HEARTBEAT; sorted by system id."""
        deadline = asyncio.get_running_loop().time() + timeout
        while len(self.channels) < count:
            self._new_vehicle.clear()
            left = deadline - asyncio.get_running_loop().time()
            if left <= 0:
                raise TimeoutError(
                    f"{len(self.channels)} of {count} vehicles seen on {self.endpoint}"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new_vehicle.wait(), left)
        return [self.channels[s] for s in sorted(self.channels)]

    # --- sending ------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message, address: Address | None = None) -> None:
        if self.transport is None:
            return
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        if self.endpoint.kind == "udpout":
            self.transport.sendto(buf)
        elif address is not None:
            self.transport.sendto(buf, address)
        else:
            for ch in self.channels.values():
                self.transport.sendto(buf, ch.address)
        self.counters.sent += 1

    async def _heartbeat(self) -> None:
        hb = M.MAVLink_heartbeat_message(
            M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
        )
        while True:
            self.send(hb)
            await asyncio.sleep(self.heartbeat_period)
