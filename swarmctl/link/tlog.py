"""MAVLink telemetry logs (``.tlog``), as QGroundControl, Mission Planner and MAVProxy write them.

A .tlog is the raw frames one after another, each preceded by an 8-byte big-endian
unsigned timestamp in microseconds since the Unix epoch. pymavlink reads one with
``mavutil.mavlink_connection("flight.tlog")`` (each message's ``_timestamp`` is that time
in seconds), as do MAVExplorer, ``mavlogdump.py`` and the ground stations.
"""

from __future__ import annotations

import os
import struct
import time

_STAMP = struct.Struct(">Q")
#: Bytes kept in memory between flushes before they are written out anyway.
BUFFER = 256 * 1024


class Tlog:
    """``log = Tlog("runs/flight.tlog")``; ``Connection(..., tlog=log)``; ``log.flush()`` per tick.

    An existing file is appended to (a .tlog is a plain concatenation). Writes are
    buffered and reach the file on :meth:`flush` (or when the buffer fills, or on
    :meth:`close`), so writing a frame costs no system call. Several connections may
    share one log; a frame written after :meth:`close` is counted in ``dropped``.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self._file = open(self.path, "ab", buffering=BUFFER)  # noqa: SIM115 - closed by close()
        #: Frames written, and frames refused because the log was closed.
        self.frames = 0
        self.dropped = 0

    def write(self, frame: bytes, when: float | None = None) -> None:
        """Log one frame received or sent at ``when`` (Unix seconds; default: now)."""
        f = self._file
        if f.closed:
            self.dropped += 1
            return
        stamp = int((time.time() if when is None else when) * 1_000_000)
        f.write(_STAMP.pack(stamp) + frame)
        self.frames += 1

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> Tlog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
