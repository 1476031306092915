"""Obstacles and their nearest boundary points.

Eqs. 21–23 and 29–34 integrate a Dirac delta along each obstacle's edge; the integral
picks out the boundary point ``s`` nearest to the evaluated position (paper notes,
item 8: docs/paper-notes.md#item-8), so each shape only has to give that point and the
outward normal there. Any shape may move with a constant velocity: its geometry is
evaluated at time ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from swarmctl.control.tasks import Array, norm


@dataclass(frozen=True)
class Obstacle:
    """Base class: a shape translated by ``velocity · t``."""

    velocity: Array | None = field(default=None, kw_only=True)

    @cached_property
    def _velocity(self) -> Array | None:
        """``velocity`` as a float array, once (the geometry is evaluated every step)."""
        return None if self.velocity is None else np.asarray(self.velocity, dtype=float)

    def offset(self, t: float, d: int) -> Array:
        if self._velocity is None:
            return np.zeros(d)
        return self._velocity[:d] * t

    def signed_distance(self, p: Array, t: float = 0.0) -> Array:
        """Distance to the boundary, negative inside; shape ``p.shape[:-1]``."""
        return self.boundary(p, t)[0]

    def boundary(self, p: Array, t: float = 0.0) -> tuple[Array, Array]:
        """``(signed distance, outward normal)`` from one nearest-point computation: the
        obstacle force (eq. 34) needs both, every step."""
        s, n = self.nearest_boundary_point(p, t)
        dist = norm(p - s)
        return np.where(self.contains(p, t), -dist, dist), n

    def nearest_boundary_point(self, p: Array, t: float = 0.0) -> tuple[Array, Array]:
        """``(s, n)``: the boundary point nearest to ``p`` and the outward unit normal there."""
        raise NotImplementedError

    def contains(self, p: Array, t: float = 0.0) -> Array:
        raise NotImplementedError


def _unit(v: Array, fallback: Array) -> Array:
    size = norm(v, keepdims=True)
    return np.where(size > 1e-12, v / np.maximum(size, 1e-12), fallback)


@dataclass(frozen=True)
class Ball(Obstacle):
    """A circle in 2D, a sphere in 3D."""

    center: Array
    radius: float

    @cached_property
    def _center0(self) -> Array:
        """``center`` as a float array, once."""
        return np.asarray(self.center, dtype=float)

    def _center(self, t: float, d: int) -> Array:
        return self._center0[:d] + self.offset(t, d)

    def nearest_boundary_point(self, p: Array, t: float = 0.0) -> tuple[Array, Array]:
        c = self._center(t, p.shape[-1])
        fallback = np.zeros(p.shape[-1])
        fallback[0] = 1.0
        n = _unit(p - c, fallback)
        return c + self.radius * n, n

    def contains(self, p: Array, t: float = 0.0) -> Array:
        c = self._center(t, p.shape[-1])
        return norm(p - c) < self.radius


@dataclass(frozen=True)
class Box(Obstacle):
    """An axis-aligned box (a rectangle in 2D)."""

    lower: Array
    upper: Array

    def _bounds(self, t: float, d: int) -> tuple[Array, Array]:
        off = self.offset(t, d)
        return np.asarray(self.lower, float)[:d] + off, np.asarray(self.upper, float)[:d] + off

    def contains(self, p: Array, t: float = 0.0) -> Array:
        lo, hi = self._bounds(t, p.shape[-1])
        return np.all((p > lo) & (p < hi), axis=-1)

    def nearest_boundary_point(self, p: Array, t: float = 0.0) -> tuple[Array, Array]:
        lo, hi = self._bounds(t, p.shape[-1])
        outside = np.clip(p, lo, hi)
        # Inside, the nearest boundary point lies on the nearest face.
        to_lo, to_hi = p - lo, hi - p
        face_dist = np.concatenate([to_lo, to_hi], axis=-1)
        face = face_dist.argmin(axis=-1)
        d = p.shape[-1]
        axis = face % d
        inside_pt = p.copy()
        face_value = np.where(face < d, lo[axis], hi[axis])
        np.put_along_axis(inside_pt, axis[..., None], face_value[..., None], axis=-1)
        inside_n = np.zeros_like(p)
        np.put_along_axis(inside_n, axis[..., None], np.where(face < d, -1.0, 1.0)[..., None], -1)
        inside = self.contains(p, t)[..., None]
        s = np.where(inside, inside_pt, outside)
        n = np.where(inside, inside_n, _unit(p - outside, inside_n))
        return s, n


@dataclass(frozen=True)
class Polygon(Obstacle):
    """A convex polygon in the horizontal plane; in 3D a vertical prism from ``z_min`` to ``z_max``.

    Vertices are in either winding order. Positions are ``(x, y)`` or ``(x, y, z)``
    with z up; the product's local frame puts altitude on the third axis.
    """

    vertices: Array
    z_min: float = -np.inf
    z_max: float = np.inf

    def _z_range(self, t: float) -> tuple[float, float]:
        """The prism's height range at time t (it moves with the velocity's z part)."""
        dz = self.offset(t, 3)[2] if self.velocity is not None and len(self.velocity) > 2 else 0.0
        return self.z_min + dz, self.z_max + dz

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if area2 < 0:  # make the winding counter-clockwise so outward normals point right
            v = v[::-1]
        object.__setattr__(self, "vertices", v)

    def _edges(self, t: float) -> tuple[Array, Array, Array]:
        a = self.vertices + self.offset(t, 2)
        b = np.roll(a, -1, axis=0)
        edge = b - a
        normal = np.stack([edge[:, 1], -edge[:, 0]], axis=-1)
        normal /= norm(normal, keepdims=True)
        return a, edge, normal

    def _planar(self, p: Array, t: float) -> tuple[Array, Array, Array, Array]:
        """Nearest point on the outline, its normal, signed distance to the outline, inside."""
        a, edge, normal = self._edges(t)
        xy = p[..., None, :2]
        u = np.clip(np.einsum("...ki,ki->...k", xy - a, edge) / np.sum(edge * edge, axis=-1), 0, 1)
        pts = a + u[..., None] * edge
        dist = norm(xy - pts)
        k = dist.argmin(axis=-1)
        s = np.take_along_axis(pts, k[..., None, None], axis=-2)[..., 0, :]
        side = np.einsum("...ki,ki->...k", xy - a, normal)
        inside = np.all(side < 0, axis=-1)
        n_out = _unit(p[..., :2] - s, normal[k])
        n = np.where(inside[..., None], normal[k], n_out)
        dmin = np.take_along_axis(dist, k[..., None], axis=-1)[..., 0]
        return s, n, dmin, inside

    def contains(self, p: Array, t: float = 0.0) -> Array:
        _, _, _, inside = self._planar(p, t)
        if p.shape[-1] == 3:
            z_min, z_max = self._z_range(t)
            inside = inside & (p[..., 2] > z_min) & (p[..., 2] < z_max)
        return inside

    def nearest_boundary_point(self, p: Array, t: float = 0.0) -> tuple[Array, Array]:
        s2, n2, _, inside2 = self._planar(p, t)
        if p.shape[-1] == 2:
            return s2, n2
        # The prism's surface is its wall (outline × [z_min, z_max]) and two caps; the
        # nearest surface point is the nearest of the three faces' nearest points.
        z = p[..., 2]
        z_min, z_max = self._z_range(t)
        xy_in_cap = np.where(inside2[..., None], p[..., :2], s2)
        candidates = [np.concatenate([s2, np.clip(z, z_min, z_max)[..., None]], -1)]
        normals = [np.concatenate([n2, np.zeros_like(z)[..., None]], -1)]
        for cap_z, sign in ((z_max, 1.0), (z_min, -1.0)):
            if np.isfinite(cap_z):
                candidates.append(
                    np.concatenate([xy_in_cap, np.full_like(z, cap_z)[..., None]], -1)
                )
                cap_n = np.zeros_like(p)
                cap_n[..., 2] = sign
                normals.append(cap_n)
        pts = np.stack(candidates, axis=-2)
        dist = norm(p[..., None, :] - pts)
        k = dist.argmin(axis=-1)[..., None, None]
        s = np.take_along_axis(pts, k, axis=-2)[..., 0, :]
        face_n = np.take_along_axis(np.stack(normals, axis=-2), k, axis=-2)[..., 0, :]
        n = np.where(self.contains(p, t)[..., None], face_n, _unit(p - s, face_n))
        return s, n


def obstacle_force(
    p: Array,
    obstacles: list[Obstacle],
    t: float,
    k_c: float,
    rho0: float,
    s0: float,
    lam: float,
    psi_floor: float = 1e-3,
) -> Array:
    """F^c, eqs. 32–34, evaluated at the modified leader (paper notes, item 8:
    docs/paper-notes.md#item-8).

    ``k_c (1/Ψ² - 1/ρ0²) n`` for ``Ψ = |p - s| - s0 - λ < ρ0``, summed over obstacles:
    the clearance left once the formation's radius λ and the safety margin s0 are
    taken off. The ``-1/ρ0²`` term makes the force vanish continuously at ρ0.
    """
    total = np.zeros_like(p, dtype=float)
    for obs in obstacles:
        sd, n = obs.boundary(p, t)
        psi = np.maximum(sd - s0 - lam, psi_floor)
        mag = np.where(psi < rho0, k_c * (1.0 / psi**2 - 1.0 / rho0**2), 0.0)
        total = total + mag[..., None] * n
    return total


def inside_any(p: Array, obstacles: list[Obstacle], t: float) -> Array:
    """Whether each position lies inside any obstacle; shape ``p.shape[:-1]``."""
    hit = np.zeros(p.shape[:-1], dtype=bool)
    for obs in obstacles:
        hit |= obs.contains(p, t)
    return hit
