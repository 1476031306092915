"""Bytes in, whole checked RTCM 3 frames out.

A correction source is a byte stream: a serial line that glitches, a TCP stream that
starts mid-frame, an NTRIP caster that sends a sourcetable line first. A vehicle's GPS
receiver rejects a broken frame, but only after it crossed the radio, so the bridge
checks each frame before it sends it: the preamble (0xD3), the six reserved bits (zero
in RTCM 3), the 10-bit length and the CRC-24Q over all of it; then pyrtcm parses the
payload (:func:`parse`). What does not pass is skipped byte by byte until the next
preamble, and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pyrtcm import RTCMReader
from pyrtcm.exceptions import RTCMMessageError, RTCMParseError, RTCMTypeError

PREAMBLE = 0xD3
#: Preamble, 6 reserved bits and the 10-bit payload length.
HEADER = 3
#: The CRC-24Q after the payload.
CRC = 3
MAX_PAYLOAD = 1023
#: The longest RTCM 3 frame (1029 bytes).
MAX_FRAME = HEADER + MAX_PAYLOAD + CRC

#: Message types a rover needs every epoch: the observations (legacy 1001-1004 GPS,
#: 1009-1012 GLONASS; MSM1-7 of every constellation, 1071-1137).
OBSERVATIONS = frozenset(range(1001, 1005)) | frozenset(range(1009, 1013))
OBSERVATIONS |= frozenset(t for base in range(1070, 1140, 10) for t in range(base + 1, base + 8))
#: Message types a rover needs now and then: where the base is and its GLONASS biases.
STATION = frozenset({1005, 1006, 1007, 1008, 1033, 1230})


def _crc24q_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= 0x1864CFB
        table.append(crc & 0xFFFFFF)
    return table


_TABLE = _crc24q_table()


def crc24q(data: bytes) -> int:
    """CRC-24Q (polynomial 0x1864CFB, as RTCM 10403 and pyrtcm's ``calc_crc24q``),
    table-driven: resynchronising on noise checks many candidate frames."""
    crc = 0
    for octet in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ _TABLE[(crc >> 16) ^ octet]
    return crc


def message_type(frame: bytes) -> int:
    """The message number (DF002, the payload's first 12 bits); 0 for an empty payload."""
    if len(frame) < HEADER + 2 + CRC:
        return 0
    return (frame[3] << 4) | (frame[4] >> 4)


@dataclass(frozen=True)
class Scan:
    """What one pass over a buffer found."""

    #: Whole frames with a good CRC, in stream order.
    frames: list[bytes]
    #: Where the unread rest of the buffer begins (a frame not yet complete).
    rest: int
    #: Bytes skipped: not the start of a frame with a good CRC.
    skipped: int
    #: Candidate frames (preamble, zero reserved bits, whole) whose CRC failed.
    bad_crc: int


def scan(buf: bytes | bytearray) -> Scan:
    """Every checked frame in ``buf``; a candidate with a bad CRC costs one byte (its
    preamble), since a real frame may begin inside it."""
    frames: list[bytes] = []
    i, n, skipped, bad = 0, len(buf), 0, 0
    while i < n:
        j = buf.find(PREAMBLE, i)
        if j < 0:
            skipped += n - i
            i = n
            break
        skipped += j - i
        i = j
        if n - i < HEADER:
            break  # the header is not all here yet
        if buf[i + 1] & 0xFC:  # reserved bits set: not a frame
            skipped += 1
            i += 1
            continue
        length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
        end = i + HEADER + length + CRC
        if end > n:
            break  # wait for the rest
        if crc24q(bytes(buf[i:end])) != 0:  # a frame with its CRC appended checks to 0
            bad += 1
            skipped += 1
            i += 1
            continue
        frames.append(bytes(buf[i:end]))
        i = end
    return Scan(frames, i, skipped, bad)


@dataclass
class RtcmFramer:
    """A stream's framer: keeps the unfinished tail between reads, counts what it drops."""

    buf: bytearray = field(default_factory=bytearray)
    frames: int = 0
    skipped: int = 0
    bad_crc: int = 0

    def feed(self, data: bytes) -> list[bytes]:
        """The frames completed by ``data``."""
        self.buf += data
        found = scan(self.buf)
        del self.buf[: found.rest]
        self.frames += len(found.frames)
        self.skipped += found.skipped
        self.bad_crc += found.bad_crc
        return found.frames

    def reset(self) -> None:
        """Forget a half-read frame (the source reconnected: its tail will not come)."""
        self.buf.clear()


def parse(frame: bytes) -> str | None:
    """pyrtcm's verdict on a frame whose CRC is good: None if it parses, else why not.

    Message types pyrtcm does not decode (proprietary 4001-4095, ...) parse as
    "not yet implemented" and pass: the receiver may know them.
    """
    try:
        RTCMReader.parse(frame, validate=0)  # the CRC is checked already
    except (RTCMParseError, RTCMMessageError, RTCMTypeError, ValueError, IndexError) as exc:
        return str(exc) or type(exc).__name__
    return None
