"""Formation generators and their geometry (λ, minimum spacing)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.formations import (
    SHAPES,
    Formation,
    cube,
    line,
    rectangle,
    ring,
    sphere,
    wedge,
)


def brute_min_spacing(offsets: np.ndarray) -> float:
    n = len(offsets)
    return min(
        float(np.linalg.norm(offsets[i] - offsets[j])) for i in range(n) for j in range(i + 1, n)
    )


def same_point_set(a: np.ndarray, b: np.ndarray, atol: float = 1e-12) -> bool:
    if a.shape != b.shape:
        return False
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return bool(np.all(d.min(axis=1) < atol) and np.all(d.min(axis=0) < atol))


def check_common(f: Formation, n: int, dim: int) -> None:
    assert f.n == n
    assert f.dim == dim
    assert f.offsets.shape == (n, dim)
    np.testing.assert_allclose(f.offsets.mean(axis=0), 0.0, atol=1e-12)
    if n > 1:
        assert f.min_spacing == pytest.approx(brute_min_spacing(f.offsets), rel=1e-12)


def test_paper_square() -> None:
    f = rectangle(2, 2, 4.0)
    check_common(f, 4, 2)
    assert same_point_set(f.offsets, np.array([[-2, -2], [-2, 2], [2, -2], [2, 2]], dtype=float))
    assert f.covering_radius == pytest.approx(2 * np.sqrt(2), rel=1e-12)
    assert f.min_spacing == pytest.approx(4.0)


def test_rectangle_with_different_spacings() -> None:
    f = rectangle(3, 4, 1.5, spacing_y=2.0)
    check_common(f, 12, 2)
    xs, ys = np.unique(np.round(f.offsets[:, 0], 12)), np.unique(np.round(f.offsets[:, 1], 12))
    np.testing.assert_allclose(xs, [-2.25, -0.75, 0.75, 2.25])
    np.testing.assert_allclose(ys, [-2.0, 0.0, 2.0])
    assert f.covering_radius == pytest.approx(np.hypot(2.25, 2.0))
    assert f.min_spacing == pytest.approx(1.5)
    assert SHAPES["grid"] is rectangle and SHAPES["rectangle"] is rectangle


@pytest.mark.parametrize("n", [1, 2, 5])
def test_line(n: int) -> None:
    f = line(n, 3.0)
    check_common(f, n, 2)
    np.testing.assert_allclose(f.offsets[:, 1], 0.0)
    np.testing.assert_allclose(np.sort(f.offsets[:, 0]), (np.arange(n) - (n - 1) / 2) * 3.0)
    assert f.covering_radius == pytest.approx((n - 1) * 1.5, abs=1e-12)
    assert f.min_spacing == (pytest.approx(3.0) if n > 1 else float("inf"))


@pytest.mark.parametrize(("n", "angle"), [(3, 90.0), (5, 90.0), (6, 60.0)])
def test_wedge(n: int, angle: float) -> None:
    spacing = 2.0
    f = wedge(n, spacing, angle)
    check_common(f, n, 2)
    half = np.deg2rad(angle) / 2
    raw = [(0.0, 0.0)]
    for rank in range(1, n):
        arm = (rank + 1) // 2
        side = 1 if rank % 2 else -1
        raw.append((-arm * spacing * np.cos(half), side * arm * spacing * np.sin(half)))
    raw = np.array(raw)
    expected = raw - raw.mean(axis=0)
    assert same_point_set(f.offsets, expected, atol=1e-9)
    assert f.covering_radius == pytest.approx(np.linalg.norm(expected, axis=1).max())
    # The apex leads along +x (alone in front); with an odd n both arms are equal and
    # the V is symmetric about the x axis.
    order = np.argsort(f.offsets[:, 0])
    assert f.offsets[order[-1], 0] > f.offsets[order[-2], 0] + 0.5 * spacing * np.cos(half)
    if n % 2 == 1:
        assert f.offsets[order[-1], 1] == pytest.approx(0.0, abs=1e-12)
        assert same_point_set(f.offsets, f.offsets * [1, -1], atol=1e-9)
    # Neighbours along an arm are one spacing apart (arm spacing ≤ cross spacing here).
    assert f.min_spacing == pytest.approx(min(spacing, 2 * spacing * np.sin(half)))


@pytest.mark.parametrize("n", [3, 4, 7, 16])
def test_ring(n: int) -> None:
    f = ring(n, 2.5)
    check_common(f, n, 2)
    np.testing.assert_allclose(np.linalg.norm(f.offsets, axis=1), 2.5, atol=1e-12)
    assert f.covering_radius == pytest.approx(2.5)
    assert f.min_spacing == pytest.approx(2 * 2.5 * np.sin(np.pi / n))


@pytest.mark.parametrize("per_side", [2, 3])
def test_cube(per_side: int) -> None:
    f = cube(per_side, 1.5)
    check_common(f, per_side**3, 3)
    half = (per_side - 1) * 1.5 / 2
    assert f.covering_radius == pytest.approx(half * np.sqrt(3))
    assert f.min_spacing == pytest.approx(1.5)
    for k in range(3):
        np.testing.assert_allclose(
            np.unique(np.round(f.offsets[:, k], 12)), np.arange(per_side) * 1.5 - half
        )


@pytest.mark.parametrize("n", [4, 12])
def test_sphere_slots_lie_on_the_sphere(n: int) -> None:
    """``sphere(n, r)``: every slot at distance r from the formation centre, so λ = r."""
    radius = 2.0
    f = sphere(n, radius)
    check_common(f, n, 3)
    np.testing.assert_allclose(np.linalg.norm(f.offsets, axis=1), radius, rtol=1e-9)
    assert f.covering_radius == pytest.approx(radius, rel=1e-9)


@pytest.mark.parametrize("n", [8, 30, 100])
def test_sphere_points_are_nearly_even(n: int) -> None:
    radius = 2.0
    f = sphere(n, radius)
    check_common(f, n, 3)
    # Each point covers about 4π r²/n of the sphere; the nearest neighbour is at a
    # distance of that order, not clustered.
    typical = radius * np.sqrt(4 * np.pi / n)
    assert f.min_spacing > 0.5 * typical
    # Points sit close to the sphere (within a few percent for these n).
    np.testing.assert_allclose(np.linalg.norm(f.offsets, axis=1), radius, rtol=0.05)


def test_formation_recentres_offsets() -> None:
    f = Formation(np.array([[1.0, 1.0], [3.0, 1.0], [2.0, 4.0]]))
    np.testing.assert_allclose(f.offsets, [[-1.0, -1.0], [1.0, -1.0], [0.0, 2.0]])
    assert f.covering_radius == pytest.approx(2.0)
    assert f.min_spacing == pytest.approx(2.0)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(4),
        np.zeros((3, 1)),
        np.zeros((3, 4)),
        np.zeros((0, 2)),
        np.zeros((2, 3, 2)),
    ],
    ids=["1d", "one-column", "four-columns", "empty", "3d-array"],
)
def test_formation_rejects_bad_shapes(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        Formation(bad)


def test_single_slot() -> None:
    f = Formation(np.array([[5.0, 5.0]]))
    np.testing.assert_allclose(f.offsets, [[0.0, 0.0]])
    assert f.covering_radius == 0.0
    assert f.min_spacing == float("inf")


def test_slots_follow_the_centre() -> None:
    f = rectangle(2, 2, 4.0)
    centre = np.array([10.0, -3.0])
    np.testing.assert_allclose(f.slots(centre), centre + f.offsets)
    batch = np.array([[0.0, 0.0], [1.0, 2.0], [-5.0, 5.0]])
    slots = f.slots(batch)
    assert slots.shape == (3, 4, 2)
    for b in range(3):
        np.testing.assert_allclose(slots[b], batch[b] + f.offsets)
        np.testing.assert_allclose(slots[b].mean(axis=0), batch[b])  # eq. 2


def test_lifted() -> None:
    f = rectangle(2, 2, 4.0)
    g = f.lifted(3)
    assert g.dim == 3 and g.n == 4
    np.testing.assert_allclose(g.offsets[:, :2], f.offsets)
    np.testing.assert_allclose(g.offsets[:, 2], 0.0)
    assert g.covering_radius == pytest.approx(f.covering_radius)
    assert g.min_spacing == pytest.approx(f.min_spacing)
    assert f.lifted(2) is f
    c = cube(2, 1.0)
    assert c.lifted(3) is c
    with pytest.raises(ValueError):
        c.lifted(2)
