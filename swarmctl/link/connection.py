"""One MAVLink connection carrying one or many vehicles, told apart by system id.

The connection owns the socket (UDP), or the byte stream (TCP, serial: see
:mod:`swarmctl.link.transport`), the pymavlink codec (MAVLink 2, optionally signed),
the GCS heartbeat, the counters and optionally a :class:`~swarmctl.link.tlog.Tlog`;
each vehicle seen on it gets a :class:`~swarmctl.link.channel.Channel` that collects
its messages.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.channel import Channel
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import DuplicateSystemId
from swarmctl.link.tlog import Tlog
from swarmctl.link.transport import REJECTED, FrameSplitter, StreamTransport, open_stream

M = mavlink
Address = tuple[str, int]

#: Our identity on the link: a ground station (255 is what ArduPilot's SYSID_MYGCS expects).
GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER
#: A HEARTBEAT from another address with a known sysid within this many seconds of the
#: last one from the first address means two vehicles share the id.
DUPLICATE_WINDOW = 3.0
#: On a byte stream every vehicle has the same address, so a shared id shows in the
#: sequence numbers instead. One sender's numbers go forward (by more than 1 after a
#: loss; a simulated link may reorder a few), and none comes back within 256 frames;
#: two senders' interleave. Evidence of two: a number received again within
#: REPEAT_WINDOW frames on a different frame, or a step back by at least BACKWARD_STEP
#: (that catches two counters too far apart for a repeat to show). DUPLICATE_EVIDENCE
#: pieces within DUPLICATE_WINDOW seconds mark the id as shared.
DUPLICATE_EVIDENCE = 3
REPEAT_WINDOW = 128
BACKWARD_STEP = 64


@dataclass
class _Sequence:
    """Sequence numbers of one (sysid, compid) on a stream."""

    count: int = 0
    last: int = -1
    #: seq -> (count when received, hash of the frame)
    seen: dict[int, tuple[int, int]] = field(default_factory=dict)


@dataclass
class Counters:
    received: int = 0
    sent: int = 0
    garbage: int = 0
    rejected_signature: int = 0
    #: TCP/serial: times the stream came back after it was lost.
    reconnects: int = 0
    #: TCP/serial: frames not sent because the stream was down or its backlog full.
    unsent: int = 0


class Connection(asyncio.DatagramProtocol):
    """``async with Connection(Endpoint.parse("udpin:127.0.0.1:14540")) as link:``.

    Over ``udpin``/``udpout`` it is the datagram protocol of its socket. Over ``tcp`` and
    ``serial`` it reads a byte stream that reconnects by itself (``counters.reconnects``):
    ``open()`` returns after the first attempt whether it worked or not, and
    :meth:`vehicles` names the last connection error when it times out.

    With a ``tlog``, every well-formed frame received (signing accepted, our own echo
    excepted) and every frame sent is logged; the caller flushes the log.
    """

    def __init__(
        self,
        endpoint: Endpoint,
        signing_key: bytes | None = None,
        heartbeat_period: float = 1.0,
        tlog: Tlog | None = None,
    ):
        self.endpoint = endpoint
        self.signing_key = signing_key
        self.heartbeat_period = heartbeat_period
        self.tlog = tlog
        self.stream: StreamTransport | None = None
        self._splitter = FrameSplitter(self._decode_frame)
        self._ever_up = False
        #: On a stream: sequence numbers per (sysid, compid), evidence times per sysid.
        self._sequences: dict[tuple[int, int], _Sequence] = {}
        self._evidence: dict[int, list[float]] = {}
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
        if ep.is_stream:
            self.stream = open_stream(ep, self._stream_received, self._stream_state)
            await self.stream.open()
        elif ep.kind == "udpin":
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
        if self.stream is not None:
            await self.stream.close()
        if self.transport is not None:
            self.transport.close()

    @property
    def local_address(self) -> Address:
        """The local socket address (UDP, TCP); for serial the device and baud rate."""
        if self.stream is not None:
            local = getattr(self.stream, "local_address", None)
            return local if local is not None else self.stream.address
        return self.transport.get_extra_info("sockname")[:2]

    @property
    def connected(self) -> bool:
        """Always True for UDP once open; for TCP/serial whether the stream is up now."""
        if self.stream is not None:
            return self.stream.connected
        return self.transport is not None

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
        tlog = self.tlog
        when = time.time() if tlog is not None else 0.0
        for m in messages:
            if m.get_type() == "BAD_DATA":
                if not rejected:
                    self.counters.garbage += 1
                continue
            self.counters.received += 1
            if tlog is not None and not _is_own(m):
                tlog.write(bytes(m.get_msgbuf()), when)
            self._route(m, addr)

    # --- receiving on a byte stream (TCP, serial) --------------------------------------------
    def _decode_frame(self, frame: bytes):
        """A message, REJECTED (well-formed, refused by signing) or None (not a frame)."""
        p = self.parser
        before = p.signing.reject_count + p.signing.badsig_count
        try:
            return p.decode(bytearray(frame))
        except Exception:  # MAVError for CRC, length, signature; worse for corrupt payloads
            return REJECTED if p.signing.reject_count + p.signing.badsig_count != before else None

    def _stream_received(self, data: bytes) -> None:
        sp, c = self._splitter, self.counters
        before = sp.garbage
        frames = sp.feed(data)
        c.garbage += sp.garbage - before
        if not frames:
            return
        addr = self.stream.address
        tlog = self.tlog
        when = time.time()
        for frame, m in frames:
            if m is REJECTED:
                c.rejected_signature += 1
                continue
            c.received += 1
            if _is_own(m):
                continue
            if tlog is not None:
                tlog.write(frame, when)
            self._check_sequence(frame, when)
            self._route(m, addr)

    def _stream_state(self, up: bool) -> None:
        if up:
            if self._ever_up:
                self.counters.reconnects += 1
            self._ever_up = True
        else:
            before = self._splitter.garbage
            self._splitter.reset()  # a half frame from the lost stream is no frame
            self.counters.garbage += self._splitter.garbage - before
            self._sequences.clear()  # the peer may number afresh

    def _check_sequence(self, frame: bytes, when: float) -> None:
        """Duplicate system ids on a stream, from interleaved sequence numbers."""
        if frame[0] == mavlink.PROTOCOL_MARKER_V2:
            seq, sysid, compid = frame[4], frame[5], frame[6]
        else:
            seq, sysid, compid = frame[2], frame[3], frame[4]
        if compid != M.MAV_COMP_ID_AUTOPILOT1 or sysid not in self.channels:
            return
        st = self._sequences.get((sysid, compid))
        if st is None:
            st = self._sequences[(sysid, compid)] = _Sequence()
        st.count += 1
        h = hash(frame)
        before = st.seen.get(seq)
        repeat = before is not None and st.count - before[0] <= REPEAT_WINDOW and before[1] != h
        step = (seq - st.last) % 256
        backward = st.last >= 0 and step > 128 and 256 - step >= BACKWARD_STEP
        st.seen[seq] = (st.count, h)
        st.last = seq
        if not (repeat or backward):
            return
        times = self._evidence.setdefault(sysid, [])
        times.append(when)
        while times and when - times[0] > DUPLICATE_WINDOW:
            times.pop(0)
        if len(times) >= DUPLICATE_EVIDENCE and sysid not in self.conflicts:
            self.conflicts.add(sysid)
            self.channels[sysid].conflict = DuplicateSystemId(
                f"system id {sysid} is used by two vehicles on {self.endpoint} "
                "(their sequence numbers interleave)"
            )

    def _route(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if _is_own(m):
            return  # our own echo
        sysid = m.get_srcSystem()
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
                why = ""
                if self.stream is not None and not self.stream.connected:
                    err = self.stream.last_error
                    why = f" (not connected: {err})" if err is not None else " (not connected)"
                raise TimeoutError(
                    f"{len(self.channels)} of {count} vehicles seen on {self.endpoint}{why}"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new_vehicle.wait(), left)
        return [self.channels[s] for s in sorted(self.channels)]

    # --- sending ------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message, address: Address | None = None) -> None:
        """Send to the vehicle at ``address`` (UDP), or to all; a stream has one peer."""
        if self.stream is not None:
            self._send_stream(msg)
            return
        if self.transport is None:
            return
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        if self.tlog is not None:
            self.tlog.write(buf)
        if self.endpoint.kind == "udpout":
            self.transport.sendto(buf)
        elif address is not None:
            self.transport.sendto(buf, address)
        else:
            # Once per address: vehicles sharing one (a SITL or a router) would otherwise
            # get the same frame twice, and a signed copy would be a replay.
            for addr in dict.fromkeys(ch.address for ch in self.channels.values()):
                self.transport.sendto(buf, addr)
        self.counters.sent += 1

    def _send_stream(self, msg: mavlink.MAVLink_message) -> None:
        if not self.stream.connected:
            self.counters.unsent += 1
            return
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        if not self.stream.write(buf):
            self.counters.unsent += 1
            return
        if self.tlog is not None:
            self.tlog.write(buf)
        self.counters.sent += 1

    async def _heartbeat(self) -> None:
        hb = M.MAVLink_heartbeat_message(
            M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
        )
        while True:
            self.send(hb)
            await asyncio.sleep(self.heartbeat_period)


def _is_own(m: mavlink.MAVLink_message) -> bool:
    """A frame with our identity: our own, echoed back by the link (radios do)."""
    return m.get_srcSystem() == GCS_SYSID and m.get_srcComponent() == GCS_COMPID
