"""The supervisor's velocity and distance arithmetic: small pure functions over arrays.

The guards of :mod:`swarmctl.fly.supervisor` need the two closest vehicles (the minimum
separation), a pull to a point (the pause), a pull to an altitude layer (a 2D formation)
and a climb limit that keeps a 3D formation in step; each is here alone so it can be
tested and timed alone (``closest_pair`` runs every tick over every vehicle).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: Above this many points :func:`closest_pair` finds its candidates with a k-d tree.
CLOSEST_PAIR_DENSE_MAX = 64
#: Relative margin of the k-d tree's closest distance within which every pair is a
#: candidate, its distance then computed exactly as the dense matrix computes it.
NEAR_TIE = 1e-9


def _pair_distances(pts: np.ndarray) -> np.ndarray:
    """The dense ``(m, m)`` distance matrix, the diagonal infinite."""
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    dist[np.diag_indices(len(pts))] = np.inf
    return dist


def closest_pair(pts: np.ndarray) -> tuple[float, int, int]:
    """``(distance, a, b)`` of the two closest of ``pts`` ``(m, 3)``, ``m ≥ 2``.

    The dense matrix's values exactly: the distance is its ``min()`` and ``(a, b)`` the
    first cell holding it (row-major: the smallest ``a``, then the smallest ``b > a``).
    For many points a k-d tree finds the pairs within a hair (:data:`NEAR_TIE`) of the
    closest distance and only their distances are computed, as the matrix does, so no
    ``(m, m)`` matrix is built; non-finite coordinates take the dense way.
    """
    pts = np.asarray(pts, dtype=float)
    m = len(pts)
    if m <= CLOSEST_PAIR_DENSE_MAX or not np.isfinite(pts).all():
        dist = _pair_distances(pts)
        a, b = np.unravel_index(dist.argmin(), dist.shape)
        return float(dist.min()), int(a), int(b)
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    near, _ = tree.query(pts, k=2)
    closest = float(near[:, 1].min())
    scale = 1.0 + float(np.abs(pts).max())
    radius = closest + NEAR_TIE * (closest + scale)
    pairs = tree.query_pairs(radius, output_type="ndarray")  # i < j
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(pts[i] - pts[j], axis=-1)
    best = dist.min()
    tied = np.flatnonzero(dist == best)
    k = tied[np.lexsort((j[tied], i[tied]))[0]]
    return float(best), int(i[k]), int(j[k])


def hold_at(point: np.ndarray, x: np.ndarray, gain: float, cap: float) -> np.ndarray:
    """Velocities ``(m, d)`` that bring each vehicle to its ``point`` (P, each capped at
    ``cap`` m/s in norm)."""
    v = gain * (np.asarray(point, float) - np.asarray(x, float))
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(speed > cap, v * (cap / np.maximum(speed, 1e-12)), v)


def altitude_hold(target: np.ndarray, up: np.ndarray, gain: float, max_climb: float) -> np.ndarray:
    """Climb rate (m/s, up) that brings each vehicle to its layer (P, saturated)."""
    return np.clip(gain * (target - up), -max_climb, max_climb)


def climb_limited(v: np.ndarray, max_climb: float) -> np.ndarray:
    """3D velocities [north, east, up] ``(m, 3)`` whose verticals are within ``max_climb``:
    all scaled by one factor, so every direction is kept and the swarm stays in step
    (the controller's synchronised straight lines to assigned slots keep clear of one
    another only when flown in step: Turpin et al., CAPT); only slower."""
    v = np.asarray(v, dtype=float)
    vz = float(np.abs(v[:, 2]).max()) if len(v) else 0.0
    return v * (max_climb / vz) if vz > max_climb else v
