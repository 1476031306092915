"""One shared local frame for the whole swarm.

Every vehicle reports its own local position relative to its own EKF origin, and the
origins differ (each vehicle's home), so the bridge does not use LOCAL_POSITION_NED.
It converts each GLOBAL_POSITION_INT to **NED metres about one shared geodetic
origin** (north, east, down), with pymap3d. NED matches the frame velocity setpoints
are sent in (MAV_FRAME_LOCAL_NED), so the controller's (x, y) are (north, east) and a
commanded velocity goes out unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink


def has_fix(m: mavlink.MAVLink_message | None) -> bool:
    """Whether a GLOBAL_POSITION_INT holds a position (ArduCopter sends zeros before its fix)."""
    return m is not None and not (m.lat == 0 and m.lon == 0)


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

    def position(self, m: mavlink.MAVLink_message) -> np.ndarray | None:
        """NED position from a GLOBAL_POSITION_INT; None for the all-zero "no fix" message."""
        if not has_fix(m):
            return None
        return self.to_ned(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)

    @staticmethod
    def velocity(m: mavlink.MAVLink_message) -> np.ndarray:
        """NED velocity (m/s) from a GLOBAL_POSITION_INT."""
        return np.array([m.vx, m.vy, m.vz], dtype=float) / 100.0

    @classmethod
    def at_home(cls, m: mavlink.MAVLink_message) -> SharedFrame:
        """The frame about a HOME_POSITION (e.g. the first vehicle's)."""
        return cls(m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
