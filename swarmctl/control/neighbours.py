"""Neighbour lists for large swarms.

The repulsive and local attractive forces decay quickly (as 1/r³ and exp(-r²/2)), so
beyond a cut-off radius their contribution is negligible. A k-d tree turns the
all-pairs sum (O(n²) memory and time) into a sum over the pairs within the cut-off,
which is what keeps a 1000-agent control step in the millisecond range. The cut-off is
exact for the truncated repulsion of ``mapf-assigned`` and costs ~1e-5 of the local
wells, but the untruncated 1/r³ repulsion of ``mapf``/``fpf`` has a tail that, summed
over a large planar swarm, falls off only as ~1/radius: at the default radius of 12 it
moves an edge agent's force by ~0.02 (a fifth of S_max). See docs/performance.md.

One control tick asks several questions of the same positions: the agent pairs of the
repulsion, the (agent, slot) pairs of the local wells, the nearest neighbour of each
agent for the switch rule and the nearest slot for ``fpf``. So that each is answered
once:

* k-d trees are kept in a small :class:`NeighbourCache` that the caller owns (a
  controller keeps one, and hands it to whatever asks about the same positions: its
  switch rule, the simulator's separation), keyed by the *content* of the point set (a
  copy is kept and compared, so a caller mutating its array in place cannot corrupt it):
  the agents' tree is built once per tick, and the nearest-neighbour distances come from
  the pair list already found rather than a second query. Without a cache every call
  builds what it needs and keeps nothing;
* agent pairs are kept once per unordered pair (:class:`SymmetricPairs`), the pair
  forces being antisymmetric;
* (agent, slot) pairs come from a grid fixed to the formation (:class:`_SlotGrid`),
  built once per formation and reused while the leader moves the slots.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.control.tasks import Array, pair_quadratic_form

IndexPairs = tuple[np.ndarray, np.ndarray]

#: Above this many points an unbatched nearest-neighbour or nearest-slot query uses a
#: k-d tree instead of all pairs (the controllers' own switch is ``DENSE_MAX``).
TREE_MIN = 64


class SymmetricPairs:
    """Agent pairs closer than a radius, each unordered pair ``(i < j)`` stored once.

    Behaves as the ``(i, j)`` tuple of ordered pairs in both orders that
    :func:`agent_pairs` has always returned (``i, j = pairs``, ``pairs[0]``,
    ``len(pairs)``), built only when asked for; the force code uses the half list and
    the antisymmetry of pair forces, which halves the arithmetic.
    """

    __slots__ = ("_both", "i", "j")

    def __init__(self, i: np.ndarray, j: np.ndarray) -> None:
        self.i = i
        self.j = j
        self._both: IndexPairs | None = None

    @property
    def both(self) -> IndexPairs:
        """Ordered pairs in both orders: ``(concat(i, j), concat(j, i))``."""
        if self._both is None:
            self._both = (np.concatenate([self.i, self.j]), np.concatenate([self.j, self.i]))
        return self._both

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.both)

    def __getitem__(self, k: int) -> np.ndarray:
        return self.both[k]

    def __len__(self) -> int:
        return 2

    def __repr__(self) -> str:
        return f"SymmetricPairs({self.i.size} unordered pairs)"


class _Entry:
    """A k-d tree over an owned copy of the points, and the pair lists found on it."""

    __slots__ = ("pairs", "points", "tree")

    def __init__(self, points: Array) -> None:
        self.points = np.array(points, dtype=np.float64, order="C", copy=True)
        # Unbalanced (sliding-midpoint) trees build 2-3x faster and query as fast.
        self.tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
        self.pairs: dict[float, SymmetricPairs] = {}


class NeighbourCache:
    """The k-d trees (with the pair lists found on them) and slot grids of the last few
    questions about one swarm, most recent first.

    Owned by whoever asks several questions of the same positions (a
    :class:`~swarmctl.control.methods.FormationController` keeps one), so that nothing
    is shared behind a caller's back: two controllers, threads or tests never see each
    other's trees. ``size`` trees and grids are kept: one tick needs the agents' and the
    slots'.
    """

    def __init__(self, size: int = 2) -> None:
        self.size = size
        self.entries: list[_Entry] = []
        self.slot_grids: list[_SlotGrid] = []

    def entry(self, points: Array) -> _Entry:
        """The tree over ``points`` (same shape and values), built if missing."""
        points = np.asarray(points)
        entries = self.entries
        for k, e in enumerate(entries):
            if e.points.shape == points.shape and np.array_equal(e.points, points):
                if k:
                    entries.insert(0, entries.pop(k))
                return e
        e = _Entry(points)
        entries.insert(0, e)
        del entries[self.size :]
        return e

    def slot_grid(self, slots: Array, radius: float) -> _SlotGrid:
        """The grid of ``slots`` (their layout, to its tolerance) at ``radius``."""
        grids = self.slot_grids
        for k, g in enumerate(grids):
            if g.fits(slots, radius):
                if k:
                    grids.insert(0, grids.pop(k))
                return g
        g = _SlotGrid(slots, radius)
        grids.insert(0, g)
        del grids[self.size :]
        return g

    def clear(self) -> None:
        self.entries.clear()
        self.slot_grids.clear()


def _entry(points: Array, cache: NeighbourCache | None) -> _Entry:
    return _Entry(np.asarray(points)) if cache is None else cache.entry(points)


def agent_pairs(x: Array, radius: float, cache: NeighbourCache | None = None) -> SymmetricPairs:
    """Ordered pairs ``(i, j)``, ``i != j``, of agents closer than ``radius`` (both orders).

    Returned as :class:`SymmetricPairs`, which unpacks to that tuple and also carries
    each unordered pair once.
    """
    e = _entry(x, cache)
    pairs = e.pairs.get(radius)
    if pairs is None:
        p = e.tree.query_pairs(radius, output_type="ndarray")
        pairs = SymmetricPairs(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]))
        e.pairs[radius] = pairs
    return pairs


class _SlotGrid:
    """Candidate slots for each cell of a grid fixed to the formation.

    Slots move with the leader as one rigid translation, so the structure is built
    once, relative to the first slot, and reused for as long as the slots keep that
    layout (to ``tol``, far below any distance that matters; the candidate radius has a
    margin above it). A query looks up each agent's cell, expands its candidate list
    and keeps the pairs whose distance, computed from the actual slots, is within the
    radius: the pairs are exact, the grid only prunes.
    """

    def __init__(self, slots: Array, radius: float) -> None:
        m, d = slots.shape
        self.radius = float(radius)
        self.rel = slots - slots[0]
        self.tol = 1e-9 * max(1.0, float(np.abs(self.rel).max()), self.radius)
        self.h = h = (SLOT_CELL_RATIO if d <= 2 else SLOT_CELL_RATIO_3D) * self.radius
        reach = self.radius + 0.5 * h * np.sqrt(d) + 4 * self.tol
        k = int(np.ceil(reach / h))
        cells = np.floor(self.rel / h).astype(np.int64)
        self.lo = cells.min(axis=0) - k
        self.shape = cells.max(axis=0) + k - self.lo + 1
        self.strides = np.cumprod(np.concatenate([self.shape[1:], [1]])[::-1])[::-1].copy()
        offsets = np.stack(np.meshgrid(*[np.arange(-k, k + 1)] * d, indexing="ij"), -1)
        offsets = offsets.reshape(-1, d)
        keys, owners = [], []
        step = max(1, 2**20 // offsets.shape[0])  # bound the temporaries
        for a in range(0, m, step):
            c = cells[a : a + step, None, :] + offsets  # (chunk, cells, d)
            gap = (c + 0.5) * h - self.rel[a : a + step, None, :]
            near = np.einsum("...i,...i->...", gap, gap) <= reach * reach
            keys.append(((c - self.lo) @ self.strides)[near])
            owners.append(np.nonzero(near)[0] + a)
        key = np.concatenate(keys)
        order = np.argsort(key, kind="stable")  # slots stay ascending within a cell
        self.keys, self.start, self.count = np.unique(
            key[order], return_index=True, return_counts=True
        )
        self.candidates = np.concatenate(owners)[order]
        # A dense key -> cell table when the grid is not much larger than its content.
        size = int(np.prod(self.shape, dtype=np.float64))
        self.table: np.ndarray | None = None
        if size <= max(1 << 16, 16 * self.keys.size):
            self.table = np.full(size, -1, dtype=np.intp)
            self.table[self.keys] = np.arange(self.keys.size)

    def fits(self, slots: Array, radius: float) -> bool:
        return (
            radius == self.radius
            and slots.shape == self.rel.shape
            and float(np.abs(slots - slots[0] - self.rel).max()) <= self.tol
        )

    def pairs(self, x: Array, slots: Array) -> IndexPairs:
        c = np.floor((x - slots[0]) / self.h).astype(np.int64) - self.lo
        inside = np.ones(c.shape[0], dtype=bool)
        for ck, size in zip(c.T, self.shape, strict=True):
            inside &= ck.view(np.uint64) < size  # negative indices wrap to huge ones
        key = np.where(inside, c @ self.strides, 0)
        if self.table is not None:
            pos = self.table[key]
            agents = np.flatnonzero(inside & (pos >= 0))
        else:
            pos = np.minimum(np.searchsorted(self.keys, key), self.keys.size - 1)
            agents = np.flatnonzero(inside & (self.keys[pos] == key))
        cell = pos[agents]
        count = self.count[cell]
        first = np.cumsum(count) - count
        i = np.repeat(agents, count)
        j = self.candidates[np.repeat(self.start[cell] - first, count) + np.arange(i.size)]
        d2 = np.zeros(i.size)
        xt, st = np.ascontiguousarray(x.T), np.ascontiguousarray(slots.T)
        for xk, sk in zip(xt, st, strict=True):
            diff = np.take(xk, i)
            diff -= np.take(sk, j)
            d2 += diff * diff
        keep = d2 <= self.radius * self.radius
        return i[keep], j[keep]


#: Cell size of the slot grid as a fraction of the radius: smaller cells give fewer
#: spurious candidates per agent and more cells per slot to store.
SLOT_CELL_RATIO = 0.25
#: In 3D the stored lists grow as the cube of the inverse ratio: coarser cells.
SLOT_CELL_RATIO_3D = 0.5


def agent_slot_pairs(
    x: Array, slots: Array, radius: float, cache: NeighbourCache | None = None
) -> IndexPairs:
    """Pairs ``(agent i, slot j)`` closer than ``radius`` (at most ``radius`` apart).

    Uses a grid fixed to the formation (built once per formation and radius, reused
    while the leader moves), sorted by agent.
    """
    x = np.asarray(x, dtype=np.float64)
    slots = np.asarray(slots, dtype=np.float64)
    if slots.shape[0] == 0 or x.shape[0] == 0 or not radius > 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty.copy()
    grid = _SlotGrid(slots, radius) if cache is None else cache.slot_grid(slots, radius)
    return grid.pairs(x, slots)


def nearest_slot_index(x: Array, slots: Array, cache: NeighbourCache | None = None) -> np.ndarray:
    """Index of the slot nearest to each agent (one swarm, a k-d tree over the slots)."""
    _, idx = _entry(slots, cache).tree.query(x, k=1)
    return idx


def scatter_sum(index: np.ndarray, values: Array, n: int) -> Array:
    """Sum the rows of ``values`` (shape ``(m, d)``) into ``n`` rows by ``index``."""
    cols = np.ascontiguousarray(values.T)
    out = np.empty((n, values.shape[-1]))
    for k, col in enumerate(cols):
        out[:, k] = np.bincount(index, weights=col, minlength=n)
    return out


def scatter_antisymmetric(i: np.ndarray, j: np.ndarray, g: Array, n: int) -> Array:
    """``out[a] = Σ_{i=a} g - Σ_{j=a} g`` for unordered pairs with ``g(j, i) = -g(i, j)``.

    ``g`` is ``(d, m)``, one contiguous row per dimension; the result is ``(n, d)``.
    """
    out = np.empty((n, g.shape[0]))
    for k, row in enumerate(g):
        out[:, k] = np.bincount(i, weights=row, minlength=n)
        out[:, k] -= np.bincount(j, weights=row, minlength=n)
    return out


def _nearest_from_pairs(e: _Entry) -> Array | None:
    """Nearest-neighbour distances from the widest cached pair list, or None."""
    if not e.pairs:
        return None
    pairs = e.pairs[max(e.pairs)]
    d2 = np.zeros(pairs.i.size)
    for row in np.ascontiguousarray(e.points.T):
        diff = np.take(row, pairs.i)
        diff -= np.take(row, pairs.j)
        d2 += diff * diff
    best = np.full(e.points.shape[0], np.inf)
    np.minimum.at(best, pairs.i, d2)
    np.minimum.at(best, pairs.j, d2)
    best = np.sqrt(best)
    lonely = np.flatnonzero(best == np.inf)
    if lonely.size:  # no neighbour within the radius: ask the tree
        dist, _ = e.tree.query(e.points[lonely], k=2)
        best[lonely] = dist[:, 1]
    return best


def nearest_neighbour_distance(x: Array, cache: NeighbourCache | None = None) -> Array:
    """Distance from each agent to its nearest other agent; ``(..., n)``.

    Dense for batches and small swarms; for one large swarm, the pair list of the same
    tick when there is one (an agent with no neighbour in it falls back to a k-d tree
    query), else a k-d tree query.
    """
    n = x.shape[-2]
    if x.ndim == 2 and n > TREE_MIN:
        e = _entry(x, cache)
        dist = _nearest_from_pairs(e)
        if dist is not None:
            return dist
        dist, _ = e.tree.query(e.points, k=2)
        return dist[:, 1]
    d2 = pair_quadratic_form(x, x)
    set_diagonal(d2, np.inf)
    # sqrt is monotonic and correctly rounded: the root of the minimum is the minimum
    # of the roots, bit for bit, for a fraction of the square roots.
    return np.sqrt(row_min(d2))


def set_diagonal(a: Array, value: float) -> None:
    """``a[..., k, k] = value`` for a square last pair of axes, in place."""
    n = a.shape[-1]
    if a.flags.c_contiguous:
        a.reshape(a.shape[:-2] + (n * n,))[..., :: n + 1] = value
    else:
        idx = np.arange(n)
        a[..., idx, idx] = value


#: ``a.min(axis=-1)`` costs about a call plus 75 ns a row (a short row is slow to
#: reduce), the running minimum of :func:`row_min` a call (~2 µs) per column: below this
#: many rows per column the reduction is the cheaper (measured on (B, n, n) arrays).
ROWS_PER_COLUMN = 24


def row_min(a: Array) -> Array:
    """``a.min(axis=-1)``; for a short last axis and many rows (a large batch of small
    swarms) as a running minimum over columns, which is then several times faster
    (same values: a minimum is exact)."""
    n = a.shape[-1]
    if n > 16 or n < 2 or a.size <= ROWS_PER_COLUMN * (n - 1) * n:
        return a.min(axis=-1)
    out = np.minimum(a[..., 0], a[..., 1])
    for k in range(2, a.shape[-1]):
        np.minimum(out, a[..., k], out=out)
    return out
