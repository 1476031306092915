"""RTK corrections on the bridge's side: fragmentation, framing, the rate limit, the
``rtk:`` section, the interface's events and the three kinds of source.

Fragments are decoded back with pymavlink and checked against the ``GPS_RTCM_DATA``
definition; frames are real RTCM 3 (``make_rtcm``: built bit by bit, parsed by pyrtcm).
"""

from __future__ import annotations

import asyncio
import base64
import os
import pty
import random
import tty
from collections import Counter

import pytest
from make_rtcm import SAMPLE, SAMPLE_GARBAGE, bits, epoch, frame, msg_msm4, stream
from pymavlink.dialects.v20 import common as mavlink
from pyrtcm import RTCMReader
from pyrtcm.rtcmhelpers import calc_crc24q

from swarmctl.mission.rtk import (
    CLI_PASSWORD_ENV,
    DEFAULT_BAUD,
    RtkSpec,
    parse_source,
    rtk_from_cli,
)
from swarmctl.rtk import fragments, framing
from swarmctl.rtk.fragments import FRAGMENT, Fragmenter, split
from swarmctl.rtk.interface import RtkInterface, RtkState
from swarmctl.rtk.limiter import TokenBucket
from swarmctl.rtk.sources import NtripSource, SerialSource, TcpSource, backoff
from swarmctl_sitl.rtk import RtcmReceiver


def blob(n: int, seed: int = 0) -> bytes:
    """``n`` bytes ending in a non-zero byte (so MAVLink 2 trims nothing)."""
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n - 1)) + b"\x01"


def wire(msgs) -> list[mavlink.MAVLink_message]:
    """Pack (unsigned MAVLink 2) and decode back, as a vehicle receives them."""
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    out = []
    for m in msgs:
        buf = m.pack(tx)
        got = rx.parse_buffer(buf)
        assert got is not None and len(got) == 1
        out.append(got[0])
    return out


def shape(msgs) -> list[tuple[bool, int, int, int]]:
    """(fragmented, fragment id, sequence id, len) of each message."""
    return [(bool(m.flags & 1), (m.flags >> 1) & 3, m.flags >> 3, m.len) for m in msgs]


# --- fragmentation, exactly as GPS_RTCM_DATA defines it ----------------------------------
@pytest.mark.parametrize(
    ("n", "lengths"),
    [
        (6, [[6]]),
        (179, [[179]]),
        (180, [[180]]),  # one full message, not fragmented
        (181, [[180, 1]]),
        (359, [[180, 179]]),
        (360, [[180, 180, 0]]),  # ends on a full fragment: an empty one closes it
        (540, [[180, 180, 180, 0]]),
        (541, [[180, 180, 180, 1]]),
        (720, [[180, 180, 180, 180]]),  # four full fragments close it by themselves
        (721, [[180, 180, 180, 180], [1]]),
        (900, [[180, 180, 180, 180], [180]]),
        (1029, [[180, 180, 180, 180], [180, 129]]),  # the longest RTCM 3 frame
    ],
)
def test_a_frame_splits_into_fragments_per_the_message_definition(n, lengths) -> None:
    assert split(n) == lengths
    data = blob(n, n)
    f = Fragmenter(sequence=30)  # runs over 31 → 0 on the longer ones
    msgs = wire(f.messages(data))
    expected = []
    for k, pieces in enumerate(lengths):
        seq = (30 + k) % 32
        for fid, size in enumerate(pieces):
            expected.append((len(pieces) > 1, fid if len(pieces) > 1 else 0, seq, size))
    assert shape(msgs) == expected
    assert b"".join(bytes(m.data[: m.len]) for m in msgs) == data
    assert all(len(m.data) == FRAGMENT for m in msgs)
    assert f.sequence == (30 + len(lengths)) % 32


def test_the_sequence_id_runs_on_mod_32_from_frame_to_frame() -> None:
    f = Fragmenter()
    seqs = [m.flags >> 3 for k in range(40) for m in f.messages(blob(200, k))[:1]]
    assert seqs == [k % 32 for k in range(40)]


def test_the_link_cost_is_the_packed_frame_length() -> None:
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    for n in (6, 180, 181, 360, 721, 1029):
        msgs = Fragmenter().messages(blob(n, n))
        packed = sum(len(m.pack(tx)) for m in msgs)
        assert fragments.cost(n) == packed, n
        assert fragments.cost(n, signed=True) == packed + 13 * len(msgs)


@pytest.mark.parametrize("n", [6, 180, 181, 360, 540, 720, 721, 900, 1029])
def test_the_stand_in_reassembles_what_the_bridge_fragments(n) -> None:
    """Bridge and stand-in agree, also on the edge cases (exact multiples, > 720 bytes)."""
    payload = blob(n - 6, n) if n > 6 else b""
    rtcm = frame(payload)
    assert len(rtcm) == n
    rx = RtcmReceiver()
    good = sum(
        rx.on_message(m.flags, bytes(m.data[: m.len]), 1.0)
        for m in wire(Fragmenter().messages(rtcm))
    )
    assert good == 1 and rx.fresh(1.0)
    assert rx.counters["discarded"] == 0


# --- framing -------------------------------------------------------------------------------
def test_framing_finds_every_generated_frame_and_pyrtcm_parses_them() -> None:
    frames = [f for k in range(3) for f in epoch(k)]
    found = framing.scan(b"".join(frames))
    assert found.frames == frames and found.skipped == 0 and found.bad_crc == 0
    kinds = [RTCMReader.parse(f).identity for f in found.frames]
    assert kinds == ["1005", "1074", "1084", "1094"] * 3
    assert all(framing.parse(f) is None for f in found.frames)
    assert [framing.message_type(f) for f in frames[:4]] == [1005, 1074, 1084, 1094]
    # Some are over 180 bytes: they are what gets fragmented.
    assert max(len(f) for f in frames) > FRAGMENT


@pytest.mark.parametrize("chunk", [1, 7, 181, 100_000])
def test_framing_skips_and_counts_garbage_whatever_the_chunks(chunk) -> None:
    data = stream(4)  # SAMPLE_GARBAGE after epoch 1
    framer = framing.RtcmFramer()
    out = []
    for k in range(0, len(data), chunk):
        out += framer.feed(data[k : k + chunk])
    assert out == [f for k in range(4) for f in epoch(k)]
    assert framer.skipped == len(SAMPLE_GARBAGE)
    assert not framer.buf


def test_a_corrupt_frame_is_rejected_by_its_crc_and_the_next_one_still_found() -> None:
    a, b, c = epoch(0)[:3]
    broken = bytearray(b)
    broken[40] ^= 0x10
    framer = framing.RtcmFramer()
    assert framer.feed(a + bytes(broken) + c) == [a, c]
    assert framer.bad_crc >= 1
    assert framer.skipped == len(b)  # every byte of the broken frame skipped, none of c


def test_framing_waits_for_a_frame_that_is_not_all_there() -> None:
    f = msg_msm4(1074, 0, 12, 2)
    framer = framing.RtcmFramer()
    assert framer.feed(f[:-1]) == []
    assert framer.feed(f[-1:]) == [f]
    assert framer.skipped == 0


def test_crc24q_is_pyrtcm_s_and_the_sample_is_the_generated_stream() -> None:
    rng = random.Random(1)
    for n in (0, 1, 3, 50, 1029):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert framing.crc24q(data) == calc_crc24q(data)
    assert SAMPLE.read_bytes() == stream(4)  # tests/make_rtcm.py wrote it
    assert len(framing.scan(SAMPLE.read_bytes()).frames) == 16


# --- the rate limit ------------------------------------------------------------------------
def test_the_bucket_passes_bursts_up_to_its_size_then_the_rate() -> None:
    b = TokenBucket(1000.0)
    assert b.take(600, 0.0)
    assert not b.take(600, 0.0)  # 400 left
    assert not b.take(600, 0.1)  # 500
    assert b.take(600, 0.2)  # 600
    # Non-essential frames leave half of the bucket to essential ones.
    b = TokenBucket(1000.0)
    assert not b.take(600, 0.0, essential=False)
    assert b.take(500, 0.0, essential=False)
    assert not b.take(10, 0.0, essential=False)
    assert b.take(500, 0.0)  # an observation may still use the rest


def test_the_bucket_holds_the_rate_over_time() -> None:
    b = TokenBucket(1000.0)
    sent = sum(300 for k in range(200) if b.take(300, k * 0.05))  # 6000 B/s offered for 10 s
    assert 9000 <= sent <= 1000 * 10 + 1000


def test_a_frame_larger_than_the_bucket_passes_only_when_it_is_full() -> None:
    b = TokenBucket(500.0)
    assert b.take(1029, 0.0)
    assert not b.take(1029, 1.0)  # refilling from debt
    assert b.take(1029, 3.5)


# --- the rtk: section --------------------------------------------------------------------
def test_sources_parse_in_every_documented_form() -> None:
    assert str(parse_source("tcp:127.0.0.1:2102")) == "tcp:127.0.0.1:2102"
    assert parse_source("serial:/dev/ttyUSB0").baud == DEFAULT_BAUD
    s = parse_source("serial:/dev/ttyACM0:57600")
    assert (s.device, s.baud) == ("/dev/ttyACM0", 57600)
    assert parse_source("serial:COM3").device == "COM3"
    n = parse_source("ntrip://pilot@caster.example.net/MOUNT1")
    assert (n.host, n.port, n.mountpoint, n.user) == ("caster.example.net", 2101, "MOUNT1", "pilot")
    assert parse_source("ntrip://caster:2102/M").port == 2102


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("udp:1.2.3.4:5", "tcp:HOST:PORT, serial:DEVICE"),
        ("tcp:host", "tcp:HOST:PORT"),
        ("tcp:host:70000", "port 70000"),
        ("ntrip://host/", "ntrip://"),
        ("ntrip://bob:secret@host/M", "no password in the NTRIP address"),
        ("serial:/dev/ttyS0:12", "baud rate 12"),
    ],
)
def test_a_bad_source_is_refused_with_the_allowed_forms(source, message) -> None:
    with pytest.raises(ValueError, match=message) as info:
        RtkSpec(source=source)
    assert "secret" not in str(info.value)  # a password never ends up in an error


def test_credentials_follow_the_mqtt_pattern(tmp_path, monkeypatch) -> None:
    (tmp_path / "pw").write_text("s3cret\n")
    spec = RtkSpec(source="ntrip://h/M", username="bob", password_file="pw")
    assert spec.password(tmp_path) == "s3cret" and spec.user == "bob"
    monkeypatch.setenv("NTRIP_PW", "envpw")
    assert RtkSpec(source="ntrip://bob@h/M", password_env="NTRIP_PW").password() == "envpw"
    with pytest.raises(ValueError, match="not both"):
        RtkSpec(source="ntrip://h/M", username="b", password_file="a", password_env="b")
    with pytest.raises(ValueError, match="needs a 'username'"):
        RtkSpec(source="ntrip://h/M", password_env="X")
    with pytest.raises(ValueError, match="ntrip:// source only"):
        RtkSpec(source="tcp:h:1", username="bob")
    with pytest.raises(ValueError, match="is not set"):
        RtkSpec(source="ntrip://bob@h/M", password_env="SWARMCTL_NO_SUCH_VAR").password()
    with pytest.raises(ValueError, match="cannot read"):
        RtkSpec(source="ntrip://bob@h/M", password_file="missing").password(tmp_path)


def test_the_cli_form_takes_an_ntrip_password_from_the_environment() -> None:
    assert rtk_from_cli("ntrip://bob@h/M").password_env == CLI_PASSWORD_ENV
    assert rtk_from_cli("tcp:127.0.0.1:2102").password_env is None
    assert rtk_from_cli("tcp:127.0.0.1:2102").rate_limit == 2000.0
    with pytest.raises(ValueError, match="not an RTCM source"):
        rtk_from_cli("nonsense")


# --- the interface, on a port that records what it is given ---------------------------
class FakePort:
    networks = ["1"]

    def __init__(self) -> None:
        self.sent: list[mavlink.MAVLink_message] = []
        self.notes: list[tuple[str, str, str, dict]] = []
        self.reports: dict[str, dict] = {}

    def broadcast(self, msg) -> int:
        self.sent.append(msg)
        return 1

    def signing_key(self, network: str) -> None:
        return None

    def note(self, kind: str, message: str, level: str = "info", **data) -> None:
        self.notes.append((kind, message, level, data))

    def report(self, name: str, figures: dict) -> None:
        self.reports[name] = figures


def interface(**spec) -> tuple[RtkInterface, FakePort, list[float]]:
    port = FakePort()
    now = [0.0]
    iface = RtkInterface(port, RtkSpec(source="tcp:127.0.0.1:9", **spec), clock=lambda: now[0])
    return iface, port, now


def test_every_good_frame_goes_out_fragmented_and_reassembles_at_a_vehicle() -> None:
    iface, port, now = interface()
    data = stream(3)
    for k in range(0, len(data), 50):
        now[0] = k / 1000  # 1000 B/s: within the rate limit
        iface.on_bytes(data[k : k + 50])
    rx = RtcmReceiver()
    good = sum(rx.on_message(m.flags, bytes(m.data[: m.len]), 0.0) for m in wire(port.sent))
    assert good == 12 == iface.counters["messages"] == iface.counters["sent"]
    assert iface.counters["fragments"] == len(port.sent) > 12  # some were fragmented
    assert iface.counters["skipped"] == len(SAMPLE_GARBAGE)
    assert iface.state is RtkState.FRESH
    figures = iface.figures()
    assert figures["types"] == {"1005": 3, "1074": 3, "1084": 3, "1094": 3}
    assert figures["age"] == 0.0 and figures["rate"] > 0


def test_over_the_limit_observations_are_kept_and_the_rest_dropped_first() -> None:
    eph = frame(bits([(12, 1019)]) + bytes(59))  # a GPS ephemeris (all zeros), 81 B a link
    obs = msg_msm4(1074, 0, 12, 2)  # 230 B a link

    def run(rate: float) -> tuple[Counter, RtkInterface]:
        iface, port, now = interface(rate_limit=rate)
        sent: Counter = Counter()
        for k in range(20):  # one epoch a second: the observations, then the ephemeris
            now[0] = k * 1.0
            for f in (obs, eph):
                before = len(port.sent)
                iface.on_bytes(f)
                if len(port.sent) > before:
                    sent[framing.message_type(f)] += 1
        return sent, iface

    roomy, _ = run(2000.0)
    assert roomy == {1074: 20, 1019: 20}
    # 600 B/s: the ephemeris would fit in what the observations leave (370 B), but not
    # above the reserve (300 B): it is dropped, every observation goes.
    tight, iface = run(600.0)
    assert tight == {1074: 20}
    assert iface.counters["dropped"] == 20


def test_a_lost_source_and_stale_corrections_are_events_not_errors() -> None:
    iface, port, now = interface(stale_after=2.0)
    iface.on_state(False, "Connection refused")
    iface.on_state(False, "Connection refused")  # the same failure again: told once
    iface.on_state(True, "connected to tcp:127.0.0.1:9")
    iface.on_bytes(b"".join(epoch(0)))
    now[0] = 1.0
    iface.check_stale()
    assert iface.state is RtkState.FRESH
    now[0] = 3.5
    iface.check_stale()
    assert iface.state is RtkState.LOST
    now[0] = 4.0
    iface.on_bytes(b"".join(epoch(1)))
    iface.on_state(False, "closed by the other end")
    states = [d.get("state") for kind, _, _, d in port.notes if kind == "rtk"]
    assert states == ["unreachable", "connected", "fresh", "lost", "fresh", "lost"]
    levels = [level for _, _, level, _ in port.notes]
    assert levels == ["warning", "info", "info", "warning", "info", "warning"]
    assert "after 0.5 s" in port.notes[4][1]
    assert "closed by the other end" in port.notes[5][1]


def test_bad_frames_are_counted_and_not_sent() -> None:
    iface, port, _ = interface()
    f = bytearray(msg_msm4(1074, 0, 12, 2))
    f[30] ^= 1
    iface.on_bytes(bytes(f))
    assert not port.sent and iface.counters["bad"] >= 1 and iface.state is RtkState.WAITING


# --- sources: real sockets and a pseudo-terminal on this machine ---------------------------
def test_backoff_doubles_and_is_capped() -> None:
    assert [backoff(k, 0.5, 4.0) for k in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]


async def _collect(source, until, timeout: float = 5.0):
    """Run ``source`` until ``until(chunks, states)``; returns (bytes, states)."""
    chunks: list[bytes] = []
    states: list[tuple[bool, str]] = []
    task = asyncio.create_task(source.run(chunks.append, lambda up, d: states.append((up, d))))
    try:
        end = asyncio.get_running_loop().time() + timeout
        while not until(b"".join(chunks), states):
            assert asyncio.get_running_loop().time() < end, states
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    return b"".join(chunks), states


def test_a_tcp_source_reads_and_reconnects_after_the_server_closes() -> None:
    data = stream(2, garbage_after=None)

    async def main() -> None:
        served = []

        async def serve(reader, writer) -> None:
            served.append(1)
            writer.write(data)
            await writer.drain()
            writer.close()  # the base closes: the source must come back by itself

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        src = TcpSource(parse_source(f"tcp:127.0.0.1:{port}"), 0.05, 0.1, idle=5.0)
        got, states = await _collect(src, lambda b, s: len(b) >= 2 * len(data))
        server.close()
        assert got[: len(data)] == data
        assert len(served) >= 2
        assert states[0] == (True, f"connected to tcp:127.0.0.1:{port}")
        assert (False, "closed by the other end") in states

    asyncio.run(main())


def test_a_tcp_source_that_cannot_connect_says_why_and_keeps_trying() -> None:
    async def main() -> None:
        server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        server.close()
        await server.wait_closed()  # nothing listens there now
        src = TcpSource(parse_source(f"tcp:127.0.0.1:{port}"), 0.02, 0.05, idle=5.0)
        _, states = await _collect(src, lambda b, s: len(s) >= 3)
        assert all(not up and "refused" in why.lower() for up, why in states)

    asyncio.run(main())


@pytest.mark.realtime  # the source reads in a thread of its own, on the wall's clock
def test_a_serial_source_reads_a_pseudo_terminal() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    data = stream(2)

    async def main() -> None:
        src = SerialSource(parse_source(f"serial:{name}:115200"), 0.05, 0.1, idle=5.0)

        async def write() -> None:
            await asyncio.sleep(0.2)
            os.write(master, data)

        writer = asyncio.create_task(write())
        got, states = await _collect(src, lambda b, s: len(b) >= len(data))
        await writer
        assert got == data
        assert states[0][0] is True and name in states[0][1]

    try:
        asyncio.run(main())
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.realtime  # the source reads in a thread of its own, on the wall's clock
def test_a_serial_source_that_is_not_there_keeps_trying() -> None:
    src = SerialSource(parse_source("serial:/dev/swarmctl-no-such-tty"), 0.02, 0.05, idle=5.0)
    _, states = asyncio.run(_collect(src, lambda b, s: len(s) >= 2))
    assert all(not up and "cannot open" in why for up, why in states)


class Caster:
    """A minimal NTRIP 2 caster on 127.0.0.1: one mountpoint, Basic authentication."""

    def __init__(self, mount: str, user: str, password: str, data: bytes) -> None:
        self.mount, self.data = mount, data
        self.auth = base64.b64encode(f"{user}:{password}".encode()).decode()
        self.requests: list[str] = []
        self.writers: list[asyncio.StreamWriter] = []

    async def serve(self, reader, writer) -> None:
        self.writers.append(writer)
        head = (await reader.readuntil(b"\r\n\r\n")).decode()
        self.requests.append(head)
        if f"GET /{self.mount} " not in head:
            writer.write(b"HTTP/1.1 404 Not Found\r\n\r\n")
        elif f"Authorization: Basic {self.auth}" not in head:
            writer.write(b"HTTP/1.1 401 Unauthorized\r\n\r\n")
        else:
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: gnss/data\r\n\r\n")
            await writer.drain()
            for _ in range(200):  # the client drops its first reads: keep sending
                writer.write(self.data)
                await writer.drain()
                await asyncio.sleep(0.02)
        await writer.drain()
        writer.close()


@pytest.mark.realtime  # the source reads in a thread of its own, on the wall's clock
def test_an_ntrip_source_logs_in_to_the_mountpoint_and_streams() -> None:
    data = b"".join(epoch(0))

    async def main() -> None:
        caster = Caster("MP1", "bob", "s3cret", data)
        server = await asyncio.start_server(caster.serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        src = NtripSource(
            parse_source(f"ntrip://127.0.0.1:{port}/MP1"), 0.05, 0.1, 5.0, "bob", "s3cret"
        )
        got, states = await _collect(src, lambda b, s: len(framing.scan(b).frames) >= 8)
        for w in caster.writers:
            w.close()
        server.close()
        # The client drops its first reads; what it hands on are whole frames of the stream.
        assert set(framing.scan(got).frames) <= set(epoch(0))
        assert framing.scan(got).skipped == 0
        assert states[0] == (True, f"streaming from ntrip://127.0.0.1:{port}/MP1")
        assert "Ntrip-Version: Ntrip/2.0" in caster.requests[0]

    asyncio.run(main())


@pytest.mark.realtime  # the source reads in a thread of its own, on the wall's clock
def test_an_ntrip_caster_that_refuses_the_password_is_a_lost_source_with_the_reason() -> None:
    async def main() -> None:
        caster = Caster("MP1", "bob", "s3cret", b"")
        server = await asyncio.start_server(caster.serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        src = NtripSource(
            parse_source(f"ntrip://127.0.0.1:{port}/MP1"), 0.05, 0.1, 5.0, "bob", "wrong"
        )
        _, states = await _collect(src, lambda b, s: len(s) >= 2)
        server.close()
        assert all(not up for up, _ in states)
        assert "401" in states[0][1]

    asyncio.run(main())


def test_the_vehicles_fix_types_are_read_from_their_gps_raw_int_frames() -> None:
    from swarmctl.rtk.interface import fix_type

    iface, _, _ = interface()
    for sysid, fix in ((1, 6), (2, 5), (3, 3)):
        tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        m = mavlink.MAVLink_gps_raw_int_message(0, fix, 1, 2, 3, 80, 120, 0, 65535, 12)
        frame = m.pack(tx)
        assert fix_type(frame) == fix
        iface.on_vehicle_frame("1", frame)
    # MAVLink 1 too; other messages are not GPS_RAW_INT.
    from pymavlink.dialects.v10 import common as mavlink1

    tx1 = mavlink1.MAVLink(None, srcSystem=4, srcComponent=1)
    v1 = mavlink1.MAVLink_gps_raw_int_message(0, 6, 1, 2, 3, 80, 120, 0, 65535, 12).pack(tx1)
    assert v1[0] == 0xFE and fix_type(v1) == 6
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(tx)
    assert fix_type(hb) is None
    iface.on_vehicle_frame("1", v1)
    f = iface.figures()
    assert (f["rtk_fixed"], f["rtk_float"], f["vehicles"]) == (2, 1, 4)
