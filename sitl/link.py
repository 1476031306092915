"""Links of the simulated vehicles (UDP, and a TCP server): framing, signing, garbage, faults.

A link is one UDP socket, or one TCP server port (:class:`TcpLink`, as ArduPilot
SITL's 5760) whose every client gets all of its vehicles' traffic. In the default
layout each vehicle has its own links (as PX4's multi-vehicle SITL or one ArduPilot
SITL process per vehicle); with a shared link every vehicle talks through one socket,
as over a swarm radio, and incoming messages are told apart by their target system.

Receiving does not use pymavlink's stream parser: a UDP datagram is split into frames
by the codec the bridge uses too (:mod:`swarmctl.link.codec`), resynchronising one byte after anything that is not a valid frame (pymavlink's
robust parser skips a whole claimed frame length and so loses a valid frame that
follows garbage in the same datagram), and signatures are checked there too, because
pymavlink's ``check_signature`` records a stream's timestamp *before* it verifies the
signature: one forged packet with a far-future timestamp would lock out every genuine
packet of that stream. pymavlink still decodes each frame (CRC, payload). A TCP
client's byte stream is split the same way, except that a frame whose rest is still to
come waits for the next read.

Signing follows the MAVLink 2 rules: a frame is accepted if its signature is valid and
its timestamp is newer than the last accepted one of its stream (link id, system,
component); a new stream must be at most one minute older than the vehicle's clock.
Replay state is shared by all links of one vehicle (as ArduPilot does), so a command
captured on one port cannot be replayed on the vehicle's other port either. The TCP
link serves every vehicle and keeps a replay state of its own.

Sending packs frames with the codec too (byte for byte what ``msg.pack(mavlink.MAVLink(...))``
gives, at about a third of the cost), and keeps the signing clock at least wall time,
so a client that connects late does not take the vehicle for a stale stream.
"""

from __future__ import annotations

import asyncio
import re
import socket
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link import codec
from swarmctl.link.codec import Rejection, SigningState, signing_timestamp

Address = tuple[str, int]

#: Bytes waiting for a TCP client beyond which frames to it are dropped (whole frames).
MAX_BACKLOG = 256 * 1024


@dataclass
class LinkCounters:
    received: int = 0
    sent: int = 0
    #: Stretches of bytes that were not a valid frame (junk, truncated, bad CRC, bad
    #: header, unknown message id); one per contiguous stretch within a datagram.
    garbage: int = 0
    #: Well-formed frames refused by signing: unsigned, wrong key, replayed or stale.
    rejected_signature: int = 0
    #: Of those, correctly signed but not newer than the stream's last (a replay), or a
    #: new stream more than a minute older than the vehicle's clock.
    replayed: int = 0
    not_for_us: int = 0
    dropped_by_faults: int = 0
    #: Accepted messages whose handler raised (reported to the loop's exception handler;
    #: the link stays open).
    handler_errors: int = 0


#: Links of one owner (the ``on_message`` target, i.e. one Sitl) and one vehicle group
#: share a SigningState; see :func:`_shared_signing_state`.
_SIGNING_STATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_GROUP = re.compile(r"(\d+)$")


def _shared_signing_state(owner: object, name: str) -> SigningState:
    """One state per vehicle: links named ``api3``, ``gcs3`` and ``serial0-3`` share one."""
    m = _GROUP.search(name)
    group = m.group(1) if m else name
    try:
        states = _SIGNING_STATES.setdefault(owner, {})
    except TypeError:  # not weak-referenceable: a state of this link alone
        return SigningState()
    return states.setdefault(group, SigningState())


@dataclass
class Link(asyncio.DatagramProtocol):
    """One UDP socket serving one or several vehicles (by system id)."""

    name: str
    bind: Address
    remote: Address | None
    on_message: Callable[[Link, mavlink.MAVLink_message, Address], None]
    signing_key: bytes | None = None
    counters: LinkCounters = field(default_factory=LinkCounters)
    peers: list[Address] = field(default_factory=list)
    transport: asyncio.DatagramTransport | None = None
    #: Replay state; by default shared by the links of one vehicle of one Sitl.
    signing_state: SigningState | None = None
    #: MAVLink 2 signing link id of what this link sends.
    link_id: int = 1
    _encoders: dict[int, mavlink.MAVLink] = field(default_factory=dict)
    _queue: list[bytes] = field(default_factory=list, repr=False)
    _reader: socket.socket | None = field(default=None, repr=False)
    #: Send the frames queued during one event-loop iteration as few datagrams (up to
    #: ``codec.DATAGRAM_MAX`` bytes each), as PX4's MAVLink UDP does, instead of one datagram per
    #: frame. Fewer system calls (the costliest part of sending); receivers must parse
    #: several frames per datagram (pymavlink, MAVSDK, QGroundControl, MAVProxy do).
    #: Off by default; set on the class or on one link.
    coalesce: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if self.signing_key is not None:
            self.signing_key = bytes(self.signing_key)
            if len(self.signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key is 32 bytes")
            if self.signing_state is None:
                owner = getattr(self.on_message, "__self__", self.on_message)
                self.signing_state = _shared_signing_state(owner, self.name)
        # Decodes frames (CRC, payload); signatures are checked in _verify, not by it.
        self.parser = mavlink.MAVLink(None, 0, 0)
        if self.remote is not None:
            self.peers.append(self.remote)

    # --- asyncio protocol -----------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        pass

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        if self.transport is not None:
            self.transport.close()

    def drain(self, most: int = 10_000) -> int:
        """Read every datagram waiting on the socket now (at most ``most``); how many.

        asyncio reads one datagram per socket per turn of the event loop, and a turn of
        an overloaded stand-in lasts its whole physics budget (20 ms): a link that serves
        hundreds of vehicles would then read 50 datagrams a second and answer commands
        seconds late. A firmware reads its link at its own pace; the stand-in calls this
        between physics budgets so that it does too.
        """
        tr = self.transport
        if tr is None or tr.is_closing():
            return 0
        sock = self._reader
        if sock is None:
            # A duplicate of the transport's descriptor (asyncio hands out no reading
            # socket): the same socket, non-blocking like the original.
            ts = tr.get_extra_info("socket")
            if ts is None:
                return 0
            sock = self._reader = ts.dup()
            sock.setblocking(False)
        n = 0
        while n < most:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP errors surface here; asyncio would ignore them too
                break
            n += 1
            self.on_datagram(data, addr[:2])
        return n

    # --- receiving --------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr: Address) -> None:
        """Handle every valid (and, with a key, authentic and fresh) frame of one datagram.

        Anything else is counted and dropped; nothing here raises on bad input.
        """
        for m in self.frames(data):
            if addr not in self.peers and len(self.peers) < 8:
                self.peers.append(addr)  # replies go to whoever talked to us (authentically)
            self._deliver(m, addr)

    def _deliver(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        """Count one accepted message and hand it on; a failing handler is reported, not raised."""
        c = self.counters
        c.received += 1
        try:
            self.on_message(self, m, addr)
        except Exception as exc:
            # Escaping datagram_received would make asyncio close this socket for good.
            c.handler_errors += 1
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                raise exc from None
            loop.call_exception_handler(
                {
                    "message": f"sitl link {self.name}: handling {m.get_type()} failed",
                    "exception": exc,
                    "protocol": self,
                }
            )

    def frames(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """Split one datagram into accepted messages, counting garbage and rejections."""
        out, _used, _junk = self.split(data)
        return out

    def split(
        self, data: bytes, stream: bool = False, junk: bool = False
    ) -> tuple[list[mavlink.MAVLink_message], int, bool]:
        """Accepted messages of ``data``, the bytes used, and whether it ends in garbage.

        For a datagram (``stream`` False) everything is used: a truncated frame is
        garbage. On a byte stream a frame whose rest is still to come is left unused
        (``data[used:]`` starts the next read), and ``junk`` carries a stretch of
        garbage from one read to the next so that it counts once. On a stream a frame
        start must also be plausible (a known message id, a payload no longer than
        that message's) before the rest of the frame is waited for. See
        :func:`swarmctl.link.codec.split`; a message id we cannot check is garbage.
        """
        c = self.counters
        frames, used, junk, garbage = codec.split(data, self._decode, stream, junk)
        c.garbage += garbage
        key = self.signing_key
        if key is None:
            return [m for _frame, m in frames], used, junk
        out: list[mavlink.MAVLink_message] = []
        for frame, m in frames:
            why = codec.verify(frame, key, self.signing_state)
            if why is None:
                codec.mark_signed(m, frame)
                out.append(m)
                continue
            c.rejected_signature += 1  # unsigned, other key or tampered with, or stale
            if why is Rejection.REPLAYED:
                c.replayed += 1
        return out, used, junk

    def _decode(self, frame: bytes) -> mavlink.MAVLink_message | None:
        """The message of one frame (CRC, payload); None for an id we cannot check."""
        m = self.parser.decode(bytearray(frame))
        return None if isinstance(m, mavlink.MAVLink_unknown) else m

    # --- sending ----------------------------------------------------------------------
    def encoder(self, sysid: int) -> mavlink.MAVLink:
        """Sequence number and signing clock of what ``sysid`` sends on this link."""
        enc = self._encoders.get(sysid)
        if enc is None:
            enc = mavlink.MAVLink(None, sysid, mavlink.MAV_COMP_ID_AUTOPILOT1)
            if self.signing_key is not None:
                enc.signing.secret_key = self.signing_key
                enc.signing.sign_outgoing = True
                enc.signing.link_id = self.link_id
                enc.signing.timestamp = signing_timestamp()
            self._encoders[sysid] = enc
        return enc

    def pack(self, sysid: int, msg: mavlink.MAVLink_message) -> bytes:
        """One MAVLink 2 frame of ``msg`` from ``sysid`` (signed with a key); bumps seq."""
        return codec.pack(msg, self._encoders.get(sysid) or self.encoder(sysid))

    def send_bytes(self, buf: bytes) -> None:
        """Send one frame to every peer (``sent`` counts frames × peers)."""
        transport = self.transport
        if transport is None or transport.is_closing():
            return
        if self.coalesce:
            if not self._queue:
                asyncio.get_running_loop().call_soon(self._flush)
            self._queue.append(buf)
            return
        sendto = transport.sendto
        for peer in self.peers:
            sendto(buf, peer)
        self.counters.sent += len(self.peers)

    def _flush(self) -> None:
        frames, self._queue = self._queue, []
        transport = self.transport
        if not frames or transport is None or transport.is_closing():
            return
        datagrams = codec.datagrams(frames)
        sendto = transport.sendto
        for peer in self.peers:
            for d in datagrams:
                sendto(d, peer)
        self.counters.sent += len(frames) * len(self.peers)


class _TcpClient(asyncio.Protocol):
    """One accepted connection of a :class:`TcpLink`: its half-read frame and garbage state."""

    def __init__(self, link: TcpLink) -> None:
        self.link = link
        self.buf = b""
        self.junk = False
        self.transport: asyncio.Transport | None = None
        self.address: Address = ("", 0)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.address = transport.get_extra_info("peername")[:2]
        self.link.clients.append(self)

    def data_received(self, data: bytes) -> None:
        self.link.on_stream(self, data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self in self.link.clients:
            self.link.clients.remove(self)
        if self.buf or self.junk:
            self.link.counters.garbage += 1  # a frame cut off by the close


@dataclass
class TcpLink(Link):
    """A TCP server port serving every vehicle of the link, as ArduPilot SITL's 5760.

    Each accepted client gets every frame the link's vehicles send (frames are packed
    once, so every client sees the same sequence numbers); what a client sends is a
    byte stream, split into frames across reads, and handled as from any GCS link.
    ``sent`` counts frames × clients. A client that does not read loses whole frames
    once MAX_BACKLOG bytes wait for it (``dropped_by_faults``).
    """

    clients: list[_TcpClient] = field(default_factory=list)
    server: asyncio.AbstractServer | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(lambda: _TcpClient(self), *self.bind)
        self.bind = self.server.sockets[0].getsockname()[:2]

    def on_stream(self, client: _TcpClient, data: bytes) -> None:
        buf = client.buf + data if client.buf else data
        messages, used, client.junk = self.split(buf, stream=True, junk=client.junk)
        client.buf = buf[used:]
        for m in messages:
            self._deliver(m, client.address)

    def send_bytes(self, buf: bytes) -> None:
        if not self.clients:
            return
        if self.coalesce:
            if not self._queue:
                asyncio.get_running_loop().call_soon(self._flush)
            self._queue.append(buf)
            return
        self._write(buf, 1)

    def _flush(self) -> None:
        frames, self._queue = self._queue, []
        if frames:
            self._write(b"".join(frames), len(frames))

    def _write(self, data: bytes, frames: int) -> None:
        c = self.counters
        for client in self.clients:
            tr = client.transport
            if tr is None or tr.is_closing():
                continue
            if tr.get_write_buffer_size() > MAX_BACKLOG:
                c.dropped_by_faults += frames
                continue
            tr.write(data)
            c.sent += frames

    def close_clients(self) -> None:
        """Close every client connection (the server keeps accepting): a dropped link."""
        for client in list(self.clients):
            if client.transport is not None:
                client.transport.close()

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        self.close_clients()
