"""The link layer over TCP and serial, and the .tlog, against real sockets, a real
pseudo-terminal and the bundled SITL (its TCP server port, as ArduPilot SITL's 5760)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import struct
import time
import tty

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega, common
from udp_ports import free_udp_base
from waiting import until

from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import CommandTimeout, DuplicateSystemId, EndpointError
from swarmctl.link.tlog import Tlog
from swarmctl.link.vehicle import Vehicle
from swarmctl_sitl.cli import add_arguments, config_from_args
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

SPEEDUP = 5.0
M = common


def _sitl(autopilot: str, count: int = 2, port: int | None = None, **kw) -> Sitl:
    """A shared-layout SITL sending UDP to ``port`` (default: a free port nobody reads)."""
    return Sitl(
        SitlConfig(
            count=count,
            autopilot=autopilot,
            layout="shared",
            shared_port=free_udp_base(1) if port is None else port,
            speedup=SPEEDUP,
            ready_after=0.5,
            **kw,
        )
    )


def _tcp(sitl: Sitl) -> Endpoint:
    host, port = sitl.tcp.bind
    return Endpoint.parse(f"tcp:{host}:{port}")


# --- connection strings ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
        ("udpout:127.0.0.1:14580", "udpout", "127.0.0.1", 14580),
        ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
        ("tcp::5760", "tcp", "127.0.0.1", 5760),
        ("serial:/dev/ttyUSB0:57600", "serial", "/dev/ttyUSB0", 57600),
        ("serial:COM3:115200", "serial", "COM3", 115200),
    ],
)
def test_endpoints_parse(text: str, kind: str, host: str, port: int) -> None:
    ep = Endpoint.parse(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)
    assert ep.is_stream == (kind in ("tcp", "serial"))
    assert Endpoint.parse(str(ep)) == ep
    if kind == "serial":
        assert (ep.device, ep.baud) == (host, port)


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("tcpin:1.2.3.4:5", "expected one of udpin:HOST:PORT, .*serial:DEVICE:BAUD"),
        ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
        ("tcp:127.0.0.1:5760:1", "expected tcp:HOST:PORT"),
        ("tcp:127.0.0.1:fast", "port 'fast' is not a number"),
        ("tcp:127.0.0.1:0", r"port 0 is out of range \(1..65535\)"),
        ("tcp:127.0.0.1:65536", "port 65536 is out of range"),
        ("serial:/dev/ttyUSB0", "expected serial:DEVICE:BAUD"),
        ("serial:/dev/serial/by-path/pci-0:1.0:57600", "the device name may not contain ':'"),
        ("serial::57600", "the device is empty"),
        ("serial:/dev/ttyUSB0:fast", "baud rate 'fast' is not a number"),
        ("serial:/dev/ttyUSB0:0", "baud rate 0 must be positive"),
        ("", "expected one of"),
    ],
)
def test_bad_endpoints_say_what_is_wrong(text: str, why: str) -> None:
    with pytest.raises(EndpointError, match=why) as caught:
        Endpoint.parse(text)
    assert isinstance(caught.value, ValueError)  # the mission schema relies on it
    assert repr(text) in str(caught.value)


def test_sitl_cli_takes_a_tcp_port() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert config_from_args(p.parse_args(["--tcp", "5760"])).tcp_port == 5760
    assert config_from_args(p.parse_args([])).tcp_port is None


# --- flying over TCP ---------------------------------------------------------------------


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_fly_two_vehicles_over_the_sitl_tcp_port(autopilot: str) -> None:
    async def main() -> None:
        # About the TCP port, not the response: the plant's exact velocity.
        sitl = _sitl(autopilot, tcp_port=0, dynamics_model="plant")
        async with sitl, Connection(_tcp(sitl)) as link:
            vehicles = [Vehicle(ch) for ch in await link.vehicles(2)]
            assert [v.sysid for v in vehicles] == [1, 2]
            assert {v.dialect.name for v in vehicles} == {autopilot}
            for v in vehicles:
                await v.request_streams()
            await asyncio.gather(*(v.wait_ready(10.0) for v in vehicles))
            await asyncio.gather(*(v.takeoff(5.0) for v in vehicles))
            assert (-sitl.fleet.pos[:, 2] > 4.4).all()
            await asyncio.gather(*(v.start_velocity_control() for v in vehicles))
            start = sitl.fleet.pos.copy()
            t0 = sitl.sim_time
            vehicles[0].send_velocity(0.0, 2.0, 0.0)  # vehicle 1 east, vehicle 2 north
            vehicles[1].send_velocity(2.0, 0.0, 0.0)
            while sitl.sim_time - t0 < 3.0:
                await asyncio.sleep(0.01)
            moved = sitl.fleet.pos - start
            assert moved[0, 1] > 4.0 and abs(moved[0, 0]) < 0.5
            assert moved[1, 0] > 4.0 and abs(moved[1, 1]) < 0.5
            await asyncio.gather(*(v.hold() for v in vehicles))
            await asyncio.gather(*(v.land() for v in vehicles))
            await asyncio.gather(*(v.wait_disarmed(30.0) for v in vehicles))
            assert not sitl.fleet.in_air.any() and not sitl.fleet.armed.any()
            assert sitl.vehicles[0].counters["setpoints"] > 0
            c = link.counters
            assert c.garbage == 0 and c.reconnects == 0 and c.unsent == 0
            assert not link.conflicts  # one sender per id: no false alarm on the stream
            assert sitl.tcp.counters.garbage == 0 and sitl.tcp.counters.received > 0

    asyncio.run(main())


@pytest.mark.integration
def test_tcp_reconnects_after_the_server_closes_the_socket() -> None:
    async def main() -> None:
        async with _sitl("px4", count=1, tcp_port=0) as sitl, Connection(_tcp(sitl)) as link:
            (ch,) = await link.vehicles(1)
            first = link.local_address
            sitl.tcp.close_clients()
            await until(lambda: link.counters.reconnects == 1 and link.connected, 5.0, "reconnect")
            assert link.local_address != first  # a new socket
            assert len(sitl.tcp.clients) == 1
            # The same channel goes on working: commands are answered after the reconnect.
            v = Vehicle(ch)
            await v.request_streams()
            await v.wait_ready(10.0)
            await v.arm()
            assert sitl.fleet.armed[0]
            sitl.tcp.close_clients()
            await until(lambda: link.counters.reconnects == 2 and link.connected, 5.0, "again")

    asyncio.run(main())


@pytest.mark.integration
def test_signed_tcp_link_flies_and_an_unsigned_one_is_ignored() -> None:
    async def main() -> None:
        key = os.urandom(32)
        async with (
            _sitl("px4", count=1, tcp_port=0, signing_key=key) as sitl,
            Connection(_tcp(sitl), signing_key=key) as signed,
            Connection(_tcp(sitl)) as plain,
        ):
            (ch,) = await plain.vehicles(1)  # signed telemetry reads without the key
            with pytest.raises(CommandTimeout):
                await Vehicle(ch).command(400, 1, what="unsigned arm", retries=2)
            assert sitl.tcp.counters.rejected_signature >= 2 and not sitl.fleet.armed[0]
            (ch,) = await signed.vehicles(1)
            v = Vehicle(ch)
            await v.request_streams()
            await v.wait_ready(10.0)
            await v.arm()
            assert sitl.fleet.armed[0]
            assert signed.counters.rejected_signature == 0 and signed.counters.garbage == 0

    asyncio.run(main())


def test_unreachable_stream_endpoints_time_out_with_the_reason(tmp_path) -> None:
    async def main() -> None:
        server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        server.close()
        await server.wait_closed()  # nobody listens there now
        for text, why in [
            (f"tcp:127.0.0.1:{port}", "(Connect call failed|refused)"),
            (f"serial:{tmp_path / 'ttyNONE'}:57600", "No such file"),
        ]:
            async with Connection(Endpoint.parse(text)) as link:
                assert not link.connected
                with pytest.raises(TimeoutError, match=f"0 of 1 vehicles .*not connected.*{why}"):
                    await link.vehicles(1, timeout=0.3)
                link.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
                assert link.counters.unsent >= 1 and link.counters.sent == 0

    asyncio.run(main())


# --- a byte stream: split frames, garbage ------------------------------------------------


def _heartbeats(n: int) -> list[bytes]:
    enc = M.MAVLink(None, 7, 1)
    out = []
    for k in range(n):
        out.append(M.MAVLink_heartbeat_message(2, 12, 0, k, 4, 3).pack(enc))
        enc.seq += 1
    return out


def test_a_stream_reassembles_split_frames_and_skips_garbage() -> None:
    hb = _heartbeats(9)
    # A message of the ArduPilot dialect, unknown to the link's (common) dialect, in
    # place of hb[6]: it cannot be checked, but is taken as a frame because another
    # one follows it.
    apm = ardupilotmega.MAVLink(None, 7, 1)
    apm.seq = 6
    unknown = ardupilotmega.MAVLink_meminfo_message(1000, 2000).pack(apm)
    # A plausible HEARTBEAT header that is no frame: the splitter waits for its 21 bytes,
    # finds the CRC wrong and resynchronises one byte on, into the real frame behind it.
    false_start = bytes([0xFD, 9, 0, 0, 0, 7, 1, 0, 0, 0]) + b"\x01\x02\x03\x04\x05"

    async def main() -> None:
        wrote = asyncio.Event()
        step = asyncio.Event()
        handlers: list[asyncio.Task] = []

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            handlers.append(asyncio.current_task())
            writer.write(hb[0][:9])
            await writer.drain()
            await step.wait()
            writer.write(hb[0][9:])
            writer.write(hb[1] + b"junk\x00\x01" + hb[2] + false_start + hb[3])
            writer.write(b"\xfe" + hb[4] + unknown + hb[5])
            for b in hb[7] + b"\xfd\x01" + hb[8]:  # one byte per write
                writer.write(bytes([b]))
                await writer.drain()
            wrote.set()
            await reader.read()  # until the client goes
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server:
            async with Connection(Endpoint.parse(f"tcp:127.0.0.1:{port}")) as link:
                await until(lambda: link.connected, 2.0, "connected")
                await asyncio.sleep(0.1)
                assert not link.channels and link.counters.received == 0  # half a frame so far
                step.set()
                (ch,) = await link.vehicles(1, timeout=2.0)
                await wrote.wait()
                await until(lambda: link.counters.received == 9, 2.0, "all 9 frames")
                assert ch.sysid == 7 and ch.heartbeat.custom_mode == 8
                assert "UNKNOWN_152" not in ch.latest  # read as a frame, then dropped unrouted
                # junk, the false start, the lone 0xFE and the 0xFD 0x01: four stretches.
                assert link.counters.garbage == 4
                assert not link.conflicts
            await asyncio.gather(*handlers)

    asyncio.run(main())


async def _relay_server(port_udp: int):
    """A TCP server that writes every UDP datagram arriving at ``port_udp`` to its clients.

    Returns the server, the UDP transport and the client handler tasks."""
    writers: list[asyncio.StreamWriter] = []
    handlers: list[asyncio.Task] = []

    class Fan(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr) -> None:
            for w in writers:
                w.write(data)

    loop = asyncio.get_running_loop()
    udp, _ = await loop.create_datagram_endpoint(Fan, local_addr=("127.0.0.1", port_udp))

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        handlers.append(asyncio.current_task())
        writers.append(writer)
        with contextlib.suppress(ConnectionError):
            await reader.read()
        writers.remove(writer)
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, udp, handlers


@pytest.mark.integration
@pytest.mark.parametrize("ahead", [0, 150])
def test_duplicate_system_ids_on_one_tcp_stream_are_detected(ahead: int) -> None:
    """Twins whose sequence numbers are close (a number comes twice) or far apart."""

    async def main() -> None:
        udp_port = free_udp_base(1)
        server, udp, handlers = await _relay_server(udp_port)
        port = server.sockets[0].getsockname()[1]
        async with server, _sitl("px4", count=1, port=udp_port) as first:
            async with Connection(Endpoint.parse(f"tcp:127.0.0.1:{port}")) as link:
                # Let the first vehicle's sequence numbers get ahead before its twin starts.
                await until(lambda: first.counters()["sent"] >= ahead, 5.0, f"{ahead} frames")
                # The twin flies elsewhere, so its frames differ even when its numbers match.
                async with _sitl("px4", count=1, port=udp_port, home_offsets=[(30.0, 0.0)]):
                    (ch,) = await link.vehicles(1)
                    await until(lambda: 1 in link.conflicts, 5.0, "duplicate detected")
                    with pytest.raises(DuplicateSystemId, match="system id 1 is used by two"):
                        await Vehicle(ch).arm()
            await asyncio.gather(*handlers)
        udp.close()

    asyncio.run(main())


# --- serial through a pseudo-terminal ----------------------------------------------------
#: A pseudo-terminal is a device with its own timing: the kernel hands what is written to
#: one side to the other from a worker thread (the tty flip buffer), not inside the
#: write as loopback UDP does, so on simulated time the loop could jump past a timeout
#: before the bytes are readable (seen: 1 run in 8-12 of this file, more with the machine
#: busy: "0 of 1 vehicles seen", nothing received). These tests keep the wall's clock.
PTY = pytest.mark.realtime


@PTY
@pytest.mark.integration
def test_fly_one_vehicle_over_a_serial_pseudo_terminal() -> None:
    """The test copies bytes between the pty's master side and the SITL's UDP link, as a
    telemetry radio would; the connection opens the pty's device with pyserial."""

    async def main() -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo before pyserial has configured the port
        os.set_blocking(master, False)
        device = os.ttyname(slave)
        loop = asyncio.get_running_loop()
        udp_port = free_udp_base(1)

        class Radio(asyncio.DatagramProtocol):
            sitl_address = None

            def datagram_received(self, data: bytes, addr) -> None:
                self.sitl_address = addr
                with contextlib.suppress(BlockingIOError):  # a full radio buffer loses it
                    os.write(master, data)

        udp, radio = await loop.create_datagram_endpoint(Radio, local_addr=("127.0.0.1", udp_port))

        def uplink() -> None:
            try:
                data = os.read(master, 4096)
            except (BlockingIOError, OSError):
                return
            if radio.sitl_address is not None:
                udp.sendto(data, radio.sitl_address)

        loop.add_reader(master, uplink)
        try:
            async with (
                _sitl("px4", count=1, port=udp_port) as sitl,
                Connection(Endpoint.parse(f"serial:{device}:57600")) as link,
            ):
                assert link.connected and link.local_address == (device, 57600)
                (ch,) = await link.vehicles(1)
                v = Vehicle(ch)
                await v.request_streams()  # COMMAND_ACKs over the pty
                await v.wait_ready(10.0)
                await v.takeoff(3.0)
                assert sitl.fleet.armed[0] and -sitl.fleet.pos[0, 2] > 2.6
                assert link.counters.garbage == 0 and link.counters.received > 50
        finally:
            loop.remove_reader(master)
            udp.close()
            os.close(master)
            os.close(slave)

    asyncio.run(main())


@PTY
def test_serial_reopens_its_device_after_a_failure(tmp_path) -> None:
    """As a USB radio that is unplugged and plugged in again behind a /dev/serial/by-id
    link: the first pty goes away, the link is pointed at a second one."""

    def pty() -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        return master, slave

    async def main() -> None:
        device = tmp_path / "ttyRADIO"
        m1, s1 = pty()
        device.symlink_to(os.ttyname(s1))
        hb = _heartbeats(2)
        endpoint = Endpoint.parse(f"serial:{device}:57600")
        async with Connection(endpoint, heartbeat_period=0.1) as link:
            os.write(m1, hb[0])
            (ch,) = await link.vehicles(1, timeout=2.0)
            os.close(m1)
            os.close(s1)
            await until(lambda: not link.connected, 2.0, "the device failing")
            m2, s2 = pty()
            device.unlink()
            device.symlink_to(os.ttyname(s2))
            try:
                await until(lambda: link.connected, 5.0, "the device reopened")
                assert link.counters.reconnects == 1
                os.write(m2, hb[1])
                await until(lambda: ch.heartbeat.custom_mode == 1, 2.0, "a frame after it")
                parser = M.MAVLink(None)
                ours: list = []

                def read() -> bool:
                    with contextlib.suppress(BlockingIOError):
                        ours.extend(parser.parse_buffer(os.read(m2, 4096)) or [])
                    return any(m.get_srcSystem() == 255 for m in ours)

                await until(read, 2.0, "our heartbeat on the new device")
            finally:
                os.close(m2)
                os.close(s2)

    asyncio.run(main())


# --- the telemetry log -------------------------------------------------------------------


def test_tlog_frames_are_stamped_in_big_endian_microseconds(tmp_path) -> None:
    path = tmp_path / "t.tlog"
    hb = _heartbeats(2)
    with Tlog(path) as log:
        log.write(hb[0], when=1_700_000_000.25)
        log.write(hb[1], when=1_700_000_001.5)
        assert path.read_bytes() == b""  # buffered until flushed
        log.flush()
        assert len(path.read_bytes()) == 2 * (8 + len(hb[0]))
    log.write(hb[0])
    assert log.dropped == 1 and log.frames == 2
    data = path.read_bytes()
    assert data[:8] == struct.pack(">Q", 1_700_000_000_250_000) and data[8:29] == hb[0]
    mlog = mavutil.mavlink_connection(str(path))
    got = [mlog.recv_match() for _ in range(3)]
    mlog.close()
    assert [m.custom_mode for m in got[:2]] == [0, 1] and got[2] is None
    assert [m._timestamp for m in got[:2]] == pytest.approx([1_700_000_000.25, 1_700_000_001.5])


@pytest.mark.integration
def test_tlog_of_a_flight_is_read_back_by_pymavlink(tmp_path) -> None:
    """One log shared by a UDP and a TCP connection to the same SITL."""
    path = tmp_path / "flight.tlog"

    async def main() -> tuple[int, int]:
        port = free_udp_base(1)
        log = Tlog(path)
        async with (
            _sitl("px4", port=port, tcp_port=0) as sitl,
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}"), tlog=log) as udp,
            Connection(_tcp(sitl), tlog=log) as tcp,
        ):
            await tcp.vehicles(2)
            vehicles = [Vehicle(ch) for ch in await udp.vehicles(2)]
            v = vehicles[0]
            await v.request_streams()
            await v.wait_ready(10.0)
            await v.takeoff(3.0)
            await v.start_velocity_control()
            v.send_velocity(1.5, 0.0, 0.0)
            await asyncio.sleep(0.3)
            await v.stop_velocity_control()
        log.close()
        frames = udp.counters.received + udp.counters.sent
        frames += tcp.counters.received + tcp.counters.sent
        return frames, log.frames

    t0 = time.time()
    expected, written = asyncio.run(main())
    t1 = time.time()
    assert written == expected  # every frame in and out of both connections
    mlog = mavutil.mavlink_connection(str(path))
    seen: dict[tuple[str, int], int] = {}
    setpoints = []
    stamps = []
    while (m := mlog.recv_match()) is not None:
        key = (m.get_type(), m.get_srcSystem())
        seen[key] = seen.get(key, 0) + 1
        stamps.append(m._timestamp)
        if key == ("SET_POSITION_TARGET_LOCAL_NED", 255):
            setpoints.append(m)
    mlog.close()
    assert sum(seen.values()) == written and "BAD_DATA" not in {k for k, _ in seen}
    assert seen[("HEARTBEAT", 1)] >= 2 and seen[("HEARTBEAT", 2)] >= 2
    assert seen[("HEARTBEAT", 255)] >= 2  # ours, on both links
    assert setpoints and all(s.target_system == 1 for s in setpoints)
    assert any(s.vx == pytest.approx(1.5) for s in setpoints)
    assert t0 - 1 <= min(stamps) and max(stamps) <= t1 + 1
