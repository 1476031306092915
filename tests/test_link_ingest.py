"""One receive path for every transport (issue 22, item 3): the same frames over UDP,
TCP and serial (a pseudo-terminal) leave the same tlog, taps, counters and vehicle
state, our own echo and a frame of an unused id included; and one setpoint encoder:
``Vehicle.send_velocity`` sends the bytes pymavlink would pack. Real sockets on
127.0.0.1 and a real pty."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import tty
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from udp_ports import free_udp_base
from waiting import until

from swarmctl.link import codec
from swarmctl.link.connection import GCS_COMPID, GCS_SYSID, Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.telemetry import USED_MESSAGES
from swarmctl.link.tlog import Tlog
from swarmctl.link.vehicle import Vehicle

KEY = bytes(range(1, 33))


def _frames(key: bytes | None = None) -> dict[str, bytes]:
    """A vehicle's heartbeat, position and attitude (an id the hot path does not use),
    a heartbeat and a position with our own identity (an echo of ours), and a second
    position; signed with ``key`` when given."""
    vehicle = M.MAVLink(None, 7, M.MAV_COMP_ID_AUTOPILOT1)
    echo = M.MAVLink(None, GCS_SYSID, GCS_COMPID)
    for mav in (vehicle, echo) if key is not None else ():
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = codec.signing_timestamp()
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    pos = M.MAVLink_global_position_int_message(1_000, 10, 20, 500_000, 10_000, 1, 2, 3, 9000)
    later = M.MAVLink_global_position_int_message(2_000, 30, 40, 500_000, 10_000, 1, 2, 3, 9000)
    att = M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0)
    return {
        "heartbeat": codec.pack(hb, vehicle),
        "position": codec.pack(pos, vehicle),
        "attitude": codec.pack(att, vehicle),
        "echo heartbeat": codec.pack(hb, echo),
        "echo position": codec.pack(pos, echo),
        "second position": codec.pack(later, vehicle),
    }


def _tlog_frames(path: Path) -> list[bytes]:
    """The frames of a tlog, without their stamps."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        i += 8
        n = codec.frame_length(data, i)
        out.append(data[i : i + n])
        i += n
    return out


@contextlib.asynccontextmanager
async def _udp(conn_kw: dict) -> AsyncIterator[tuple[Connection, Callable[[bytes], None]]]:
    port = free_udp_base(1)
    conn = Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"), **conn_kw)
    await conn.open()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        yield conn, lambda buf: sock.sendto(buf, ("127.0.0.1", port))
    finally:
        sock.close()
        await conn.close()


@contextlib.asynccontextmanager
async def _tcp(conn_kw: dict) -> AsyncIterator[tuple[Connection, Callable[[bytes], None]]]:
    writers: list[asyncio.StreamWriter] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.append(writer)
        with contextlib.suppress(ConnectionError):
            await reader.read()
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        conn = Connection(Endpoint.parse(f"tcp:127.0.0.1:{port}"), **conn_kw)
        await conn.open(must_connect=True)
        await until(lambda: writers, 2.0, "the client connected")
        try:
            yield conn, writers[0].write
        finally:
            await conn.close()


@contextlib.asynccontextmanager
async def _serial(conn_kw: dict) -> AsyncIterator[tuple[Connection, Callable[[bytes], None]]]:
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo before pyserial has configured the port
    try:
        conn = Connection(Endpoint.parse(f"serial:{os.ttyname(slave)}:57600"), **conn_kw)
        await conn.open(must_connect=True)
        try:
            yield conn, lambda buf: os.write(master, buf)
        finally:
            await conn.close()
    finally:
        os.close(master)
        os.close(slave)


TRANSPORTS = {"udp": _udp, "tcp": _tcp, "serial": _serial}


def _receive(transport: str, frames: dict[str, bytes], tmp: Path, key: bytes | None) -> dict:
    """Send ``frames`` one write (datagram) each, in order; what the connection made of them."""
    path = tmp / f"{transport}.tlog"

    async def main() -> dict:
        tlog = Tlog(path)
        taps: list[bytes] = []
        kw = {
            "signing_key": key,
            "heartbeat_period": 3600.0,
            "tlog": tlog,
            "accept": USED_MESSAGES,
            "fast_positions": True,
        }
        async with TRANSPORTS[transport](kw) as (conn, send):
            conn.taps.append(taps.append)
            for frame in frames.values():
                send(frame)
                await asyncio.sleep(0.01)  # one read each: a stream does not merge them
            c = conn.counters
            await until(lambda: c.received + c.unused >= len(frames), 3.0, "every frame")
            await asyncio.sleep(0.05)
            ch = conn.channels[7]
            out = {
                "taps": taps,
                "received": c.received,
                "unused": c.unused,
                "garbage": c.garbage,
                "rejected": c.rejected_signature,
                "counts": dict(ch.counts),
                "telemetry": (ch.telemetry.geodetic, ch.telemetry.boot_time),
                "channels": sorted(conn.channels),
            }
        tlog.close()
        # What we sent ourselves (the one GCS heartbeat, logged where it could go out)
        # is not what this compares: the frames received.
        out["tlog"] = [f for f in _tlog_frames(path) if f[5] != GCS_SYSID]
        out["echo logged"] = any(
            f in (frames["echo heartbeat"], frames["echo position"]) for f in _tlog_frames(path)
        )
        return out

    return asyncio.run(main())


# A pseudo-terminal hands bytes over from a kernel worker, not inside the write: on
# simulated time the loop could jump past the wait before they are readable
# (tests/test_link_transports.py, PTY). These keep the wall's clock.
@pytest.mark.realtime
@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_udp_tcp_and_serial_see_the_same_frames_the_same_way(tmp_path, key) -> None:
    frames = _frames(key)
    seen = {t: _receive(t, frames, tmp_path, key) for t in TRANSPORTS}
    want = {
        # The vehicle's frames, in order; the unused id too (taps are for everything a
        # vehicle says); never our own echo.
        "taps": [frames[k] for k in ("heartbeat", "position", "attitude", "second position")],
        # Our echo is received (well-formed and signed) but goes no further.
        "received": 5,
        "unused": 1,
        "garbage": 0,
        "rejected": 0,
        "counts": {"HEARTBEAT": 1, "GLOBAL_POSITION_INT": 2},
        "telemetry": ((30 / 1e7, 40 / 1e7, 500.0), 2.0),
        "channels": [7],
        # Logged: what the bridge reads; neither the unused id nor the echo.
        "tlog": [frames[k] for k in ("heartbeat", "position", "second position")],
        "echo logged": False,
    }
    for transport, got in seen.items():
        assert got == want, transport


@pytest.mark.realtime  # a pseudo-terminal among the transports (above)
def test_a_corrupted_frame_of_an_unused_id_is_garbage_on_every_transport(tmp_path) -> None:
    """The id filter comes after the CRC on UDP as on a stream: a damaged frame is no
    frame, whatever its id (a stream must resynchronise on it; a datagram now agrees)."""
    frames = _frames()
    bad = bytearray(frames["attitude"])
    bad[12] ^= 0x10
    frames["attitude"] = bytes(bad)
    for transport in TRANSPORTS:
        got = _receive_until_position(transport, frames, tmp_path)
        assert got == (5, 0, 1), transport


def _receive_until_position(transport: str, frames: dict[str, bytes], tmp: Path) -> tuple:
    async def main() -> tuple:
        kw = {"heartbeat_period": 3600.0, "accept": USED_MESSAGES, "fast_positions": True}
        async with TRANSPORTS[transport](kw) as (conn, send):
            for frame in frames.values():
                send(frame)
                await asyncio.sleep(0.01)
            await until(lambda: conn.counters.received >= 5, 3.0, "every good frame")
            await asyncio.sleep(0.05)
            c = conn.counters
            return c.received, c.unused, c.garbage

    return asyncio.run(main())


def test_a_setpoint_is_the_frame_pymavlink_packs() -> None:
    """``Vehicle.send_velocity`` goes through the fast path's encoder (the one encoder of
    SET_POSITION_TARGET_LOCAL_NED): byte for byte what pymavlink packs for it, received
    on the vehicle's socket."""

    async def main() -> None:
        port = free_udp_base(1)
        async with Connection(
            Endpoint.parse(f"udpin:127.0.0.1:{port}"), heartbeat_period=3600.0
        ) as conn:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            try:
                sock.sendto(_frames()["heartbeat"], ("127.0.0.1", port))
                (ch,) = await conn.vehicles(1, 2.0)
                ch.telemetry.boot_time = 12.3456
                ref = M.MAVLink(None, GCS_SYSID, GCS_COMPID)
                ref.seq = conn.codec.seq
                Vehicle(ch).send_velocity(1.5, -2.25, 1e-3)
                want = M.MAVLink_set_position_target_local_ned_message(
                    12345, 7, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 1.5, -2.25, 1e-3,
                    0, 0, 0, 0, 0,
                ).pack(ref)  # fmt: skip
                loop = asyncio.get_running_loop()
                got = await asyncio.wait_for(loop.sock_recv(sock, 2048), 2.0)
                assert got == bytes(want)
                assert conn.counters.sent == 2  # the GCS heartbeat at open, the setpoint
            finally:
                sock.close()

    asyncio.run(main())
