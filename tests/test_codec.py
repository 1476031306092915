"""The shared MAVLink codec (``swarmctl.link.codec``): splitting, signing, packing."""

from __future__ import annotations

import itertools
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega, common

from swarmctl.link import codec
from swarmctl.link.codec import Rejection, SigningState, signing_timestamp

M = common
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
DAY = 86_400 * 100_000  # one day in signing units (10 µs)


def mav(sysid: int = 1, key: bytes | None = None, link_id: int = 1, stamp: int | None = None):
    m = M.MAVLink(None, sysid, 1)
    if key is not None:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = signing_timestamp() if stamp is None else stamp
    return m


def heartbeat(custom_mode: int = 0) -> M.MAVLink_heartbeat_message:
    return M.MAVLink_heartbeat_message(2, 12, 1, custom_mode, 4, 3)


def pymavlink_frame(sender: M.MAVLink, msg: M.MAVLink_message) -> bytes:
    """A frame as pymavlink packs it (its clock as set, not wall time)."""
    buf = msg.pack(sender)
    sender.seq = (sender.seq + 1) & 0xFF
    return bytes(buf)


def decode(frame: bytes):
    return M.MAVLink(None, 0, 0).decode(bytearray(frame))


# --- splitting ---------------------------------------------------------------------------------
def test_a_datagram_splits_into_frames_resyncing_one_byte_after_garbage() -> None:
    s = mav(7)
    a, b, c = (codec.pack(heartbeat(k), s) for k in range(3))
    # Garbage, then a false start whose claimed length swallows the next frame's start:
    # pymavlink's robust parser would skip the claimed length and lose frame b.
    false_start = bytes([0xFD, 9, 0, 0, 0, 7, 1, 0, 0, 0, 1, 2])
    data = b"xx" + a + false_start + b + c + b"\xfd\x09"
    frames, used, junk, garbage = codec.split(data, decode)
    assert [m.custom_mode for _f, m in frames] == [0, 1, 2]
    assert [f for f, _m in frames] == [a, b, c]
    assert used == len(data) and not junk
    assert garbage == 3  # "xx", the false start, the truncated tail


def test_a_stream_waits_for_the_rest_of_a_frame_and_counts_a_stretch_once() -> None:
    s = mav(7)
    a, b = codec.pack(heartbeat(1), s), codec.pack(heartbeat(2), s)
    frames, used, junk, garbage = codec.split(b"ju" + a[:9], decode, stream=True)
    assert frames == [] and used == 2 and junk and garbage == 0
    rest = a + b  # what was left unused, then the next read
    frames, used, junk, garbage = codec.split(rest, decode, stream=True, junk=junk)
    assert [m.custom_mode for _f, m in frames] == [1, 2]
    assert used == len(rest) and not junk and garbage == 1  # "ju", counted once


def test_a_stray_start_byte_does_not_hold_back_the_frames_behind_it() -> None:
    a = codec.pack(heartbeat(5), mav(7))
    # 0xFD, length 200: no HEARTBEAT is that long, so it is no frame start to wait for.
    stray = bytes([0xFD, 200, 0, 0, 0, 7, 1, 0, 0, 0])
    frames, used, junk, garbage = codec.split(stray + a, decode, stream=True)
    assert [m.custom_mode for _f, m in frames] == [5] and garbage == 1
    assert used == len(stray + a) and not junk


def test_an_unknown_message_id_is_a_frame_only_where_the_caller_accepts_it() -> None:
    apm = ardupilotmega.MAVLink(None, 7, 1)
    # A MEMINFO frame renumbered to an id no dialect we read has (the bridge decodes
    # ardupilotmega, a superset of common).
    frame = bytearray(ardupilotmega.MAVLink_meminfo_message(1000, 2000).pack(apm))
    free = 42999
    assert free not in ardupilotmega.mavlink_map
    frame[7:10] = free.to_bytes(3, "little")
    unknown = bytes(frame)
    a = codec.pack(heartbeat(5), mav(7))
    data = unknown + a
    frames, _used, _junk, garbage = codec.split(data, decode, stream=True, unknown_ids=True)
    assert [m.get_type() for _f, m in frames] == [f"UNKNOWN_{free}", "HEARTBEAT"] and garbage == 0
    # On a stream it waits while nothing follows it (it cannot be checked)...
    frames, used, _junk, _g = codec.split(unknown, decode, stream=True, unknown_ids=True)
    assert frames == [] and used == 0
    # ...and without unknown_ids it is garbage (the stand-in's rule).
    frames, _used, _junk, garbage = codec.split(data, decode, stream=True)
    assert [m.get_type() for _f, m in frames] == ["HEARTBEAT"] and garbage == 1


def test_a_decoder_that_raises_or_refuses_makes_garbage_not_an_exception() -> None:
    a = codec.pack(heartbeat(), mav(7))
    bad = bytearray(a)
    bad[12] ^= 0xFF  # payload byte: the CRC fails, pymavlink raises
    frames, _used, _junk, garbage = codec.split(bytes(bad) + a, decode)
    assert len(frames) == 1 and garbage == 1
    frames, _used, _junk, garbage = codec.split(a, lambda _f: None)
    assert frames == [] and garbage == 1


def test_frame_length_and_plausibility_from_the_header() -> None:
    signed = codec.pack(heartbeat(), mav(7, KEY))
    plain = codec.pack(heartbeat(), mav(7))
    assert codec.frame_length(signed, 0) == len(signed) == len(plain) + codec.SIGNATURE_LEN
    assert codec.frame_length(plain, 0) == len(plain)
    assert codec.plausible(plain, 0)
    odd = bytearray(plain)
    odd[2] = 0x02  # an incompatibility flag we do not know
    assert codec.frame_length(bytes(odd), 0) == -1
    long = bytearray(plain)
    long[1] = 100  # longer than any HEARTBEAT
    assert not codec.plausible(bytes(long), 0)


# --- signing -----------------------------------------------------------------------------------
def test_a_forged_future_frame_changes_no_state_and_the_genuine_stream_goes_on() -> None:
    st = SigningState()
    genuine = mav(1, KEY, link_id=1)
    forger = mav(1, OTHER_KEY, link_id=1, stamp=signing_timestamp() + DAY)
    first = codec.pack(heartbeat(), genuine)
    assert codec.verify(first, KEY, st) is None
    before = (dict(st.streams), st.timestamp)
    for _ in range(5):
        forged = pymavlink_frame(forger, heartbeat())
        assert codec.verify(forged, KEY, st) is Rejection.BAD_SIGNATURE
    assert (dict(st.streams), st.timestamp) == before
    for _ in range(5):
        assert codec.verify(codec.pack(heartbeat(), genuine), KEY, st) is None


def test_pymavlink_alone_is_locked_out_by_the_same_forgery() -> None:
    """Why the codec checks signatures itself (if pymavlink fixes this, the test says so)."""
    rx = M.MAVLink(None, 0, 0)
    rx.robust_parsing = True
    rx.signing.secret_key = KEY
    rx.signing.timestamp = signing_timestamp()
    rx.signing.allow_unsigned_callback = lambda _mav, _id: False
    genuine = mav(1, KEY, link_id=1)
    forger = mav(1, OTHER_KEY, link_id=1, stamp=signing_timestamp() + DAY)
    rx.parse_buffer(pymavlink_frame(forger, heartbeat()))
    got = rx.parse_buffer(codec.pack(heartbeat(), genuine)) or []
    assert [m.get_type() for m in got] == ["BAD_DATA"]  # the genuine frame is a "replay"


def test_replays_unsigned_wrong_key_and_tampered_frames_are_told_apart() -> None:
    st = SigningState()
    genuine = mav(1, KEY, link_id=1)
    frame = codec.pack(heartbeat(), genuine)
    assert codec.verify(frame, KEY, st) is None
    assert codec.verify(frame, KEY, st) is Rejection.REPLAYED
    assert codec.verify(codec.pack(heartbeat(), mav(1)), KEY, st) is Rejection.UNSIGNED
    v1 = bytes(heartbeat().pack(M.MAVLink(None, 1, 1), force_mavlink1=True))
    assert v1[0] == codec.STX_V1 and codec.verify(v1, KEY, st) is Rejection.UNSIGNED
    wrong = codec.pack(heartbeat(), mav(1, OTHER_KEY, link_id=3))
    assert codec.verify(wrong, KEY, st) is Rejection.BAD_SIGNATURE
    tampered = bytearray(codec.pack(heartbeat(), genuine))
    tampered[-7] ^= 1  # the timestamp's top byte: a far-future claim
    assert codec.verify(bytes(tampered), KEY, st) is Rejection.BAD_SIGNATURE
    assert (1, 1, 1) in st.streams and (3, 1, 1) not in st.streams


def test_a_new_stream_may_be_at_most_a_minute_old() -> None:
    st = SigningState()
    now = signing_timestamp()
    fresh = codec.pack(heartbeat(), mav(1, KEY, link_id=4, stamp=now - 30 * 100_000))
    assert codec.verify(fresh, KEY, st) is None  # pack keeps it at least wall time anyway
    old = mav(1, KEY, link_id=5, stamp=now - 120 * 100_000)
    assert codec.verify(pymavlink_frame(old, heartbeat()), KEY, st) is Rejection.REPLAYED
    assert (1, 1, 5) not in st.streams
    within = mav(1, KEY, link_id=6, stamp=now - 50 * 100_000)
    assert codec.verify(pymavlink_frame(within, heartbeat()), KEY, st) is None


def test_mark_signed_sets_what_pymavlink_reports() -> None:
    frame = codec.pack(heartbeat(), mav(1, KEY, link_id=9))
    m = decode(frame)
    assert not m.get_signed()
    codec.mark_signed(m, frame)
    assert m.get_signed() and m.get_link_id() == 9


# --- packing -----------------------------------------------------------------------------------
@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_pack_is_byte_identical_to_pymavlink_and_bumps_seq(key: bytes | None) -> None:
    msgs = [
        heartbeat(3),
        M.MAVLink_statustext_message(4, b"PreArm: hello"),
        M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 3527, 0, 0, 0, 1.5, -2.0, 0, 0, 0, 0, 0, 0
        ),
    ]
    mine, ref = mav(42, key, link_id=2), mav(42, key, link_id=2)
    mine.seq = ref.seq = 254
    for msg in msgs:
        frame = codec.pack(msg, mine)
        if key is not None:  # the same timestamp (ours follows wall time)
            ref.signing.timestamp = int.from_bytes(frame[-12:-6], "little")
        assert frame == pymavlink_frame(ref, msg)
        assert mine.seq == ref.seq
    assert mine.seq == 2  # wrapped past 255


def test_the_signing_clock_is_never_behind_wall_time_and_strictly_increases() -> None:
    stale = mav(255, KEY, link_id=2, stamp=signing_timestamp() - 3600 * 100_000)
    stamps = []
    for _ in range(50):
        frame = codec.pack(heartbeat(), stale)
        stamps.append(int.from_bytes(frame[-12:-6], "little"))
    assert stamps[0] >= signing_timestamp() - 100_000
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert codec.stream_of(frame) == (2, 255, 1)


def test_importing_the_codec_imports_nothing_else_of_swarmctl() -> None:
    code = (
        "import sys, swarmctl.link.codec; "
        "print(sorted(m for m in sys.modules if m.startswith(('swarmctl', 'sitl'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['swarmctl', 'swarmctl.link', 'swarmctl.link.codec']"
