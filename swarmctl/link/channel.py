"""The messages of one vehicle on a connection: latest of each type, and waiting for one."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmctl import timebase
from swarmctl.link import codec
from swarmctl.link.telemetry import Telemetry

if TYPE_CHECKING:
    from swarmctl.link.connection import Address, Connection

Predicate = Callable[[mavlink.MAVLink_message], bool]
POSITION = "GLOBAL_POSITION_INT"
POSITION_ID = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


class Channel:
    """One vehicle (system id) on a connection."""

    def __init__(self, connection: Connection, sysid: int, address: Address) -> None:
        self.connection = connection
        self.sysid = sysid
        self.address = address
        #: The latest message of each type, and how many of each arrived (raw; the
        #: bridge itself reads :attr:`telemetry`).
        self.latest: dict[str, mavlink.MAVLink_message] = {}
        self.counts: dict[str, int] = {}
        #: The messages the bridge uses, typed (converted here, once, on arrival).
        self.telemetry = Telemetry()
        self.conflict: Exception | None = None
        self.last_heartbeat_wall = 0.0
        self._waiters: list[tuple[str, Predicate, asyncio.Future]] = []
        self._streams: list[tuple[str, asyncio.Queue]] = []
        #: Called with every COMMAND_ACK before any waiter sees it; True: it is not ours
        #: to act on (a late duplicate, :meth:`Vehicle._stale_ack`), no waiter gets it.
        self.ack_filter: Predicate | None = None

    def deliver(self, m: mavlink.MAVLink_message) -> None:
        kind = m.get_type()
        self.latest[kind] = m
        self.telemetry.update(m, timebase.now())
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind == "COMMAND_ACK" and self.ack_filter is not None and self.ack_filter(m):
            return
        self._notify(kind, m)

    def _notify(self, kind: str, m: mavlink.MAVLink_message) -> None:
        for entry in list(self._waiters):
            want, pred, fut = entry
            if want == kind and not fut.done() and pred(m):
                fut.set_result(m)
                self._waiters.remove(entry)
        for want, queue in self._streams:
            if want == kind:
                queue.put_nowait(m)

    def deliver_position(self, fields: tuple, frame: bytes) -> None:
        """A GLOBAL_POSITION_INT from the fast path: its fields (``fastpath.unpack_position``)
        go straight into the telemetry; a pymavlink message is built only for a waiter or
        a stream that asked for positions (and kept as ``latest``, as :meth:`deliver`)."""
        self.telemetry.position_fields(fields, timebase.now())
        self.counts[POSITION] = self.counts.get(POSITION, 0) + 1
        if self._position_wanted():  # the rare path: a full pymavlink decode
            m = self.connection.parser.decode(bytearray(frame))
            if self.connection.signing_key is not None:
                codec.mark_signed(m, frame)
            self.latest[POSITION] = m
            self._notify(POSITION, m)

    def _position_wanted(self) -> bool:
        return any(w[0] == POSITION for w in self._waiters) or any(
            q[0] == POSITION for q in self._streams
        )

    def check(self) -> None:
        """Raise if this system id turned out to be shared by two vehicles."""
        if self.conflict is not None:
            raise self.conflict

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.check()
        self.connection.send(msg, self.address)

    def send_frame(self, frame: bytes) -> None:
        """One frame already packed with the connection's codec (a setpoint), to this vehicle."""
        self.check()
        self.connection.send_frames([frame], [self.address])

    async def wait_for(self, kind: str, pred: Predicate | None = None, timeout: float = 5.0):
        """The next ``kind`` message satisfying ``pred`` (TimeoutError after ``timeout`` s)."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        entry = (kind, pred or (lambda _m: True), fut)
        self._waiters.append(entry)
        try:
            return await asyncio.wait_for(fut, timeout)
        finally:
            if entry in self._waiters:
                self._waiters.remove(entry)

    async def messages(self, kind: str) -> AsyncIterator[mavlink.MAVLink_message]:
        """``async for m in channel.messages("GLOBAL_POSITION_INT"):`` every one that arrives."""
        queue: asyncio.Queue = asyncio.Queue()
        entry = (kind, queue)
        self._streams.append(entry)
        try:
            while True:
                yield await queue.get()
        finally:
            self._streams.remove(entry)

    @property
    def heartbeat(self) -> mavlink.MAVLink_message | None:
        return self.latest.get("HEARTBEAT")
