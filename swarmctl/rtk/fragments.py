"""One RTCM frame → the ``GPS_RTCM_DATA`` messages that carry it.

The message definition (common.xml, id 233): ``data[180]`` and ``len``; ``flags`` bit 0
"fragmented", bits 1-2 the fragment id (0-3), bits 3-7 a sequence id (0-31) that tells
one reassembly buffer from the next. The autopilot flushes a buffer to its GPS only
once it is whole: all four fragments, or every fragment before the first one that is
not full (ArduPilot's ``AP_GPS::handle_gps_rtcm_fragment``; PX4 forwards the pieces in
order). Hence the rules here, as MAVProxy's and ArduPilot's own injectors send them:

* up to 180 bytes: one message, not fragmented (flags carry only the sequence id, which
  the autopilot ignores for it);
* 181-720 bytes: ``ceil(n / 180)`` fragments; when ``n`` is a multiple of 180 below 720
  the buffer's end would be unknown, so a last, empty fragment closes it;
* 720 bytes: four full fragments (the buffer is whole at four);
* over 720 bytes (an RTCM 3 frame reaches 1029): one buffer cannot hold it, so it goes
  as consecutive buffers of at most 720 bytes, each under its own sequence id. The
  receiver reads its RTCM from the bytes the autopilot writes to it, in order, so it
  reads the frame whole when every buffer arrived, and drops it by its CRC otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

#: ``GPS_RTCM_DATA.data``: bytes one message carries.
FRAGMENT = 180
#: Fragments of one buffer (a two-bit fragment id).
MAX_FRAGMENTS = 4
#: The longest buffer one sequence id carries.
MAX_BUFFER = FRAGMENT * MAX_FRAGMENTS
#: Sequence ids are five bits.
SEQUENCES = 32
#: A frame's bytes on the wire besides ``len`` data bytes: the MAVLink 2 header (10),
#: ``flags`` and ``len`` (2) and the checksum (2); MAVLink 2 trims the zero padding of
#: a short ``data``. A signed network adds its 13-byte signature (:data:`SIGNATURE`).
OVERHEAD = 14
SIGNATURE = 13


def flags(fragmented: bool, fragment: int, sequence: int) -> int:
    """``GPS_RTCM_DATA.flags``: bit 0 fragmented, bits 1-2 fragment id, bits 3-7 sequence."""
    return int(fragmented) | (fragment & 0x03) << 1 | (sequence % SEQUENCES) << 3


def split(n: int) -> list[list[int]]:
    """The lengths of the messages ``n`` bytes go out in, one list per sequence id."""
    buffers = []
    while True:
        take = min(n, MAX_BUFFER)
        n -= take
        if take <= FRAGMENT:
            buffers.append([take])
        else:
            pieces = [FRAGMENT] * (take // FRAGMENT) + (
                [take % FRAGMENT] if take % FRAGMENT else []
            )
            if take % FRAGMENT == 0 and len(pieces) < MAX_FRAGMENTS:
                pieces.append(0)  # closes a buffer that ends on a full fragment
            buffers.append(pieces)
        if n == 0:
            return buffers


def wire_bytes(data_len: int, signed: bool = False) -> int:
    """Bytes one ``GPS_RTCM_DATA`` of ``data_len`` data bytes takes on a link (at most:
    trailing zero data bytes are trimmed too; an empty closing fragment is its flags
    alone, ``len`` 0 trimmed with the padding)."""
    payload = OVERHEAD + data_len if data_len else OVERHEAD - 1
    return payload + (SIGNATURE if signed else 0)


@dataclass
class Fragmenter:
    """Frames → messages, with the sequence id running on from frame to frame (mod 32),
    so a late fragment of one buffer cannot complete the next."""

    sequence: int = 0

    def messages(self, frame: bytes) -> list[mavlink.MAVLink_gps_rtcm_data_message]:
        """The ``GPS_RTCM_DATA`` messages of one frame, in the order to send them."""
        out = []
        at = 0
        for pieces in split(len(frame)):
            fragmented = len(pieces) > 1
            for k, size in enumerate(pieces):
                chunk = frame[at : at + size]
                at += size
                data = list(chunk) + [0] * (FRAGMENT - size)
                out.append(
                    mavlink.MAVLink_gps_rtcm_data_message(
                        flags(fragmented, k, self.sequence), size, data
                    )
                )
            self.sequence = (self.sequence + 1) % SEQUENCES
        return out


def cost(frame_len: int, signed: bool = False) -> int:
    """Bytes one frame of ``frame_len`` bytes takes on each link, all its messages."""
    return sum(wire_bytes(size, signed) for pieces in split(frame_len) for size in pieces)
