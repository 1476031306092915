"""Local NED about each vehicle's home → geodetic, as pymap3d computes it, for less CPU.

Every telemetry tick turns each vehicle's NED position about its home into latitude,
longitude and altitude (``pymap3d.ned2geodetic``), and that was a tenth of a flight's
CPU on simulated time. Two parts of it are waste on this path:

* the homes' own conversion (their ECEF position, the sines and cosines of their
  latitude and longitude), which ``enu2ecef`` repeats every call and which never
  changes;
* ``ecef2geodetic``'s care for points on the Earth's axis or at its centre (three
  ``numpy.isclose``, a gather of the other points and a scatter back), which no
  vehicle is near: a batch with such a point is handed to pymap3d as it is.

Everything else is pymap3d's own arithmetic (3.2: You, 2000, "Transformation of
Cartesian to Geodetic Coordinates without Iterations"), the same numpy functions in the
same order, so the figures are pymap3d's bit for bit (tests/test_sitl_geodesy.py): the
stand-in's telemetry, and with it every flight, stays exactly as it was.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
from pymap3d.ellipsoid import Ellipsoid

_WGS84 = Ellipsoid.from_name("wgs84")
_A = _WGS84.semimajor_axis
_B = _WGS84.semiminor_axis
_E = np.sqrt(_A**2 - _B**2)  # as ecef2geodetic computes it
#: ecef2geodetic's bound for its near-pole patches of latitude and altitude.
_LIM_PI2 = math.pi / 2 - np.finfo(np.float64).eps


class HomeFrames:
    """NED metres about each of N homes → (latitude°, longitude°, altitude m), vectorised."""

    def __init__(self, homes: np.ndarray) -> None:
        """``homes``: (N, 3) latitude°, longitude°, altitude m AMSL."""
        lat0, lon0, h0 = homes[:, 0], homes[:, 1], homes[:, 2]
        self.x0, self.y0, self.z0 = pymap3d.geodetic2ecef(lat0, lon0, h0)
        lat0, lon0 = np.radians(lat0), np.radians(lon0)
        self._sin_lat, self._cos_lat = np.sin(lat0), np.cos(lat0)
        self._sin_lon, self._cos_lon = np.sin(lon0), np.cos(lon0)

    def to_geodetic(
        self, n: np.ndarray, e: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``pymap3d.ned2geodetic(n, e, d, *homes.T)``: ENU turned to ECEF about each home
        (``enu2uvw``), then :func:`ecef_to_geodetic`."""
        up = -d
        t = self._cos_lat * up - self._sin_lat * n
        w = self._sin_lat * up + self._cos_lat * n
        u = self._cos_lon * t - self._sin_lon * e
        v = self._sin_lon * t + self._cos_lon * e
        return ecef_to_geodetic(self.x0 + u, self.y0 + v, self.z0 + w)


def ecef_to_geodetic(
    x: np.ndarray, y: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pymap3d.ecef2geodetic(x, y, z)`` (WGS84, degrees) of 1-d arrays, without its
    special case of points on the axis or at the centre (those go to pymap3d)."""
    r = np.sqrt(x**2 + y**2 + z**2)
    u = np.sqrt(0.5 * (r**2 - _E**2) + 0.5 * np.hypot(r**2 - _E**2, 2 * _E * z))
    hxy = np.hypot(x, y)
    # np.isclose(a, 0) of its default tolerances, NaN and infinity included (not close)
    if (np.abs(u) <= 1e-8).any() or (np.abs(hxy) <= 1e-8).any():
        return pymap3d.ecef2geodetic(x, y, z)
    huE = np.hypot(u, _E)
    beta = np.arctan(huE / u * z / hxy)
    beta += ((_B * u - _A * huE + _E**2) * np.sin(beta)) / (
        _A * huE * 1 / np.cos(beta) - _E**2 * np.cos(beta)
    )
    lat = np.arctan(_A / _B * np.tan(beta))
    lat = np.where(beta >= _LIM_PI2, math.pi / 2, lat)
    lat = np.where(beta <= -_LIM_PI2, -math.pi / 2, lat)
    lon = np.arctan2(y, x)
    cos_beta = np.cos(beta)
    cos_beta = np.where(beta >= _LIM_PI2, 0, cos_beta)
    cos_beta = np.where(beta <= -_LIM_PI2, 0, cos_beta)
    alt = np.hypot(z - _B * np.sin(beta), hxy - _A * cos_beta)
    inside = x**2 / _A**2 + y**2 / _A**2 + z**2 / _B**2 < 1
    if inside.any():
        alt[inside] = -alt[inside]
    return np.degrees(lat), np.degrees(lon), alt
