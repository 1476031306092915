"""RTK corrections for the whole swarm, plugged into a flight's port.

One source (``rtk.source``) feeds every vehicle of every network: its bytes are cut into
checked RTCM 3 frames (:mod:`~swarmctl.rtk.framing`), each frame that the rate limit
lets through (:mod:`~swarmctl.rtk.limiter`) goes out as ``GPS_RTCM_DATA`` fragments
(:mod:`~swarmctl.rtk.fragments`) with :meth:`FlightPort.broadcast`, which packs and
signs them per network. Nothing here blocks the control loop: the source runs in its
own task (or thread) and a frame costs one parse and a few sends.

A source that goes away is an ``rtk`` event and a reconnect, never an exception into
the flight; so is a source that sends nothing usable for ``stale_after`` seconds.
About once a second the interface reports its figures as ``status.interfaces["rtk"]``
(see :meth:`RtkInterface.figures`), which the live view, the flight log and MQTT show.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmctl.fly.port import FlightPort
from swarmctl.mission.rtk import RtkSpec
from swarmctl.rtk import fragments, framing
from swarmctl.rtk.limiter import TokenBucket
from swarmctl.rtk.sources import ByteSource, make_source

#: Seconds of history behind the reported rates.
RATE_WINDOW = 5.0
#: Seconds between reports (and staleness checks).
REPORT_EVERY = 1.0
#: GPS_RAW_INT: its id (MAVLink 2, three bytes little-endian) and where ``fix_type``
#: sits in its payload (after time_usec, lat, lon, alt, eph, epv, vel, cog).
GPS_RAW_INT = 24
FIX_TYPE_AT = 28
#: GPS_FIX_TYPE values a vehicle reports with corrections applied.
RTK_FLOAT, RTK_FIXED = 5, 6


def fix_type(frame: bytes) -> int | None:
    """The ``fix_type`` of a GPS_RAW_INT frame (MAVLink 1 or 2), None for any other
    frame: read from the bytes, as the tap runs on the receive path."""
    if frame[0] == 0xFD and len(frame) > 10:
        if frame[7] != GPS_RAW_INT or frame[8] or frame[9]:
            return None
        length, start = frame[1], 10
    elif frame[0] == 0xFE and len(frame) > 6:
        if frame[5] != GPS_RAW_INT:
            return None
        length, start = frame[1], 6
    else:
        return None
    return frame[start + FIX_TYPE_AT] if length > FIX_TYPE_AT else 0  # trimmed: zero


class RtkState(enum.Enum):
    #: No good frame yet.
    WAITING = "waiting"
    #: Good frames within ``stale_after``.
    FRESH = "fresh"
    #: Fresh once, then the source went or stopped sending good frames.
    LOST = "lost"


def windowed_rate(samples: deque[tuple[float, int]], now: float, window: float) -> float:
    """Bytes/s of the ``(time, bytes)`` samples within ``window`` before ``now`` (older
    ones are dropped from the deque)."""
    while samples and samples[0][0] < now - window:
        samples.popleft()
    return sum(n for _, n in samples) / window


class RtkInterface:
    """``flight.plug(RtkInterface(flight.port, mission.rtk, mission_folder))``.

    ``base`` is the mission file's folder (a relative ``password_file`` is read from
    there). A missing password raises ValueError here, as a misconfigured mission
    should; everything after :meth:`start` is events.
    """

    def __init__(
        self,
        port: FlightPort,
        spec: RtkSpec,
        base: Path | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.port = port
        #: Seconds, monotonic: the event loop's time unless a test gives its own.
        self.clock = clock
        self.spec = spec
        self.src = spec.parsed
        self.name = str(self.src)
        password = spec.password(base)
        self.reader: ByteSource = make_source(
            self.src,
            spec.reconnect_min,
            spec.reconnect_max,
            idle=max(2.0 * spec.stale_after, 10.0),
            user=spec.user,
            password=password,
            gga=spec.gga,
        )
        self.framer = framing.RtcmFramer()
        self.fragmenter = fragments.Fragmenter()
        self.bucket = TokenBucket(spec.rate_limit)
        self.state = RtkState.WAITING
        self.connected = False
        self.last_good: float | None = None
        self.lost_at: float | None = None
        self.counters = {
            "messages": 0,  # good frames received
            "sent": 0,  # frames put on the links
            "bad": 0,  # CRC failures and frames pyrtcm cannot parse
            "skipped": 0,  # garbage bytes between frames
            "dropped": 0,  # frames over the rate limit
            "fragments": 0,  # GPS_RTCM_DATA messages sent (on each link)
            "connects": 0,
        }
        self.types: dict[int, int] = {}
        #: Each vehicle's last GPS fix type, by (network, sysid).
        self.fixes: dict[tuple[str, int], int] = {}
        self._received: deque[tuple[float, int]] = deque()
        self._sent: deque[tuple[float, int]] = deque()
        self._failure: str | None = None  # the last connection failure told
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    # --- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        if self.spec.fix_rate > 0:
            # The bridge turns GPS_RAW_INT off (it reads positions elsewhere); ask for it
            # to show how many vehicles have their RTK fix.
            self.port.request_streams({GPS_RAW_INT: self.spec.fix_rate})
            self.port.tap(self.on_vehicle_frame)
        self._tasks = [
            asyncio.create_task(self._run_source(), name="rtk-source"),
            asyncio.create_task(self._report_loop(), name="rtk-report"),
        ]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks = []
        self.port.report("rtk", self.figures())

    async def _run_source(self) -> None:
        while True:
            try:
                await self.reader.run(self.on_bytes, self.on_state)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a bug here must not end the flight: say it, go on
                self.connected = False
                self.port.note("rtk", f"RTK source {self.name} failed: {exc!r}", level="error")
                await asyncio.sleep(self.spec.reconnect_max)

    async def _report_loop(self) -> None:
        # A short stale_after is checked more often than the reports would be.
        period = min(REPORT_EVERY, self.spec.stale_after / 2)
        while True:
            self.check_stale()
            self.port.report("rtk", self.figures())
            await asyncio.sleep(period)

    def _now(self) -> float:
        if self.clock is not None:
            return self.clock()
        return self._loop.time() if self._loop is not None else asyncio.get_running_loop().time()

    # --- the source's side -------------------------------------------------------------
    def on_state(self, up: bool, detail: str) -> None:
        """The source connected, or was lost / not reached (``detail`` says why)."""
        if up:
            self.connected = True
            self.counters["connects"] += 1
            self._failure = None
            self.port.note("rtk", f"RTK source {detail}", source=self.name, state="connected")
            return
        was = self.connected
        self.connected = False
        self.framer.reset()
        if self.state is RtkState.FRESH:
            self._lose(f"source lost: {detail}")
        elif was or detail != self._failure:
            # Reconnect attempts that fail alike are told once, not every backoff.
            self.port.note(
                "rtk",
                f"RTK source {self.name}: {detail}; retrying",
                level="warning",
                source=self.name,
                state="unreachable",
                reason=detail,
            )
        self._failure = detail

    def on_bytes(self, chunk: bytes) -> None:
        """Bytes from the source: frame, check, limit, fragment, send."""
        now = self._now()
        before = (self.framer.skipped, self.framer.bad_crc)
        frames = self.framer.feed(chunk)
        self.counters["skipped"] += self.framer.skipped - before[0]
        self.counters["bad"] += self.framer.bad_crc - before[1]
        for frame in frames:
            if framing.parse(frame) is not None:
                self.counters["bad"] += 1
                continue
            self.on_frame(frame, now)

    def on_frame(self, frame: bytes, now: float) -> None:
        """One good frame: it counts as fresh corrections and goes to every vehicle if
        the limit allows."""
        kind = framing.message_type(frame)
        self.counters["messages"] += 1
        self.types[kind] = self.types.get(kind, 0) + 1
        self._received.append((now, len(frame)))
        self.last_good = now
        if self.state is not RtkState.FRESH:
            self._fresh(now)
        signed = any(self.port.signing_key(n) is not None for n in self.port.networks)
        size = fragments.cost(len(frame), signed)
        essential = kind in framing.OBSERVATIONS or kind in framing.STATION
        if not self.bucket.take(size, now, essential):
            self.counters["dropped"] += 1
            return
        sent = 0
        for msg in self.fragmenter.messages(frame):
            if self.port.broadcast(msg):
                sent += 1
        if sent:
            self.counters["sent"] += 1
            self.counters["fragments"] += sent
            self._sent.append((now, size))

    def on_vehicle_frame(self, network: str, frame: bytes) -> None:
        """A vehicle's frame (the port's tap): keep its GPS fix type."""
        fix = fix_type(frame)
        if fix is not None:
            sysid = frame[5] if frame[0] == 0xFD else frame[3]
            self.fixes[(network, sysid)] = fix

    # --- states and events -------------------------------------------------------------
    def _fresh(self, now: float) -> None:
        if self.state is RtkState.LOST and self.lost_at is not None:
            msg = f"RTK corrections back from {self.name} after {now - self.lost_at:.1f} s"
        else:
            msg = f"RTK corrections flowing from {self.name}"
        self.state = RtkState.FRESH
        self.lost_at = None
        self.port.note("rtk", msg, source=self.name, state="fresh")

    def _lose(self, reason: str) -> None:
        self.state = RtkState.LOST
        self.lost_at = self._now()
        self.port.note(
            "rtk",
            f"RTK corrections lost ({self.name}): {reason}",
            level="warning",
            source=self.name,
            state="lost",
            reason=reason,
        )

    def check_stale(self) -> None:
        """Fresh corrections that stopped for ``stale_after`` seconds are lost."""
        if self.state is RtkState.FRESH and self.last_good is not None:
            quiet = self._now() - self.last_good
            if quiet > self.spec.stale_after:
                self._lose(f"no good frame for {quiet:.1f} s")

    def figures(self) -> dict[str, Any]:
        """What every view shows (JSON-serialisable): ``age`` seconds since the last good
        frame (None: none yet), ``rate`` bytes/s of good RTCM received and ``link_rate``
        bytes/s put on each link over the last :data:`RATE_WINDOW` seconds."""
        now = self._now()
        return {
            "source": self.name,
            "state": self.state.value,
            "connected": self.connected,
            "age": None if self.last_good is None else round(now - self.last_good, 2),
            "rate": round(windowed_rate(self._received, now, RATE_WINDOW), 1),
            "link_rate": round(windowed_rate(self._sent, now, RATE_WINDOW), 1),
            "rate_limit": self.spec.rate_limit,
            **self.counters,
            "types": {str(k): v for k, v in sorted(self.types.items())},
            # Vehicles whose GPS reports an RTK fix (fixed, float) of those heard.
            "rtk_fixed": sum(f == RTK_FIXED for f in self.fixes.values()),
            "rtk_float": sum(f == RTK_FLOAT for f in self.fixes.values()),
            "vehicles": len(self.fixes),
        }
