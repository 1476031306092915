"""One shared local frame for the whole swarm.

Every vehicle reports its own local position relative to its own EKF origin, and the
origins differ (each vehicle's home), so the bridge does not use LOCAL_POSITION_NED.
It converts each position (``Telemetry.geodetic``) to **NED metres about one shared geodetic
origin** (north, east, down), with pymap3d. NED matches the frame velocity setpoints
are sent in (MAV_FRAME_LOCAL_NED), so the controller's (x, y) are (north, east) and a
commanded velocity goes out unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True)
class SharedFrame:
    """NED about ``origin`` = (latitude°, longitude°, altitude m AMSL)."""

    lat: float
    lon: float
    alt: float

    def to_ned(self, lat, lon, alt) -> np.ndarray:
        """Geodetic position(s) → NED metres, shape ``(..., 3)``."""
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, self.lat, self.lon, self.alt)
        return np.stack(np.broadcast_arrays(n, e, d), axis=-1)

    def to_geodetic(self, ned: np.ndarray) -> np.ndarray:
        """NED metres → (latitude°, longitude°, altitude m AMSL), shape ``(..., 3)``."""
        ned = np.asarray(ned, dtype=float)
        lat, lon, alt = pymap3d.ned2geodetic(
            ned[..., 0], ned[..., 1], ned[..., 2], self.lat, self.lon, self.alt
        )
        return np.stack(np.broadcast_arrays(lat, lon, alt), axis=-1)

    @classmethod
    def at_home(cls, home: tuple[float, float, float]) -> SharedFrame:
        """The frame about a vehicle's home (``Telemetry.home``, e.g. the first vehicle's)."""
        return cls(*home)
