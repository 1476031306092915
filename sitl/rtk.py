"""The stand-in's RTK receiver: ``GPS_RTCM_DATA`` in, an RTK fix while corrections are fresh.

An autopilot reassembles ``GPS_RTCM_DATA`` as ArduPilot's
``AP_GPS::handle_gps_rtcm_fragment`` does, and writes each whole buffer to its GPS
receiver, which reads RTCM 3 frames from those bytes. :class:`RtcmReceiver` does both:

* a message without the fragmented bit is a buffer by itself;
* fragments (flags bit 0) fill a buffer at ``180 × fragment id``; a fragment of another
  sequence id, or one whose slot is already filled, discards what was there (counted);
* the buffer is whole when a fragment shorter than 180 bytes arrived with every one
  before it (so a buffer that ends on a full fragment needs an empty one to close it),
  or when all four full fragments are in;
* whole buffers go, in order, into a byte stream that is cut into RTCM 3 frames
  (preamble 0xD3, zero reserved bits, length, CRC-24Q); only a frame with a good CRC
  counts as corrections.

The receiver reports an RTK fix (``GPS_FIX_TYPE_RTK_FIXED``, centimetre noise) while
its last good frame is at most :data:`FRESH_FOR` seconds of simulated time old.

The stand-in is independent of the bridge: nothing here imports ``swarmctl`` (the
CRC-24Q is a few lines below).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

#: ``GPS_RTCM_DATA.data`` length.
FRAGMENT = 180
#: Seconds (simulated) after the last good RTCM frame that the RTK fix holds. ArduPilot
#: takes the fix type from the receiver; a u-blox F9P keeps "RTK fixed" for a while
#: after corrections stop (its DGNSS timeout, CFG-NAVSPG-CONSTR_DGNSSTO, is 60 s by
#: default, but the fix degrades to float after a few seconds of missing epochs). Five
#: seconds is five missed epochs of a 1 Hz base: long enough that one lost radio packet
#: does not drop the fix, short enough that a test sees it fall back.
FRESH_FOR = 5.0
#: Standard deviation (m) of an RTK-fixed position on each axis (a centimetre, as the
#: receivers specify: 1 cm + 1 ppm horizontal).
RTK_NOISE = 0.01
#: GPS_RAW_INT ``eph`` / ``epv`` (DOP × 100) and ``h_acc`` / ``v_acc`` (mm) while fixed.
RTK_EPH, RTK_EPV = 50, 70
RTK_H_ACC, RTK_V_ACC = 14, 20
#: The longest RTCM 3 frame's payload.
MAX_PAYLOAD = 1023


def _table() -> list[int]:
    out = []
    for byte in range(256):
        crc = byte << 16
        for _ in range(8):
            crc = (crc << 1) ^ (0x1864CFB if crc & 0x800000 else 0)
        out.append(crc & 0xFFFFFF)
    return out


_CRC_TABLE = _table()


def crc24q(data: bytes | bytearray) -> int:
    """CRC-24Q of RTCM 3 (polynomial 0x1864CFB); a frame with its CRC appended gives 0."""
    crc = 0
    for octet in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ _CRC_TABLE[(crc >> 16) ^ octet]
    return crc


@dataclass
class RtcmReceiver:
    """One vehicle's GPS receiver, as far as corrections go."""

    #: Reassembly: the sequence id, the fragments received (bit per fragment id), the
    #: fragment count once known, and the data by fragment id.
    sequence: int = -1
    received: int = 0
    count: int = 0
    total: int = 0
    parts: list[bytes] = field(default_factory=lambda: [b""] * 4)
    #: Bytes written to the receiver, not yet a whole frame.
    stream: bytearray = field(default_factory=bytearray)
    #: Simulated time of the last good frame.
    last_good: float = -math.inf
    counters: dict[str, int] = field(
        default_factory=lambda: {
            "messages": 0,  # GPS_RTCM_DATA received
            "buffers": 0,  # whole buffers written to the receiver
            "discarded": 0,  # fragments thrown away (sequence mismatch, repeats)
            "frames": 0,  # RTCM frames with a good CRC
            "bad_crc": 0,
            "skipped": 0,  # bytes between frames
        }
    )

    def fresh(self, t: float) -> bool:
        """An RTK fix at simulated time ``t``."""
        return t - self.last_good <= FRESH_FOR

    def on_message(self, flags: int, data: bytes, t: float) -> int:
        """One ``GPS_RTCM_DATA`` (``data`` already cut to ``len``); the number of good
        frames it completed."""
        self.counters["messages"] += 1
        if not flags & 1:
            return self._inject(data, t)
        fragment = (flags >> 1) & 0x03
        sequence = (flags >> 3) & 0x1F
        if self.received and (sequence != self.sequence or self.received & (1 << fragment)):
            self.counters["discarded"] += bin(self.received).count("1")
            self.received = self.count = 0
        self.sequence = sequence
        self.received |= 1 << fragment
        self.parts[fragment] = bytes(data)
        if len(data) < FRAGMENT:
            self.count = fragment + 1
        elif self.received == 0x0F:
            self.count = 4
        if self.count and self.received == (1 << self.count) - 1:
            buffer = b"".join(self.parts[: self.count])
            self.received = self.count = 0
            return self._inject(buffer, t)
        return 0

    def _inject(self, buffer: bytes, t: float) -> int:
        """A whole buffer into the receiver's byte stream; good frames found."""
        self.counters["buffers"] += 1
        self.stream += buffer
        good = 0
        s, i = self.stream, 0
        while True:
            j = s.find(0xD3, i)
            if j < 0:
                self.counters["skipped"] += len(s) - i
                i = len(s)
                break
            self.counters["skipped"] += j - i
            i = j
            if len(s) - i < 3:
                break
            if s[i + 1] & 0xFC:
                self.counters["skipped"] += 1
                i += 1
                continue
            end = i + 6 + (((s[i + 1] & 0x03) << 8) | s[i + 2])
            if end > len(s):
                break
            if crc24q(s[i:end]) == 0:
                good += 1
                i = end
            else:
                self.counters["bad_crc"] += 1
                self.counters["skipped"] += 1
                i += 1
        del s[:i]
        if len(s) > 2 * (MAX_PAYLOAD + 6):  # never grows without bound on junk
            self.counters["skipped"] += len(s)
            s.clear()
        if good:
            self.counters["frames"] += good
            self.last_good = t
        return good
