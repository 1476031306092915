"""Obstacle geometry (nearest boundary point, normal, inside test) and the obstacle force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from swarmctl.control.obstacles import Ball, Box, Polygon, inside_any, obstacle_force

# A convex, irregular pentagon, counter-clockwise.
PENTAGON = np.array([[0.0, 0.0], [3.0, -0.5], [4.0, 1.5], [2.0, 3.0], [-0.5, 2.0]])
Z_MIN, Z_MAX = 0.5, 2.5


# ---------------------------------------------------------------- independent geometry
def ccw(v: np.ndarray) -> np.ndarray:
    area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    return v if area2 > 0 else v[::-1]


def in_convex_polygon(xy: np.ndarray, v: np.ndarray) -> np.ndarray:
    v = ccw(v)
    a, b = v, np.roll(v, -1, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (xy[..., None, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
        xy[..., None, 0] - a[:, 0]
    )
    return np.all(cross > 0, axis=-1)


def dist_to_outline(xy: np.ndarray, v: np.ndarray) -> np.ndarray:
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a
    u = np.clip(np.einsum("...ki,ki->...k", xy[..., None, :] - a, ab) / (ab * ab).sum(-1), 0, 1)
    foot = a + u[..., None] * ab
    return np.linalg.norm(xy[..., None, :] - foot, axis=-1).min(axis=-1)


def sample_segments(v: np.ndarray, per_edge: int) -> np.ndarray:
    a, b = v, np.roll(v, -1, axis=0)
    u = np.linspace(0, 1, per_edge, endpoint=False)[:, None, None]
    return (a + u * (b - a)).reshape(-1, 2)


def sample_convex_fill(v: np.ndarray, per_side: int) -> np.ndarray:
    """Points covering a convex polygon (triangle fan from vertex 0)."""
    g = np.linspace(0, 1, per_side)
    a, b = np.meshgrid(g, g)
    keep = a + b <= 1
    a, b = a[keep], b[keep]
    pts = [
        v[0] + a[:, None] * (v[k] - v[0]) + b[:, None] * (v[k + 1] - v[0])
        for k in range(1, len(v) - 1)
    ]
    return np.concatenate(pts)


def fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * k / n)
    az = np.pi * (1 + 5**0.5) * k
    return np.column_stack([np.cos(az) * np.sin(polar), np.sin(az) * np.sin(polar), np.cos(polar)])


def box_surface(lo: np.ndarray, hi: np.ndarray, per_side: int) -> np.ndarray:
    d = len(lo)
    g = [np.linspace(lo[k], hi[k], per_side) for k in range(d)]
    pts = []
    for axis in range(d):
        others = [g[k] for k in range(d) if k != axis]
        mesh = np.meshgrid(*others, indexing="ij")
        flat = np.column_stack([m.ravel() for m in mesh])
        for value in (lo[axis], hi[axis]):
            p = np.insert(flat, axis, value, axis=1)
            pts.append(p)
    return np.concatenate(pts)


def prism_surface(v: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    outline = sample_segments(v, 300)
    zs = np.linspace(z_min, z_max, 120)
    wall = np.column_stack([np.repeat(outline, len(zs), 0), np.tile(zs, len(outline))])
    fill = sample_convex_fill(v, 120)
    caps = [np.column_stack([fill, np.full(len(fill), z)]) for z in (z_min, z_max)]
    return np.concatenate([wall, *caps])


# ---------------------------------------------------------------- cases
def make_case(name: str):
    """(obstacle, dense boundary samples, independent inside test, on-boundary test, box)."""
    if name == "ball2":
        c, r = np.array([1.0, -0.5]), 1.5
        a = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
        samples = c + r * np.column_stack([np.cos(a), np.sin(a)])
        return (
            Ball(c, r),
            samples,
            lambda p: np.linalg.norm(p - c, axis=-1) < r,
            lambda s: np.abs(np.linalg.norm(s - c, axis=-1) - r) < 1e-9,
            (c - 2.5 * r, c + 2.5 * r),
        )
    if name == "ball3":
        c, r = np.array([1.0, -0.5, 2.0]), 1.5
        samples = c + r * fibonacci_sphere(60000)
        return (
            Ball(c, r),
            samples,
            lambda p: np.linalg.norm(p - c, axis=-1) < r,
            lambda s: np.abs(np.linalg.norm(s - c, axis=-1) - r) < 1e-9,
            (c - 2.5 * r, c + 2.5 * r),
        )
    if name in ("box2", "box3"):
        d = int(name[-1])
        lo = np.array([-1.0, 0.5, -2.0])[:d]
        hi = np.array([2.0, 1.5, 1.0])[:d]

        def on_box(s):
            within = np.all((s >= lo - 1e-12) & (s <= hi + 1e-12), axis=-1)
            on_face = np.min(np.minimum(np.abs(s - lo), np.abs(s - hi)), axis=-1) < 1e-12
            return within & on_face

        return (
            Box(lo, hi),
            box_surface(lo, hi, 1500 if d == 2 else 160),
            lambda p: np.all((p > lo) & (p < hi), axis=-1),
            on_box,
            (lo - 2.0, hi + 2.0),
        )
    if name == "poly2":
        return (
            Polygon(PENTAGON),
            sample_segments(PENTAGON, 4000),
            lambda p: in_convex_polygon(p, PENTAGON),
            lambda s: dist_to_outline(s, PENTAGON) < 1e-9,
            (np.array([-2.5, -2.5]), np.array([6.0, 5.0])),
        )
    if name == "prism3":

        def on_prism(s):
            z = s[..., 2]
            in_z = (z >= Z_MIN - 1e-12) & (z <= Z_MAX + 1e-12)
            wall = (dist_to_outline(s[..., :2], PENTAGON) < 1e-9) & in_z
            on_cap = (np.abs(z - Z_MIN) < 1e-12) | (np.abs(z - Z_MAX) < 1e-12)
            cap = on_cap & (
                in_convex_polygon(s[..., :2], PENTAGON)
                | (dist_to_outline(s[..., :2], PENTAGON) < 1e-9)
            )
            return wall | cap

        return (
            Polygon(PENTAGON, z_min=Z_MIN, z_max=Z_MAX),
            prism_surface(PENTAGON, Z_MIN, Z_MAX),
            lambda p: (
                in_convex_polygon(p[..., :2], PENTAGON) & (p[..., 2] > Z_MIN) & (p[..., 2] < Z_MAX)
            ),
            on_prism,
            (np.array([-2.0, -2.0, -1.0]), np.array([5.5, 4.5, 4.0])),
        )
    raise ValueError(name)


CASES = ["ball2", "ball3", "box2", "box3", "poly2", "prism3"]


def random_points(rng, box, n=400):
    lo, hi = box
    return rng.uniform(lo, hi, size=(n, len(lo)))


#: Every boundary point is within this distance of a sample (the samples are dense).
RESOLUTION = 0.05


def sampled_distance(p: np.ndarray, samples: np.ndarray) -> np.ndarray:
    return cKDTree(samples).query(p)[0]


@pytest.mark.parametrize("name", CASES)
def test_nearest_boundary_point_is_nearest(name: str) -> None:
    obs, samples, inside_ref, on_boundary, box = make_case(name)
    rng = np.random.default_rng(CASES.index(name))
    p = random_points(rng, box)
    inside = inside_ref(p)
    assert inside.sum() > 10 and (~inside).sum() > 10
    s, _ = obs.nearest_boundary_point(p)
    assert s.shape == p.shape
    assert np.all(on_boundary(s)), p[~on_boundary(s)][:5]
    dist = np.linalg.norm(p - s, axis=-1)
    sampled = sampled_distance(p, samples)
    # No boundary sample is nearer than s (s is on the boundary, so the exact minimum
    # is ≤ every sample) ...
    assert np.all(dist <= sampled + 1e-9), np.max(dist - sampled)
    # ... and the samples get as close as their resolution allows.
    assert np.all(sampled - dist <= RESOLUTION)


@pytest.mark.parametrize("name", CASES)
def test_normals_are_unit_and_outward(name: str) -> None:
    obs, _, inside_ref, _, box = make_case(name)
    rng = np.random.default_rng(1 + CASES.index(name))
    p = random_points(rng, box)
    s, n = obs.nearest_boundary_point(p)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    assert not np.any(inside_ref(s + 1e-4 * n))
    assert not np.any(obs.contains(s + 1e-4 * n))
    # The normal is along the segment from p to s: from s towards p outside, from p
    # towards s inside.
    inside = inside_ref(p)
    dist = np.linalg.norm(p - s, axis=-1)[:, None]
    np.testing.assert_allclose(p[~inside], (s + dist * n)[~inside], atol=1e-9)
    np.testing.assert_allclose(p[inside], (s - dist * n)[inside], atol=1e-9)


@pytest.mark.parametrize("name", CASES)
def test_contains_and_signed_distance(name: str) -> None:
    obs, samples, inside_ref, _, box = make_case(name)
    rng = np.random.default_rng(2 + CASES.index(name))
    p = random_points(rng, box)
    inside = inside_ref(p)
    np.testing.assert_array_equal(obs.contains(p), inside)
    sd = obs.signed_distance(p)
    assert sd.shape == p.shape[:-1]
    assert np.all(sd[inside] < 0) and np.all(sd[~inside] > 0)
    sampled = sampled_distance(p, samples)
    np.testing.assert_allclose(np.abs(sd), sampled, atol=RESOLUTION)
    # Unbatched points work too.
    assert obs.contains(p[0]) == inside[0]
    assert obs.signed_distance(p[0]) == pytest.approx(sd[0])


def test_signed_distance_exact_values() -> None:
    ball = Ball(np.array([0.0, 0.0]), 2.0)
    np.testing.assert_allclose(
        ball.signed_distance(np.array([[3.0, 4.0], [0.5, 0.0]])), [3.0, -1.5]
    )
    box = Box(np.array([0.0, 0.0, 0.0]), np.array([4.0, 2.0, 6.0]))
    pts = np.array([[1.0, 1.5, 3.0], [5.0, 3.0, 3.0], [-1.0, 1.0, 8.0]])
    np.testing.assert_allclose(box.signed_distance(pts), [-0.5, np.sqrt(2), np.sqrt(5)])
    square = Polygon(
        np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]), z_min=0.0, z_max=1.0
    )
    pts = np.array(
        [[1.0, 1.0, 0.8], [1.0, 0.1, 0.5], [3.0, 1.0, 0.5], [1.0, 1.0, 4.0], [3.0, 3.0, 2.0]]
    )
    np.testing.assert_allclose(square.signed_distance(pts), [-0.2, -0.1, 1.0, 3.0, np.sqrt(3)])


def test_infinite_prism_is_the_polygon_extruded() -> None:
    rng = np.random.default_rng(5)
    p = rng.uniform([-2, -2, -50], [6, 5, 50], size=(300, 3))
    prism, flat = Polygon(PENTAGON), Polygon(PENTAGON)
    s3, n3 = prism.nearest_boundary_point(p)
    s2, n2 = flat.nearest_boundary_point(p[:, :2])
    np.testing.assert_allclose(s3[:, :2], s2, atol=1e-12)
    np.testing.assert_allclose(s3[:, 2], p[:, 2], atol=1e-12)
    np.testing.assert_allclose(n3[:, :2], n2, atol=1e-12)
    np.testing.assert_allclose(n3[:, 2], 0.0, atol=1e-12)
    np.testing.assert_array_equal(prism.contains(p), flat.contains(p[:, :2]))


@pytest.mark.parametrize("dim", [2, 3])
def test_clockwise_polygon_equals_counter_clockwise(dim: int) -> None:
    kwargs = {"z_min": Z_MIN, "z_max": Z_MAX} if dim == 3 else {}
    a = Polygon(PENTAGON, **kwargs)
    b = Polygon(PENTAGON[::-1].copy(), **kwargs)
    c = Polygon(np.roll(PENTAGON[::-1], 2, axis=0), **kwargs)
    rng = np.random.default_rng(6 + dim)
    p = rng.uniform([-2, -2, -1][:dim], [6, 5, 4][:dim], size=(400, dim))
    sa, na = a.nearest_boundary_point(p)
    assert a.contains(p).any()
    for other in (b, c):
        s, n = other.nearest_boundary_point(p)
        np.testing.assert_allclose(s, sa, atol=1e-12)
        np.testing.assert_allclose(n, na, atol=1e-12)
        np.testing.assert_array_equal(other.contains(p), a.contains(p))
        np.testing.assert_allclose(other.signed_distance(p), a.signed_distance(p), atol=1e-12)


def moving_pairs():
    v2, v3 = np.array([0.4, -0.3]), np.array([0.4, -0.3, 0.2])
    t = 2.5
    return [
        (Ball(np.array([1.0, 2.0]), 1.0, velocity=v2), Ball(np.array([1.0, 2.0]) + v2 * t, 1.0), 2),
        (
            Ball(np.array([1.0, 2.0, 0.0]), 1.0, velocity=v3),
            Ball(np.array([1.0, 2.0, 0.0]) + v3 * t, 1.0),
            3,
        ),
        (
            Box(np.array([0.0, 0.0]), np.array([2.0, 1.0]), velocity=v2),
            Box(np.array([0.0, 0.0]) + v2 * t, np.array([2.0, 1.0]) + v2 * t),
            2,
        ),
        (
            Box(np.zeros(3), np.array([2.0, 1.0, 3.0]), velocity=v3),
            Box(v3 * t, np.array([2.0, 1.0, 3.0]) + v3 * t),
            3,
        ),
        (Polygon(PENTAGON, velocity=v2), Polygon(PENTAGON + v2 * t), 2),
        (
            Polygon(PENTAGON, z_min=Z_MIN, z_max=Z_MAX, velocity=np.array([0.4, -0.3, 0.0])),
            Polygon(PENTAGON + v2 * t, z_min=Z_MIN, z_max=Z_MAX),
            3,
        ),
    ]


@pytest.mark.parametrize(
    "k", range(6), ids=["ball2", "ball3", "box2", "box3", "poly2", "prism3-horizontal"]
)
def test_moving_obstacle_shifts_with_time(k: int) -> None:
    moving, shifted, d = moving_pairs()[k]
    t = 2.5
    rng = np.random.default_rng(20 + k)
    p = rng.uniform(-3, 6, size=(300, d))
    s_m, n_m = moving.nearest_boundary_point(p, t)
    s_s, n_s = shifted.nearest_boundary_point(p)
    np.testing.assert_allclose(s_m, s_s, atol=1e-12)
    np.testing.assert_allclose(n_m, n_s, atol=1e-12)
    np.testing.assert_array_equal(moving.contains(p, t), shifted.contains(p))
    np.testing.assert_allclose(moving.signed_distance(p, t), shifted.signed_distance(p), atol=1e-12)
    # At t = 0 it is where it was defined, and it really has moved by t.
    assert not np.allclose(moving.signed_distance(p, 0.0), moving.signed_distance(p, t))


def test_moving_prism_shifts_vertically() -> None:
    """A 3D velocity with a vertical component moves the prism's caps as well."""
    v = np.array([0.4, -0.3, 0.2])
    t = 2.5
    moving = Polygon(PENTAGON, z_min=Z_MIN, z_max=Z_MAX, velocity=v)
    shifted = Polygon(PENTAGON + v[:2] * t, z_min=Z_MIN + v[2] * t, z_max=Z_MAX + v[2] * t)
    rng = np.random.default_rng(30)
    p = rng.uniform([-3, -3, -1], [6, 5, 5], size=(300, 3))
    np.testing.assert_array_equal(moving.contains(p, t), shifted.contains(p))
    np.testing.assert_allclose(moving.signed_distance(p, t), shifted.signed_distance(p), atol=1e-12)


# ---------------------------------------------------------------- obstacle force
K_C, RHO0, S0, LAM = 1.0, 2.0, 0.5, 1.0


def test_obstacle_force_exact_value_and_direction() -> None:
    ball = Ball(np.zeros(2), 1.0)
    # |p| = 3.5: Ψ = 3.5 - 1 - 0.5 - 1 = 1, magnitude k_c (1 - 1/4).
    p = np.array([[3.5 * np.cos(0.3), 3.5 * np.sin(0.3)]])
    f = obstacle_force(p, [ball], 0.0, K_C, RHO0, S0, LAM)
    np.testing.assert_allclose(f, 0.75 * p / 3.5, rtol=1e-12)


def test_obstacle_force_zero_beyond_rho0() -> None:
    ball = Ball(np.zeros(3), 1.0)
    rng = np.random.default_rng(40)
    u = rng.normal(size=(50, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    far = u * rng.uniform(1 + S0 + LAM + RHO0, 20.0, size=(50, 1))  # Ψ ≥ ρ0
    assert np.all(obstacle_force(far, [ball], 0.0, K_C, RHO0, S0, LAM) == 0.0)
    at_edge = u * (1 + S0 + LAM + RHO0 - 1e-9)
    assert np.all(
        np.linalg.norm(obstacle_force(at_edge, [ball], 0.0, K_C, RHO0, S0, LAM), axis=1) < 1e-8
    )


@pytest.mark.parametrize("name", CASES)
def test_obstacle_force_along_outward_normal_within_range(name: str) -> None:
    obs, _, _, _, box = make_case(name)
    rng = np.random.default_rng(50 + CASES.index(name))
    p = random_points(rng, (box[0] - 3.0, box[1] + 3.0), 600)
    psi = obs.signed_distance(p) - S0 - LAM
    near = psi < RHO0
    assert near.sum() > 50 and (~near).sum() > 5
    f = obstacle_force(p, [obs], 0.0, K_C, RHO0, S0, LAM)
    _, n = obs.nearest_boundary_point(p)
    mag = np.einsum("ni,ni->n", f, n)
    assert np.all(mag[near] > 0)
    np.testing.assert_allclose(f[near], mag[near, None] * n[near], atol=1e-12 * (1 + mag.max()))
    assert np.all(f[~near] == 0.0)
    inside = obs.contains(p)
    assert inside.any()
    # Inside the obstacle Ψ is floored: the largest push, straight out.
    np.testing.assert_allclose(mag[inside], K_C * (1e6 - 1 / RHO0**2), rtol=1e-9)


@pytest.mark.parametrize("name", ["ball2", "box3", "poly2", "prism3"])
def test_obstacle_force_grows_as_leader_gets_closer(name: str) -> None:
    obs, _, _, _, _ = make_case(name)
    d = 3 if name.endswith("3") else 2
    # Walk in from far away along the outward normal at a boundary point.
    start = np.array([12.0, 9.0, 7.0])[:d]
    s, n = obs.nearest_boundary_point(start)
    dist = np.linspace(S0 + LAM + RHO0 - 0.01, S0 + LAM + 0.05, 40)
    p = s + dist[:, None] * n
    mag = np.linalg.norm(obstacle_force(p, [obs], 0.0, K_C, RHO0, S0, LAM), axis=1)
    assert np.all(np.diff(mag) > 0)
    np.testing.assert_allclose(mag, K_C * (1 / (dist - S0 - LAM) ** 2 - 1 / RHO0**2), rtol=1e-9)


def test_obstacle_force_sums_over_obstacles_and_moves_with_them() -> None:
    a = Ball(np.array([0.0, 3.0]), 1.0)
    b = Box(np.array([-1.0, -4.0]), np.array([1.0, -2.0]), velocity=np.array([0.0, 0.2]))
    p = np.array([[0.0, 0.0], [0.5, 0.2], [3.0, 0.0]])
    t = 1.5
    both = obstacle_force(p, [a, b], t, K_C, RHO0, S0, LAM)
    np.testing.assert_allclose(
        both,
        obstacle_force(p, [a], t, K_C, RHO0, S0, LAM)
        + obstacle_force(p, [b], t, K_C, RHO0, S0, LAM),
    )
    # At the origin the two push in opposite directions; b is nearer at t = 1.5.
    assert both[0, 1] > 0
    assert not np.allclose(
        obstacle_force(p, [b], 0.0, K_C, RHO0, S0, LAM),
        obstacle_force(p, [b], t, K_C, RHO0, S0, LAM),
    )
    assert np.all(obstacle_force(p, [], t, K_C, RHO0, S0, LAM) == 0.0)


def test_inside_any() -> None:
    obstacles = [Ball(np.array([0.0, 0.0]), 1.0), Box(np.array([3.0, 3.0]), np.array([4.0, 4.0]))]
    p = np.array([[0.5, 0.0], [3.5, 3.5], [2.0, 2.0], [1.0, 0.0]])
    np.testing.assert_array_equal(inside_any(p, obstacles, 0.0), [True, True, False, False])
    assert not inside_any(p, [], 0.0).any()
