"""Byte-stream transports of a connection: TCP (as a client) and serial, and their framing.

UDP hands the connection whole datagrams; TCP and serial hand it a stream of bytes in
which frames may be split across reads and garbage (line noise, a half frame from
before a reconnect) may sit between frames. :class:`FrameSplitter` cuts such a stream
into frames with :func:`swarmctl.link.codec.split` (as the SITL stand-in does): it
reads the length from each header, waits for the rest of the frame, lets the caller
check it (its CRC) and, when that fails, moves on by one byte, so that a valid
frame hidden behind a false start byte is not lost.

Both transports reconnect by themselves with a growing delay (TCP when the peer closes
or cannot be reached, serial when the device reports an error, e.g. a USB adapter
unplugged); the connection counts each re-established link. Serial I/O runs on the
event loop: pyserial opens and configures the port, then the (non-blocking) file
descriptor is watched with ``loop.add_reader``/``add_writer``; no threads.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import Callable

from swarmctl.link import codec
from swarmctl.link.endpoint import Endpoint

#: Bytes waiting to be written beyond which further frames are dropped (whole frames).
MAX_BACKLOG = 64 * 1024
#: Reconnection delays (s): the first retry, doubling up to the last.
RECONNECT_FIRST = 0.1
RECONNECT_MAX = 2.0
#: A link that stayed up this long (s) resets the delay to RECONNECT_FIRST.
STABLE_AFTER = 5.0

Decoded = object  # what the callback says of a frame: anything but None (not a frame)


class FrameSplitter:
    """Cuts a MAVLink byte stream into frames, keeping a partial frame for the next read.

    ``feed(data)`` returns ``[(frame_bytes, decoded), ...]`` for every frame that
    ``decode`` accepted (did not return None: the connection's only checks the CRC);
    ``garbage`` counts the stretches of bytes that were no frame (one per stretch, even
    when a stretch spans several reads).

    A header must be plausible before the splitter waits for the rest of the frame: a
    known message id with a payload no longer than that message's, so a stray start
    byte does not hold back the frames behind it. A message id this dialect does not
    know cannot be checked (no CRC extra); such a frame is taken when the byte after
    it starts another frame, else its first byte is treated as garbage.
    """

    def __init__(self, decode: Callable[[bytes], Decoded]) -> None:
        self.decode = decode
        self.buf = b""
        self.garbage = 0
        self._junk = False

    def reset(self) -> None:
        """Forget a partial frame (the stream was re-established); it counts as garbage."""
        if self.buf or self._junk:
            self.garbage += 1
        self.buf = b""
        self._junk = False

    def feed(self, data: bytes) -> list[tuple[bytes, Decoded]]:
        buf = self.buf + data if self.buf else bytes(data)
        out, used, self._junk, garbage = codec.split(
            buf, self.decode, stream=True, junk=self._junk, unknown_ids=True
        )
        self.garbage += garbage
        self.buf = buf[used:]
        return out


class StreamTransport:
    """One byte stream to one peer that re-establishes itself after a failure.

    ``on_bytes(data)`` gets what arrives; ``on_state(up)`` is called with True each time
    the stream comes up and False each time it goes down.
    """

    def __init__(
        self,
        endpoint: Endpoint,
        on_bytes: Callable[[bytes], None],
        on_state: Callable[[bool], None],
    ) -> None:
        self.endpoint = endpoint
        self.on_bytes = on_bytes
        self.on_state = on_state
        #: The latest failure to connect or of the connection (None while all is well).
        self.last_error: Exception | None = None
        self.connected = False
        self._task: asyncio.Task | None = None
        self._attempted: asyncio.Event | None = None
        self._closing = False

    async def open(self) -> None:
        """Start connecting; returns after the first attempt, whether it worked or not."""
        self._attempted = asyncio.Event()
        self._task = asyncio.create_task(self._run(), name=f"link {self.endpoint}")
        waiter = asyncio.create_task(self._attempted.wait())
        try:
            await asyncio.wait({waiter, self._task}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if self._task.done():  # not an OSError (e.g. pyserial missing): raise it here
            self._task.result()

    async def close(self) -> None:
        self._closing = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self._shutdown()

    @property
    def address(self) -> tuple[str, int]:
        return (self.endpoint.host, self.endpoint.port)

    def write(self, buf: bytes) -> bool:
        """Queue one frame; False (dropped) while down or when the backlog is full."""
        raise NotImplementedError

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay = RECONNECT_FIRST
        while True:
            try:
                lost = await self._connect()
            except OSError as exc:  # includes serial.SerialException
                self.last_error = exc
                self._attempted.set()
                await asyncio.sleep(delay)
                delay = min(2 * delay, RECONNECT_MAX)
                continue
            self.last_error = None
            self.connected = True
            self._attempted.set()
            self.on_state(True)
            since = loop.time()
            try:
                self.last_error = await lost
            finally:
                self.connected = False
                self._shutdown()
                if not self._closing:
                    self.on_state(False)
            if loop.time() - since >= STABLE_AFTER:
                delay = RECONNECT_FIRST
            await asyncio.sleep(delay)
            delay = min(2 * delay, RECONNECT_MAX)

    async def _connect(self) -> asyncio.Future:
        """Open the stream; return a future that is set (to the error, or None) once it is lost."""
        raise NotImplementedError

    def _shutdown(self) -> None:
        """Release the stream's resources (idempotent)."""


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, owner: TcpTransport, lost: asyncio.Future) -> None:
        self.owner = owner
        self.lost = lost

    def data_received(self, data: bytes) -> None:
        self.owner.on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc or ConnectionResetError("closed by the peer"))


class TcpTransport(StreamTransport):
    """A TCP client (``tcp:HOST:PORT``); reconnects when the peer closes or vanishes."""

    transport: asyncio.Transport | None = None

    async def _connect(self) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        lost = loop.create_future()
        ep = self.endpoint
        self.transport, _ = await loop.create_connection(
            lambda: _TcpProtocol(self, lost), ep.host, ep.port
        )
        return lost

    def write(self, buf: bytes) -> bool:
        tr = self.transport
        if tr is None or tr.is_closing() or tr.get_write_buffer_size() > MAX_BACKLOG:
            return False
        tr.write(buf)
        return True

    @property
    def local_address(self) -> tuple[str, int] | None:
        tr = self.transport
        return None if tr is None else tr.get_extra_info("sockname")[:2]

    def _shutdown(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


class SerialTransport(StreamTransport):
    """A serial port (``serial:DEVICE:BAUD``), reopened when the device fails.

    pyserial opens the port (raw mode, the baud rate, an exclusive lock); reading and
    writing use the non-blocking descriptor directly from the event loop, because
    pyserial's own non-blocking ``write`` spins while the output buffer is full.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.port = None
        self._fd: int | None = None
        self._out = bytearray()
        self._writing = False
        self._lost: asyncio.Future | None = None

    async def _connect(self) -> asyncio.Future:
        import serial  # pyserial

        loop = asyncio.get_running_loop()
        ep = self.endpoint
        port = serial.Serial(ep.device, ep.baud, timeout=0, write_timeout=0, exclusive=True)
        self.port, self._fd = port, port.fileno()
        os.set_blocking(self._fd, False)
        self._lost = loop.create_future()
        self._out.clear()
        loop.add_reader(self._fd, self._readable)
        return self._lost

    def _fail(self, exc: Exception) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(exc)
        self._unwatch()

    def _unwatch(self) -> None:
        if self._fd is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(self._fd)
        if self._writing:
            loop.remove_writer(self._fd)
            self._writing = False

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: the device went away (or a pty's other side closed)
            self._fail(exc)
            return
        if not data:
            self._fail(EOFError(f"{self.endpoint.device}: end of file"))
            return
        self.on_bytes(data)

    def write(self, buf: bytes) -> bool:
        if self._fd is None or not self.connected or len(self._out) + len(buf) > MAX_BACKLOG:
            return False
        self._out += buf
        if not self._writing:
            self._drain()
        return True

    def _drain(self) -> None:
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail(exc)
            return
        del self._out[:n]
        loop = asyncio.get_running_loop()
        if self._out and not self._writing:
            loop.add_writer(self._fd, self._drain)
            self._writing = True
        elif not self._out and self._writing:
            loop.remove_writer(self._fd)
            self._writing = False

    def _shutdown(self) -> None:
        if self.port is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop may already be gone
            self._unwatch()
        with contextlib.suppress(Exception):
            self.port.close()
        self.port, self._fd = None, None
        self._out.clear()


def open_stream(
    endpoint: Endpoint, on_bytes: Callable[[bytes], None], on_state: Callable[[bool], None]
) -> StreamTransport:
    """The transport of a ``tcp`` or ``serial`` endpoint (not yet opened)."""
    if endpoint.kind == "tcp":
        return TcpTransport(endpoint, on_bytes, on_state)
    if endpoint.kind == "serial":
        return SerialTransport(endpoint, on_bytes, on_state)
    raise ValueError(f"{endpoint} is not a stream endpoint")
