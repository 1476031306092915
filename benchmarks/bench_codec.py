"""Per-tick cost of the bridge's two hot messages: pymavlink objects vs ``fastpath``.

For N vehicles one tick is:

* encode: a velocity ``SET_POSITION_TARGET_LOCAL_NED`` to each vehicle, either as the
  bridge builds it today (a pymavlink message object, then :func:`codec.pack`) or with
  :func:`fastpath.encode_velocity_setpoints` for the whole tick;
* decode: one ``GLOBAL_POSITION_INT`` frame from each vehicle, either through
  pymavlink's ``MAVLink.decode`` (CRC check and a message object), or
  :func:`fastpath.position_crc_ok` + :func:`fastpath.unpack_position` per frame (what
  the bridge does as each datagram arrives).

Each case, unsigned and signed (signature checking is not part of decoding in either
path: the bridge runs :func:`codec.verify` separately), is timed with
``time.perf_counter`` as the best of ``--repeats`` runs, each run the mean of enough
ticks to last about 10 ms. The speedup is against the pymavlink case of the same row
group. Prints a markdown table, then one JSON line per row.

    python benchmarks/bench_codec.py
    python benchmarks/bench_codec.py --sizes 100 1000 --repeats 15
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable

import numpy as np
import pymavlink
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link import codec, fastpath

KEY = bytes(range(32))


def make_mav(signed: bool, system: int = 255, component: int = 190) -> M.MAVLink:
    mav = M.MAVLink(None, system, component)
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
    return mav


def best_per_tick(tick: Callable[[], object], repeats: int) -> float:
    """Best over ``repeats`` of the mean seconds of one ``tick()``."""
    start = time.perf_counter()
    tick()
    once = max(time.perf_counter() - start, 1e-7)
    inner = max(1, int(0.01 / once))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            tick()
        best = min(best, (time.perf_counter() - start) / inner)
    return best


def encode_cases(n: int, signed: bool, rng: np.random.Generator) -> dict[str, Callable]:
    targets = rng.integers(1, 256, n)
    times = rng.integers(0, 2**32, n)
    velocity = rng.normal(0.0, 3.0, (n, 3))
    rows = list(zip(targets.tolist(), times.tolist(), velocity.tolist(), strict=True))
    mav_ref, mav_fast = make_mav(signed), make_mav(signed)
    cls = M.MAVLink_set_position_target_local_ned_message
    frame = M.MAV_FRAME_LOCAL_NED

    def pymavlink_objects() -> list[bytes]:
        return [
            codec.pack(cls(ms, t, 1, frame, 0x0DC7, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0), mav_ref)
            for t, ms, (vn, ve, vd) in rows
        ]

    def batch() -> list[bytes]:
        return fastpath.encode_velocity_setpoints(mav_fast, targets, times, velocity)

    return {"pymavlink + codec.pack": pymavlink_objects, "encode_velocity_setpoints": batch}


def decode_cases(n: int, signed: bool, rng: np.random.Generator) -> dict[str, Callable]:
    frames = []
    for sysid in range(1, n + 1):
        mav = make_mav(signed, system=sysid % 255 + 1, component=1)
        msg = M.MAVLink_global_position_int_message(
            int(rng.integers(0, 2**32)),
            int(rng.integers(-900_000_000, 900_000_000)),
            int(rng.integers(-1_800_000_000, 1_800_000_000)),
            int(rng.integers(0, 1_000_000)),
            int(rng.integers(0, 100_000)),
            int(rng.integers(-500, 500)),
            int(rng.integers(-500, 500)),
            int(rng.integers(-100, 100)),
            int(rng.integers(1, 36000)),
        )
        frames.append(msg.pack(mav))
    receiver = M.MAVLink(None)

    def pymavlink_decode() -> list:
        return [receiver.decode(bytearray(f)) for f in frames]

    def per_frame() -> list:
        ok, unpack = fastpath.position_crc_ok, fastpath.unpack_position
        return [unpack(f) for f in frames if ok(f)]

    assert all(fastpath.position_crc_ok(f) for f in frames)
    return {
        "pymavlink MAVLink.decode": pymavlink_decode,
        "crc_ok + unpack_position": per_frame,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, "
        f"pymavlink {pymavlink.__version__}, {platform.machine()}, "
        f"best of {args.repeats}\n"
    )
    print("| op | case | signing | N | µs/tick | µs/frame | speedup |")
    print("|---|---|---|---:|---:|---:|---:|")
    rows = []
    for op, make in (("encode", encode_cases), ("decode", decode_cases)):
        for signed in (False, True):
            for n in args.sizes:
                cases = make(n, signed, rng)
                base = None
                for name, tick in cases.items():
                    us = best_per_tick(tick, args.repeats) * 1e6
                    base = us if base is None else base
                    row = {
                        "bench": "codec",
                        "op": op,
                        "case": name,
                        "signed": signed,
                        "n": n,
                        "us_per_tick": round(us, 1),
                        "us_per_frame": round(us / n, 3),
                        "speedup": round(base / us, 2),
                    }
                    rows.append(row)
                    print(
                        f"| {op} | {name} | {'signed' if signed else 'unsigned'} | {n} "
                        f"| {us:.1f} | {us / n:.3f} | {base / us:.1f}× |"
                    )
    print()
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
