"""The Phase-1 → Phase-2 switch (eqs. 15–17; paper notes, item 6:
docs/paper-notes.md#item-6)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.control.switch import SwitchRule, mean_leader_distance, nearest_neighbour_spread

LAM = 2 * np.sqrt(2)  # paper square, paper notes, item 5 (docs/paper-notes.md#item-5)
EPS = 0.059


def polygon(n: int, radius: float, centre=(0.0, 0.0), phase: float = 0.3) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return np.asarray(centre) + radius * np.column_stack([np.cos(a), np.sin(a)])


@pytest.mark.parametrize("n", [3, 4, 5, 8])
def test_regular_polygon_has_zero_spread(n: int) -> None:
    sigma, dbar = nearest_neighbour_spread(polygon(n, 1.7, (2.0, -1.0)))
    assert sigma == pytest.approx(0.0, abs=1e-12)
    assert dbar == pytest.approx(2 * 1.7 * np.sin(np.pi / n))


def test_hand_made_spread() -> None:
    # On a line at 0, 1, 3: nearest-neighbour distances 1, 1, 2.
    x = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    sigma, dbar = nearest_neighbour_spread(x)
    assert dbar == pytest.approx(4 / 3)
    assert sigma == pytest.approx(np.sqrt(((1 - 4 / 3) ** 2 * 2 + (2 - 4 / 3) ** 2) / 3))
    # A 1 × 2 rectangle: every nearest neighbour is at distance 1.
    rect = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0]])
    sigma, dbar = nearest_neighbour_spread(rect)
    assert sigma == pytest.approx(0.0, abs=1e-12) and dbar == pytest.approx(1.0)
    # A regular tetrahedron in 3D.
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    sigma, dbar = nearest_neighbour_spread(tet)
    assert sigma == pytest.approx(0.0, abs=1e-12) and dbar == pytest.approx(2 * np.sqrt(2))


def test_spread_batched() -> None:
    x = np.stack([polygon(4, 1.0), np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [7.0, 0.0]])])
    sigma, dbar = nearest_neighbour_spread(x)
    assert sigma.shape == dbar.shape == (2,)
    # second: nearest distances 1, 1, 2, 4
    d = np.array([1.0, 1.0, 2.0, 4.0])
    np.testing.assert_allclose(sigma, [0.0, d.std()], atol=1e-12)
    np.testing.assert_allclose(dbar, [np.sqrt(2), 2.0])


def test_mean_leader_distance() -> None:
    leader = np.array([1.0, 1.0])
    x = np.array([[1.0, 2.0], [4.0, 5.0]])
    assert mean_leader_distance(x, leader) == pytest.approx(3.0)


def rule(**kw) -> SwitchRule:
    return SwitchRule(**{"sigma0": 0.01, "eps": EPS, "lam": LAM, **kw})


LEADER = np.array([5.0, -3.0])


def test_ready_on_a_ring_inside_the_formation() -> None:
    x = polygon(4, 1.45, LEADER)
    assert bool(rule().ready(x, LEADER))


def test_not_ready_when_spread_is_uneven() -> None:
    x = polygon(4, 1.45, LEADER)
    x[0] += np.array([0.0, 0.15])  # σ > σ0, still centred and gathered
    x[1] -= np.array([0.0, 0.15])  # keep the centroid on the leader
    sigma, _ = nearest_neighbour_spread(x)
    assert sigma > 0.01
    assert np.linalg.norm(x.mean(axis=0) - LEADER) < 1e-12
    assert mean_leader_distance(x, LEADER) < LAM
    assert not bool(rule().ready(x, LEADER))
    assert bool(rule(sigma0=sigma + 1e-3).ready(x, LEADER))


def test_not_ready_when_off_centre() -> None:
    shift = np.array([1.0, 0.0]) * (EPS * LAM * 1.5)
    x = polygon(4, 1.45, LEADER + shift)  # regular and close, but centroid off by 1.5 ε λ
    assert mean_leader_distance(x, LEADER) < LAM
    assert not bool(rule().ready(x, LEADER))
    x_ok = polygon(4, 1.45, LEADER + 0.5 * shift)
    assert bool(rule().ready(x_ok, LEADER))


def test_not_ready_when_not_gathered() -> None:
    x = polygon(4, 1.2 * LAM, LEADER)  # regular and centred, but outside λ
    assert not bool(rule().ready(x, LEADER))
    assert bool(rule().ready(polygon(4, 0.9 * LAM, LEADER), LEADER))


def test_relative_spread_is_scale_free() -> None:
    # On a line at 0, 1, 2.2, 3.4: nearest distances 1, 1, 1.2, 1.2, so σ/d̄ = 0.1/1.1.
    base = np.column_stack([[0.0, 1.0, 2.2, 3.4], np.zeros(4)])
    base -= base.mean(axis=0)
    sigma, dbar = nearest_neighbour_spread(base)
    rel = float(sigma / dbar)
    assert rel == pytest.approx(0.1 / 1.1)
    small = LEADER + 0.05 * base  # σ = 0.005
    large = LEADER + 2.0 * base  # σ = 0.2
    assert mean_leader_distance(large, LEADER) < LAM
    absolute = rule(sigma0=0.01)
    relative = rule(sigma0=0.1, relative=True)
    assert bool(absolute.ready(small, LEADER)) and not bool(absolute.ready(large, LEADER))
    # σ/d̄ is the same at both scales: below 0.1 at both ...
    assert bool(relative.ready(small, LEADER)) and bool(relative.ready(large, LEADER))
    # ... and above 0.05 at both.
    stricter = rule(sigma0=0.05, relative=True)
    assert not bool(stricter.ready(small, LEADER)) and not bool(stricter.ready(large, LEADER))


def test_ready_batched() -> None:
    x = np.stack(
        [
            polygon(4, 1.45, LEADER),
            polygon(4, 1.2 * LAM, LEADER),
            polygon(4, 1.45, LEADER + [EPS * LAM * 2, 0.0]),
        ]
    )
    leaders = np.tile(LEADER, (3, 1))
    np.testing.assert_array_equal(rule().ready(x, leaders), [True, False, False])
