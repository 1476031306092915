"""Vehicle time: the controller runs on the clock in the telemetry, not on the wall.

Under a SITL speedup the vehicles' ``time_boot_ms`` runs faster than the wall; a
controller on wall time would then integrate its leader and its gains too slowly. The
clock estimates the rate of vehicle time against the wall from the reference
vehicle's timestamps and integrates it, so it stays continuous when the reference
vehicle is lost and another takes over.
"""

from __future__ import annotations

from collections import deque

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

    def now(self, wall: float | None = None) -> float:
        """Vehicle seconds since the clock started."""
        wall = timebase.now() if wall is None else wall
        return self._anchor_t + (wall - self._anchor_wall) * self.rate

    def observe(self, vehicle_time: float, wall: float) -> None:
        """A timestamp from the reference vehicle and the wall time it arrived."""
        s = self._samples
        if s and vehicle_time < s[-1][1]:
            s.clear()  # the vehicle rebooted or the reference changed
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
