"""UDP links of the simulated vehicles: framing, signing, garbage and faults.

A link is one UDP socket. In the default layout each vehicle has its own links (as
PX4's multi-vehicle SITL or one ArduPilot SITL process per vehicle); with a shared
link every vehicle talks through one socket, as over a swarm radio, and incoming
messages are told apart by their target system.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

Address = tuple[str, int]

#: Initial ``expected_length`` of a fresh pymavlink parser (a v1 header plus CRC).
_FRESH_EXPECTED = mavlink.HEADER_LEN_V1 + 2


@dataclass
class LinkCounters:
    received: int = 0
    sent: int = 0
    garbage: int = 0  # datagrams or bytes that were not a valid frame
    rejected_signature: int = 0
    not_for_us: int = 0
    dropped_by_faults: int = 0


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
    _encoders: dict[int, mavlink.MAVLink] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.parser = mavlink.MAVLink(None, 0, 0)
        self.parser.robust_parsing = True
        if self.signing_key is not None:
            self.parser.signing.secret_key = self.signing_key
            self.parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
        if self.remote is not None:
            self.peers.append(self.remote)

    # --- asyncio protocol -----------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        pass

    # --- receiving --------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr: Address) -> None:
        """Parse one datagram; anything that is not a valid (signed) frame is counted and dropped."""
        p = self.parser
        before = p.signing.reject_count + p.signing.badsig_count
        try:
            messages = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises MAVError and struct errors on corrupt frames
            messages = []
            self.counters.garbage += 1
        if p.buf_len() > 0:  # a truncated frame: do not let it swallow the next datagram
            self.counters.garbage += 1
            self._reset_parser()
        rejected = p.signing.reject_count + p.signing.badsig_count - before
        self.counters.rejected_signature += rejected
        for m in messages:
            if m.get_type() == "BAD_DATA":
                if rejected == 0:
                    self.counters.garbage += 1
                continue
            self.counters.received += 1
            if addr not in self.peers and len(self.peers) < 8:
                self.peers.append(addr)
            self.on_message(self, m, addr)

    def _reset_parser(self) -> None:
        p = self.parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = _FRESH_EXPECTED
        p.have_prefix_error = False

    # --- sending ----------------------------------------------------------------------
    def encoder(self, sysid: int) -> mavlink.MAVLink:
        enc = self._encoders.get(sysid)
        if enc is None:
            enc = mavlink.MAVLink(None, sysid, mavlink.MAV_COMP_ID_AUTOPILOT1)
            if self.signing_key is not None:
                enc.signing.secret_key = self.signing_key
                enc.signing.sign_outgoing = True
                enc.signing.link_id = 1
                enc.signing.timestamp = _signing_timestamp()
            self._encoders[sysid] = enc
        return enc

    def pack(self, sysid: int, msg: mavlink.MAVLink_message) -> bytes:
        enc = self.encoder(sysid)
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def send_bytes(self, buf: bytes) -> None:
        if self.transport is None:
            return
        for peer in self.peers:
            self.transport.sendto(buf, peer)
            self.counters.sent += 1


def _signing_timestamp() -> int:
    """MAVLink signing time: 10 µs units since 2015-01-01."""
    import time

    return int((time.time() - 1420070400) * 100_000)
