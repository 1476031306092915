"""The batched hot-path codec (:mod:`swarmctl.link.fastpath`) against pymavlink and
:func:`codec.pack`: setpoints byte for byte, positions field for field."""

from __future__ import annotations

import itertools
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link import codec, fastpath

KEY = bytes(range(1, 33))
FIELDS = fastpath.POSITION_FIELDS


def make_mav(
    signed: bool = False,
    seq: int = 0,
    timestamp: int = 0,
    link_id: int = 0,
    system: int = 255,
    component: int = 190,
) -> M.MAVLink:
    mav = M.MAVLink(None, system, component)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
    return mav


def setpoint(ms, target, v, component=1, frame=M.MAV_FRAME_LOCAL_NED, mask=0x0DC7):
    vn, ve, vd = (float(x) for x in v)
    return M.MAVLink_set_position_target_local_ned_message(
        int(ms), int(target), component, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
    )


def with_codec(mav, targets, times, velocity, **kw) -> list[bytes]:
    args = {
        "component": kw.get("target_component", 1),
        "frame": kw.get("coordinate_frame", 1),
        "mask": kw.get("type_mask", 0x0DC7),
    }
    return [
        codec.pack(setpoint(ms, t, v, **args), mav)
        for t, ms, v in zip(targets, times, velocity, strict=True)
    ]


def with_pymavlink(mav, targets, times, velocity) -> list[bytes]:
    """pymavlink's own ``msg.pack``; ``MAVLink.send`` bumps the sequence number, so here."""
    out = []
    for t, ms, v in zip(targets, times, velocity, strict=True):
        out.append(setpoint(ms, t, v).pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


def random_tick(rng: np.random.Generator, n: int):
    targets = rng.integers(0, 256, n)
    times = rng.integers(0, 2**32, n)
    velocity = rng.normal(0.0, 6.0, (n, 3))
    # Some exact zeros and values a float32 must round.
    velocity[rng.random((n, 3)) < 0.1] = 0.0
    velocity[rng.random((n, 3)) < 0.1] *= 1 + 1e-9
    return targets, times, velocity


@pytest.fixture
def fixed_clock(monkeypatch):
    """Wall time frozen (signing units), for codec.pack and the batch alike."""
    now = codec.signing_timestamp()
    monkeypatch.setattr(codec, "signing_timestamp", lambda now_=None: now)
    return now


def stamps_of(frames: list[bytes]) -> list[int]:
    return [int.from_bytes(f[-12:-6], "little") for f in frames]


# --- encoding ------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("start_seq", [0, 200, 255])
def test_unsigned_byte_identical_to_codec_pack(seed, start_seq):
    rng = np.random.default_rng(seed)
    targets, times, velocity = random_tick(rng, 300)
    ours, ref = make_mav(seq=start_seq), make_mav(seq=start_seq)
    frames = fastpath.encode_velocity_setpoints(ours, targets, times, velocity)
    assert frames == with_codec(ref, targets, times, velocity)
    assert ours.seq == ref.seq == (start_seq + 300) % 256
    assert [f[4] for f in frames[:3]] == [start_seq, (start_seq + 1) % 256, (start_seq + 2) % 256]


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("ahead", [True, False])
def test_signed_byte_identical_to_codec_pack(seed, ahead, fixed_clock):
    """The signing clock either ahead of wall time (counts on from itself) or behind it
    (jumps to wall time), both ending where codec.pack leaves it."""
    rng = np.random.default_rng(100 + seed)
    targets, times, velocity = random_tick(rng, 257)
    start = fixed_clock + 12345 if ahead else fixed_clock - 999
    ours = make_mav(True, seq=250, timestamp=start, link_id=seed + 3)
    ref = make_mav(True, seq=250, timestamp=start, link_id=seed + 3)
    frames = fastpath.encode_velocity_setpoints(ours, targets, times, velocity)
    assert frames == with_codec(ref, targets, times, velocity)
    assert ours.seq == ref.seq == (250 + 257) % 256
    assert ours.signing.timestamp == ref.signing.timestamp
    first = start if ahead else fixed_clock
    assert stamps_of(frames) == list(range(first, first + 257))
    assert all(f[2] == codec.SIGNED and f[-13] == seed + 3 for f in frames)


@pytest.mark.parametrize("seed", range(3))
def test_several_senders_in_one_pass_each_as_if_alone(seed, fixed_clock):
    """Frames of interleaved senders (a port per vehicle: a link per vehicle), signed with
    different keys or not, are what each sender's own codec.pack calls give, and every
    sender's sequence number and signing clock end where those calls leave them."""
    rng = np.random.default_rng(200 + seed)
    n = 400
    targets, times, velocity = random_tick(rng, n)

    def senders():
        out = [make_mav(seq=int(s0)) for s0 in (0, 130, 255)]
        for j, (stamp, link) in enumerate(((fixed_clock + 77, 4), (fixed_clock - 5, 9))):
            mav = make_mav(True, seq=250 - j, timestamp=stamp, link_id=link)
            mav.signing.secret_key = bytes([j + 1]) * 32
            out.append(mav)
        return out

    ours, refs = senders(), senders()
    who = rng.integers(0, len(ours), n)
    frames = fastpath.encode_velocity_setpoints_from(ours, who, targets, times, velocity)
    expected = [
        with_codec(refs[j], [targets[i]], [times[i]], [velocity[i]])[0]
        for i, j in enumerate(who.tolist())
    ]
    assert frames == expected
    for a, b in zip(ours, refs, strict=True):
        assert a.seq == b.seq and a.signing.timestamp == b.signing.timestamp


@pytest.mark.parametrize("signed", [False, True])
def test_byte_identical_to_pymavlink_pack(signed):
    """pymavlink stamps from its own counter: start it ahead of wall time, where
    codec.pack (and so the batch) counts on from it too."""
    rng = np.random.default_rng(7 + signed)
    targets, times, velocity = random_tick(rng, 400)
    start = codec.signing_timestamp() + 10**9
    ours = make_mav(signed, seq=100, timestamp=start, link_id=9)
    ref = make_mav(signed, seq=100, timestamp=start, link_id=9)
    frames = fastpath.encode_velocity_setpoints(ours, targets, times, velocity)
    assert frames == with_pymavlink(ref, targets, times, velocity)
    assert ours.seq == ref.seq
    assert ours.signing.timestamp == ref.signing.timestamp
    assert all(len(f) == 10 + 53 + 2 + (13 if signed else 0) for f in frames)


def test_signed_stamps_increase_and_keep_up_with_wall_time():
    mav = make_mav(True, timestamp=5)  # far behind wall time
    before = codec.signing_timestamp()
    a = fastpath.encode_velocity_setpoints(mav, [1, 2, 3], [0, 0, 0], np.zeros((3, 3)))
    b = fastpath.encode_velocity_setpoints(mav, [1], [0], np.zeros((1, 3)))
    stamps = stamps_of(a + b)
    assert stamps[0] >= before
    assert all(y > x for x, y in itertools.pairwise(stamps))
    assert mav.signing.timestamp == stamps[-1] + 1


def test_empty_tick_leaves_mav_untouched():
    mav = make_mav(True, seq=17, timestamp=42)
    assert fastpath.encode_velocity_setpoints(mav, [], [], np.zeros((0, 3))) == []
    assert (mav.seq, mav.signing.timestamp) == (17, 42)


@pytest.mark.parametrize("signed", [False, True])
def test_single_frame(signed, fixed_clock):
    ours, ref = make_mav(signed, seq=255), make_mav(signed, seq=255)
    frames = fastpath.encode_velocity_setpoints(ours, [4], [1500.9], [[1.5, -2.25, 0.1]])
    assert frames == [codec.pack(setpoint(1500, 4, (1.5, -2.25, 0.1)), ref)]
    assert ours.seq == ref.seq == 0
    assert ours.signing.timestamp == ref.signing.timestamp


@pytest.mark.parametrize("signed", [False, True])
def test_trailing_zero_truncation(signed, fixed_clock):
    """With a zero coordinate frame, component and mask the payload can end in zeros:
    each frame is cut to its last non-zero byte (at least one), as pymavlink does."""
    rng = np.random.default_rng(11)
    n = 200
    targets = np.where(rng.random(n) < 0.5, 0, rng.integers(1, 256, n))
    times = np.where(rng.random(n) < 0.3, 0, rng.integers(1, 2**32, n))
    velocity = rng.normal(0.0, 3.0, (n, 3))
    velocity[rng.random((n, 3)) < 0.5] = 0.0
    velocity[:5] = 0.0
    targets[:5], times[:5] = 0, 0  # all-zero payloads
    kw = {"target_component": 0, "coordinate_frame": 0, "type_mask": 0}
    ours, ref = make_mav(signed, seq=3), make_mav(signed, seq=3)
    frames = fastpath.encode_velocity_setpoints(ours, targets, times, velocity, **kw)
    assert frames == with_codec(ref, targets, times, velocity, **kw)
    lengths = {f[1] for f in frames}
    assert 1 in lengths and 53 not in lengths and len(lengths) > 3
    assert ours.signing.timestamp == ref.signing.timestamp


def test_bridge_constants_never_truncate():
    """coordinate_frame (LOCAL_NED = 1) is the payload's last byte: never stripped."""
    mav = make_mav()
    frames = fastpath.encode_velocity_setpoints(mav, [0] * 4, [0] * 4, np.zeros((4, 3)))
    assert all(f[1] == 53 and len(f) == 65 for f in frames)
    assert frames == with_codec(make_mav(), [0] * 4, [0] * 4, np.zeros((4, 3)))


def test_float32_rounding_and_special_values():
    values = [
        0.1,
        -0.0,
        1e-46,
        -1e-46,
        5e-324,
        1 / 3,
        3.4028234663852886e38,
        np.nan,
        -np.nan,
        np.inf,
        -np.inf,
        16777217.0,  # halfway between two float32: rounds to even
    ]
    velocity = np.array([[v, -v, v * 0.5] for v in values])
    n = len(values)
    frames = fastpath.encode_velocity_setpoints(make_mav(), [1] * n, [1] * n, velocity)
    assert frames == with_codec(make_mav(), [1] * n, [1] * n, velocity)


def test_refuses_what_codec_pack_refuses():
    mav = make_mav(True, seq=9, timestamp=77)
    too_big = [[1e39, 0.0, 0.0]]
    with pytest.raises(OverflowError):
        codec.pack(setpoint(0, 1, too_big[0]), make_mav())
    with pytest.raises(OverflowError):
        fastpath.encode_velocity_setpoints(mav, [1], [0], too_big)
    with pytest.raises(struct.error):
        codec.pack(setpoint(0, 256, (0, 0, 0)), make_mav())
    with pytest.raises(ValueError):
        fastpath.encode_velocity_setpoints(mav, [256], [0], np.zeros((1, 3)))
    with pytest.raises(ValueError):
        fastpath.encode_velocity_setpoints(mav, [1], [2**32], np.zeros((1, 3)))
    with pytest.raises(ValueError):
        fastpath.encode_velocity_setpoints(mav, [1, 2], [0], np.zeros((2, 3)))
    with pytest.raises(ValueError):
        fastpath.encode_velocity_setpoints(mav, [1], [0], np.zeros((1, 2)))
    assert (mav.seq, mav.signing.timestamp) == (9, 77)


def test_frames_verify_with_codec():
    """The receiver's own check accepts the batch's signed frames, each once."""
    frames = fastpath.encode_velocity_setpoints(
        make_mav(True, link_id=2), [1, 1, 1], [0, 1, 2], np.ones((3, 3))
    )
    state = codec.SigningState()
    assert [codec.verify(f, KEY, state) for f in frames] == [None, None, None]
    assert codec.verify(frames[0], KEY, state) is codec.Rejection.REPLAYED


# --- decoding ------------------------------------------------------------------------------
def random_positions(rng: np.random.Generator, n: int) -> list[tuple]:
    """Field tuples over the whole ranges; many with zero fields at the end (hdg, vz,
    vy...), which MAVLink 2 strips."""
    out = []
    for _ in range(n):
        row = [
            int(rng.integers(0, 2**32)),
            int(rng.integers(-(2**31), 2**31)),
            int(rng.integers(-(2**31), 2**31)),
            int(rng.integers(-(2**31), 2**31)),
            int(rng.integers(-(2**31), 2**31)),
            int(rng.integers(-(2**15), 2**15)),
            int(rng.integers(-(2**15), 2**15)),
            int(rng.integers(-(2**15), 2**15)),
            int(rng.integers(0, 2**16)),
        ]
        zeros_from = int(rng.integers(0, 12))  # < 9: fields from there on are zero
        for k in range(min(zeros_from, 9), 9):
            row[k] = 0
        out.append(tuple(row))
    return out


def pack_positions(rows, signed: bool, rng: np.random.Generator) -> list[bytes]:
    frames = []
    for row in rows:
        mav = make_mav(
            signed,
            seq=int(rng.integers(0, 256)),
            timestamp=int(rng.integers(0, 2**40)),
            link_id=int(rng.integers(0, 256)),
            system=int(rng.integers(1, 256)),
            component=int(rng.integers(0, 256)),
        )
        frames.append(M.MAVLink_global_position_int_message(*row).pack(mav))
    return frames


def pymavlink_decode(frame: bytes) -> M.MAVLink_message:
    return M.MAVLink(None).decode(bytearray(frame))


@pytest.mark.parametrize("signed", [False, True])
def test_decode_matches_pymavlink(signed):
    rng = np.random.default_rng(21 + signed)
    rows = random_positions(rng, 400)
    frames = pack_positions(rows, signed, rng)
    assert any(f[1] < 28 for f in frames) and any(f[1] == 28 for f in frames)
    assert any(f[1] <= 4 for f in frames)
    for i, frame in enumerate(frames):
        msg = pymavlink_decode(frame)
        expected = tuple(getattr(msg, name) for name in FIELDS)
        assert expected == rows[i]  # the test's own premise
        assert fastpath.position_crc_ok(frame)
        assert fastpath.crc_ok(frame, fastpath.POSITION_CRC_EXTRA)
        assert fastpath.unpack_position(frame) == expected


@pytest.mark.parametrize("signed", [False, True])
def test_corrupted_byte_is_not_ok(signed):
    rng = np.random.default_rng(5)
    (frame,) = pack_positions([(123456, -1, 2, -3, 4, -5, 6, -7, 8)], signed, rng)
    covered = len(frame) - (13 if signed else 0)  # the CRC covers all but the signature
    assert fastpath.position_crc_ok(frame) and fastpath.unpack_position(frame)[1] == -1
    for i in range(covered):
        bad = bytearray(frame)
        bad[i] ^= 0x10
        assert not fastpath.position_crc_ok(bytes(bad)), i
        assert not fastpath.crc_ok(bytes(bad), fastpath.POSITION_CRC_EXTRA), i


def test_signature_bytes_are_not_the_crc_check():
    """A tampered signature passes the CRC (codec.verify is what rejects it)."""
    rng = np.random.default_rng(6)
    (frame,) = pack_positions([(1, 2, 3, 4, 5, 6, 7, 8, 9)], True, rng)
    bad = frame[:-1] + bytes([frame[-1] ^ 1])
    assert fastpath.position_crc_ok(bad)
    assert codec.verify(bad, KEY, codec.SigningState()) is codec.Rejection.BAD_SIGNATURE


def test_other_messages_and_broken_frames_are_not_ok():
    mav = make_mav()
    attitude = M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6).pack(mav)
    heartbeat = M.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav)
    good = M.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(mav)
    v1 = M.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(
        mav, force_mavlink1=True
    )
    assert fastpath.crc_ok(attitude, M.MAVLink_attitude_message.crc_extra)
    assert not fastpath.crc_ok(attitude, fastpath.POSITION_CRC_EXTRA)
    odd_flag = bytearray(good)
    odd_flag[2] = 0x02
    broken = [
        attitude,
        heartbeat,
        v1,
        good[:-1],
        good + b"\0",
        good[:5],
        b"",
        bytes(odd_flag),
    ]
    assert fastpath.position_crc_ok(good)
    for frame in broken:
        assert not fastpath.position_crc_ok(frame), frame


def test_overlong_payload_with_a_valid_crc_is_not_ok():
    """A crafted id-33 frame with 29 payload bytes and a correct CRC: not a position."""
    body = bytes([0xFD, 29, 0, 0, 0, 1, 1, 33, 0, 0]) + bytes(range(1, 30))
    crc = struct.pack("<H", M.x25crc(body[1:] + bytes([fastpath.POSITION_CRC_EXTRA])).crc)
    frame = body + crc
    assert fastpath.crc_ok(frame, fastpath.POSITION_CRC_EXTRA)
    assert not fastpath.position_crc_ok(frame)


def test_unpack_position_refuses_an_impossible_length():
    frame = bytearray(
        M.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(make_mav())
    )
    frame[1] = 29
    with pytest.raises(ValueError):
        fastpath.unpack_position(bytes(frame))


@pytest.mark.parametrize("kind", [bytearray, memoryview])
def test_single_frame_functions_take_any_bytes_like(kind):
    mav = make_mav(True, link_id=1)
    frame = M.MAVLink_global_position_int_message(1, -2, 3, -4, 5, -6, 7, 0, 0).pack(mav)
    assert frame[1] < 28  # truncated: the padding path
    assert fastpath.position_crc_ok(kind(frame))
    assert fastpath.crc_ok(kind(frame), fastpath.POSITION_CRC_EXTRA)
    assert fastpath.unpack_position(kind(frame)) == (1, -2, 3, -4, 5, -6, 7, 0, 0)


def test_position_layout_is_pymavlinks():
    assert FIELDS == (
        "time_boot_ms",
        "lat",
        "lon",
        "alt",
        "relative_alt",
        "vx",
        "vy",
        "vz",
        "hdg",
    )
    assert (fastpath.POSITION_ID, fastpath.POSITION_LEN) == (33, 28)
    assert M.MAVLink_global_position_int_message.crc_extra == fastpath.POSITION_CRC_EXTRA
