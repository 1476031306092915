"""Where the RTCM bytes come from: a TCP stream, a serial base station, an NTRIP caster.

Each source runs until cancelled and reconnects by itself, with a backoff that doubles
from ``reconnect_min`` to ``reconnect_max``: a base station that reboots or a caster
that drops the stream costs the swarm its RTK fix for a while, never the flight. A
source only hands on bytes (``data``) and says when it is up or down (``state``); the
framing, the checks and the events are the interface's.

The serial line and the NTRIP client block, so they run in threads and hand their
bytes to the event loop with ``call_soon_threadsafe``; the TCP stream is asyncio's.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import queue
import threading
from collections.abc import Callable
from typing import Any

from swarmctl.mission.rtk import GgaSpec, Source

#: ``data(chunk)``: bytes as they arrived, on the event loop.
DataSink = Callable[[bytes], None]
#: ``state(up, detail)``: the source connected (True) or was lost / not reached (False).
StateSink = Callable[[bool, str], None]

#: Bytes read at a time.
CHUNK = 4096
#: A TCP connect that takes longer than this failed (s).
CONNECT_TIMEOUT = 5.0
#: How often a thread looks at its stop flag (s).
POLL = 0.2


def backoff(attempt: int, low: float, high: float) -> float:
    """Seconds to wait before reconnect ``attempt`` (0 = the first): doubling, capped."""
    return min(high, low * 2 ** min(attempt, 30))


class ByteSource:
    """A correction source; :meth:`run` until cancelled."""

    def __init__(self, source: Source, reconnect_min: float, reconnect_max: float, idle: float):
        self.source = source
        self.low, self.high = reconnect_min, reconnect_max
        #: No byte for this long on an open connection: it is half dead, reconnect.
        self.idle = idle

    async def run(self, data: DataSink, state: StateSink) -> None:
        attempt = 0
        while True:
            got = await self.session(data, state)
            attempt = 0 if got else attempt + 1
            await asyncio.sleep(backoff(attempt, self.low, self.high))

    async def session(self, data: DataSink, state: StateSink) -> bool:
        """One connection: whether it delivered any byte (the backoff starts over)."""
        raise NotImplementedError


def _counting(data: DataSink, seen: list[bool]) -> DataSink:
    def sink(chunk: bytes) -> None:
        seen[0] = True
        data(chunk)

    return sink


class TcpSource(ByteSource):
    """``tcp:HOST:PORT``: a raw RTCM stream, e.g. RTKLIB's ``str2str -out tcpsvr://:PORT``."""

    async def session(self, data: DataSink, state: StateSink) -> bool:
        src = self.source
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(src.host, src.port), CONNECT_TIMEOUT
            )
        except (OSError, TimeoutError) as exc:
            state(False, _why(exc))
            return False
        state(True, f"connected to {src}")
        got = False
        try:
            while True:
                try:
                    chunk = await asyncio.wait_for(reader.read(CHUNK), self.idle)
                except TimeoutError:
                    state(False, f"nothing received for {self.idle:g} s")
                    return got
                if not chunk:
                    state(False, "closed by the other end")
                    return got
                got = True
                data(chunk)
        except OSError as exc:
            state(False, _why(exc))
            return got
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()


class SerialSource(ByteSource):
    """``serial:DEVICE[:BAUD]``: a base station on a serial line (pyserial, in a thread)."""

    async def session(self, data: DataSink, state: StateSink) -> bool:
        loop = asyncio.get_running_loop()
        done: asyncio.Future[str] = loop.create_future()
        stop = threading.Event()
        seen = [False]
        sink = _counting(data, seen)

        def finish(reason: str) -> None:
            if not done.done():
                done.set_result(reason)

        def read() -> None:
            import serial  # pyserial: only a serial source needs it

            try:
                port = serial.Serial(self.source.device, self.source.baud, timeout=POLL)
            except (serial.SerialException, OSError, ValueError) as exc:
                _call(loop, finish, f"cannot open: {_why(exc)}")
                return
            _call(loop, state, True, f"opened {self.source}")
            idle = 0.0
            try:
                with port:
                    while not stop.is_set():
                        chunk = port.read(CHUNK)
                        if chunk:
                            idle = 0.0
                            _call(loop, sink, chunk)
                        else:
                            idle += POLL
                            if idle >= self.idle:
                                _call(loop, finish, f"nothing received for {self.idle:g} s")
                                return
            except (serial.SerialException, OSError, TypeError) as exc:  # unplugged
                _call(loop, finish, f"read failed: {_why(exc)}")
                return
            _call(loop, finish, "closed")

        thread = threading.Thread(target=read, name="rtk-serial", daemon=True)
        thread.start()
        try:
            reason = await done
        finally:
            stop.set()
        state(False, reason)
        return seen[0]


class _LoopQueue(queue.Queue):
    """What pygnssutils writes its output to (it puts ``(raw, parsed)`` on a Queue):
    each frame straight onto the event loop instead of into a queue someone polls."""

    def __init__(self, loop: asyncio.AbstractEventLoop, sink: DataSink) -> None:
        super().__init__()
        self._loop, self._sink = loop, sink

    def put(self, item: Any, block: bool = True, timeout: float | None = None) -> None:
        raw = item[0] if isinstance(item, tuple) else item
        if isinstance(raw, bytes | bytearray):  # (a sourcetable is a list: not data)
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self._sink, bytes(raw))


class _LastError(logging.Handler):
    """pygnssutils reports why a connection failed only in its log: keep the last line."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.last = ""

    def emit(self, record: logging.LogRecord) -> None:
        self.last = record.getMessage()


@contextlib.contextmanager
def _quiet_library_loggers():
    """GNSSNTRIPClient's constructor adds a console handler to the pyrtcm and pyspartn
    loggers (and sets them to DEBUG) each time: one client per reconnect would pile them
    up, and a console handler would write into the live view. Undo both."""
    loggers = [logging.getLogger(name) for name in ("pyrtcm", "pyspartn")]
    before = [(lg, list(lg.handlers), lg.level) for lg in loggers]
    try:
        yield
    finally:
        for lg, handlers, level in before:
            for h in [h for h in lg.handlers if h not in handlers]:
                lg.removeHandler(h)
            lg.setLevel(level)


class NtripSource(ByteSource):
    """``ntrip://[USER@]HOST[:PORT]/MOUNT``: pygnssutils' NTRIP client (NTRIP 2, Basic
    authentication, a GGA sentence for VRS casters), in its own thread."""

    def __init__(
        self,
        source: Source,
        reconnect_min: float,
        reconnect_max: float,
        idle: float,
        user: str | None,
        password: str | None,
        gga: GgaSpec | None = None,
    ) -> None:
        super().__init__(source, reconnect_min, reconnect_max, idle)
        self.user, self.password, self.gga = user, password, gga

    async def session(self, data: DataSink, state: StateSink) -> bool:
        from pygnssutils import GNSSNTRIPClient

        loop = asyncio.get_running_loop()
        seen = [False]
        up = [False]

        def sink(chunk: bytes) -> None:
            if not up[0]:
                up[0] = True
                state(True, f"streaming from {self.source}")
            seen[0] = True
            data(chunk)

        log = logging.getLogger("pygnssutils.gnssntripclient")
        errors = _LastError()
        log.addHandler(errors)
        # retries=0: this loop reconnects (with a capped backoff; the client's own
        # backoff doubles without a cap).
        with _quiet_library_loggers():
            client = GNSSNTRIPClient(
                retries=0, retryinterval=1, timeout=int(max(1, self.idle)), verbosity=-1
            )
        stop = threading.Event()
        gga = self.gga
        src = self.source
        try:
            client.run(
                server=src.host,
                port=src.port,
                mountpoint=src.mountpoint,
                version="2.0",
                ntripuser=self.user or "anonymous",
                ntrippassword=self.password or "",
                ggainterval=gga.interval if gga else -1,
                ggamode=1,  # the fixed position below, not a receiver's
                reflat=gga.lat if gga else 0.0,
                reflon=gga.lon if gga else 0.0,
                refalt=gga.alt if gga else 0.0,
                output=_LoopQueue(loop, sink),
                stopevent=stop,
            )
            # The client reconnects by itself once after a stream that ended cleanly;
            # gaps show as stale corrections. It gives up (connected False) on an error.
            while client.connected:
                await asyncio.sleep(POLL)
        finally:
            client.stop()
            stop.set()
            log.removeHandler(errors)
        state(False, errors.last or "the caster closed the stream")
        return seen[0]


def _why(exc: BaseException) -> str:
    """A short reason: "Connection refused" rather than asyncio's "Connect call failed"."""
    if isinstance(exc, TimeoutError):
        return "timed out"
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        return os.strerror(code)
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__


def _call(loop: asyncio.AbstractEventLoop, fn: Callable[..., None], *args: Any) -> None:
    """From a thread: ``fn(*args)`` on the loop, unless the loop is gone (the flight ended)."""
    with contextlib.suppress(RuntimeError):
        loop.call_soon_threadsafe(fn, *args)


def make_source(
    source: Source,
    reconnect_min: float,
    reconnect_max: float,
    idle: float,
    user: str | None = None,
    password: str | None = None,
    gga: GgaSpec | None = None,
) -> ByteSource:
    """The reader of one parsed ``rtk.source``."""
    if source.kind == "tcp":
        return TcpSource(source, reconnect_min, reconnect_max, idle)
    if source.kind == "serial":
        return SerialSource(source, reconnect_min, reconnect_max, idle)
    return NtripSource(source, reconnect_min, reconnect_max, idle, user, password, gga)
