"""Several MAVLink networks from one stand-in: own ports, the same sysids, no cross-talk.

Real UDP on 127.0.0.1 against the real stand-in (``SitlNetworks`` in-process, and the
command line as a process), frames parsed with pymavlink. Also: PX4's recorded unasked
streams with the fast boot (``px4_streams``), and the array-built position streams
being byte for byte the per-message ones.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from udp_ports import bind_consecutive
from waiting import sim_wait, until

from swarmctl_sitl import telemetry as tm
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.link import Link
from swarmctl_sitl.networks import (
    SitlNetworks,
    default_stride,
    network_config,
    network_configs,
)
from swarmctl_sitl.server import Sitl

pytestmark = pytest.mark.integration

M = mavlink
ROOT = Path(__file__).resolve().parent.parent


class Client(asyncio.DatagramProtocol):
    """Everything heard on one port: messages by (sysid, type), and who sent them."""

    def __init__(self) -> None:
        self.parser = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
        self.parser.robust_parsing = True
        self.mav = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
        self.seen: dict[tuple[int, str], list] = defaultdict(list)
        self.sources: set = set()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.sources.add(addr[:2])
        for m in self.parser.parse_buffer(data) or []:
            self.seen[(m.get_srcSystem(), m.get_type())].append(m)

    def sysids(self) -> set[int]:
        return {s for s, _kind in self.seen}

    def count(self, sysid: int, kind: str) -> int:
        return len(self.seen.get((sysid, kind), []))

    def send(self, msg, to) -> None:
        self.transport.sendto(msg.pack(self.mav), to)


async def _clients(n: int) -> tuple[list[Client], int]:
    loop = asyncio.get_running_loop()
    socks = bind_consecutive(n)
    base = socks[0].getsockname()[1]
    clients = []
    for s in socks:
        _t, c = await loop.create_datagram_endpoint(Client, sock=s)
        clients.append(c)
    return clients, base


def _config(base: int, count: int = 3, **kw) -> SitlConfig:
    return SitlConfig(
        count=count,
        layout="shared",
        shared_port=base,
        speedup=4.0,
        ready_after=0.2,
        coalesce=True,
        **kw,
    )


def test_port_rule() -> None:
    shared = SitlConfig(count=250, layout="shared", shared_port=14550, tcp_port=5760)
    assert default_stride(shared) == 1
    n2 = network_config(shared, 2)
    assert (n2.shared_port, n2.shared_bind, n2.tcp_port, n2.seed) == (14552, 0, 5762, 2)
    assert n2.sysids == shared.sysids and n2.count == 250
    assert n2.home[0] > shared.home[0]  # its grid lies north of network 0's
    px4 = SitlConfig(count=4)
    n1 = network_config(px4, 1)
    assert (n1.api_port, n1.gcs_port, n1.api_bind, n1.gcs_bind) == (15540, 15550, 15580, 19570)
    ardu = SitlConfig(count=4, autopilot="ardupilot")
    assert network_config(ardu, 1).ardupilot_port == 14550 + 10 * 4  # continues network 0
    assert network_config(px4, 3, stride=7).api_port == 14540 + 21
    assert network_config(px4, 0) is px4
    network_configs(SitlConfig(count=254), 4)  # PX4's ports: 4 networks of 254 fit
    with pytest.raises(ValueError, match="share ports"):
        network_configs(SitlConfig(count=254), 5)  # network 4's API ports hit 0's GCS binds
    with pytest.raises(ValueError, match="share ports"):
        network_configs(shared, 2, stride=0)


def test_two_networks_same_sysids_own_ports() -> None:
    asyncio.run(_two_networks_same_sysids_own_ports())


async def _two_networks_same_sysids_own_ports() -> None:
    (c0, c1), base = await _clients(2)
    async with SitlNetworks(_config(base), networks=2) as nets:
        assert [s.cfg.shared_port for s in nets] == [base, base + 1]
        await until(
            lambda: all(
                c.count(s, "GLOBAL_POSITION_INT") >= 3 for c in (c0, c1) for s in (1, 2, 3)
            ),
            10,
            "positions of every vehicle on both ports",
        )
        # Each port hears exactly its network: the same system ids, from its own socket.
        assert c0.sysids() == c1.sysids() == {1, 2, 3}
        assert c0.sources == {nets[0].links[0].bind}
        assert c1.sources == {nets[1].links[0].bind}
        assert nets[0].links[0].bind != nets[1].links[0].bind
        # Different vehicles: network 1's grid of homes lies north of network 0's.
        lat0 = c0.seen[(1, "GLOBAL_POSITION_INT")][-1].lat
        lat1 = c1.seen[(1, "GLOBAL_POSITION_INT")][-1].lat
        assert lat1 > lat0 + 50  # > 5 mm; the grids are metres apart
    for c in (c0, c1):
        c.transport.close()


def test_commands_reach_only_their_network() -> None:
    asyncio.run(_commands_reach_only_their_network())


async def _commands_reach_only_their_network() -> None:
    (c0, c1), base = await _clients(2)
    async with SitlNetworks(_config(base), networks=2) as nets:
        n0, n1 = nets[0], nets[1]
        await until(lambda: c0.count(1, "HEARTBEAT") and c1.count(1, "HEARTBEAT"), 10, "heartbeats")
        await sim_wait(n0, 0.3)  # past ready_after: armable
        to0 = n0.links[0].bind
        c0.send(
            M.MAVLink_command_long_message(
                1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            ),
            to0,
        )
        c0.send(
            M.MAVLink_command_long_message(
                1,
                1,
                M.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                M.MAVLINK_MSG_ID_ATTITUDE,
                -1,
                0,
                0,
                0,
                0,
                0,
            ),
            to0,
        )
        await until(lambda: c0.count(1, "COMMAND_ACK") >= 2, 10, "two acks from network 0")
        assert all(a.result == M.MAV_RESULT_ACCEPTED for a in c0.seen[(1, "COMMAND_ACK")])
        assert n0.by_sysid[1].armed
        assert not n0.by_sysid[2].armed
        assert not n1.by_sysid[1].armed  # the same sysid on the other network: untouched
        assert c1.count(1, "COMMAND_ACK") == 0
        # Network 0's sysid 1 stopped ATTITUDE; network 1's sysid 1 (and 0's sysid 2) did not.
        await sim_wait(n0, 0.1)
        a0, a1, a2 = c0.count(1, "ATTITUDE"), c1.count(1, "ATTITUDE"), c0.count(2, "ATTITUDE")
        await sim_wait(n0, 1.0)
        assert c0.count(1, "ATTITUDE") == a0
        assert c1.count(1, "ATTITUDE") >= a1 + 5
        assert c0.count(2, "ATTITUDE") >= a2 + 5
        hb = c0.seen[(1, "HEARTBEAT")][-1]
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert not c1.seen[(1, "HEARTBEAT")][-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    for c in (c0, c1):
        c.transport.close()


def test_px4_recorded_streams_with_fast_boot() -> None:
    asyncio.run(_px4_recorded_streams_with_fast_boot())


async def _px4_recorded_streams_with_fast_boot() -> None:
    assert SitlConfig(boot="fast").px4_streams == "minimal"
    assert SitlConfig().px4_streams == "recorded"
    with pytest.raises(ValueError):
        SitlConfig(px4_streams="some")
    (c,), base = await _clients(1)
    async with Sitl(_config(base, count=1, boot="fast", px4_streams="recorded")) as sitl:
        await sim_wait(sitl, 2.6)  # HOME_POSITION is 0.5 Hz and waits for the home
        names = {kind for _s, kind in c.seen}
        recorded = {M.mavlink_map[m].msgname for m in tm.PX4_RECORDED_RATES}
        assert recorded <= names, recorded - names
        assert sitl.vehicles[0].ready(sitl.sim_time)  # the fast boot: armable at 0.2 s
        # A bridge turns what it does not need off (the stand-in honours it).
        imu = c.count(1, "HIGHRES_IMU")
        assert imu >= 50  # 50 Hz
        c.send(
            M.MAVLink_command_long_message(
                1,
                1,
                M.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                M.MAVLINK_MSG_ID_HIGHRES_IMU,
                -1,
                0,
                0,
                0,
                0,
                0,
            ),
            sitl.links[0].bind,
        )
        await until(lambda: c.count(1, "COMMAND_ACK"), 10, "ack")
        imu = c.count(1, "HIGHRES_IMU")
        await sim_wait(sitl, 0.5)
        assert c.count(1, "HIGHRES_IMU") == imu
    c.transport.close()
    minimal = Sitl(SitlConfig(count=1, boot="fast"))
    assert not np.isfinite(minimal.interval_table[0, tm.COLUMN[M.MAVLINK_MSG_ID_HIGHRES_IMU]])


class _Capture(Link):
    def send_bytes(self, buf: bytes) -> None:
        self.out.append(bytes(buf))


def _captured(fast: bool, **kw) -> tuple[Sitl, list[bytes]]:
    sitl = Sitl(SitlConfig(**kw))
    sitl.fast_telemetry = fast
    link = _Capture("shared", ("127.0.0.1", 0), None, sitl._on_message)
    link.out = []
    for v in sitl.vehicles:
        sitl.links_of[v.sysid].append(link)
    return sitl, link.out


@pytest.mark.parametrize(
    "kw",
    [
        {"count": 40, "boot": "fast", "position_rate": 10},
        {"count": 20, "boot": "realistic"},
        {"count": 12, "autopilot": "ardupilot", "boot": "fast"},
    ],
)
def test_array_built_streams_are_the_same_bytes(kw: dict) -> None:
    a, out_a = _captured(True, **kw)
    b, out_b = _captured(False, **kw)
    for s in (a, b):
        if kw.get("autopilot") == "ardupilot":
            for v in s.vehicles:
                for m in (33, 32, 30):
                    s.set_stream(v, m, 0.1)
        s.vehicles[3].faults.loss = 0.5  # a faulty vehicle takes the per-message path
    rng = np.random.default_rng(3)
    for step in range(300):
        if step % 20 == 0:
            n = a.fleet.n
            pos, vel = rng.normal(0, 50, (n, 3)), rng.normal(0, 10, (n, 3))
            yaw, rate = rng.uniform(-20, 20, n), rng.normal(0, 1, n)
            if step == 200:
                vel[0, 0], pos[1, 1] = 1e5, np.nan  # out of range: as the per-message path
            for s in (a, b):
                s.fleet.pos[:], s.fleet.vel[:] = pos, vel
                s.fleet.yaw[:], s.fleet.yaw_rate[:] = yaw, rate
        for s in (a, b):
            s.step(0.02)
            s.send_due_telemetry()

    def by_vehicle(out: list[bytes]) -> dict[int, list[bytes]]:
        d: dict[int, list[bytes]] = defaultdict(list)
        for f in out:
            if f[7] != M.MAVLINK_MSG_ID_SYSTEM_TIME:  # carries wall time
                d[f[5]].append(f)
        return d

    assert len(out_a) == len(out_b) > 1000
    assert by_vehicle(out_a) == by_vehicle(out_b)
    assert a.telemetry_errors == b.telemetry_errors > 0


def _wait_lines(proc: subprocess.Popen, pred, timeout: float) -> list[str]:
    lines: list[str] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip())
        if pred(lines):
            return lines
    raise AssertionError(f"not printed in {timeout} s: {lines}")


def _heard(socks: list[socket.socket], seconds: float) -> list[set[int]]:
    parsers = [M.MAVLink(None) for _ in socks]
    heard: list[set[int]] = [set() for _ in socks]
    end = time.monotonic() + seconds
    for s in socks:
        s.settimeout(0.05)
    while time.monotonic() < end and not all(len(h) >= 2 for h in heard):
        for s, p, h in zip(socks, parsers, heard, strict=True):
            try:
                data = s.recv(4096)
            except TimeoutError:
                continue
            for m in p.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT":
                    h.add(m.get_srcSystem())
    return heard


@pytest.mark.parametrize("processes", [False, True])
def test_cli_serves_and_prints_each_network(processes: bool) -> None:
    socks = bind_consecutive(2)
    base = socks[0].getsockname()[1]
    args = ["--networks", "2", "--count", "2", "--layout", "shared", "--shared-port", str(base)]
    args += ["--boot", "fast", "--speedup", "4"] + (["--processes"] if processes else [])
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl_sitl", *args],
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = _wait_lines(
            proc,
            lambda ls: (
                sum(" network " in x and "sysids" in x for x in ls) == 2
                and sum("sysid 2:" in x for x in ls) == 2
            ),
            20,
        )
        heard = _heard(socks, 10)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
        for s in socks:
            s.close()
    text = "\n".join(lines)
    assert lines[0].startswith("SITL: 2 networks")
    for j in (0, 1):
        net = next(x for x in lines if f"network {j}: sysids 1..2:" in x)
        assert net.endswith(f"-> 127.0.0.1:{base + j}"), text
    assert heard == [{1, 2}, {1, 2}], text
    assert proc.returncode == 0, text + out


def test_cli_many_vehicles_one_line_per_network() -> None:
    socks = bind_consecutive(3)
    base = socks[0].getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl_sitl", "--networks", "3", "--count", "100"]
        + ["--layout", "shared", "--shared-port", str(base), "--boot", "fast"],
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = _wait_lines(proc, lambda ls: any("network 2: sysids" in x for x in ls), 20)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=20)
        for s in socks:
            s.close()
    assert lines[0] == "SITL: 3 networks of 100 px4 vehicles, speedup 1.0"
    assert len(lines) == 4 and "sysids 1..100" in lines[3], lines


def test_an_overloaded_stand_in_drains_its_socket_in_one_go() -> None:
    """asyncio reads one datagram per socket per turn of the loop; an overloaded
    stand-in's turn is a whole physics budget. ``Link.drain`` reads every waiting
    datagram at once, each handled as ``datagram_received`` would."""

    async def main() -> None:
        got: list[int] = []
        sitl_side = Link("drain", ("127.0.0.1", 0), None, lambda _l, m, _a: got.append(m.get_seq()))
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: sitl_side, local_addr=("127.0.0.1", 0))
        port = sitl_side.transport.get_extra_info("sockname")[1]
        gcs = mavlink.MAVLink(None, 255, 190)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(200):
                hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
                s.sendto(bytes(hb.pack(gcs)), ("127.0.0.1", port))
                gcs.seq = (gcs.seq + 1) & 0xFF
            time.sleep(0.05)  # all queued in the kernel; the event loop has not run
            assert sitl_side.drain() == 200
        assert got == [k & 0xFF for k in range(200)]
        assert sitl_side.counters.received == 200 and sitl_side.drain() == 0
        sitl_side.close()

    asyncio.run(main())
