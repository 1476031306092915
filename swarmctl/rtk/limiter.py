"""A token bucket over the bytes RTCM puts on each link.

Corrections share the radio with the setpoints, heartbeats and commands that keep the
swarm flying; a base station with four constellations, or a burst after a reconnect,
would otherwise fill it. Every link carries the same corrections (each
``GPS_RTCM_DATA`` goes to every vehicle), so one bucket holds for each of them.

Whole RTCM frames are taken or refused, never a part (a partial frame is lost at the
receiver anyway). A refused frame is dropped, not queued: a correction that waits is
older than the next epoch's, and a queue behind a slow radio only grows. Observations
(``framing.OBSERVATIONS``) and the base's position and biases (``framing.STATION``) may
empty the bucket; anything else (ephemerides, text, proprietary messages) only the
part of it above :data:`RESERVE`, so when the radio is tight the next epoch's
observations still find room.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Share of the bucket that only essential frames may use.
RESERVE = 0.5


@dataclass
class TokenBucket:
    """``rate`` bytes/s on average, bursts up to ``burst`` bytes (default one second's)."""

    rate: float
    burst: float = 0.0
    tokens: float = -1.0
    last: float | None = None

    def __post_init__(self) -> None:
        if self.rate <= 0:
            raise ValueError("rate must be positive")
        if self.burst <= 0:
            self.burst = self.rate  # one epoch of a 1 Hz base at the full rate
        if self.tokens < 0:
            self.tokens = self.burst

    def refill(self, now: float) -> None:
        if self.last is not None and now > self.last:
            self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now if self.last is None else max(self.last, now)

    def take(self, size: int, now: float, essential: bool = True) -> bool:
        """Spend ``size`` bytes at time ``now`` (s); False (nothing spent) if they do not fit.

        A non-essential frame must leave :data:`RESERVE` of the bucket for essential
        ones. A frame larger than the whole bucket passes when the bucket is full (else
        it could never pass), leaving it in debt until it refilled.
        """
        self.refill(now)
        floor = RESERVE * self.burst if not essential else 0.0
        if self.tokens - size >= floor or (essential and self.tokens >= self.burst):
            self.tokens -= size
            return True
        return False
