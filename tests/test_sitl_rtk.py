"""The stand-in's RTK receiver: GPS_RTCM_DATA reassembled as ArduPilot does, an RTK fix
(GPS_RAW_INT fix type 6) while good corrections are fresh, the plain fix after.

The fragments here are made by hand from the message definition (not with the bridge's
fragmenter), so a bug shared by both could not hide.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from make_rtcm import epoch, msg_msm4
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import run_sitl

from swarmctl_sitl import rtk
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.rtk import FRESH_FOR, RtcmReceiver
from swarmctl_sitl.server import Sitl

M = mavlink
RTK_FIXED, FIX_3D = M.GPS_FIX_TYPE_RTK_FIXED, M.GPS_FIX_TYPE_3D_FIX


def by_hand(data: bytes, seq: int) -> list[tuple[int, bytes]]:
    """(flags, data) of the GPS_RTCM_DATA messages of one buffer (≤ 720 bytes)."""
    if len(data) <= 180:
        return [(seq << 3, data)]
    pieces = [data[k : k + 180] for k in range(0, len(data), 180)]
    if len(data) % 180 == 0 and len(pieces) < 4:
        pieces.append(b"")
    return [(1 | k << 1 | seq << 3, p) for k, p in enumerate(pieces)]


def message(flags: int, data: bytes) -> M.MAVLink_gps_rtcm_data_message:
    return M.MAVLink_gps_rtcm_data_message(flags, len(data), list(data.ljust(180, b"\0")))


# --- reassembly, as AP_GPS::handle_gps_rtcm_fragment --------------------------------------
def test_fragments_complete_in_any_order_and_only_when_all_are_in() -> None:
    f = msg_msm4(1074, 0, 16, 4)  # 456 bytes: three fragments
    parts = by_hand(f, 5)
    assert len(parts) == 3
    rx = RtcmReceiver()
    assert rx.on_message(*parts[2], 1.0) == 0
    assert rx.on_message(*parts[0], 1.0) == 0
    assert not rx.fresh(1.0)
    assert rx.on_message(*parts[1], 2.0) == 1
    assert rx.fresh(2.0) and rx.last_good == 2.0


def test_a_fragment_of_another_sequence_or_a_repeat_discards_the_half_built_buffer() -> None:
    f = msg_msm4(1074, 0, 12, 2)  # 202 bytes: two fragments
    a0, a1 = by_hand(f, 1)
    b0, b1 = by_hand(f, 2)
    rx = RtcmReceiver()
    rx.on_message(*a0, 0.0)
    assert rx.on_message(*b1, 0.0) == 0  # sequence 2 arrives: sequence 1's fragment is gone
    assert rx.counters["discarded"] == 1
    assert rx.on_message(*a1, 0.0) == 0  # too late for sequence 1: discards b1
    assert rx.counters["discarded"] == 2
    assert rx.on_message(*a0, 0.0) == 1  # a0 + a1: sequence 1 whole after all
    rx.on_message(*b0, 0.0)
    assert rx.on_message(*b0, 0.0) == 0  # a repeat: starts over
    assert rx.counters["discarded"] == 3


def test_a_buffer_that_ends_on_a_full_fragment_needs_the_empty_closing_one() -> None:
    head = bytes([0xD3, 0x01, 360 - 6 - 256])  # a 360-byte frame: 354 bytes of payload
    body = head + bytes(range(256)) + bytes(354 - 256)
    f = body + rtk.crc24q(body).to_bytes(3, "big")
    assert len(f) == 360
    parts = by_hand(f, 3)
    assert [len(d) for _, d in parts] == [180, 180, 0]
    rx = RtcmReceiver()
    assert rx.on_message(*parts[0], 0.0) == 0
    assert rx.on_message(*parts[1], 0.0) == 0  # whole data, but the end is not known yet
    assert rx.on_message(*parts[2], 0.0) == 1
    # Four full fragments close a buffer by themselves.
    body = bytes([0xD3, 0x02, 720 - 6 - 512]) + bytes(714)
    f = body + rtk.crc24q(body).to_bytes(3, "big")
    parts = by_hand(f, 4)
    assert [len(d) for _, d in parts] == [180] * 4
    assert [rx.on_message(*p, 0.0) for p in parts] == [0, 0, 0, 1]


def test_only_whole_frames_with_a_good_crc_count_as_corrections() -> None:
    rx = RtcmReceiver()
    good = epoch(0)[0]
    bad = bytearray(good)
    bad[8] ^= 0x40
    assert rx.on_message(0, bytes(bad), 0.0) == 0
    assert rx.counters["bad_crc"] >= 1 and not rx.fresh(0.0)
    assert rx.on_message(0, b"\x00garbage", 0.0) == 0
    assert rx.on_message(0, good[:10], 0.0) == 0  # half a frame: wait
    assert rx.on_message(0, good[10:], 1.0) == 1  # the rest: one good frame
    assert rx.fresh(1.0 + FRESH_FOR) and not rx.fresh(1.01 + FRESH_FOR)


def test_the_position_noise_is_centimetres_while_rtk_is_fixed() -> None:
    sitl = Sitl(SitlConfig(count=2, autopilot="px4"))
    for v in sitl.vehicles:
        v.faults.gps_noise = 2.0
        v.faults.gps_noise_tau = 0.0  # white: independent draws to take the spread of
    sitl.rtk[0].last_good = sitl.sim_time  # vehicle 0 has fresh corrections
    t0 = sitl.sim_time

    def spread() -> np.ndarray:
        draws = []
        for k in range(200):
            sitl.steps = k  # (the RTK noise is seeded by the step)
            sitl.sim_time = t0 + k * 1e-3  # (the plain error is one per instant)
            draws.append(sitl._gps_noise())
        return np.array(draws).std(axis=0)  # (vehicle, axis)

    std = spread()
    assert np.all(std[0] < 2 * rtk.RTK_NOISE) and np.all(std[0] > 0.5 * rtk.RTK_NOISE)
    assert np.all(std[1] > 1.5)
    sitl.rtk[0].last_good = sitl.sim_time - FRESH_FOR - 1  # stale: the plain noise again
    assert np.all(spread()[0] > 1.5)


# --- over real UDP -------------------------------------------------------------------------
@pytest.mark.integration
def test_corrections_over_udp_give_every_vehicle_an_rtk_fix_until_they_stop() -> None:
    async def scenario() -> None:
        async with run_sitl("px4", count=2, layout="shared", speedup=10.0, ready_after=0.5) as h:
            for s in (1, 2):
                await h.wait("GPS_RAW_INT", lambda m: m.fix_type == FIX_3D, 5.0, sysid=s)

            async def send(frames: list[bytes], seq: int) -> None:
                for f in frames:
                    for flags, data in by_hand(f, seq):
                        h.send(message(flags, data))  # target 0: every vehicle
                    seq = (seq + 1) % 32

            # Broken corrections first: bad CRCs and a fragmented message short of a
            # fragment give no RTK fix.
            k = h.mark()
            for e in range(3):
                frames = [bytearray(f) for f in epoch(e)]
                for f in frames:
                    f[-1] ^= 0xFF
                await send([bytes(f) for f in frames], e * 4)
                parts = by_hand(epoch(e)[1], 20)
                h.send(message(*parts[1]))  # fragment 1 of 2 only
                await h.sleep(1.0)
            raw = h.received("GPS_RAW_INT", k)
            assert raw and all(m.fix_type == FIX_3D for m in raw)
            assert all(r.counters["bad_crc"] >= 3 and r.counters["frames"] == 0 for r in h.sitl.rtk)

            # Good corrections at 1 Hz: both vehicles report RTK fixed.
            k = h.mark()
            last = 0.0
            for e in range(4):
                await send(epoch(e), e * 4)
                last = h.t
                await h.sleep(1.0)
            for s in (1, 2):
                fixed = await h.wait("GPS_RAW_INT", lambda m: m.fix_type == RTK_FIXED, 2.0, k, s)
                assert fixed.h_acc == rtk.RTK_H_ACC and fixed.eph < 80
            # They stop: the fix holds FRESH_FOR seconds, then falls back to 3D.
            k = h.mark()
            for s in (1, 2):
                back = await h.wait(
                    "GPS_RAW_INT", lambda m: m.fix_type == FIX_3D, FRESH_FOR + 3, k, s
                )
                held = back.time_usec / 1e6 - last
                assert FRESH_FOR < held <= FRESH_FOR + 1.5, held
            before = [m for m in h.received("GPS_RAW_INT", k) if m.fix_type == RTK_FIXED]
            assert before, "the fix fell back at once instead of holding"

    asyncio.run(scenario())
