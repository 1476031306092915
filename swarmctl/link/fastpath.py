"""A batched codec for the bridge's two hot messages, without pymavlink objects.

At 1000 vehicles the bridge receives ``GLOBAL_POSITION_INT`` from each and sends each a
velocity ``SET_POSITION_TARGET_LOCAL_NED`` on every tick. Building one pymavlink message
object per frame (and decoding through ``MAVLink.decode``) costs several microseconds a
frame; here the fixed layouts of these two messages are packed and unpacked directly:

- decoding: :func:`crc_ok` / :func:`position_crc_ok` check a frame's X.25 CRC and
  :func:`unpack_position` reads its fields with a precompiled ``struct``, as each
  datagram arrives (a position must be in the vehicle's telemetry with its arrival
  time: gathering them for a batch decode at the tick would only delay them);
- encoding: :func:`encode_velocity_setpoints` builds the frames of a whole tick, the
  payloads and headers as one numpy array, then per frame only the CRC (fastcrc) and,
  when signing, the HMAC. The result is byte for byte what :func:`codec.pack` (and so
  pymavlink's ``msg.pack(mav)``) gives for the same messages packed one after another.

Signatures are not checked here (the caller runs :func:`codec.verify`), but signed frames
(incompatibility flag 0x01, 13 bytes after the CRC) decode like unsigned ones. Only
MAVLink 2 frames are handled: the bridge speaks nothing else.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence

import numpy as np
from fastcrc.crc16 import mcrf4xx as _crc16

from swarmctl.link import codec
from swarmctl.link.codec import mavlink

_POSITION = mavlink.MAVLink_global_position_int_message
_SETPOINT = mavlink.MAVLink_set_position_target_local_ned_message

#: GLOBAL_POSITION_INT: message id (33), CRC extra and full payload length (28).
POSITION_ID: int = _POSITION.id
POSITION_CRC_EXTRA: int = _POSITION.crc_extra
POSITION_LEN: int = _POSITION.unpacker.size
#: SET_POSITION_TARGET_LOCAL_NED: message id (84), CRC extra and full payload length (53).
SETPOINT_ID: int = _SETPOINT.id
SETPOINT_CRC_EXTRA: int = _SETPOINT.crc_extra
SETPOINT_LEN: int = _SETPOINT.unpacker.size

#: The bridge's velocity-only setpoint: ignore position, acceleration, yaw and yaw rate.
VELOCITY_MASK = 0x0DC7
MAV_FRAME_LOCAL_NED: int = mavlink.MAV_FRAME_LOCAL_NED

_HEADER = 10  # MAVLink 2 header: STX, len, incompat, compat, seq, sysid, compid, id (3)
_CRC = 2
_SIG = codec.SIGNATURE_LEN  # 13: link id, 6-byte timestamp, 6-byte signature

# The wire (size-sorted) order of GLOBAL_POSITION_INT, which here equals the declared
# order; taken from pymavlink so that a dialect change cannot silently reorder fields.
POSITION_FIELDS: tuple[str, ...] = tuple(_POSITION.ordered_fieldnames)
_POSITION_STRUCT = struct.Struct(_POSITION.unpacker.format)  # "<IiiiihhhH"
_NP_TYPE = {"I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2", "B": "u1", "f": "<f4"}
_POSITION_ID_BYTES = POSITION_ID.to_bytes(3, "little")
_POSITION_EXTRA = bytes([POSITION_CRC_EXTRA])
# Zero padding that brings a truncated payload of each length back to 28 bytes.
_PAD = [bytes(POSITION_LEN - n) for n in range(POSITION_LEN + 1)]
# What a position frame's first 3 bytes (STX, payload length, incompatibility flags) may
# be, each with where its payload ends and the frame's whole length.
_POSITION_LAYOUT = {
    bytes([codec.STX_V2, n, flags]): (_HEADER + n, _HEADER + n + _CRC + (_SIG if flags else 0))
    for n in range(POSITION_LEN + 1)
    for flags in (0, codec.SIGNED)
}

# The wire order of SET_POSITION_TARGET_LOCAL_NED: time_boot_ms, the 11 floats (x, y, z,
# vx, vy, vz, afx, afy, afz, yaw, yaw_rate), type_mask, target_system, target_component,
# coordinate_frame. Built from pymavlink's own field order and format.
_SETPOINT_RECORD = np.dtype(
    [
        ("stx", "u1"),
        ("len", "u1"),
        ("incompat", "u1"),
        ("compat", "u1"),
        ("seq", "u1"),
        ("sysid", "u1"),
        ("compid", "u1"),
        ("msgid_low", "<u2"),
        ("msgid_high", "u1"),
        *zip(
            _SETPOINT.ordered_fieldnames,
            [_NP_TYPE[c] for c in _SETPOINT.unpacker.format.lstrip("<")],
            strict=True,
        ),
    ]
)
assert _SETPOINT_RECORD.itemsize == _HEADER + SETPOINT_LEN
# encode_velocity_setpoints relies on this: a non-zero frame means nothing is stripped.
assert _SETPOINT.ordered_fieldnames[-1] == "coordinate_frame"
_SETPOINT_EXTRA = bytes([SETPOINT_CRC_EXTRA])
# The signing block's first 7 bytes: link id and the low 6 bytes of the timestamp.
_SIGN_PREFIX = np.dtype([("link_id", "u1"), ("timestamp", "<u8")])


# --- decoding ----------------------------------------------------------------------------
def crc_ok(frame: bytes, crc_extra: int) -> bool:
    """Whether ``frame`` is one whole MAVLink 2 frame whose X.25 CRC (seeded with the
    message's ``crc_extra``) matches.

    The frame's length must be the one its header implies (header, payload, CRC and,
    when the signing flag is set, the 13-byte signature after the CRC): the CRC covers
    header and payload only, so a signed frame is checked the same way. An unknown
    incompatibility flag means no frame we can read, so False. Any bytes-like ``frame``.
    """
    frame = bytes(frame)
    n = len(frame)
    if n < _HEADER + _CRC or frame[0] != codec.STX_V2:
        return False
    flags = frame[2]
    if flags & ~codec.SIGNED:
        return False
    end = _HEADER + frame[1]
    if n != end + _CRC + (_SIG if flags else 0):
        return False
    crc = _crc16(frame[1:end] + bytes([crc_extra]))
    return crc == frame[end] | frame[end + 1] << 8


def _position_ok(frame: bytes) -> bool:
    """:func:`position_crc_ok`, with one dict look-up for the header checks (hot loop)."""
    layout = _POSITION_LAYOUT.get(frame[:3])
    if layout is None or frame[7:10] != _POSITION_ID_BYTES or len(frame) != layout[1]:
        return False
    end = layout[0]
    return _crc16(frame[1:end] + _POSITION_EXTRA) == frame[end] | frame[end + 1] << 8


def position_crc_ok(frame: bytes) -> bool:
    """Whether ``frame`` is a whole, intact MAVLink 2 ``GLOBAL_POSITION_INT`` frame
    (signed or not): id 33, a payload of at most 28 bytes, the length its header implies
    and a matching CRC. The id is checked too because the CRC extra is per message: a
    frame of another id cannot be judged with this message's. Any bytes-like ``frame``."""
    return _position_ok(frame if type(frame) is bytes else bytes(frame))


def unpack_position(frame: bytes) -> tuple[int, int, int, int, int, int, int, int, int]:
    """The fields of one ``GLOBAL_POSITION_INT`` frame, in pymavlink's order
    (:data:`POSITION_FIELDS`: time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg),
    raw units (1e-7 deg, mm, cm/s, cdeg) exactly as pymavlink decodes them.

    MAVLink 2 drops the payload's trailing zero bytes, so a shorter payload is padded with
    zeros. Nothing is checked (call :func:`position_crc_ok` first): this is the
    per-datagram path and a check is its caller's choice. Raises ``ValueError`` when the
    header claims more payload than the message has. Any bytes-like ``frame``.
    """
    plen = frame[1]
    if plen == POSITION_LEN:
        return _POSITION_STRUCT.unpack_from(frame, _HEADER)
    if plen > POSITION_LEN:
        raise ValueError(f"GLOBAL_POSITION_INT payload of {plen} bytes (at most {POSITION_LEN})")
    return _POSITION_STRUCT.unpack(bytes(frame[_HEADER : _HEADER + plen]) + _PAD[plen])


# --- encoding ----------------------------------------------------------------------------
def _as_range(values: np.ndarray, name: str, lo: int, hi: int) -> np.ndarray:
    """``values`` as int64 (truncated toward zero, like ``int()``), refusing what the
    wire field cannot hold: ``struct`` (and so :func:`codec.pack`) refuses it too."""
    out = np.asarray(values).astype(np.int64)
    if out.size and (out.min() < lo or out.max() > hi):
        raise ValueError(f"{name} out of range {lo}..{hi}")
    return out


def _float32(values: np.ndarray) -> np.ndarray:
    """``values`` rounded to float32 as ``struct.pack("f")`` rounds them (to nearest), and
    like it refusing a finite value too large for a float32 (OverflowError) rather than
    sending infinity."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        out = v.astype(np.float32)
    if np.any(np.isinf(out) & np.isfinite(v)):
        raise OverflowError("velocity too large for a float32")
    return out


def encode_velocity_setpoints(
    mav: mavlink.MAVLink,
    target_system: np.ndarray,
    time_boot_ms: np.ndarray,
    velocity: np.ndarray,
    *,
    target_component: int = 1,
    coordinate_frame: int = MAV_FRAME_LOCAL_NED,
    type_mask: int = VELOCITY_MASK,
) -> list[bytes]:
    """The frames of one tick: a velocity ``SET_POSITION_TARGET_LOCAL_NED`` to each of n
    vehicles, as a list of n ``bytes`` (one per vehicle, in order, ready for ``sendto``).

    ``target_system`` (n,), ``time_boot_ms`` (n,) (truncated to int like ``int(ms)``) and
    ``velocity`` (n, 3) north, east, down in m/s (rounded to float32); position,
    acceleration, yaw and yaw rate are 0. Byte for byte what n calls of
    ``codec.pack(MAVLink_set_position_target_local_ned_message(int(ms), target,
    target_component, coordinate_frame, type_mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0),
    mav)`` give, and ``mav`` advances the same way: ``mav.seq`` by n (mod 256) and, when
    signing (``mav.signing.sign_outgoing`` with a key), the signing timestamp: frame i
    is stamped ``max(timestamp, wall time) + i`` and ``timestamp`` ends one past the
    last stamp, strictly increasing and never behind wall time. Wall time is read once
    for the batch (the per-call reads of :func:`codec.pack` would differ only in being
    later, and a tick is sent at once). Out-of-range integers raise ``ValueError``, a
    finite velocity too large for a float32 ``OverflowError``; ``mav`` is then untouched.

    MAVLink 2 strips a payload's trailing zero bytes. The payload ends with
    ``coordinate_frame``, so with the bridge's ``MAV_FRAME_LOCAL_NED`` (1) nothing is ever
    stripped; for other arguments each frame's length is still computed exactly.
    """
    n = len(np.asarray(velocity))
    return encode_velocity_setpoints_from(
        [mav],
        np.zeros(n, dtype=np.int64),
        target_system,
        time_boot_ms,
        velocity,
        target_component=target_component,
        coordinate_frame=coordinate_frame,
        type_mask=type_mask,
    )


def encode_velocity_setpoints_from(
    senders: Sequence[mavlink.MAVLink],
    sender: np.ndarray,
    target_system: np.ndarray,
    time_boot_ms: np.ndarray,
    velocity: np.ndarray,
    *,
    target_component: int = 1,
    coordinate_frame: int = MAV_FRAME_LOCAL_NED,
    type_mask: int = VELOCITY_MASK,
) -> list[bytes]:
    """:func:`encode_velocity_setpoints` for frames of several senders in one pass: frame
    i is sent by ``senders[sender[i]]`` (each link has its own sequence numbers and
    signing key and clock: a bridge with a port per vehicle has a sender per vehicle).
    Each sender advances as if its frames, in order, had been packed by it alone.

    Every input is checked before any sender is touched (:func:`_checked`); then the
    headers and payloads of all frames are one numpy record array (:func:`_records`),
    the senders' sequence numbers move on, and each frame gets its CRC (and signature)
    in one Python loop (:func:`_finish`)."""
    target, ms, who, v32 = _checked(sender, target_system, time_boot_ms, velocity)
    n = len(v32)
    if n == 0:
        return []
    rank, count, used = _ranks(who, len(senders))
    keys = [mav.signing.secret_key if mav.signing.sign_outgoing else None for mav in senders]
    signed = np.array([k is not None for k in keys])[who]
    rec = _records(senders, who, rank, signed, ms, v32, target)
    rec["type_mask"] = type_mask
    rec["target_component"] = target_component
    rec["coordinate_frame"] = coordinate_frame
    starts, ends = _frame_bounds(rec, coordinate_frame)
    flat = rec.tobytes()
    for j in used:
        senders[j].seq = (senders[j].seq + int(count[j])) & 0xFF
    if not signed.any():
        return _finish(flat, starts, ends)
    prefixes = _signing_prefixes(senders, keys, who, rank, count, used)
    return _finish(flat, starts, ends, prefixes, [keys[j] for j in who.tolist()])


def _checked(
    sender: np.ndarray, target_system: np.ndarray, time_boot_ms: np.ndarray, velocity: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inputs as the wire takes them (target, ms, sender, float32 velocity), or the
    error the caller gets before any sender has moved on."""
    velocity = np.asarray(velocity)
    n = len(velocity)
    if velocity.shape != (n, 3):
        raise ValueError(f"velocity must be (n, 3), not {velocity.shape}")
    target = _as_range(target_system, "target_system", 0, 0xFF)
    ms = _as_range(time_boot_ms, "time_boot_ms", 0, 0xFFFF_FFFF)
    who = np.asarray(sender, dtype=np.int64)
    if target.shape != (n,) or ms.shape != (n,) or who.shape != (n,):
        raise ValueError("target_system, time_boot_ms and sender must be (n,) like velocity")
    return target, ms, who, _float32(velocity)


def _ranks(who: np.ndarray, senders: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Each frame's rank among its sender's frames (the order they are packed in), the
    number of frames of each sender and the senders that have any."""
    n = len(who)
    order = np.argsort(who, kind="stable")
    sorted_who = who[order]
    first = np.searchsorted(sorted_who, sorted_who, side="left")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n) - first
    return rank, np.bincount(who, minlength=senders), np.unique(who).tolist()


def _records(
    senders: Sequence[mavlink.MAVLink],
    who: np.ndarray,
    rank: np.ndarray,
    signed: np.ndarray,
    ms: np.ndarray,
    v32: np.ndarray,
    target: np.ndarray,
) -> np.ndarray:
    """The frames' headers and payloads (no CRC yet), one record each; the fields that
    are the same in every frame (mask, component, coordinate frame) are the caller's."""
    rec = np.zeros(len(who), dtype=_SETPOINT_RECORD)
    base_seq = np.array([mav.seq for mav in senders], dtype=np.int64)
    rec["stx"] = codec.STX_V2
    rec["len"] = SETPOINT_LEN
    rec["incompat"] = np.where(signed, codec.SIGNED, 0)
    rec["seq"] = (base_seq[who] + rank) & 0xFF
    rec["sysid"] = np.array([mav.srcSystem for mav in senders])[who]
    rec["compid"] = np.array([mav.srcComponent for mav in senders])[who]
    rec["msgid_low"] = SETPOINT_ID & 0xFFFF
    rec["msgid_high"] = SETPOINT_ID >> 16
    rec["time_boot_ms"] = ms
    rec["vx"] = v32[:, 0]
    rec["vy"] = v32[:, 1]
    rec["vz"] = v32[:, 2]
    rec["target_system"] = target
    return rec


def _frame_bounds(rec: np.ndarray, coordinate_frame: int) -> tuple[list[int], list[int]]:
    """Where each frame's header and payload start and end in ``rec.tobytes()``: MAVLink 2
    strips a payload's trailing zero bytes (keeping at least one, as pymavlink does),
    which with a non-zero last field (the bridge's coordinate frame) strips nothing."""
    n = len(rec)
    size = _SETPOINT_RECORD.itemsize
    starts = np.arange(n) * size
    if coordinate_frame:
        ends = starts + size
    else:
        payload = rec.view(np.uint8).reshape(n, size)[:, _HEADER:]
        nonzero = payload != 0
        last = SETPOINT_LEN - np.argmax(nonzero[:, ::-1], axis=1)
        plen = np.where(nonzero.any(axis=1), last, 1)
        rec["len"] = plen
        ends = starts + _HEADER + plen
    return starts.tolist(), ends.tolist()


def _signing_prefixes(
    senders: Sequence[mavlink.MAVLink],
    keys: list[bytes | None],
    who: np.ndarray,
    rank: np.ndarray,
    count: np.ndarray,
    used: list[int],
) -> bytes:
    """The 7-byte signing prefix (link id, low 48 bits of the timestamp) of every frame,
    joined; each signing sender's clock moves on past its frames (wall time read once)."""
    now = codec.signing_timestamp()
    stamp0 = np.zeros(len(senders), dtype=np.uint64)
    link = np.zeros(len(senders), dtype=np.uint8)
    for j in used:
        sig = senders[j].signing
        if keys[j] is None:
            continue
        stamp = max(sig.timestamp, now)
        sig.timestamp = stamp + int(count[j])
        stamp0[j], link[j] = stamp, sig.link_id
    prefix = np.zeros(len(who), dtype=_SIGN_PREFIX)
    prefix["link_id"] = link[who]
    # The wire keeps the low 48 bits (codec.pack: struct "<BQ" cut to 7 bytes).
    prefix["timestamp"] = (stamp0[who] + rank.astype(np.uint64)) & 0xFFFF_FFFF_FFFF
    return prefix.view(np.uint8).reshape(len(who), _SIGN_PREFIX.itemsize)[:, :7].tobytes()


def _finish(
    flat: bytes,
    starts: list[int],
    ends: list[int],
    prefixes: bytes | None = None,
    keys: list[bytes | None] | None = None,
) -> list[bytes]:
    """Each frame of ``flat`` with its CRC and, where its sender has a key, its signature
    (``prefixes``: 7 bytes per frame, ``keys``: each frame's key or None)."""
    extra = _SETPOINT_EXTRA
    crc16 = _crc16
    if keys is None:
        out = []
        for a, b in zip(starts, ends, strict=True):
            body = flat[a:b]
            out.append(body + crc16(body[1:] + extra).to_bytes(2, "little"))
        return out
    sha256 = hashlib.sha256
    out = []
    for i, (a, b, key) in enumerate(zip(starts, ends, keys, strict=True)):
        body = flat[a:b]
        frame = body + crc16(body[1:] + extra).to_bytes(2, "little")
        if key is None:
            out.append(frame)
            continue
        frame += prefixes[7 * i : 7 * i + 7]
        out.append(frame + sha256(key + frame).digest()[:6])
    return out
