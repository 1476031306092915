"""A SiK telemetry radio between the vehicles and the bridge (off unless configured).

SiK radios (3DR, RFD900, Holybro) carry MAVLink over a half-duplex, time-division link;
the model, per radio (one for the whole network with ``shared``, else one per vehicle):

- **Air rate and budget.** Of the air rate (``air_kbps``, SiK's AIR_SPEED, 64 by
  default) about 90 % carries payload in one direction (preamble, sync word, header,
  CRC and the TDM guard take the rest); Golay ECC (``ecc``) doubles every byte, halving
  it. That is :attr:`RadioConfig.bytes_per_second`, the rate at which a radio empties
  its buffer while it holds the air.
- **Time division.** The two ends take turns: the one holding the token transmits for
  at most ``max_window_ms`` (MAX_WINDOW, 131 ms by default) in packets of at most 252
  bytes, then the other end has its turn. An end with nothing to send yields at once,
  so one busy direction gets the whole budget and two busy directions about half each
  (the ~16 kbit/s per direction of 64 kbit/s with ECC, PX4 issue #1206). A frame waits
  for its end's window: up to a whole window of the other direction.
- **Serial buffer.** Each end buffers what waits for the air in 2048 bytes; a frame
  that does not fit is dropped at the tail (SiK's serial overflow), whole, as MAVLink
  framing keeps frames whole.
- **RADIO_STATUS.** With MAVLink framing the ground radio injects one RADIO_STATUS
  (system id 51 ``'3'``, component 68 ``'D'``, as SiK's mavlink.c has it) into its
  serial stream to the ground station each time it transmits a HEARTBEAT of the ground
  station (SiK's ``seen_mavlink``; about once a second). ``txbuf`` is the free part of
  its serial buffer in percent (MAVLink: "remaining free transmitter buffer space"), so
  it falls while a burst waits; ``rssi``/``remrssi``/``noise``/``remnoise`` are fixed
  plausible values and ``rxerrors``/``fixed`` 0 (no bit errors are modelled; the link
  faults of :mod:`swarmctl_sitl.faults` still apply).

Everything runs on the event loop's clock (``loop.time()``, ``asyncio.sleep``), so it
behaves the same on simulated time; durations are simulated seconds divided by the
stand-in's speedup.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

#: Payload share of the air time in one direction with ECC off (ArduPilot wiki, "SiK
#: Radio - Advanced Configuration"; PX4 issue #1206).
USABLE_SHARE = 0.9
#: Largest air packet (bytes).
MAX_PACKET = 252
#: Each end's serial buffer (bytes).
SERIAL_BUFFER = 2048
#: SiK's RADIO_STATUS source: '3' and 'D' ("3D radio").
RADIO_SYSID = 51
RADIO_COMPID = 68
#: Fixed levels of RADIO_STATUS (SiK units, about 1.9 per dBm above -127 dBm).
RSSI = 180
NOISE = 40
#: Where RADIO_STATUS frames go (the serial port to the ground station).
StatusSink = Callable[[bytes], None]


@dataclass(frozen=True)
class RadioConfig:
    """A SiK radio's settings (``sitl.radio``, ``--radio``)."""

    air_kbps: float = 64.0
    ecc: bool = False
    max_window_ms: float = 131.0
    #: One radio for every vehicle of the network (a multipoint network or one ground
    #: modem); False: one per vehicle.
    shared: bool = True

    def __post_init__(self) -> None:
        if not self.air_kbps > 0:
            raise ValueError(f"radio air_kbps must be positive, not {self.air_kbps}")
        if not self.max_window_ms > 0:
            raise ValueError(f"radio max_window_ms must be positive, not {self.max_window_ms}")

    @property
    def bytes_per_second(self) -> float:
        """Payload bytes per second while one end holds the air."""
        rate = self.air_kbps * 1000 / 8 * USABLE_SHARE
        return rate / 2 if self.ecc else rate


class Direction(enum.Enum):
    """Which end transmits: the ground radio (to the vehicles) or the air radio."""

    UP = "up"
    DOWN = "down"


@dataclass
class _Frame:
    size: int
    left: int
    deliver: Callable[[], None]
    #: A ground station's HEARTBEAT: RADIO_STATUS goes here once it is sent.
    status_to: StatusSink | None = None


@dataclass
class RadioCounters:
    """What one direction of a radio carried and dropped (frames and bytes)."""

    frames: int = 0
    bytes: int = 0
    dropped: int = 0
    dropped_bytes: int = 0


@dataclass
class End:
    """One end's serial buffer: frames waiting for the air, oldest first."""

    capacity: int = SERIAL_BUFFER
    queue: deque[_Frame] = field(default_factory=deque)
    queued: int = 0
    counters: RadioCounters = field(default_factory=RadioCounters)

    def offer(self, frame: _Frame) -> bool:
        """Buffer ``frame``; False (dropped at the tail) if it does not fit."""
        if self.queued + frame.size > self.capacity:
            self.counters.dropped += 1
            self.counters.dropped_bytes += frame.size
            return False
        self.queue.append(frame)
        self.queued += frame.size
        return True

    def transmit(self, n: int) -> list[_Frame]:
        """Take ``n`` bytes off the head; the frames whose last byte went."""
        done = []
        self.queued -= n
        while n > 0 and self.queue:
            head = self.queue[0]
            took = min(n, head.left)
            head.left -= took
            n -= took
            if head.left == 0:
                done.append(self.queue.popleft())
        self.counters.frames += len(done)
        self.counters.bytes += sum(f.size for f in done)
        return done

    def free_percent(self) -> int:
        return int(100 * (self.capacity - self.queued) / self.capacity)


class Radio:
    """A pair of SiK radios (ground and air end) and the air between them."""

    def __init__(self, config: RadioConfig, speedup: float = 1.0) -> None:
        self.cfg = config
        self.speedup = speedup
        self.ends = {Direction.UP: End(), Direction.DOWN: End()}
        self._mav = mavlink.MAVLink(None, RADIO_SYSID, RADIO_COMPID)
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._turn = Direction.UP
        #: Simulated seconds the air spent in each direction's windows.
        self.air_time = {Direction.UP: 0.0, Direction.DOWN: 0.0}

    # --- the two serial ports ---------------------------------------------------------
    def send(
        self,
        direction: Direction,
        size: int,
        deliver: Callable[[], None],
        status_to: StatusSink | None = None,
    ) -> bool:
        """A frame of ``size`` bytes into ``direction``'s end; ``deliver`` runs when its
        last byte has crossed the air. ``status_to``: the frame is a ground station's
        HEARTBEAT, and the ground radio writes RADIO_STATUS there once it has sent it.
        False: dropped (the buffer was full)."""
        ok = self.ends[direction].offer(_Frame(size, size, deliver, status_to))
        if ok:
            self._wake.set()
        return ok

    def status(self) -> mavlink.MAVLink_message:
        """The ground radio's RADIO_STATUS now."""
        return mavlink.MAVLink_radio_status_message(
            RSSI, RSSI, self.ends[Direction.UP].free_percent(), NOISE, NOISE, 0, 0
        )

    def status_frame(self) -> bytes:
        """RADIO_STATUS as the radio writes it: MAVLink 2, from 51/68, unsigned."""
        return self.status().pack(self._mav)

    # --- the air ------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="sitl-radio")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        """Hand the air back and forth: the token holder sends for one window, an end
        with nothing to send yields at once."""
        while True:
            ready = [d for d in (self._turn, _other(self._turn)) if self.ends[d].queue]
            if not ready:
                self._wake.clear()
                await self._wake.wait()
                continue
            await self._window(ready[0])
            self._turn = _other(ready[0])

    async def _window(self, direction: Direction) -> None:
        """One transmit window of ``direction``: packets until its buffer is empty or
        the window is over (a packet that would overrun it waits for the next)."""
        end = self.ends[direction]
        rate = self.cfg.bytes_per_second
        left = self.cfg.max_window_ms / 1000
        while end.queued and left > 0:
            n = min(MAX_PACKET, end.queued, int(left * rate))
            if n <= 0:
                break
            air = n / rate
            await asyncio.sleep(air / self.speedup)
            left -= air
            self.air_time[direction] += air
            for frame in end.transmit(n):
                frame.deliver()
                if frame.status_to is not None:
                    frame.status_to(self.status_frame())


def _other(d: Direction) -> Direction:
    return Direction.DOWN if d is Direction.UP else Direction.UP
