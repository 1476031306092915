"""A small asyncio MAVLink 2 client for the SITL tests: real UDP on 127.0.0.1, pymavlink.

The SITL runs in-process (``async with run_sitl(...) as h``) so tests can read ground
truth from ``h.sitl`` while they talk to it over UDP. Waits are bounded in *simulated*
time (``h.sitl.sim_time``) with a loose wall-clock cap, so results do not depend on how
fast the machine is.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.fastpath import VELOCITY_MASK
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

M = mavlink
Message = mavlink.MAVLink_message
Address = tuple[str, int]
Predicate = Callable[[Message], bool]

GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER
#: SET_POSITION_TARGET type masks: velocity only (the bridge's own, as a real ArduCopter
#: SITL flew with here), position only, and position with a yaw setpoint.
POSITION_MASK = 0x0DF8
POSITION_YAW_MASK = 0x09F8
FORCE_MAGIC = 21196


class Client(asyncio.DatagramProtocol):
    """A GCS/offboard endpoint: one UDP socket, every message received kept in ``inbox``."""

    def __init__(self, sysid: int = GCS_SYSID, compid: int = GCS_COMPID) -> None:
        self.encoder = mavlink.MAVLink(None, sysid, compid)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.inbox: list[tuple[Address, Message]] = []
        self.peers: dict[int, Address] = {}  # vehicle sysid → where its datagrams come from
        self.transport: asyncio.DatagramTransport | None = None
        self.arrived = asyncio.Event()

    @classmethod
    async def open(cls, port: int = 0) -> Client:
        loop = asyncio.get_running_loop()
        client = cls()
        await loop.create_datagram_endpoint(lambda: client, local_addr=("127.0.0.1", port))
        return client

    @property
    def port(self) -> int:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[1]

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Address) -> None:
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.peers[m.get_srcSystem()] = addr
            self.inbox.append((addr, m))
        self.arrived.set()

    def error_received(self, exc: Exception) -> None:
        pass

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def send(self, msg: Message, to: int | Address) -> None:
        """Send to a vehicle (by the sysid it was heard from) or to an address."""
        addr = self.peers[to] if isinstance(to, int) else to
        buf = msg.pack(self.encoder)
        self.encoder.seq = (self.encoder.seq + 1) % 256
        assert self.transport is not None
        self.transport.sendto(buf, addr)


@dataclass
class Harness:
    """The running SITL and a client connected to it."""

    sitl: Sitl
    client: Client
    #: Address datagrams for vehicle ``sysid`` go to (a shared socket serves several).
    routes: dict[int, Address] = field(default_factory=dict)

    @property
    def t(self) -> float:
        return self.sitl.sim_time

    @property
    def speedup(self) -> float:
        return self.sitl.cfg.speedup

    def vehicle(self, sysid: int = 1):
        return self.sitl.by_sysid[sysid]

    def mark(self) -> int:
        """Index into the inbox: wait/collect ``since`` it see only later messages."""
        return len(self.client.inbox)

    def send(self, msg: Message, sysid: int = 1) -> None:
        self.client.send(msg, self.routes.get(sysid) or sysid)

    # --- waiting (simulated time, with a loose wall-clock cap) -------------------------
    async def sleep(self, sim_seconds: float) -> None:
        """Sleep until ``sim_seconds`` of simulated time have passed."""
        end = self.t + sim_seconds
        wall_cap = asyncio.get_running_loop().time() + sim_seconds / self.speedup * 5 + 5
        while self.t < end:
            assert asyncio.get_running_loop().time() < wall_cap, "simulation stalled"
            await asyncio.sleep(min(0.01, max(0.001, (end - self.t) / self.speedup)))

    async def until(self, cond: Callable[[], bool], timeout: float, what: str = "") -> float:
        """Poll ``cond`` (ground truth) until true; returns the simulated time it became true."""
        end = self.t + timeout
        wall_cap = asyncio.get_running_loop().time() + timeout / self.speedup * 5 + 5
        while not cond():
            if self.t > end or asyncio.get_running_loop().time() > wall_cap:
                raise AssertionError(f"not within {timeout} s simulated: {what}")
            await asyncio.sleep(0.002)
        return self.t

    async def wait(
        self,
        kind: str,
        pred: Predicate | None = None,
        timeout: float = 5.0,
        since: int | None = None,
        sysid: int | None = None,
    ) -> Message:
        """The first message of type ``kind`` (from ``sysid``) matching ``pred`` after ``since``."""
        k = self.mark() if since is None else since
        end = self.t + timeout
        wall_cap = asyncio.get_running_loop().time() + timeout / self.speedup * 5 + 5
        while True:
            inbox = self.client.inbox
            while k < len(inbox):
                m = inbox[k][1]
                k += 1
                if m.get_type() != kind:
                    continue
                if sysid is not None and m.get_srcSystem() != sysid:
                    continue
                if pred is None or pred(m):
                    return m
            if self.t > end or asyncio.get_running_loop().time() > wall_cap:
                raise AssertionError(f"no {kind} matching within {timeout} s simulated")
            self.client.arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.client.arrived.wait(), 0.02)

    def received(self, kind: str | None = None, since: int = 0, sysid: int | None = None):
        return [
            m
            for _, m in self.client.inbox[since:]
            if (kind is None or m.get_type() == kind)
            and (sysid is None or m.get_srcSystem() == sysid)
        ]

    async def collect(self, kind: str, sim_seconds: float, sysid: int | None = None):
        """Every ``kind`` message that arrives during the next ``sim_seconds``."""
        k = self.mark()
        await self.sleep(sim_seconds)
        return self.received(kind, k, sysid)

    # --- commands ---------------------------------------------------------------------
    async def command(
        self, cmd: int, *params: float, sysid: int = 1, timeout: float = 3.0, target: int = -1
    ) -> Message:
        """COMMAND_LONG to ``sysid`` (target_system ``target`` if given); returns its ACK."""
        p = [*params] + [0.0] * (7 - len(params))
        k = self.mark()
        tgt = sysid if target < 0 else target
        self.send(M.MAVLink_command_long_message(tgt, 1, cmd, 0, *p), sysid)
        return await self.wait(
            "COMMAND_ACK", lambda a: a.command == cmd, timeout, since=k, sysid=sysid
        )

    async def command_int(
        self, cmd: int, *params: float, x: int = 0, y: int = 0, z: float = 0.0, sysid: int = 1
    ) -> Message:
        p = [*params] + [0.0] * (4 - len(params))
        k = self.mark()
        self.send(
            M.MAVLink_command_int_message(sysid, 1, M.MAV_FRAME_GLOBAL, cmd, 0, 0, *p, x, y, z),
            sysid,
        )
        return await self.wait("COMMAND_ACK", lambda a: a.command == cmd, since=k, sysid=sysid)

    async def arm(self, force: bool = False, sysid: int = 1) -> Message:
        return await self.command(
            M.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC if force else 0, sysid=sysid
        )

    async def disarm(self, force: bool = False, sysid: int = 1) -> Message:
        return await self.command(
            M.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC if force else 0, sysid=sysid
        )

    async def set_mode(self, main: int, sub: int = 0, sysid: int = 1) -> Message:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle(sysid).armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return await self.command(M.MAV_CMD_DO_SET_MODE, base, main, sub, sysid=sysid)

    async def set_param(
        self, name: str, value: float, ptype: int = M.MAV_PARAM_TYPE_REAL32, sysid: int = 1
    ) -> Message:
        """PARAM_SET encoded as the autopilot expects; returns the PARAM_VALUE echo."""
        bytewise = self.sitl.cfg.autopilot == "px4"
        wire = encode_param(value, ptype, bytewise)
        k = self.mark()
        self.send(M.MAVLink_param_set_message(sysid, 1, name.encode(), wire, ptype), sysid)
        return await self.wait("PARAM_VALUE", lambda m: m.param_id == name, since=k, sysid=sysid)

    def stream(self, make: Callable[[], Message], rate: float, sysid: int = 1) -> asyncio.Task:
        """Send ``make()`` at ``rate`` Hz of simulated time until the task is cancelled."""

        async def run() -> None:
            while True:
                self.send(make(), sysid)
                await self.sleep(1.0 / rate)

        return asyncio.create_task(run())

    # --- telemetry ---------------------------------------------------------------------
    async def heartbeat(self, pred: Predicate | None = None, sysid: int = 1, timeout: float = 3.0):
        return await self.wait("HEARTBEAT", pred, timeout, sysid=sysid)

    async def position(self, sysid: int = 1, timeout: float = 3.0) -> Message:
        """The next GLOBAL_POSITION_INT of ``sysid``."""
        return await self.wait("GLOBAL_POSITION_INT", None, timeout, sysid=sysid)

    def ned(self, gp: Message, sysid: int = 1) -> tuple[float, float, float]:
        """NED metres of a GLOBAL_POSITION_INT from the vehicle's home."""
        home = self.sitl.homes[self.vehicle(sysid).index]
        n, e, d = pymap3d.geodetic2ned(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000, *home)
        return float(n), float(e), float(d)


def encode_param(value: float, ptype: int, bytewise: bool) -> float:
    """A parameter value as PARAM_SET carries it (PX4: integers bytewise; ArduPilot: cast)."""
    if bytewise and ptype == M.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_param(wire: float, ptype: int, bytewise: bool) -> float:
    if bytewise and ptype == M.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def velocity_ned(
    vn: float, ve: float, vd: float, frame: int = M.MAV_FRAME_LOCAL_NED, sysid: int = 1
) -> Callable[[], Message]:
    """A factory of velocity-only SET_POSITION_TARGET_LOCAL_NED (type mask 0x0DC7)."""
    return lambda: M.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, frame, VELOCITY_MASK, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
    )


def position_ned(
    n: float,
    e: float,
    d: float,
    yaw: float = math.nan,
    frame: int = M.MAV_FRAME_LOCAL_NED,
    sysid: int = 1,
) -> Callable[[], Message]:
    """A factory of position SET_POSITION_TARGET_LOCAL_NED, with a yaw setpoint if given."""
    mask = POSITION_MASK if math.isnan(yaw) else POSITION_YAW_MASK
    y = 0.0 if math.isnan(yaw) else yaw
    return lambda: M.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, frame, mask, n, e, d, 0, 0, 0, 0, 0, 0, y, 0
    )


@contextlib.asynccontextmanager
async def run_sitl(
    autopilot: str = "px4",
    count: int = 1,
    speedup: float = 10.0,
    ready_after: float = 1.0,
    layout: str = "default",
    boot: str = "fast",
    **kw,
) -> AsyncIterator[Harness]:
    """Start a client socket and a SITL that sends vehicle 1 (or the shared link) to it."""
    client = await Client.open()
    port = client.port
    cfg = SitlConfig(
        count=count,
        autopilot=autopilot,
        speedup=speedup,
        boot=boot,  # tests about other things boot fast
        ready_after=ready_after if boot == "fast" else None,
        layout=layout,
        api_port=port,
        api_bind=0,
        gcs_port=0,
        ardupilot_port=port,
        shared_port=port,
        **kw,
    )
    sitl = Sitl(cfg)
    try:
        async with sitl:
            h = Harness(sitl, client)
            if layout == "shared":
                bind = sitl.links[0].bind
                h.routes = {v.sysid: bind for v in sitl.vehicles}
            else:
                h.routes = {e["sysid"]: e["links"][0][0] for e in sitl.ports() if e["links"]}
            yield h
    finally:
        client.close()
