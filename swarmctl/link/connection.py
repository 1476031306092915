"""One MAVLink connection carrying one or many vehicles, told apart by system id.

The connection owns the socket (UDP), or the byte stream (TCP, serial: see
:mod:`swarmctl.link.transport`), the MAVLink 2 framing and signing (optional) of
:mod:`swarmctl.link.codec`, the GCS heartbeat, the counters and optionally a
:class:`~swarmctl.link.tlog.Tlog`; each vehicle seen on it gets a
:class:`~swarmctl.link.channel.Channel` that collects its messages.

Incoming signatures are checked by the codec, not by pymavlink: pymavlink's
``check_signature`` stores a stream's timestamp before it verifies the HMAC, so one
forged frame with a far-future timestamp would lock the bridge out of a signed
vehicle. Frames are split by the codec (their CRC checked), and each goes through
:meth:`Connection._ingest`, the one receive path of UDP, TCP and serial: id filter,
signature (the codec's, with a key), our own echo, tlog, taps, decoding (a pymavlink
MAVLink that has no signing configured, or the fast path); a refused frame changes
no state.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from fastcrc.crc16 import mcrf4xx as _crc16
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmctl import timebase
from swarmctl.link import codec, fastpath
from swarmctl.link.channel import Channel
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import DuplicateSystemId, LinkOpenError
from swarmctl.link.tlog import Tlog
from swarmctl.link.transport import FrameSplitter, StreamTransport, open_stream

M = mavlink
Address = tuple[str, int]

#: Our identity on the link: a ground station (255 is what ArduPilot's SYSID_MYGCS expects).
GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER
#: MAVLink 2 signing link id of what we send (the vehicles sign with their own).
GCS_LINK_ID = 2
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
    #: Stretches of bytes that were no frame (junk, truncated, bad CRC, bad header).
    garbage: int = 0
    #: Well-formed frames refused by signing (a key is set): the sum of the three below.
    rejected_signature: int = 0
    #: Of those: without a signature (or MAVLink 1, which cannot be signed),
    unsigned: int = 0
    #: with a signature that does not match (another key, forged, tampered with),
    bad_signature: int = 0
    #: correctly signed but not newer than its stream's last frame (a replay), or a
    #: new stream more than a minute older than our clock.
    replayed: int = 0
    #: Frames of message ids the bridge does not use, dropped by their header (after the
    #: CRC, before any decoding; only with ``Connection(accept=...)``).
    unused: int = 0
    #: TCP/serial: times the stream came back after it was lost.
    reconnects: int = 0
    #: TCP/serial: frames not sent because the stream was down or its backlog full.
    unsent: int = 0
    #: Frames sent as they came (:meth:`Connection.send_raw`: a ground station's, forwarded).
    relayed: int = 0


class Connection(asyncio.DatagramProtocol):
    """``async with Connection(Endpoint.parse("udpin:127.0.0.1:14540")) as link:``.

    Over ``udpin``/``udpout`` it is the datagram protocol of its socket. Over ``tcp`` and
    ``serial`` it reads a byte stream that reconnects by itself (``counters.reconnects``):
    ``open()`` returns after the first attempt whether it worked or not (unless
    ``open(must_connect=True)``), and :meth:`vehicles` names the last connection error
    when it times out. A link that cannot be opened raises
    :class:`~swarmctl.link.errors.LinkOpenError`.

    With a ``signing_key`` (32 bytes) everything sent is signed (link id 2) and every
    frame received must be signed with it and newer than its stream's last one; the
    refused are counted (``unsigned``, ``bad_signature``, ``replayed``, and their sum
    ``rejected_signature``) and dropped.

    Every listener in :attr:`taps` gets every frame a vehicle sends, whole, CRC- and
    signature-checked, our own echo excepted, including the frames of ids the hot path
    does not read (ground-station forwarding, ``docs/operators.md``); with no tap that
    costs nothing.

    With a ``tlog``, every well-formed frame received (signing accepted, our own echo
    excepted) and every frame sent is logged; the caller flushes the log.

    The bridge's hot path (``accept``, ``fast_positions``): with ``accept`` (message ids),
    a frame of any other id is dropped by its header (counted ``unused``) before any
    decoding, once its CRC has shown it is a frame (so garbage still resynchronises
    byte by byte, on a datagram as on a stream). With
    ``fast_positions`` a GLOBAL_POSITION_INT is checked (CRC, then signature) and
    unpacked by :mod:`swarmctl.link.fastpath` straight into the vehicle's telemetry,
    with no pymavlink object (one is built only while someone waits for one).
    """

    def __init__(
        self,
        endpoint: Endpoint,
        signing_key: bytes | None = None,
        heartbeat_period: float = 1.0,
        tlog: Tlog | None = None,
        accept: frozenset[int] | None = None,
        fast_positions: bool = False,
    ):
        self.endpoint = endpoint
        self.accept = accept
        self.fast_positions = fast_positions
        self.signing_key = signing_key
        self.heartbeat_period = heartbeat_period
        self.tlog = tlog
        #: ``tap(frame)`` for every checked frame received (see the class docstring).
        self.taps: list[Callable[[bytes], None]] = []
        self.stream: StreamTransport | None = None
        self._splitter = FrameSplitter(self._intact)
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
        #: Our sequence number and signing clock (packed by :func:`codec.pack`).
        self.codec = mavlink.MAVLink(None, GCS_SYSID, GCS_COMPID)
        #: Decodes frames (CRC, payload) only: it never has signing configured.
        self.parser = mavlink.MAVLink(None, 0, 0)
        #: Replay state of the signed streams received (advances only on a valid HMAC).
        self.signing_state = codec.SigningState()
        if signing_key is not None:
            signing_key = bytes(signing_key)
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key is 32 bytes")
            self.signing_key = signing_key
            sig = self.codec.signing
            sig.secret_key = signing_key
            sig.link_id = GCS_LINK_ID
            sig.timestamp = codec.signing_timestamp()
            sig.sign_outgoing = True

    # --- lifecycle ----------------------------------------------------------------------
    async def __aenter__(self) -> Connection:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def open(self, must_connect: bool = False) -> None:
        """Open the socket or start the stream; :class:`LinkOpenError` if it cannot be.

        UDP: a host that does not resolve, a port in use, any socket error raises.
        TCP/serial: by default this returns after the first attempt whether it worked
        or not (the transport goes on reconnecting); with ``must_connect`` a failed
        first attempt closes the transport and raises with the reason.
        """
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.is_stream:
            self.stream = stream = open_stream(ep, self._stream_received, self._stream_state)
            try:
                await stream.open()
            except ImportError as exc:  # pyserial missing
                await stream.close()
                self.stream = None
                raise LinkOpenError.because(ep, exc) from exc
            if must_connect and not stream.connected:
                err = stream.last_error
                await stream.close()
                self.stream = None
                if err is None:
                    raise LinkOpenError(ep, "not connected")
                raise LinkOpenError.because(ep, err) from err
        else:
            where = "local_addr" if ep.kind == "udpin" else "remote_addr"
            try:
                await loop.create_datagram_endpoint(lambda: self, **{where: (ep.host, ep.port)})
            except OSError as exc:  # socket.gaierror is one too
                raise LinkOpenError.because(ep, exc) from exc
            _grow_buffers(self.transport.get_extra_info("socket"))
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
        when = time.time() if self.tlog is not None else 0.0
        if (
            data[:1] == b"\xfd"
            and len(data) >= 10
            and codec.frame_length(data, 0) == len(data)
            and self._intact(data)
        ):
            # The commonest datagram by far (PX4 sends each message in its own): one
            # whole, intact MAVLink 2 frame, which is all codec.split would find in it.
            # (A bad CRC takes the general path: resynchronised byte by byte, a frame
            # inside is not lost.)
            self._ingest(data, addr, when)
            return
        frames, _used, _junk, garbage = codec.split(data, self._intact, unknown_ids=True)
        self.counters.garbage += garbage
        for frame, _ in frames:
            self._ingest(frame, addr, when)

    def _intact(self, frame: bytes) -> bool | None:
        """What :func:`codec.split` asks of the bytes it cut off: True when they are a
        frame (a matching CRC; an id the dialect does not know has none and is taken on
        its length, as pymavlink takes it), None to resynchronise one byte on.

        Only the CRC (fastcrc): no message is decoded before :meth:`_ingest` has passed
        the frame's id. With ``fast_positions`` a GLOBAL_POSITION_INT must also have the
        payload the fast path can unpack (at most 28 bytes).
        """
        if self.fast_positions and frame[0] == codec.STX_V2 and frame[7:10] == _POSITION_ID:
            return True if fastpath.position_crc_ok(frame) else None
        cls = _MESSAGES.get(codec.message_id(frame, 0))
        if cls is None:
            return True
        return True if _crc_matches(frame, cls.crc_extra) else None

    def _ingest(self, frame: bytes, addr: Address, when: float, stream: bool = False) -> None:
        """One whole, intact frame from ``addr`` (received at ``when``, Unix seconds),
        through the one order that UDP, TCP and serial share:

        1. **id filter** (``accept``): a frame of an id the bridge does not use is
           counted ``unused`` and goes no further: never decoded, never logged; only
           when someone taps the link is it checked (a MAVLink 2 frame of a known id,
           not our own echo, its signature with a key) and tapped;
        2. **signature** (with a key): a refused frame is counted and dropped, it
           changes no state;
        3. ``received`` counts it;
        4. **our own echo** (our system and component id, sent back by a radio or a
           router) is dropped: not logged, not tapped, not routed;
        5. the **tlog**, 6. the **taps** get the frame;
        7. on a byte stream (``stream``) its **sequence number** is checked for a
           shared system id;
        8. **decoded** and routed: a GLOBAL_POSITION_INT with ``fast_positions`` by
           :mod:`swarmctl.link.fastpath` straight into the vehicle's telemetry, any
           other frame by pymavlink into its vehicle's channel.
        """
        if frame[0] == codec.STX_V2:
            mid = frame[7] | frame[8] << 8 | frame[9] << 16
            own = frame[5] == GCS_SYSID and frame[6] == GCS_COMPID
        else:
            mid = frame[5]
            own = frame[3] == GCS_SYSID and frame[4] == GCS_COMPID
        c = self.counters
        if self.accept is not None and mid not in self.accept:
            c.unused += 1
            if self.taps and not own:
                self._tap_unused(frame, mid)
            return
        if self.signing_key is not None and not self._signature_ok(frame):
            return
        c.received += 1
        if own:
            return
        if self.tlog is not None:
            self.tlog.write(frame, when)
        if self.taps:
            self._tap(frame)
        if stream:  # its evidence is timed on the loop's clock; ``when`` is the tlog's wall
            self._check_sequence(frame, timebase.now())
        if mid == fastpath.POSITION_ID and self.fast_positions and frame[0] == codec.STX_V2:
            self._route_position(frame, addr)
            return
        try:
            m = self.parser.decode(bytearray(frame))
        except Exception:  # not after a matching CRC; were it to happen, no frame
            c.garbage += 1
            return
        if self.signing_key is not None:
            codec.mark_signed(m, frame)
        self._route(m, addr)

    def _tap_unused(self, frame: bytes, mid: int) -> None:
        """A frame the bridge does not read, tapped if it is what a tap expects: MAVLink
        2 of a known id (its CRC is checked), its signature good when there is a key."""
        if frame[0] != codec.STX_V2 or mid not in _MESSAGES:
            return
        if self.signing_key is None or self._signature_ok(frame):
            self._tap(frame)

    def _tap(self, frame: bytes) -> None:
        for tap in self.taps:
            with contextlib.suppress(Exception):  # a broken listener must never stop the link
                tap(frame)

    def _route_position(self, frame: bytes, addr: Address) -> None:
        """A CRC- and signature-checked GLOBAL_POSITION_INT into its vehicle's telemetry."""
        ch = self.channels.get(frame[5])
        if ch is not None and addr == ch.address:
            ch.deliver_position(fastpath.unpack_position(frame), frame)

    def _signature_ok(self, frame: bytes) -> bool:
        """:func:`codec.verify` with this link's key and replay state; a refusal counted."""
        why = codec.verify(frame, self.signing_key, self.signing_state)
        if why is None:
            return True
        c = self.counters
        c.rejected_signature += 1
        setattr(c, why.value, getattr(c, why.value) + 1)
        return False

    # --- receiving on a byte stream (TCP, serial) --------------------------------------------
    def _stream_received(self, data: bytes) -> None:
        sp = self._splitter
        before = sp.garbage
        frames = sp.feed(data)
        self.counters.garbage += sp.garbage - before
        if not frames:
            return
        addr = self.stream.address
        when = time.time()
        for frame, _ in frames:
            self._ingest(frame, addr, when, stream=True)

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
        """A checked message (never our own echo: :meth:`_ingest` drops it first) to its
        vehicle's channel; a first autopilot HEARTBEAT makes the channel."""
        sysid = m.get_srcSystem()
        ch = self.channels.get(sysid)
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1:
            now = timebase.now()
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
        buf = codec.pack(msg, self.codec)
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

    def send_frames(self, frames: list[bytes], addresses: list[Address]) -> None:
        """Frames already packed with this connection's :attr:`codec` (its sequence
        numbers and signing), frame i to the vehicle at ``addresses[i]``: a tick's
        setpoints, encoded for all vehicles at once by
        :func:`fastpath.encode_velocity_setpoints_from`.

        Frames to one address (vehicles behind one port: a shared stand-in socket, a
        router, a radio) go out together in datagrams of at most :data:`codec.DATAGRAM_MAX`
        bytes (:func:`codec.datagrams`): MAVLink over UDP is parsed as a byte stream by PX4, ArduPilot and
        MAVLink routers, and it saves a system call per vehicle.
        """
        tlog = self.tlog
        if self.stream is not None:
            for buf in frames:
                if self.stream.connected and self.stream.write(buf):
                    self.counters.sent += 1
                    if tlog is not None:
                        tlog.write(buf)
                else:
                    self.counters.unsent += 1
            return
        if self.transport is None:
            return
        if tlog is not None:
            for buf in frames:
                tlog.write(buf)
        if self.endpoint.kind == "udpout":
            addresses = [None] * len(frames)
        if len(frames) == 1:
            self._sendto(frames[0], addresses[0])
        else:
            pending: dict[Address | None, list[bytes]] = {}
            for buf, addr in zip(frames, addresses, strict=True):
                pending.setdefault(addr, []).append(buf)
            for addr, bufs in pending.items():
                for datagram in codec.datagrams(bufs):
                    self._sendto(datagram, addr)
        self.counters.sent += len(frames)

    def send_raw(self, frame: bytes, sysid: int | None = None) -> int:
        """Send one frame as it is (packed and signed by someone else: a ground station's
        frame, forwarded) to vehicle ``sysid``, or to every vehicle (None); the number
        of destinations it went to (0: no such vehicle seen yet, or the stream is down).

        Over UDP each address gets it once (vehicles behind one port share it); a
        ``udpout`` link and a stream have one peer.
        """
        if self.stream is not None:
            if not (self.stream.connected and self.stream.write(frame)):
                self.counters.unsent += 1
                return 0
            sent = 1
        elif self.transport is None:
            return 0
        elif self.endpoint.kind == "udpout":
            self.transport.sendto(frame)
            sent = 1
        else:
            if sysid is None:
                addresses = list(dict.fromkeys(ch.address for ch in self.channels.values()))
            else:
                ch = self.channels.get(sysid)
                addresses = [] if ch is None else [ch.address]
            for addr in addresses:
                self.transport.sendto(frame, addr)
            sent = len(addresses)
        if sent:
            self.counters.relayed += 1
            if self.tlog is not None:
                self.tlog.write(frame)
        return sent

    def _sendto(self, datagram: bytes, addr: Address | None) -> None:
        if addr is None:
            self.transport.sendto(datagram)
        else:
            self.transport.sendto(datagram, addr)

    def _send_stream(self, msg: mavlink.MAVLink_message) -> None:
        if not self.stream.connected:
            self.counters.unsent += 1
            return
        buf = codec.pack(msg, self.codec)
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


#: The message classes of the dialect, by id (CRC extras for :meth:`Connection._intact`).
_MESSAGES = mavlink.mavlink_map
_POSITION_ID = fastpath.POSITION_ID.to_bytes(3, "little")
#: Socket buffers asked for (the kernel caps them at net.core.rmem_max / wmem_max): a
#: link that carries hundreds of vehicles receives bursts (a vehicle's unasked streams
#: before they are turned off, every vehicle's ACK at once) that the default ~200 kB
#: would drop, taking COMMAND_ACKs with them.
SOCKET_BUFFER = 4 * 1024 * 1024


def _grow_buffers(sock) -> None:
    import socket

    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, opt, SOCKET_BUFFER)


def _crc_matches(frame: bytes, crc_extra: int) -> bool:
    """Whether a whole frame's X.25 CRC (seeded with its message's ``crc_extra``)
    matches: MAVLink 2 by :func:`fastpath.crc_ok`, MAVLink 1 (6-byte header, never
    signed) here."""
    if frame[0] == codec.STX_V2:
        return fastpath.crc_ok(frame, crc_extra)
    end = 6 + frame[1]
    if len(frame) != end + 2:
        return False
    return _crc16(frame[1:end] + bytes([crc_extra])) == frame[end] | frame[end + 1] << 8
