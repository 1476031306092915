"""MAVLink 2 signing and garbage on the SITL stand-in's links, with a pymavlink client.

Over real UDP on 127.0.0.1: the SITL runs in-process (``asyncio.run``), the client is
pymavlink framing and signing (``MAVLink.signing`` set up as ``mavutil``'s
``setup_signing`` does) on sockets in the same event loop. Ground truth: the fleet
state, ``vehicle.counters`` and the links' counters.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
from collections.abc import AsyncIterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from udp_ports import bind_consecutive
from waiting import sim_wait, until

from swarmctl import timebase
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.link import Link, signing_timestamp
from swarmctl_sitl.server import Sitl

M = mavlink
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
GPI = "GLOBAL_POSITION_INT"
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
REQUEST_MESSAGE = M.MAV_CMD_REQUEST_MESSAGE


def encoder(key: bytes | None, link_id: int = 0, timestamp: int | None = None) -> M.MAVLink:
    """A client's MAVLink (system 255, QGC's component), signing as mavutil sets it up."""
    mav = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
        mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    return mav


def pack(mav: M.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


def command(sysid: int, cmd: int, *params: float) -> mavlink.MAVLink_message:
    p = [*params, *[0.0] * (7 - len(params))]
    return M.MAVLink_command_long_message(sysid, 1, cmd, 0, *p)


class Gcs(asyncio.DatagramProtocol):
    """A ground station on one socket: receives (verifying with ``key``) and sends."""

    def __init__(self, sitl: Sitl, index: int, key: bytes | None) -> None:
        self.sitl = sitl
        self.sysid = sitl.vehicles[index].sysid
        self.tx = encoder(key)
        self.rx = M.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        if key is not None:
            self.rx.signing.secret_key = key
            self.rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            self.rx.signing.timestamp = signing_timestamp()
        self.datagrams: list[bytes] = []
        self.msgs: list[mavlink.MAVLink_message] = []
        self.bad: list[mavlink.MAVLink_message] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.datagrams.append(data)
        for m in self.rx.parse_buffer(data) or []:
            (self.bad if m.get_type() == "BAD_DATA" else self.msgs).append(m)

    def addr(self, link: int = 0) -> tuple[str, int]:
        return self.sitl.links_of[self.sysid][link].bind

    def send_raw(self, buf: bytes, link: int = 0) -> bytes:
        self.transport.sendto(buf, self.addr(link))
        return buf

    def send(self, msg: mavlink.MAVLink_message, mav: M.MAVLink | None = None) -> bytes:
        return self.send_raw(pack(mav or self.tx, msg))

    def of(self, kind: str, since: int = 0) -> list[mavlink.MAVLink_message]:
        return [m for m in self.msgs[since:] if m.get_type() == kind]

    async def ack(self, cmd: int, since: int, timeout: float = 1.0):
        deadline = timebase.now() + timeout
        while timebase.now() < deadline:
            for m in self.of("COMMAND_ACK", since):
                if m.command == cmd:
                    return m
            await asyncio.sleep(0.003)
        return None

    async def command(self, cmd: int, *params: float, mav=None, timeout: float = 1.0):
        start = len(self.msgs)
        buf = self.send(command(self.sysid, cmd, *params), mav)
        return await self.ack(cmd, start, timeout), buf


@contextlib.asynccontextmanager
async def running(
    count: int = 1, key: bytes | None = KEY, gcs_link: bool = False, speedup: float = 10.0
) -> AsyncIterator[tuple]:
    """SITL of PX4 vehicles, one API ground station each (and a GCS-port one, if asked)."""
    loop = asyncio.get_running_loop()
    errors: list[dict] = []
    loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
    socks = bind_consecutive(count)
    extra = bind_consecutive(1) if gcs_link else []
    cfg = SitlConfig(
        count=count,
        autopilot="px4",
        api_port=socks[0].getsockname()[1],
        api_bind=0,
        gcs_port=extra[0].getsockname()[1] if extra else 0,
        gcs_bind=0,
        speedup=speedup,
        ready_after=0.5,
        signing_key=key,
    )
    async with Sitl(cfg) as sitl:
        stations: list[Gcs] = []
        for i, s in enumerate(socks + extra):
            index = i if i < count else 0
            _, proto = await loop.create_datagram_endpoint(
                lambda index=index: Gcs(sitl, index, key), sock=s
            )
            stations.append(proto)
        try:
            await until(lambda: all(g.of(GPI) for g in stations), 5, "first telemetry")
            await sim_wait(sitl, 0.6)
            yield sitl, stations
            assert all(not t.done() for t in sitl._tasks), "a SITL ticker died"
        finally:
            for g in stations:
                g.transport.close()
    assert not errors, errors


def counters(sitl: Sitl, link: int = 0, vehicle: int = 0):
    return sitl.links_of[sitl.vehicles[vehicle].sysid][link].counters


# --- signing ------------------------------------------------------------------------------
@pytest.mark.integration
def test_vehicle_signs_everything_it_sends() -> None:
    async def main() -> None:
        async with running() as (sitl, (g,)):
            await sim_wait(sitl, 2.0)
            assert len(g.datagrams) > 50
            assert all(d[0] == 0xFD and d[2] & M.MAVLINK_IFLAG_SIGNED for d in g.datagrams)
            # pymavlink verified every signature (it would have turned them into BAD_DATA).
            assert not g.bad and len(g.msgs) >= len(g.datagrams)
            assert all(m.get_signed() and m.get_link_id() == 1 for m in g.msgs)
            # The signing clock is wall time (a late client does not see a stale stream).
            stamp = int.from_bytes(g.datagrams[-1][-12:-6], "little")
            assert abs(stamp - signing_timestamp()) < 5 * 100_000
            # With another key, pymavlink rejects all of it.
            other = M.MAVLink(None, 0, 0)
            other.robust_parsing = True
            other.signing.secret_key = OTHER_KEY
            other.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            parsed = [m for d in g.datagrams for m in other.parse_buffer(d) or []]
            assert parsed and all(m.get_type() == "BAD_DATA" for m in parsed)

    asyncio.run(main())


@pytest.mark.integration
def test_unsigned_and_wrongly_signed_commands_are_rejected() -> None:
    async def main() -> None:
        async with running() as (sitl, (g,)):
            v, c = sitl.vehicles[0], counters(sitl)
            for mav in (encoder(None), encoder(OTHER_KEY)):
                before, commands = c.rejected_signature, v.counters["commands"]
                ack, _ = await g.command(ARM, 1, mav=mav, timeout=0.3)
                assert ack is None
                assert c.rejected_signature == before + 1
                assert v.counters["commands"] == commands and not sitl.fleet.armed[0]
            # A setpoint stream with the wrong key is not taken either.
            bad = encoder(OTHER_KEY)
            for _ in range(5):
                g.send(
                    M.MAVLink_set_position_target_local_ned_message(
                        0, v.sysid, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
                    ),
                    bad,
                )
            await sim_wait(sitl, 0.5)
            assert v.counters["setpoints"] == 0
            assert c.garbage == 0  # well-formed frames: a signing rejection, not garbage
            # Correctly signed: accepted.
            ack, _ = await g.command(ARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert sitl.fleet.armed[0]

    asyncio.run(main())


@pytest.mark.integration
def test_replayed_signed_command_is_rejected_on_every_port() -> None:
    async def main() -> None:
        async with running(gcs_link=True) as (sitl, (g, gcs_port)):
            v = sitl.vehicles[0]
            api, gcs = counters(sitl, 0), counters(sitl, 1)
            ack, arm = await g.command(ARM, 1)
            assert ack.result == M.MAV_RESULT_ACCEPTED and sitl.fleet.armed[0]
            ack, _ = await g.command(ARM, 0)
            assert ack.result == M.MAV_RESULT_ACCEPTED and not sitl.fleet.armed[0]
            commands = v.counters["commands"]
            # The captured arm datagram again, later: it parses, but it is old.
            await sim_wait(sitl, 1.0)
            g.send_raw(arm)
            await sim_wait(sitl, 0.5)
            assert not sitl.fleet.armed[0] and v.counters["commands"] == commands
            assert (api.rejected_signature, api.replayed) == (1, 1)
            # ... nor on the vehicle's other port: its replay state is the vehicle's.
            g.send_raw(arm, link=1)
            await sim_wait(sitl, 0.5)
            assert not sitl.fleet.armed[0] and v.counters["commands"] == commands
            assert (gcs.rejected_signature, gcs.replayed) == (1, 1)
            # A new stream (another link id) more than a minute old is a replay too.
            stale = encoder(KEY, link_id=7, timestamp=signing_timestamp() - 120 * 100_000)
            ack, _ = await g.command(ARM, 1, mav=stale, timeout=0.3)
            assert ack is None and api.replayed == 2
            # Fresh signed commands from a new stream on the GCS port work.
            fresh = encoder(KEY, link_id=3)
            gcs_port.tx = fresh
            ack, _ = await gcs_port.command(ARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert sitl.fleet.armed[0]

    asyncio.run(main())


@pytest.mark.integration
def test_forged_future_timestamp_does_not_lock_out_the_real_stream() -> None:
    """pymavlink records a stream's timestamp before checking its signature; we must not."""

    async def main() -> None:
        async with running() as (sitl, (g,)):
            c = counters(sitl)
            # Same stream (link id 0, system 255, component 190), an hour ahead, wrong key.
            forged = encoder(OTHER_KEY, timestamp=signing_timestamp() + 3600 * 100_000)
            ack, _ = await g.command(ARM, 1, mav=forged, timeout=0.3)
            assert ack is None and c.rejected_signature == 1 and c.replayed == 0
            ack, _ = await g.command(ARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED

    asyncio.run(main())


@pytest.mark.integration
def test_rejected_senders_do_not_become_peers() -> None:
    """Only authentic frames make the vehicle reply to (and stream to) a new address."""

    async def main() -> None:
        async with running() as (sitl, (_g,)):
            loop = asyncio.get_running_loop()
            link = sitl.links_of[sitl.vehicles[0].sysid][0]
            stranger_sock = bind_consecutive(1)[0]
            _, stranger = await loop.create_datagram_endpoint(
                lambda: Gcs(sitl, 0, KEY), sock=stranger_sock
            )
            try:
                here = stranger_sock.getsockname()
                frame = bytearray(pack(encoder(None), command(1, REQUEST_MESSAGE, 0)))
                unknown = bytearray(frame)
                unknown[7:10] = (12345).to_bytes(3, "little")  # an id nobody can check
                for buf in (
                    bytes(frame),  # unsigned
                    pack(encoder(OTHER_KEY), command(1, REQUEST_MESSAGE, 0)),  # other key
                    bytes(unknown),  # unknown message id (pymavlink skips CRC and signature)
                ):
                    stranger.send_raw(buf)
                await sim_wait(sitl, 1.0)
                assert here not in link.peers and not stranger.datagrams
                # A correctly signed frame from there does make it a peer.
                stranger.tx = encoder(KEY, link_id=5)
                ack, _ = await stranger.command(REQUEST_MESSAGE, 0)
                assert ack is not None and here in link.peers
                await until(lambda: len(stranger.of(GPI)) > 3, 3, "telemetry to the new peer")
            finally:
                stranger.transport.close()

    asyncio.run(main())


# --- garbage ------------------------------------------------------------------------------
@pytest.mark.integration
@pytest.mark.parametrize("key", [KEY, None], ids=["signed", "unsigned"])
def test_garbage_is_counted_and_the_vehicle_flies_on(key: bytes | None) -> None:
    async def main() -> None:
        async with running(key=key) as (sitl, (g,)):
            v, c, f = sitl.vehicles[0], counters(sitl), sitl.fleet
            ack, _ = await g.command(ARM, 1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            amsl = float(v.home[2])
            ack, _ = await g.command(
                M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl + 5
            )
            assert ack.result == M.MAV_RESULT_ACCEPTED
            await until(lambda: -f.pos[0, 2] > 4.5, 10, "take-off")
            rng = random.Random(7)

            def junk(n: int) -> bytes:
                return bytes(rng.randrange(256) for _ in range(n))

            def valid(cmd_id: int = 0) -> bytes:
                return pack(g.tx, command(v.sysid, REQUEST_MESSAGE, cmd_id))

            corrupt = bytearray(valid())
            corrupt[14] ^= 0x5A  # a payload byte: the CRC no longer matches
            g0, r0, n0 = c.garbage, c.received, len(g.msgs)
            commands = v.counters["commands"]
            pieces = [
                *[junk(rng.randrange(1, 300)) for _ in range(20)],  # random datagrams
                b"\xfd",  # a lone start byte
                b"\xfd\x20\x01\x00",  # a header that stops
                valid()[:15],  # a truncated frame
                bytes(corrupt),  # a bad CRC
                bytes([0xFD, 0x09, 0x80]) + junk(30),  # unknown incompat flag
                junk(40) + valid(),  # garbage, then a frame, in one datagram
                valid()[:20] + valid(),  # a truncated frame, then a whole one
                bytes(corrupt) + valid(),  # a bad CRC, then a good frame
                junk(25),  # garbage, and the next datagram is a good frame:
                valid(),
            ]
            for p in pieces:
                g.send_raw(p)
                await asyncio.sleep(0.001)
            await sim_wait(sitl, 1.0)
            assert v.counters["commands"] == commands + 4  # every valid frame was handled
            assert len([m for m in g.of("COMMAND_ACK", n0) if m.command == REQUEST_MESSAGE]) == 4
            assert c.received == r0 + 4
            assert c.garbage == g0 + len(pieces) - 1  # one per stretch of garbage
            assert c.rejected_signature == 0
            # Still flying, still streaming, the tickers alive (checked on exit).
            n, t = len(g.msgs), sitl.sim_time
            await sim_wait(sitl, 1.0)
            assert len(g.of(GPI, n)) >= 5 and sitl.sim_time > t
            assert f.in_air[0] and -f.pos[0, 2] > 4.5

    asyncio.run(main())


def test_fuzzed_frames_never_raise_and_never_pass_unsigned() -> None:
    """Thousands of mangled frames straight into a link: counted, never accepted, no raise."""
    got: list[mavlink.MAVLink_message] = []
    link = Link("api0", ("127.0.0.1", 0), None, lambda _l, m, _a: got.append(m), KEY)
    plain = Link("api1", ("127.0.0.1", 0), None, lambda _l, m, _a: got.append(m), None)
    rng = random.Random(11)
    tx = encoder(KEY)
    msgs = [
        command(1, ARM, 1),
        M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        M.MAVLink_statustext_message(6, b"hello"),
        M.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 5.0, 9),
    ]
    mangled = intact = 0
    for k in range(3000):
        orig = pack(tx, rng.choice(msgs))
        frame = bytearray(orig)
        how = k % 4
        if how == 0:
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)  # one bit flipped
        elif how == 1:
            frame = frame[: rng.randrange(len(frame))]  # truncated
        elif how == 2:
            at = rng.randrange(1, len(frame))  # inside (before it, the frame is intact)
            frame[at:at] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5)))
        else:
            frame = bytearray(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        if orig in frame:  # e.g. junk inserted before the last byte, starting with it
            intact += 1  # the whole frame is still there, trailing garbage after it
        else:
            mangled += 1
        got_before = link.counters.received
        link.on_datagram(bytes(frame), ("127.0.0.1", 9))
        plain.on_datagram(bytes(frame), ("127.0.0.1", 9))
        assert link.counters.received - got_before == (orig in frame)
    c = link.counters
    assert c.received == intact  # nothing mangled got through the signature check
    assert c.garbage + c.rejected_signature >= mangled * 0.99
    # Without signing only a frame with an intact CRC is accepted: the unflipped ones.
    assert all(
        m.get_type() in {"COMMAND_LONG", "HEARTBEAT", "STATUSTEXT", "PARAM_SET"} for m in got
    )
    assert plain.counters.received + c.received == len(got)


def test_link_pack_is_byte_identical_to_pymavlink() -> None:
    """The fast packer against ``msg.pack`` for every message of the dialect."""
    rng = random.Random(5)
    ranges = {
        "uint8_t": (0, 255),
        "int8_t": (-128, 127),
        "uint16_t": (0, 65535),
        "int16_t": (-32768, 32767),
        "uint32_t": (0, 2**32 - 1),
        "int32_t": (-(2**31), 2**31 - 1),
        "uint64_t": (0, 2**64 - 1),
        "int64_t": (-(2**63), 2**63 - 1),
    }

    def value(kind: str, n: int, zeros: bool):
        def one():
            if zeros and rng.random() < 0.5:
                return 0
            if kind in ("float", "double"):
                return rng.uniform(-1e3, 1e3)
            return rng.randint(*ranges[kind])

        if kind == "char":
            return bytes(rng.randrange(1, 127) for _ in range(rng.randint(0, n or 1)))
        return [one() for _ in range(n)] if n else one()

    checked = 0
    for key in (None, KEY):
        for cls in sorted(set(M.mavlink_map.values()), key=lambda c: c.id):
            lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
            for zeros in (False, True):
                msg = cls(
                    *[
                        value(t, lengths.get(n, 0), zeros)
                        for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)
                    ]
                )
                link = Link("x", ("127.0.0.1", 0), None, lambda *_: None, key)
                link.encoder(7).seq = rng.randrange(256)
                ref = M.MAVLink(None, 7, M.MAV_COMP_ID_AUTOPILOT1)
                ref.seq = link.encoder(7).seq
                mine = link.pack(7, msg)
                if key is not None:
                    ref.signing.secret_key, ref.signing.sign_outgoing = key, True
                    ref.signing.link_id = 1
                    ref.signing.timestamp = link.encoder(7).signing.timestamp - 1
                assert mine == msg.pack(ref), cls.__name__
                checked += 1
    assert checked > 300


@pytest.mark.integration
def test_coalesced_datagrams_carry_every_signed_frame() -> None:
    """``Link.coalesce``: several signed frames per datagram, all of them verifiable."""

    async def main() -> None:
        async with running() as (sitl, (g,)):
            link = sitl.links_of[sitl.vehicles[0].sysid][0]
            link.coalesce = True
            await sim_wait(sitl, 0.3)  # datagrams sent before the switch have arrived
            d0, m0, s0 = len(g.datagrams), len(g.msgs), link.counters.sent
            await sim_wait(sitl, 3.0)
            link.coalesce = False
            await sim_wait(sitl, 0.3)
            datagrams = g.datagrams[d0:]
            frames = len(g.msgs) - m0
            assert not g.bad and all(m.get_signed() for m in g.msgs[m0:])
            assert frames > 2 * len(datagrams) > 0  # several frames per datagram
            assert max(len(d) for d in datagrams) <= 1400
            assert frames >= link.counters.sent - s0 - 40  # none lost (a few sent after)

    asyncio.run(main())


def test_a_raising_handler_does_not_close_the_link() -> None:
    """An exception in the message handler is reported, counted, and the socket stays open."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        errors: list[dict] = []
        loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
        got: list[str] = []

        def handler(_link: Link, m: mavlink.MAVLink_message, _addr) -> None:
            got.append(m.get_type())
            if len(got) == 1:
                raise ValueError("a handler bug")

        link = Link("api0", ("127.0.0.1", 0), None, handler, None)
        await loop.create_datagram_endpoint(lambda: link, local_addr=("127.0.0.1", 0))
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            addr = link.transport.get_extra_info("sockname")
            tx = encoder(None)
            for _ in range(2):
                client.sendto(pack(tx, command(1, REQUEST_MESSAGE, 0)), addr)
            await until(lambda: len(got) == 2, 2, "both datagrams")
            assert link.counters.handler_errors == 1 and not link.transport.is_closing()
            assert len(errors) == 1 and isinstance(errors[0]["exception"], ValueError)
        finally:
            client.close()
            link.transport.close()

    asyncio.run(main())


@pytest.mark.integration
def test_hostile_well_formed_messages_do_not_break_the_swarm() -> None:
    async def main() -> None:
        async with running(count=2, key=None) as (sitl, (g0, g1)):
            f = sitl.fleet
            for g in (g0, g1):
                ack, _ = await g.command(ARM, 1)
                assert ack.result == M.MAV_RESULT_ACCEPTED
                amsl = float(sitl.vehicles[0].home[2])
                await g.command(
                    M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl + 5
                )
            await until(lambda: (-f.pos[:, 2] > 4.5).all(), 10, "take-off")

            def vel(vx: float) -> mavlink.MAVLink_message:
                return M.MAVLink_set_position_target_local_ned_message(
                    0, g0.sysid, 1, 1, 3527, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0
                )

            for _ in range(10):
                g0.send(vel(1.0))
                await sim_wait(sitl, 0.05)
            ack, _ = await g0.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            assert ack.result == M.MAV_RESULT_ACCEPTED  # OFFBOARD
            for bad in (math.nan, math.inf):
                for cmd in (
                    ARM,
                    M.MAV_CMD_DO_SET_MODE,
                    M.MAV_CMD_NAV_TAKEOFF,
                    511,
                    REQUEST_MESSAGE,
                ):
                    g0.send(command(g0.sysid, cmd, *[bad] * 7))
                g0.send(vel(bad))
            n = len(g1.msgs)
            await sim_wait(sitl, 1.0)
            assert sitl.counters()["handler_errors"] == 0
            assert all(not t.done() for t in sitl._tasks)
            assert bool(np.isfinite(f.pos).all())
            assert len(g1.of(GPI, n)) >= 5  # the rest of the swarm streams on

    asyncio.run(main())
