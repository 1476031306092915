"""The stand-in's NED → geodetic conversion is pymap3d's, bit for bit.

``swarmctl_sitl.geodesy`` keeps the homes' conversion and skips ecef2geodetic's case of
points on the Earth's axis; every telemetry frame's latitude, longitude and altitude
must still be exactly what ``pymap3d.ned2geodetic`` gives (the flights' logs depend on
it to the last bit)."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from swarmctl_sitl.geodesy import HomeFrames, ecef_to_geodetic


def _homes(rng: np.random.Generator, n: int, lat: float, lon: float) -> np.ndarray:
    """N homes metres apart about (lat, lon), ground at several heights."""
    return np.column_stack(
        [lat + rng.normal(0, 1e-4, n), lon + rng.normal(0, 1e-4, n), rng.uniform(-50, 3000, n)]
    )


@pytest.mark.parametrize(
    "where", [(47.397742, 8.545594), (-33.9, 151.2), (78.2, 15.6), (0.0, -179.9)]
)
@pytest.mark.parametrize("n", [1, 4, 17])
def test_ned_to_geodetic_is_pymap3ds_bit_for_bit(where, n) -> None:
    rng = np.random.default_rng(n)
    homes = _homes(rng, n, *where)
    frames = HomeFrames(homes)
    for scale in (0.0, 1e-3, 1.0, 100.0, 1e4):
        # (n, 3) positions, passed as the telemetry passes them: strided column views
        p = rng.normal(0, scale, (n, 3))
        got = frames.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
        want = pymap3d.ned2geodetic(
            p[:, 0], p[:, 1], p[:, 2], homes[:, 0], homes[:, 1], homes[:, 2]
        )
        for g, w in zip(got, want, strict=True):
            assert g.tobytes() == np.asarray(w, float).tobytes()


def test_points_on_the_axis_or_inside_the_earth_are_pymap3ds() -> None:
    """The pole and the centre take pymap3d's own path; a point below the ellipsoid
    has a negative altitude, as there."""
    x = np.array([0.0, 0.0, 1000.0, 6.0e6])
    y = np.array([0.0, 0.0, 0.0, 1.0e5])
    z = np.array([6356752.31424518 + 10, 0.0, 6.0e6, 1.0e5])
    for idx in ([0, 3], [1, 3], [2, 3], [3]):
        got = ecef_to_geodetic(x[idx], y[idx], z[idx])
        want = pymap3d.ecef2geodetic(x[idx], y[idx], z[idx])
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
