"""A generated RTCM 3 stream for the RTK tests (and ``tests/data/rtcm/sample.rtcm3``).

Real base-station recordings are a few kB a second and tied to a place and day; the
tests need frames whose contents they know. So the frames are built here, bit by bit
as RTCM 10403.3 lays them out: 1005 (the station's antenna position) and MSM4
observations (1074 GPS, 1084 GLONASS, 1094 Galileo) with made-up but in-range values,
each with its CRC-24Q. pyrtcm parses every one of them (``tests/test_rtk.py``), which is
what checks the layout.

``python tests/make_rtcm.py`` rewrites the sample: 4 epochs at 1 Hz with a little
garbage between two of them, as a serial line gives after a glitch.
"""

from __future__ import annotations

import random
from pathlib import Path

from pyrtcm.rtcmhelpers import crc2bytes

SAMPLE = Path(__file__).parent / "data" / "rtcm" / "sample.rtcm3"
#: Bytes of junk written between epochs 1 and 2 of the sample (not a frame).
SAMPLE_GARBAGE = b"\x00\xff\xd3\x3f\x12noise\xd3"


def bits(fields: list[tuple[int, int]]) -> bytes:
    """(width, value) fields, most significant bit first, zero-padded to whole bytes;
    negative values in two's complement, as RTCM's signed fields are."""
    s = "".join(format(value & ((1 << width) - 1), f"0{width}b") for width, value in fields)
    s += "0" * (-len(s) % 8)
    return int(s, 2).to_bytes(len(s) // 8, "big") if s else b""


def frame(payload: bytes) -> bytes:
    """One RTCM 3 transport frame: preamble, 6 reserved zero bits, 10-bit length, CRC-24Q."""
    if len(payload) > 1023:
        raise ValueError("an RTCM 3 payload is at most 1023 bytes")
    head = bytes([0xD3, len(payload) >> 8, len(payload) & 0xFF]) + payload
    return head + crc2bytes(head)


def msg_1005(station: int = 7, ecef_m: tuple[float, float, float] = (4.0e6, 6.0e5, 4.9e6)) -> bytes:
    """Stationary antenna reference point (ECEF, 0.1 mm units)."""
    x, y, z = (round(c * 10000) for c in ecef_m)
    return frame(
        bits(
            [
                (12, 1005),
                (12, station),
                (6, 0),  # ITRF realisation year
                (1, 1),  # GPS
                (1, 1),  # GLONASS
                (1, 1),  # Galileo
                (1, 0),  # reference-station indicator
                (38, x),
                (1, 0),  # single receiver oscillator
                (1, 0),  # reserved
                (38, y),
                (2, 0),  # quarter cycle indicator
                (38, z),
            ]
        )
    )


def msg_msm4(
    msg_type: int, epoch_ms: int, nsat: int, nsig: int, station: int = 7, seed: int = 0
) -> bytes:
    """An MSM4 observation message (e.g. 1074) of ``nsat`` satellites × ``nsig`` signals,
    every cell present; ranges, phases and C/N0 from ``seed``."""
    rng = random.Random(seed * 1000 + msg_type)
    sats = sorted(rng.sample(range(1, 33), nsat))
    sigs = sorted(rng.sample(range(2, 32), nsig))
    sat_mask = sum(1 << (64 - s) for s in sats)
    sig_mask = sum(1 << (32 - s) for s in sigs)
    ncell = nsat * nsig
    fields = [
        (12, msg_type),
        (12, station),
        (30, epoch_ms % (7 * 86400 * 1000) if msg_type != 1084 else epoch_ms % 86400000),
        (1, 0),  # last message of the epoch: no multiple-message bit
        (3, 0),  # IODS
        (7, 0),  # reserved
        (2, 0),  # clock steering
        (2, 0),  # external clock
        (1, 0),  # divergence-free smoothing
        (3, 0),  # smoothing interval
        (64, sat_mask),
        (32, sig_mask),
        (ncell, (1 << ncell) - 1),  # every satellite has every signal
    ]
    fields += [(8, rng.randrange(64, 90)) for _ in range(nsat)]  # rough range, whole ms
    fields += [(10, rng.randrange(1024)) for _ in range(nsat)]  # rough range, 1/1024 ms
    fields += [(15, rng.randrange(-16000, 16000)) for _ in range(ncell)]  # fine pseudorange
    fields += [(22, rng.randrange(-2000000, 2000000)) for _ in range(ncell)]  # fine phase
    fields += [(4, 15) for _ in range(ncell)]  # lock time indicator
    fields += [(1, 0) for _ in range(ncell)]  # half-cycle ambiguity
    fields += [(6, rng.randrange(30, 50)) for _ in range(ncell)]  # C/N0 dB-Hz
    return frame(bits(fields))


def epoch(k: int, station: int = 7) -> list[bytes]:
    """Epoch ``k`` (1 Hz) of a three-constellation base: 1005 every epoch (a real base
    sends it every few seconds; here every epoch, so every epoch carries a short frame),
    then GPS (12 × 2 signals: 202 bytes, two fragments), GLONASS (8 × 2: 144 bytes, one)
    and Galileo (10 × 3: 234 bytes, two) MSM4."""
    ms = k * 1000
    return [
        msg_1005(station),
        msg_msm4(1074, ms, 12, 2, station, k),
        msg_msm4(1084, ms, 8, 2, station, k),
        msg_msm4(1094, ms, 10, 3, station, k),
    ]


def stream(epochs: int, garbage_after: int | None = 1) -> bytes:
    """``epochs`` epochs back to back, :data:`SAMPLE_GARBAGE` after epoch ``garbage_after``."""
    out = b""
    for k in range(epochs):
        out += b"".join(epoch(k))
        if k == garbage_after:
            out += SAMPLE_GARBAGE
    return out


if __name__ == "__main__":
    SAMPLE.parent.mkdir(parents=True, exist_ok=True)
    SAMPLE.write_bytes(stream(4))
    print(f"{SAMPLE}: {SAMPLE.stat().st_size} bytes")
