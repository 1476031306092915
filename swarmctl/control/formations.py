"""Formations: slot offsets Δ_j from the formation centre, and their geometry.

Slots are ``x^d_j = x^r* + Δ_j``. Eq. 2 makes the centre the mean of the slots, so
offsets are re-centred to zero mean. λ is the radius of the smallest ball centred on
the formation centre that covers every slot, ``max_j |Δ_j|`` (paper notes, item 5,
docs/paper-notes.md#item-5: the paper's λ = √2/2 belongs to slots at (±½, ±½), not to its
own (±2, ±2)).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.distance import pdist

from swarmctl.control.tasks import Array


@dataclass(frozen=True)
class Formation:
    """A fixed formation (Definition 1): offsets that do not change in time."""

    offsets: Array

    def __post_init__(self) -> None:
        off = np.asarray(self.offsets, dtype=float)
        if off.ndim != 2 or off.shape[1] not in (2, 3) or off.shape[0] < 1:
            raise ValueError(f"offsets must be an (n, 2) or (n, 3) array, got shape {off.shape}")
        object.__setattr__(self, "offsets", off - off.mean(axis=0))

    @property
    def n(self) -> int:
        return self.offsets.shape[0]

    @property
    def dim(self) -> int:
        return self.offsets.shape[1]

    @cached_property
    def covering_radius(self) -> float:
        """λ: radius of the ball about the centre covering all slots (paper notes, item 5:
        docs/paper-notes.md#item-5)."""
        return float(np.linalg.norm(self.offsets, axis=1).max())

    @cached_property
    def min_spacing(self) -> float:
        """Smallest distance between two slots (∞ for a single slot)."""
        return float(pdist(self.offsets).min()) if self.n > 1 else float("inf")

    def slots(self, centre: Array) -> Array:
        """Slot positions ``x^r* + Δ_j`` for a centre shaped ``(..., d)``."""
        return np.asarray(centre)[..., None, :] + self.offsets

    def lifted(self, dim: int) -> Formation:
        """The same formation in ``dim`` dimensions (a planar one gets z = 0)."""
        if dim == self.dim:
            return self
        if dim == 3 and self.dim == 2:
            return Formation(np.column_stack([self.offsets, np.zeros(self.n)]))
        raise ValueError("a 3D formation cannot be flown in 2D")


def rectangle(rows: int, cols: int, spacing: float, spacing_y: float | None = None) -> Formation:
    """A ``rows × cols`` grid. The paper's square is ``rectangle(2, 2, 4)``."""
    sy = spacing if spacing_y is None else spacing_y
    xs, ys = np.meshgrid(np.arange(cols) * spacing, np.arange(rows) * sy, indexing="xy")
    return Formation(np.column_stack([xs.ravel(), ys.ravel()]))


def line(n: int, spacing: float) -> Formation:
    """``n`` slots abreast along the first axis."""
    return Formation(np.column_stack([np.arange(n) * spacing, np.zeros(n)]))


def wedge(n: int, spacing: float, angle_deg: float = 90.0) -> Formation:
    """A V with its apex leading along +x; ``angle_deg`` is the full opening angle."""
    half = np.deg2rad(angle_deg) / 2
    pts = [(0.0, 0.0)]
    for k in range(1, n):
        rank, side = (k + 1) // 2, 1 if k % 2 else -1
        pts.append((-rank * spacing * np.cos(half), side * rank * spacing * np.sin(half)))
    return Formation(np.array(pts))


def ring(n: int, radius: float) -> Formation:
    """``n`` slots evenly on a circle."""
    a = 2 * np.pi * np.arange(n) / n
    return Formation(radius * np.column_stack([np.cos(a), np.sin(a)]))


def cube(per_side: int, spacing: float) -> Formation:
    """A 3D grid of ``per_side³`` slots; ``cube(2, s)`` is the cube of 8."""
    g = np.arange(per_side) * spacing
    xs, ys, zs = np.meshgrid(g, g, g, indexing="ij")
    return Formation(np.column_stack([xs.ravel(), ys.ravel(), zs.ravel()]))


def sphere(n: int, radius: float) -> Formation:
    """``n`` nearly even points on a sphere (Fibonacci lattice).

    The raw lattice's mean is not zero, and re-centring (eq. 2) would pull the points
    off the sphere; alternately re-centring and projecting back converges to points
    that are both centred and on the sphere.
    """
    k = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * k / n)
    azimuth = np.pi * (1 + 5**0.5) * k
    p = np.column_stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    )
    for _ in range(200):
        p -= p.mean(axis=0)
        p /= np.linalg.norm(p, axis=1, keepdims=True)
    return Formation(radius * p)


def vertical(formation: Formation) -> Formation:
    """A planar formation stood up in the vertical east–up plane, in the flight's 3D frame
    ``[north, east, up]``: the shape's first axis becomes up and its second axis east
    (north 0). A ``line`` becomes a column, a ``wedge`` (apex leading along +x) a chevron
    with its apex on top, a rectangle a wall facing north."""
    if formation.dim != 2:
        raise ValueError("only a planar (2D) formation can be stood up in a vertical plane")
    off = formation.offsets
    return Formation(np.column_stack([np.zeros(formation.n), off[:, 1], off[:, 0]]))


SHAPES = {
    "rectangle": rectangle,
    "grid": rectangle,
    "line": line,
    "wedge": wedge,
    "ring": ring,
    "cube": cube,
    "sphere": sphere,
}
