"""Vehicle time: the controller runs on the clock in the telemetry, not on the wall.

Under a SITL speedup the vehicles' ``time_boot_ms`` runs faster than the wall; a
controller on wall time would then integrate its leader and its gains too slowly. The
clock estimates the rate of vehicle time against the wall from the reference
vehicle's timestamps and integrates it, so it stays continuous when the reference
vehicle is lost and another takes over.

Vehicles are powered on at different times, so their ``time_boot_ms`` differ by their
boot offsets (minutes, in the field). A rate is therefore only ever measured between
two timestamps of one vehicle: a change of reference (``observe(..., source=k)`` with
another ``k``), or a vehicle's clock going back (a reboot), restarts the samples, and the
clock runs on at the rate it had until the new reference has given a span of
:data:`MIN_SPAN` wall seconds. Mission time neither leaps nor changes pace at a change.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable

from swarmctl import timebase

#: Rate estimates use samples spanning at least this many wall seconds.
MIN_SPAN = 0.5
WINDOW = 4.0


class VehicleClock:
    def __init__(self, rate: float = 1.0) -> None:
        self.rate = rate
        self._samples: deque[tuple[float, float]] = deque()
        self._anchor_wall = timebase.now()
        self._anchor_t = 0.0
        #: Whether the rate has been measured (not just assumed).
        self.calibrated = False
        #: The vehicle the samples are of (None: not named by the caller).
        self.source: Hashable | None = None
        #: How many times the samples were restarted (a new reference, or a reboot).
        self.restarts = 0

    def now(self, wall: float | None = None) -> float:
        """Vehicle seconds since the clock started."""
        wall = timebase.now() if wall is None else wall
        return self._anchor_t + (wall - self._anchor_wall) * self.rate

    def observe(self, vehicle_time: float, wall: float, source: Hashable | None = None) -> None:
        """A timestamp from the reference vehicle ``source`` and the wall time it arrived.

        Samples of one vehicle only are compared: another ``source`` than the last one's,
        or a vehicle time before the last one (a reboot), restarts them, keeping the
        current rate and the time reached."""
        s = self._samples
        if s and (source != self.source or vehicle_time < s[-1][1]):
            s.clear()
            self.restarts += 1
        self.source = source
        s.append((wall, vehicle_time))
        while s and wall - s[0][0] > WINDOW:
            s.popleft()
        span = s[-1][0] - s[0][0]
        if span >= MIN_SPAN:
            rate = (s[-1][1] - s[0][1]) / span
            if rate > 0:
                t = self.now(wall)
                self._anchor_wall, self._anchor_t = wall, t
                self.rate = min(max(rate, 0.01), 1000.0)
                self.calibrated = True

    def wall_seconds(self, vehicle_seconds: float) -> float:
        return vehicle_seconds / self.rate
