"""The ground-station side of forwarding: one small class per kind of endpoint.

Each peer sends bytes to its ground station(s) and hands what they send to
``on_bytes(data, source)``, where ``source`` tells the byte streams apart (a TCP client
of ``tcpin``, a UDP address of ``udpin``) so that each is cut into frames on its own.

- ``udpout:HOST:PORT``: we send to a ground station that listens (QGroundControl and
  Mission Planner listen on 14550); it answers to our socket.
- ``udpin:HOST:PORT``: we listen; every address that has sent us a datagram within
  :data:`PEER_TIMEOUT` seconds gets the traffic (MAVProxy's ``--out udpout:`` side).
- ``tcp:HOST:PORT``: we connect, and reconnect when it goes away.
- ``tcpin:HOST:PORT``: we listen; every connected client gets the traffic.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import Any

from swarmctl import timebase
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.transport import open_stream

#: A ``udpin`` ground station that has sent nothing for this long gets nothing more.
PEER_TIMEOUT = 10.0
#: Bytes a TCP ground station may have waiting before frames to it are dropped (a
#: stalled ground station must not grow the bridge's memory).
MAX_TCP_BACKLOG = 1 << 20

OnBytes = Callable[[bytes, Any], None]
OnState = Callable[[str], None]


class Peer:
    """One ground-station endpoint; :meth:`send` never blocks and never raises."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes, on_state: OnState) -> None:
        self.endpoint = endpoint
        self.on_bytes = on_bytes
        self.on_state = on_state
        #: Bytes dropped because nobody was there or the peer was backed up.
        self.unsent = 0

    async def open(self) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    def __str__(self) -> str:
        return str(self.endpoint)


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, peer: UdpPeer) -> None:
        self.peer = peer

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.peer.received(data, addr)

    def error_received(self, exc: Exception) -> None:  # nobody listening yet: ICMP
        pass


class UdpPeer(Peer):
    """``udpout`` (one ground station we send to) or ``udpin`` (whoever sends to us)."""

    transport: asyncio.DatagramTransport | None = None

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes, on_state: OnState) -> None:
        super().__init__(endpoint, on_bytes, on_state)
        #: udpin: address -> monotonic time of its last datagram.
        self.clients: dict[tuple[str, int], float] = {}

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        where = "local_addr" if ep.kind == "udpin" else "remote_addr"
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self), **{where: (ep.host, ep.port)}
        )

    def received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.endpoint.kind == "udpin":
            if addr not in self.clients:
                self.on_state(f"ground station at {addr[0]}:{addr[1]}")
            self.clients[addr] = timebase.now()
        self.on_bytes(data, addr)

    def send(self, data: bytes) -> None:
        tr = self.transport
        if tr is None:
            return
        if self.endpoint.kind == "udpout":
            tr.sendto(data)
            return
        now = timebase.now()
        live = [a for a, t in self.clients.items() if now - t <= PEER_TIMEOUT]
        if not live:
            self.unsent += len(data)
        for addr in live:
            tr.sendto(data, addr)

    async def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class TcpClientPeer(Peer):
    """``tcp``: a ground station we connect to; the link's reconnecting TCP transport."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes, on_state: OnState) -> None:
        super().__init__(endpoint, on_bytes, on_state)
        self.stream = open_stream(endpoint, self._bytes, self._state)

    def _bytes(self, data: bytes) -> None:
        self.on_bytes(data, "tcp")

    def _state(self, up: bool) -> None:
        self.on_state("connected" if up else "connection lost; reconnecting")
        if not up:
            self.on_bytes(b"", "tcp")  # the stream starts afresh: forget a partial frame

    async def open(self) -> None:
        await self.stream.open()

    def send(self, data: bytes) -> None:
        if not (self.stream.connected and self.stream.write(data)):
            self.unsent += len(data)

    async def close(self) -> None:
        await self.stream.close()


class _TcpClient(asyncio.Protocol):
    def __init__(self, server: TcpServerPeer) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.server.clients.append(self)
        host, port = transport.get_extra_info("peername")[:2]
        self.server.on_state(f"ground station connected from {host}:{port}")

    def data_received(self, data: bytes) -> None:
        self.server.on_bytes(data, self)

    def connection_lost(self, exc: Exception | None) -> None:
        with contextlib.suppress(ValueError):
            self.server.clients.remove(self)
        self.server.on_bytes(b"", self)
        self.server.on_state("a ground station disconnected")


class TcpServerPeer(Peer):
    """``tcpin``: we listen; every connected ground station gets the traffic."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes, on_state: OnState) -> None:
        super().__init__(endpoint, on_bytes, on_state)
        self.clients: list[_TcpClient] = []
        self.server: asyncio.Server | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        self.server = await loop.create_server(lambda: _TcpClient(self), ep.host, ep.port)

    @property
    def port(self) -> int:
        return self.server.sockets[0].getsockname()[1]

    def send(self, data: bytes) -> None:
        if not self.clients:
            self.unsent += len(data)
        for client in self.clients:
            tr = client.transport
            if tr is None or tr.is_closing() or tr.get_write_buffer_size() > MAX_TCP_BACKLOG:
                self.unsent += len(data)
            else:
                tr.write(data)

    async def close(self) -> None:
        for client in list(self.clients):
            if client.transport is not None:
                client.transport.close()
        if self.server is not None:
            self.server.close()
            with contextlib.suppress(Exception):
                await self.server.wait_closed()


def open_peer(endpoint: Endpoint, on_bytes: OnBytes, on_state: OnState) -> Peer:
    """The peer of one ground-station endpoint (not yet opened)."""
    kind = {"udpout": UdpPeer, "udpin": UdpPeer, "tcp": TcpClientPeer, "tcpin": TcpServerPeer}
    return kind[endpoint.kind](endpoint, on_bytes, on_state)
