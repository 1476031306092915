"""The bridge's own MAVLink 2 signature checks, and links that cannot be opened.

Against the bundled stand-in (signed) over real UDP and TCP sockets on 127.0.0.1; the
attacker is a third socket in the same event loop (on TCP, a relay in the middle, as a
second transmitter on a radio link would be).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket

import pytest
from pymavlink.dialects.v20 import common
from udp_ports import free_tcp_port, free_udp_base
from waiting import until

from swarmctl import timebase
from swarmctl.link import codec
from swarmctl.link.codec import signing_timestamp
from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import LinkError, LinkOpenError
from swarmctl.link.vehicle import Vehicle
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

M = common
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
DAY = 86_400 * 100_000  # one day in signing units (10 µs)
FORGED_MODE = 0xDEAD
GPI = "GLOBAL_POSITION_INT"


def _sitl(port: int, key: bytes | None = KEY, **kw) -> Sitl:
    return Sitl(
        SitlConfig(
            count=1,
            autopilot="px4",
            layout="shared",
            shared_port=port,
            speedup=5.0,
            ready_after=0.5,
            signing_key=key,
            **kw,
        )
    )


@contextlib.asynccontextmanager
async def _signed_bridge_and_sitl(vehicle_key: bytes | None = KEY):
    """A bridge signing with KEY on a free UDP port, and a stand-in sending to it."""
    port = free_udp_base(1)
    async with (
        Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"), KEY) as link,
        _sitl(port, key=vehicle_key) as sitl,
    ):
        yield link, sitl, port


def _forger(key: bytes | None = OTHER_KEY, stamp: int | None = None) -> M.MAVLink:
    """Claims to be vehicle 1's autopilot on its link id 1, a day ahead by default."""
    mav = M.MAVLink(None, 1, M.MAV_COMP_ID_AUTOPILOT1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = signing_timestamp() + DAY if stamp is None else stamp
    return mav


def _forged_heartbeat(mav: M.MAVLink) -> bytes:
    buf = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_PX4, 1, FORGED_MODE, 4, 3
    ).pack(mav)  # pymavlink's packer: its clock stays a day ahead
    mav.seq = (mav.seq + 1) & 0xFF
    return bytes(buf)


async def _udp_sender(port: int) -> asyncio.DatagramTransport:
    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(
        asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port)
    )
    return tr


@contextlib.asynccontextmanager
async def _every(period: float, send):
    """Call ``send()`` every ``period`` s while the block runs; yields the count sent."""
    sent = [0]

    async def loop() -> None:
        while True:
            send()
            sent[0] += 1
            await asyncio.sleep(period)

    task = asyncio.create_task(loop())
    try:
        yield sent
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def _telemetry_flows(ch, seconds: float = 0.6) -> int:
    """How many GLOBAL_POSITION_INT arrive in ``seconds`` (the stand-in sends 10 Hz × 5)."""
    before = ch.counts.get(GPI, 0)
    await asyncio.sleep(seconds)
    return ch.counts.get(GPI, 0) - before


def _assert_sum(c) -> None:
    assert c.rejected_signature == c.unsigned + c.bad_signature + c.replayed


# --- (a) the forged future timestamp ------------------------------------------------------------
def test_forged_future_heartbeats_do_not_lock_the_bridge_out_over_udp() -> None:
    async def main() -> None:
        port = free_udp_base(1)
        async with Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"), KEY) as link:
            forger, tr = _forger(), await _udp_sender(port)
            # The attack starts before the vehicle's first frame and goes on throughout.
            async with _every(0.1, lambda: tr.sendto(_forged_heartbeat(forger))) as sent:
                await until(lambda: sent[0] >= 3, 2.0, "forgeries sent")
                async with _sitl(port) as sitl:
                    (ch,) = await link.vehicles(1, timeout=3.0)
                    assert await _telemetry_flows(ch) >= 10
                    v = Vehicle(ch)
                    ack = await v.command(
                        M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000
                    )
                    assert ack.result == M.MAV_RESULT_ACCEPTED
                    await v.wait_ready(5.0)
                    await v.arm()
                    assert sitl.fleet.armed[0] and v.armed
                    assert await _telemetry_flows(ch, 0.3) > 0  # still flowing, late on
            tr.close()
            c = link.counters
            assert c.bad_signature >= sent[0] - 1  # every forgery that arrived is refused
            assert c.unsigned == 0 and c.replayed == 0
            _assert_sum(c)
            # ...and changed nothing: no forged heartbeat, no second vehicle, no state.
            assert set(link.channels) == {1} and not link.conflicts
            assert ch.heartbeat.custom_mode != FORGED_MODE
            assert ch.heartbeat.type == M.MAV_TYPE_QUADROTOR
            assert link.signing_state.streams[(1, 1, 1)] < signing_timestamp() + DAY // 2
            assert link.signing_state.timestamp < signing_timestamp() + DAY // 2

    asyncio.run(main())


def test_forged_future_heartbeats_do_not_lock_the_bridge_out_over_tcp() -> None:
    """A relay between the stand-in's TCP port and the bridge adds forgeries to the
    stream, between whole frames (as a second transmitter on a radio link)."""

    async def main() -> None:
        forger = _forger()
        forged = [0]
        relays: list[asyncio.Task] = []
        async with _sitl(free_udp_base(1), tcp_port=0) as sitl:
            host, port = sitl.tcp.bind

            async def serve(bridge_r, bridge_w) -> None:
                relays.append(asyncio.current_task())
                sitl_r, sitl_w = await asyncio.open_connection(host, port)

                async def upstream() -> None:  # bridge -> stand-in, unchanged
                    while data := await bridge_r.read(4096):
                        sitl_w.write(data)

                up = asyncio.create_task(upstream())
                buf, last = b"", 0.0
                try:
                    while data := await sitl_r.read(4096):
                        frames, used, _junk, _g = codec.split(
                            buf + data, lambda _f: True, stream=True
                        )
                        buf = (buf + data)[used:]
                        for frame, _ in frames:
                            bridge_w.write(frame)
                            if timebase.now() - last >= 0.1:
                                bridge_w.write(_forged_heartbeat(forger))
                                forged[0] += 1
                                last = timebase.now()
                finally:
                    up.cancel()
                    sitl_w.close()
                    bridge_w.close()

            server = await asyncio.start_server(serve, "127.0.0.1", 0)
            relay_port = server.sockets[0].getsockname()[1]
            async with (
                server,
                Connection(Endpoint.parse(f"tcp:127.0.0.1:{relay_port}"), KEY) as link,
            ):
                (ch,) = await link.vehicles(1, timeout=3.0)
                assert await _telemetry_flows(ch) >= 10
                ack = await Vehicle(ch).command(
                    M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000
                )
                assert ack.result == M.MAV_RESULT_ACCEPTED
                await until(lambda: forged[0] >= 5, 3.0, "forgeries relayed")
                await asyncio.sleep(0.1)
                c = link.counters
                assert c.bad_signature >= forged[0] - 1 and c.bad_signature >= 5
                assert c.garbage == 0 and c.unsigned == 0 and c.replayed == 0
                _assert_sum(c)
                assert ch.heartbeat.custom_mode != FORGED_MODE
                assert await _telemetry_flows(ch, 0.3) > 0
            for t in relays:
                t.cancel()
            await asyncio.gather(*relays, return_exceptions=True)

    asyncio.run(main())


# --- (b) replays -------------------------------------------------------------------------------
def test_a_replayed_genuine_frame_is_refused_and_changes_nothing() -> None:
    async def main() -> None:
        async with _signed_bridge_and_sitl() as (link, sitl, port):
            (ch,) = await link.vehicles(1, timeout=3.0)
            await until(lambda: GPI in ch.latest, 2.0, "a position")
            captured = bytes(ch.latest[GPI].get_msgbuf())
            assert captured[2] & codec.SIGNED and ch.latest[GPI].get_signed()
            await until(lambda: ch.counts[GPI] >= 5, 2.0, "newer positions")
            sitl.vehicles[0].faults.failure = "silent"  # nothing genuine from now on
            await asyncio.sleep(0.2)
            latest, counts = dict(ch.latest), dict(ch.counts)
            received = link.counters.received
            # Replayed from the vehicle's own address (a relay repeating it), and from
            # a third socket.
            (vehicle_link,) = (lk for lk in sitl.links_of[1] if lk.transport is not None)
            vehicle_link.send_bytes(captured)
            tr = await _udp_sender(port)
            tr.sendto(captured)
            await until(lambda: link.counters.replayed == 2, 2.0, "two replays refused")
            await asyncio.sleep(0.1)
            tr.close()
            assert ch.latest == latest and all(ch.latest[k] is latest[k] for k in latest)
            assert ch.counts == counts and link.counters.received == received
            c = link.counters
            assert c.bad_signature == 0 and c.unsigned == 0
            _assert_sum(c)

    asyncio.run(main())


# --- (c) another key, (d) unsigned frames on a signed network ------------------------------------
@pytest.mark.parametrize(
    ("vehicle_key", "counter"),
    [(OTHER_KEY, "bad_signature"), (None, "unsigned")],
    ids=["another-key", "unsigned"],
)
def test_a_vehicle_without_our_key_is_not_seen(vehicle_key: bytes | None, counter: str) -> None:
    async def main() -> None:
        async with _signed_bridge_and_sitl(vehicle_key) as (link, sitl, _port):
            with pytest.raises(TimeoutError, match="0 of 1 vehicles"):
                await link.vehicles(1, timeout=1.0)
            c = link.counters
            assert getattr(c, counter) > 5 and c.rejected_signature == getattr(c, counter)
            _assert_sum(c)
            assert not link.channels and c.received == 0 and c.garbage == 0
            if vehicle_key is None:
                return
            # What we send a vehicle with another key is refused there too.
            arm = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0)
            for _ in range(3):
                link.send(arm, sitl.links[0].bind)
            await until(lambda: sitl.counters()["rejected_signature"] == 3, 2.0, "refused")
            assert not sitl.fleet.armed[0]

    asyncio.run(main())


def test_unsigned_frames_injected_into_a_signed_link_are_refused() -> None:
    async def main() -> None:
        async with _signed_bridge_and_sitl() as (link, _s, port):
            (ch,) = await link.vehicles(1, timeout=3.0)
            tr = await _udp_sender(port)
            as_vehicle_1, as_vehicle_9 = _forger(None), M.MAVLink(None, 9, 1)
            for _ in range(3):
                tr.sendto(_forged_heartbeat(as_vehicle_1))
                tr.sendto(_forged_heartbeat(as_vehicle_9))
            await until(lambda: link.counters.unsigned == 6, 2.0, "six unsigned refused")
            tr.close()
            assert set(link.channels) == {1} and not link.conflicts
            assert ch.heartbeat.custom_mode != FORGED_MODE
            assert await _telemetry_flows(ch, 0.3) > 0
            _assert_sum(link.counters)

    asyncio.run(main())


# --- outgoing frames -----------------------------------------------------------------------------
def test_a_long_running_bridge_signs_at_wall_time_so_a_restarted_vehicle_accepts_it() -> None:
    """pymavlink's clock only counts up one a frame from where it was set; ours keeps up
    with wall time, so a vehicle that starts afresh does not take us for a stale stream."""

    async def main() -> None:
        port = free_udp_base(1)
        async with Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"), KEY) as link:
            link.codec.signing.timestamp = signing_timestamp() - 3600 * 100_000  # an hour
            async with _sitl(port) as sitl:
                (ch,) = await link.vehicles(1, timeout=3.0)
                ack = await Vehicle(ch).command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 100_000)
                assert ack.result == M.MAV_RESULT_ACCEPTED
                assert sitl.counters()["rejected_signature"] == 0
            assert link.codec.signing.link_id == 2

    asyncio.run(main())


# --- (f) links that cannot be opened -------------------------------------------------------------
def _open_error(text: str, must_connect: bool = False) -> LinkOpenError:
    async def main() -> LinkOpenError:
        link = Connection(Endpoint.parse(text))
        with pytest.raises(LinkOpenError) as info:
            await link.open(must_connect=must_connect)
        await link.close()
        assert not [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        return info.value

    err = asyncio.run(main())
    assert isinstance(err, LinkError) and "\n" not in str(err) and err.endpoint == text
    return err


@pytest.mark.parametrize("kind", ["udpin", "udpout"])
def test_an_unresolvable_host_is_a_clear_error(kind: str) -> None:
    err = _open_error(f"{kind}:999.1.1.1:14550")
    assert str(err) == f"{kind}:999.1.1.1:14550: host 999.1.1.1 does not resolve"


def test_a_udp_port_in_use_is_a_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        err = _open_error(f"udpin:127.0.0.1:{port}")
    assert str(err) == f"udpin:127.0.0.1:{port}: port {port} is in use by another program"
    assert err.reason == f"port {port} is in use by another program"


def test_a_missing_serial_device_is_a_clear_error_when_it_must_connect(tmp_path) -> None:
    text = f"serial:{tmp_path / 'ttyUSB9'}:57600"
    assert str(_open_error(text, must_connect=True)) == f"{text}: no such device"

    async def default() -> None:  # without must_connect it keeps trying, as before
        async with Connection(Endpoint.parse(text)) as link:
            assert not link.connected

    asyncio.run(default())


def test_a_refused_tcp_connection_is_a_clear_error_when_it_must_connect() -> None:
    port = free_tcp_port()  # nobody listens there
    err = _open_error(f"tcp:127.0.0.1:{port}", must_connect=True)
    assert str(err) == f"tcp:127.0.0.1:{port}: connection refused"


def test_must_connect_opens_a_reachable_tcp_link() -> None:
    async def main() -> None:
        async with _sitl(free_udp_base(1), tcp_port=0) as sitl:
            host, port = sitl.tcp.bind
            link = Connection(Endpoint.parse(f"tcp:{host}:{port}"), KEY)
            await link.open(must_connect=True)
            try:
                assert link.connected
                (ch,) = await link.vehicles(1, timeout=3.0)
                assert ch.heartbeat.get_signed()
            finally:
                await link.close()

    asyncio.run(main())
