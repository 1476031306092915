"""The bridge's hot path on real UDP sockets (127.0.0.1): frames of unused ids dropped by
their header, positions decoded without pymavlink, setpoints batched, and the streams
a real PX4 sends unasked turned off on connect (the recording and the stand-in).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from udp_ports import free_udp_base
from waiting import until

from swarmctl.link import codec
from swarmctl.link.connection import Connection
from swarmctl.link.dialects import Px4
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.telemetry import USED_MESSAGES
from swarmctl.link.vehicle import Vehicle
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

KEY = bytes(range(1, 33))
DATA = Path(__file__).parent / "data" / "firmware-streams"


def vehicle_mav(sysid: int = 1, key: bytes | None = None) -> M.MAVLink:
    mav = M.MAVLink(None, sysid, M.MAV_COMP_ID_AUTOPILOT1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = codec.signing_timestamp()
    return mav


def heartbeat(mav: M.MAVLink) -> bytes:
    msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    return codec.pack(msg, mav)


def position(mav: M.MAVLink, ms: int, lat: int, lon: int, vx: int = 0) -> bytes:
    msg = M.MAVLink_global_position_int_message(ms, lat, lon, 500_000, 10_000, vx, -3, 0, 9000)
    return codec.pack(msg, mav)


def attitude(mav: M.MAVLink) -> bytes:
    return codec.pack(M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0), mav)


@contextlib.asynccontextmanager
async def hot_link(key: bytes | None = None):
    """The bridge's hot connection on a free port and a UDP socket that is "the vehicle"."""
    port = free_udp_base(1)
    conn = Connection(
        Endpoint.parse(f"udpin:127.0.0.1:{port}"),
        key,
        accept=USED_MESSAGES,
        fast_positions=True,
    )
    await conn.open()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        yield conn, lambda buf: sock.sendto(buf, ("127.0.0.1", port))
    finally:
        sock.close()
        await conn.close()


async def settle() -> None:
    await asyncio.sleep(0.05)


def test_positions_decoded_without_pymavlink_match_its_decoding() -> None:
    async def main() -> None:
        async with hot_link() as (conn, send):
            mav = vehicle_mav()
            send(heartbeat(mav))
            (ch,) = await conn.vehicles(1, 2.0)
            send(position(mav, 12_345, 473_977_420, 85_455_940, vx=-250))
            await until(lambda: ch.telemetry.positions == 1, 2.0, "a position")
            t = ch.telemetry
            assert t.geodetic == (47.397742, 8.545594, 500.0)
            assert t.relative_altitude == 10.0 and t.velocity == (-2.5, -0.03, 0.0)
            assert t.boot_time == 12.345 and ch.counts["GLOBAL_POSITION_INT"] == 1
            # No pymavlink object was built: nobody asked for one.
            assert "GLOBAL_POSITION_INT" not in ch.latest
            # Someone waiting for a position gets pymavlink's own decoding of the frame.
            frame = position(mav, 20_000, -336_000_000, 1_512_000_000)
            waiter = asyncio.ensure_future(ch.wait_for("GLOBAL_POSITION_INT", timeout=2.0))
            await asyncio.sleep(0)
            send(frame)
            m = await waiter
            ref = M.MAVLink(None, 0, 0).decode(bytearray(frame))
            assert m.to_dict() == ref.to_dict()
            assert t.geodetic == (-33.6, 151.2, 500.0)

    asyncio.run(main())


def test_unused_ids_are_dropped_by_header_and_change_nothing() -> None:
    async def main() -> None:
        async with hot_link() as (conn, send):
            mav = vehicle_mav()
            send(heartbeat(mav))
            (ch,) = await conn.vehicles(1, 2.0)
            received = conn.counters.received
            for _ in range(5):
                send(attitude(mav))
            # One datagram of three frames: unused, used, unused: the used one arrives.
            send(attitude(mav) + position(mav, 1_000, 10, 20) + attitude(mav))
            await until(lambda: ch.telemetry.positions == 1, 2.0, "the position")
            await settle()
            assert conn.counters.unused == 7
            assert conn.counters.received == received + 1
            assert "ATTITUDE" not in ch.counts and "ATTITUDE" not in ch.latest
            assert conn.counters.garbage == 0

    asyncio.run(main())


def test_garbage_before_a_frame_still_resynchronises_byte_by_byte() -> None:
    """A stray start byte whose "header" names an unused id is not taken for a frame
    when the bytes after its claimed end do not start one: the real frame is kept."""

    async def main() -> None:
        async with hot_link() as (conn, send):
            mav = vehicle_mav()
            send(heartbeat(mav))
            (ch,) = await conn.vehicles(1, 2.0)
            fake = bytes([0xFD, 4, 0, 0, 0, 1, 1, 30, 0, 0])  # "ATTITUDE", 4-byte payload
            real = position(mav, 2_000, 30, 40)
            send(fake + real)  # the fake's claimed end falls inside the real frame
            await until(lambda: ch.telemetry.positions == 1, 2.0, "the position")
            assert ch.telemetry.geodetic[:2] == (30 / 1e7, 40 / 1e7)
            assert conn.counters.garbage == 1 and conn.counters.unused == 0

    asyncio.run(main())


def test_a_corrupted_position_is_garbage_and_changes_no_state() -> None:
    async def main() -> None:
        async with hot_link() as (conn, send):
            mav = vehicle_mav()
            send(heartbeat(mav))
            (ch,) = await conn.vehicles(1, 2.0)
            good = position(mav, 1_000, 11, 22)
            send(good)
            await until(lambda: ch.telemetry.positions == 1, 2.0, "a position")
            bad = bytearray(position(mav, 2_000, 99, 99))
            bad[14] ^= 0x40  # a payload bit flipped: the CRC no longer matches
            send(bytes(bad))
            await settle()
            assert conn.counters.garbage == 1
            assert ch.telemetry.positions == 1 and ch.telemetry.geodetic[:2] == (11e-7, 22e-7)

    asyncio.run(main())


def test_signed_hot_path_counts_and_drops_forged_and_replayed_positions() -> None:
    async def main() -> None:
        async with hot_link(KEY) as (conn, send):
            mav = vehicle_mav(key=KEY)
            send(heartbeat(mav))
            (ch,) = await conn.vehicles(1, 2.0)
            frame = position(mav, 1_000, 11, 22)
            send(frame)
            await until(lambda: ch.telemetry.positions == 1, 2.0, "a signed position")
            # Forged: another key, a far-future timestamp (the lock-out of round 1).
            forger = vehicle_mav(key=bytes(range(101, 133)))
            forger.signing.timestamp = codec.signing_timestamp() + 86_400 * 100_000
            send(position(forger, 5_000, 66, 66))
            send(frame)  # replayed
            send(position(vehicle_mav(), 6_000, 77, 77))  # unsigned
            await settle()
            c = conn.counters
            assert (c.bad_signature, c.replayed, c.unsigned) == (1, 1, 1)
            assert ch.telemetry.positions == 1 and ch.telemetry.geodetic[:2] == (11e-7, 22e-7)
            # The genuine vehicle is not locked out: its next position is taken.
            send(position(mav, 7_000, 12, 23))
            await until(lambda: ch.telemetry.positions == 2, 2.0, "the next genuine position")

    asyncio.run(main())


def test_setpoints_of_a_tick_are_batched_and_byte_identical_to_one_by_one() -> None:
    """Vehicles behind one port get their setpoints together, in datagrams of whole
    frames; each frame is what ``Connection.send`` of the same message would send."""

    async def main() -> None:
        port = free_udp_base(1)
        conn = Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"))
        await conn.open()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        try:
            for sysid in range(1, 41):
                sock.sendto(heartbeat(vehicle_mav(sysid)), ("127.0.0.1", port))
            channels = await conn.vehicles(40, 2.0)
            streamer = SetpointStreamer()
            vehicles = [Vehicle(ch, streamer) for ch in channels]
            reference = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
            reference.seq = conn.codec.seq
            velocity = [[0.1 * k, -0.2 * k, 0.05] for k in range(40)]
            await asyncio.sleep(0.05)
            with contextlib.suppress(BlockingIOError):
                while True:
                    sock.recv(65536)  # the GCS heartbeats so far
            streamer.send_many(vehicles, velocity)
            await asyncio.sleep(0.1)
            datagrams = []
            with contextlib.suppress(BlockingIOError):
                while True:
                    datagrams.append(sock.recv(65536))
            setpoints = [d for d in datagrams if d[7] == 84]
            assert 1 < len(setpoints) <= 3  # 40 × 53 bytes in ≤ 1400-byte datagrams
            assert all(len(d) <= 1400 for d in setpoints)
            frames, _u, _j, garbage = codec.split(b"".join(setpoints), lambda f: f)
            assert garbage == 0 and len(frames) == 40
            expected = [
                codec.pack(
                    M.MAVLink_set_position_target_local_ned_message(
                        0, v.sysid, 1, 1, 0x0DC7, 0, 0, 0, *velocity[k], 0, 0, 0, 0, 0
                    ),
                    reference,
                )
                for k, v in enumerate(vehicles)
            ]
            assert [f for f, _ in frames] == expected
            assert conn.codec.seq == reference.seq
            assert [v.velocity for v in vehicles] == [tuple(x) for x in velocity]
            await streamer.close()
        finally:
            sock.close()
            await conn.close()

    asyncio.run(main())


# --- PX4's unasked streams ------------------------------------------------------------------
def recorded_streams() -> list[dict]:
    """What the real PX4 (SIH) sent on its API link, unasked or asked for by the recording's
    ground station (benchmarks/extract_streams.py)."""
    return json.loads((DATA / "px4.json").read_text())["messages"]


def test_px4_dialect_turns_off_every_recorded_stream_the_bridge_does_not_read() -> None:
    streamed = [m for m in recorded_streams() if m["rate_hz"] >= 0.5]
    assert len(streamed) > 20  # the recording holds PX4's whole default set
    turned_off = {i for i, rate in Px4.streams.items() if rate == 0}
    left_on = [m["name"] for m in streamed if m["id"] not in USED_MESSAGES | turned_off]
    assert left_on == []
    # …and what the bridge reads is requested, not turned off.
    assert not turned_off & USED_MESSAGES


@pytest.mark.integration
def test_on_connect_the_stand_ins_px4_streams_stop_except_what_the_bridge_reads() -> None:
    """The stand-in's recorded PX4 stream set (~260 msg/s): after ``request_streams`` the
    hot connection sees no frame of an unused id, and positions keep coming."""

    async def main() -> None:
        port = free_udp_base(1)
        conn = Connection(
            Endpoint.parse(f"udpin:127.0.0.1:{port}"), accept=USED_MESSAGES, fast_positions=True
        )
        cfg = SitlConfig(
            count=2,
            autopilot="px4",
            layout="shared",
            shared_port=port,
            speedup=2.0,
            ready_after=0.5,
            px4_streams="recorded",
        )
        async with conn, Sitl(cfg):
            channels = await conn.vehicles(2, 5.0)
            await asyncio.sleep(0.5)
            assert conn.counters.unused > 100  # the unasked streams arrive, dropped unread
            vehicles = [Vehicle(ch) for ch in channels]
            await asyncio.gather(*(v.request_streams(position_rate=10.0) for v in vehicles))
            await asyncio.sleep(0.3)  # frames already on their way
            unused, positions = conn.counters.unused, [ch.telemetry.positions for ch in channels]
            await asyncio.sleep(1.0)
            assert conn.counters.unused == unused
            assert all(
                ch.telemetry.positions > p + 5 for ch, p in zip(channels, positions, strict=True)
            )

    asyncio.run(main())
