"""MAVLink 2 framing and signing shared by the bridge and the SITL stand-in.

Small and self-contained (the standard library, pymavlink and fastcrc only, nothing
else of ``swarmctl``), so that ``sitl/`` uses the very same code as the bridge:

- :func:`split` cuts a datagram, or the bytes read so far from a stream, into frames.
  It resynchronises one byte after anything that is not a frame (pymavlink's robust
  parser skips a whole claimed frame length and so loses a valid frame behind
  garbage), and counts one garbage stretch however long. pymavlink decodes each frame
  (CRC, payload) through a callback.
- :func:`verify` checks a frame's MAVLink 2 signature and its freshness, with the
  replay state of :class:`SigningState`. The state of a stream advances only once the
  HMAC has passed: pymavlink's ``check_signature`` stores a stream's timestamp *before*
  it verifies the signature, so one forged frame with a far-future timestamp would
  make every genuine frame of that stream a "replay".
- :func:`pack` packs a frame byte for byte as ``msg.pack(mav)`` does (about three
  times faster with fastcrc), signing it with a signing clock kept at least wall time.
- :func:`datagrams` joins whole frames into datagrams below the Ethernet MTU, as PX4's
  MAVLink UDP batches them (every MAVLink receiver parses a datagram as a byte stream).

Signing rules (MAVLink 2): a frame is accepted if its signature is valid and its
timestamp is newer than the last accepted one of its stream (link id, system,
component); a stream not seen before must be at most one minute older than our clock
(the newest accepted timestamp or wall time, whichever is later).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from operator import attrgetter

from pymavlink.dialects.v20 import ardupilotmega as mavlink

try:
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - fastcrc is a dependency
    _crc16 = None

STX_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
STX_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte time, 6-byte sig
#: Header length by start byte.
HEADER_LEN = {STX_V2: 10, STX_V1: 6}
#: Unix time of the MAVLink signing epoch (2015-01-01) and the clock unit (10 µs).
SIGNING_EPOCH = 1420070400
#: A new stream may be this much older than our clock (MAVLink: one minute, 10 µs units).
NEW_STREAM_WINDOW = 6_000_000
#: Largest payload of each known message (extensions included).
MAX_PAYLOAD = {msg_id: cls.unpacker.size for msg_id, cls in mavlink.mavlink_map.items()}

_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_SIGN_PREFIX = struct.Struct("<BQ")


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink signing time: 10 µs units since 2015-01-01."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH) * 100_000)


# --- framing --------------------------------------------------------------------------------
def frame_length(data: bytes, i: int) -> int:
    """Length of the frame whose whole header starts at ``i``, read from the header;
    -1 when it cannot be a frame (an incompatibility flag other than signing)."""
    if data[i] == STX_V2:
        flags = data[i + 2]
        if flags & ~SIGNED:
            return -1
        return 12 + data[i + 1] + (SIGNATURE_LEN if flags & SIGNED else 0)
    return 8 + data[i + 1]


def message_id(data: bytes, i: int) -> int:
    """The message id in the whole header at ``i``."""
    if data[i] == STX_V2:
        return data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
    return data[i + 5]


def plausible(data: bytes, i: int) -> bool:
    """The whole header at ``i`` names a known message with a payload length it can have."""
    most = MAX_PAYLOAD.get(message_id(data, i))
    return most is not None and data[i + 1] <= most


#: What :func:`split` needs of a frame's decoder: the decoded message (or any other
#: object: it is handed back), or None when the bytes are no frame (bad CRC, payload).
Decode = Callable[[bytes], object]
_WAIT, _JUNK, _TAKE = 0, 1, 2


def _judge(data: bytes, i: int, n: int, stream: bool, unknown_ids: bool) -> tuple[int, int]:
    """What to do with the start byte at ``i``: wait for more bytes (stream), resync one
    byte on (junk), or decode the frame of the returned length."""
    if n - i < HEADER_LEN[data[i]]:
        return (_WAIT if stream else _JUNK), 0
    length = frame_length(data, i)
    if length < 0:
        return _JUNK, 0
    end = i + length
    if not stream:  # a datagram: its frames are all here, the decoder judges them
        return (_JUNK if end > n else _TAKE), length
    most = MAX_PAYLOAD.get(message_id(data, i))
    if most is not None:
        if data[i + 1] > most:
            return _JUNK, 0  # a stray start byte: do not wait for a length it cannot have
        return (_WAIT if end > n else _TAKE), length
    # An id the dialect does not know has no CRC to check: trust its length only when
    # another frame starts right after it.
    if not unknown_ids:
        return _JUNK, 0
    if end >= n:
        return _WAIT, 0
    return (_TAKE if data[end] in (STX_V1, STX_V2) else _JUNK), length


def split(
    data: bytes,
    decode: Decode,
    stream: bool = False,
    junk: bool = False,
    unknown_ids: bool = False,
) -> tuple[list[tuple[bytes, object]], int, bool, int]:
    """Frames of ``data``: ``(frames, used, junk, garbage)``.

    ``frames`` lists ``(frame_bytes, decode(frame_bytes))`` for every frame ``decode``
    did not refuse (None); ``garbage`` counts the stretches of bytes that were no frame
    (one per contiguous stretch).

    For a datagram (``stream`` False) everything is used: a truncated frame is garbage.
    On a byte stream a frame whose rest is still to come is left unused (``data[used:]``
    starts the next read), and ``junk`` carries a stretch of garbage from one read to
    the next so that it counts once (pass the returned ``junk`` back in). On a stream a
    frame start must also be plausible (a known message id, a payload no longer than
    that message's) before the rest of the frame is waited for, so a stray start byte
    does not hold back the frames behind it; with ``unknown_ids`` a frame of an id the
    dialect does not know is taken when another frame starts right after it.
    """
    out: list[tuple[bytes, object]] = []
    garbage = 0
    n = len(data)
    i = 0
    while i < n:
        b = data[i]
        if b != STX_V2 and b != STX_V1:
            j2, j1 = data.find(b"\xfd", i), data.find(b"\xfe", i)
            j = min(j2, j1) if j2 >= 0 and j1 >= 0 else max(j2, j1)
            junk = True
            i = n if j < 0 else j
            continue
        verdict, length = _judge(data, i, n, stream, unknown_ids)
        if verdict == _WAIT:
            break
        if verdict == _TAKE:
            frame = bytes(data[i : i + length])
            try:
                decoded = decode(frame)
            except Exception:  # pymavlink raises MAVError (and worse) on corrupt frames
                decoded = None
            if decoded is not None:
                if junk:
                    garbage += 1
                    junk = False
                out.append((frame, decoded))
                i += length
                continue
        junk = True  # not a frame (bad header, truncated, bad CRC): resync one byte on
        i += 1
    if junk and not stream:
        garbage += 1
        junk = False
    return out, i, junk, garbage


#: Largest datagram of joined frames (below the 1500-byte Ethernet MTU, as PX4's MAVLink
#: UDP batching).
DATAGRAM_MAX = 1400


def datagrams(frames: list[bytes], most: int = DATAGRAM_MAX) -> list[bytes]:
    """Whole frames, in order, joined into datagrams of at most ``most`` bytes (a frame
    alone longer than that is a datagram of its own)."""
    if len(frames) <= 1:
        return list(frames)
    out: list[bytes] = []
    batch: list[bytes] = []
    size = 0
    for f in frames:
        if batch and size + len(f) > most:
            out.append(b"".join(batch))
            batch, size = [], 0
        batch.append(f)
        size += len(f)
    out.append(b"".join(batch))
    return out


# --- signing ------------------------------------------------------------------------------
@dataclass
class SigningState:
    """Replay protection of one receiver: last accepted timestamp of each stream."""

    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    #: The newest accepted timestamp (our clock is the max of this and wall time).
    timestamp: int = 0


class Rejection(enum.Enum):
    """Why :func:`verify` refused a frame (the value names the counter)."""

    #: No signature (or MAVLink 1, which cannot be signed).
    UNSIGNED = "unsigned"
    #: A signature that does not match: another key, a forged or tampered frame.
    BAD_SIGNATURE = "bad_signature"
    #: A correct signature, but not newer than the stream's last (a replay), or a new
    #: stream more than a minute older than our clock.
    REPLAYED = "replayed"


def stream_of(frame: bytes) -> tuple[int, int, int]:
    """The signing stream of a signed MAVLink 2 frame: (link id, system, component)."""
    return frame[-13], frame[5], frame[6]


def verify(frame: bytes, key: bytes, state: SigningState) -> Rejection | None:
    """Check the signature and freshness of one whole frame; None when accepted.

    Only an accepted frame changes ``state``: a forged frame (whatever its timestamp)
    or a replay leaves every stream as it was.
    """
    if frame[0] != STX_V2 or not frame[2] & SIGNED:
        return Rejection.UNSIGNED
    digest = hashlib.sha256(key + frame[:-6]).digest()[:6]
    if not hmac.compare_digest(digest, frame[-6:]):
        return Rejection.BAD_SIGNATURE
    stamp = int.from_bytes(frame[-12:-6], "little")
    stream = stream_of(frame)
    last = state.streams.get(stream)
    if last is not None:
        fresh = stamp > last
    else:
        fresh = stamp + NEW_STREAM_WINDOW >= max(state.timestamp, signing_timestamp())
    if not fresh:
        return Rejection.REPLAYED
    state.streams[stream] = stamp
    if stamp > state.timestamp:
        state.timestamp = stamp
    return None


def mark_signed(m: mavlink.MAVLink_message, frame: bytes) -> None:
    """Record on a decoded message that its frame was accepted as signed (as pymavlink
    does: ``get_signed()``, ``get_link_id()``)."""
    m._signed = True
    m._link_id = frame[-13]


# --- packing ------------------------------------------------------------------------------
@dataclass
class _Spec:
    """How one message class is packed (cached per class)."""

    msg_id: int
    crc_extra: bytes
    packer: struct.Struct
    values: Callable[[mavlink.MAVLink_message], tuple]


_SPECS: dict[type, _Spec] = {}


def _spec(cls: type) -> _Spec:
    spec = _SPECS.get(cls)
    if spec is None:
        names = list(cls.ordered_fieldnames)
        lengths = list(cls.array_lengths)
        # Char arrays are one "Ns" struct item, packed from the raw bytes pymavlink keeps
        # as ``_<name>_raw`` (the public attribute is a decoded str); numeric arrays are
        # flattened.
        chars = {n for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True) if t == "char"}
        if chars or any(lengths):
            items = [
                (n, 0 if n in chars else L, n in chars) for n, L in zip(names, lengths, strict=True)
            ]

            def values(msg: mavlink.MAVLink_message, items=items) -> tuple:
                out: list = []
                for n, L, char in items:
                    if char:
                        v = getattr(msg, f"_{n}_raw", None)
                        if v is None:
                            v = getattr(msg, n)
                        out.append(v.encode() if isinstance(v, str) else v)
                    elif L:
                        out.extend(getattr(msg, n)[:L])
                    else:
                        out.append(getattr(msg, n))
                return tuple(out)

        elif len(names) == 1:
            getter = attrgetter(names[0])

            def values(msg: mavlink.MAVLink_message, getter=getter) -> tuple:
                return (getter(msg),)

        else:
            values = attrgetter(*names)
        fmt = cls.unpacker.format
        spec = _Spec(cls.id, bytes([cls.crc_extra]), struct.Struct(fmt), values)
        _SPECS[cls] = spec
    return spec


def pack(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink) -> bytes:
    """One MAVLink 2 frame of ``msg`` from ``mav``'s system, component and sequence number;
    bumps the sequence number.

    Signed when ``mav.signing`` has a key and ``sign_outgoing``, with its link id and a
    timestamp that increases strictly and is never behind wall time (pymavlink's own
    only counts up from where it was set, so a long-running sender falls behind and a
    vehicle that restarts would take it for a stale stream). Byte for byte what
    ``msg.pack(mav)`` gives for the same sequence number and timestamp.
    """
    sig = mav.signing
    key = sig.secret_key if sig.sign_outgoing else None
    if _crc16 is None:  # pragma: no cover
        if key is not None:
            sig.timestamp = max(sig.timestamp, signing_timestamp())
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf
    spec = _SPECS.get(type(msg)) or _spec(type(msg))
    payload = spec.packer.pack(*spec.values(msg))
    # MAVLink 2 strips trailing zero bytes of the payload (keeping at least one).
    payload = payload.rstrip(b"\0") or payload[:1]
    msg_id = spec.msg_id
    header = _HEADER_V2.pack(
        STX_V2,
        len(payload),
        SIGNED if key is not None else 0,
        0,
        mav.seq,
        mav.srcSystem,
        mav.srcComponent,
        msg_id & 0xFFFF,
        msg_id >> 16,
    )
    mav.seq = (mav.seq + 1) & 0xFF
    body = header + payload
    crc = _crc16(body[1:] + spec.crc_extra)
    frame = body + crc.to_bytes(2, "little")
    if key is None:
        return frame
    return _sign(frame, sig)


def _sign(frame: bytes, sig) -> bytes:
    """``frame`` (flagged signed, no signature yet) with its signature: ``sig``'s link id
    and a timestamp from its clock (``sig.timestamp``, moved on), HMAC with its key.
    ``sig`` is a pymavlink ``MAVLinkSigning`` or a :class:`Signer`."""
    stamp = max(sig.timestamp, signing_timestamp())
    sig.timestamp = stamp + 1
    frame += _SIGN_PREFIX.pack(sig.link_id, stamp)[:7]
    return frame + hashlib.sha256(sig.secret_key + frame).digest()[:6]


# --- re-signing frames of others (forwarding) ----------------------------------------------
@dataclass
class Signer:
    """A signing identity for frames packed by someone else (a ground station's, forwarded
    to a signed network): the key, our link id, and a clock that only goes forward."""

    secret_key: bytes
    link_id: int
    timestamp: int = 0


def _reflagged(frame: bytes, signed: bool) -> bytes | None:
    """A MAVLink 2 frame's header and payload with the signed flag set or cleared and the
    CRC (which covers the flags) recomputed; None for an id this dialect does not know."""
    cls = mavlink.mavlink_map.get(message_id(frame, 0))
    if cls is None or frame[0] != STX_V2:
        return None
    end = 10 + frame[1]
    flags = (frame[2] | SIGNED) if signed else (frame[2] & ~SIGNED)
    body = frame[:2] + bytes([flags]) + frame[3:end]
    if _crc16 is not None:
        crc = _crc16(body[1:] + bytes([cls.crc_extra]))
    else:  # pragma: no cover
        from pymavlink.generator.mavcrc import x25crc

        crc = x25crc(body[1:] + bytes([cls.crc_extra])).crc
    return body + crc.to_bytes(2, "little")


def unsigned(frame: bytes) -> bytes | None:
    """The frame without its signature (as is when it has none); None if it cannot be
    rewritten (MAVLink 1 is passed as it is: it has no signature)."""
    if frame[0] == STX_V1 or not frame[2] & SIGNED:
        return frame
    return _reflagged(frame, False)


def resigned(frame: bytes, signer: Signer) -> bytes | None:
    """The frame signed by ``signer`` (its own signature, if any, replaced); None for
    MAVLink 1 (which cannot be signed) or an unknown id (whose CRC cannot be redone)."""
    if frame[0] != STX_V2:
        return None
    body = _reflagged(frame, True)
    return None if body is None else _sign(body, signer)
