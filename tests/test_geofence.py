"""The geofence's structured breaches: which limit, and the message for a person."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.fly.geofence import Breach, BreachKind, Geofence

SQUARE = np.array([[-10, -10], [-10, 10], [10, 10], [10, -10]], dtype=float)


def _fence(**kw) -> Geofence:
    base = dict(polygon=SQUARE, radius=12.5, min_altitude=2.0, max_altitude=40.0, lookahead=2.0)
    base.update(kw)
    return Geofence(**base)


def test_inside_every_limit_is_no_breach() -> None:
    assert _fence().violations(np.array([[0.0, 0.0], [8.0, -8.0]]), np.array([10.0, 2.0])) == [
        [],
        [],
    ]


@pytest.mark.parametrize(
    "ne, alt, kind, text",
    [
        ([11.0, 0.0], 10.0, BreachKind.POLYGON, "outside the fence polygon"),
        ([9.0, 9.0], 10.0, BreachKind.RADIUS, "more than 12.5 m from the origin"),
        ([0.0, 0.0], 1.0, BreachKind.BELOW, "below 2 m"),
        ([0.0, 0.0], 41.0, BreachKind.ABOVE, "above 40 m"),
    ],
)
def test_each_limit_gives_its_kind_and_todays_message(
    ne: list[float], alt: float, kind: BreachKind, text: str
) -> None:
    (breaches,) = _fence().violations(np.array([ne]), np.array([alt]))
    assert [b.kind for b in breaches] == [kind]
    assert str(breaches[0]) == text


def test_horizontal_kinds_are_the_polygon_and_the_radius() -> None:
    assert BreachKind.POLYGON.horizontal and BreachKind.RADIUS.horizontal
    assert not BreachKind.BELOW.horizontal and not BreachKind.ABOVE.horizontal


def test_breaches_per_vehicle_in_order_polygon_radius_below_above() -> None:
    ne = np.array([[20.0, 0.0], [0.0, 0.0], [0.0, 11.0]])
    alt = np.array([50.0, 10.0, 0.5])
    out = _fence().violations(ne, alt)
    assert [[b.kind for b in w] for w in out] == [
        [BreachKind.POLYGON, BreachKind.RADIUS, BreachKind.ABOVE],
        [],
        [BreachKind.POLYGON, BreachKind.BELOW],
    ]
    assert [str(b) for b in out[0]] == [
        "outside the fence polygon",
        "more than 12.5 m from the origin",
        "above 40 m",
    ]
    assert out[0][1].limit == 12.5 and out[2][1].limit == 2.0


def test_nan_altitude_checks_the_horizontal_limits_only() -> None:
    """What preflight does on the ground: below min_altitude is not a problem there."""
    ne = np.array([[0.0, 0.0], [0.0, 11.0]])
    out = _fence().violations(ne, np.full(2, np.nan))
    assert [[b.kind for b in w] for w in out] == [[], [BreachKind.POLYGON]]
    assert all(b.kind.horizontal for w in out for b in w)


def test_missing_limits_are_not_checked() -> None:
    fence = Geofence(polygon=None, radius=None, min_altitude=None, max_altitude=None)
    assert fence.violations(np.array([[1e6, -1e6]]), np.array([-100.0])) == [[]]
    only_radius = Geofence(radius=100.0)
    (w,) = only_radius.violations(np.array([[100.0, 1.0]]), np.array([0.0]))
    assert [str(b) for b in w] == ["more than 100 m from the origin"]


def test_predicted_looks_ahead_along_the_command() -> None:
    fence = _fence()
    ne, alt = np.array([[8.0, 0.0]]), np.array([38.0])
    assert fence.violations(ne, alt) == [[]]
    ahead = fence.predicted(ne, alt, np.array([[1.5, 0.0]]), np.array([1.5]))
    assert [[b.kind for b in w] for w in ahead] == [[BreachKind.POLYGON, BreachKind.ABOVE]]
    assert fence.predicted(ne, alt, np.array([[0.5, 0.0]]), np.array([0.5])) == [[]]


def test_breach_is_hashable_and_frozen() -> None:
    b = Breach(BreachKind.BELOW, 2.0)
    assert {b, Breach(BreachKind.BELOW, 2.0)} == {b}
    with pytest.raises(AttributeError):
        b.limit = 3.0  # type: ignore[misc]


def test_a_vehicle_braking_onto_a_target_inside_the_fence_is_judged_inside() -> None:
    """Issue 20 (cube8-fly, eight real ArduCopters): a launch spot 2 m inside the east
    edge, the vehicle flying to it at 2 m/s: position + command × 2 s is 2 m outside,
    but it stops on its target, which is inside."""
    from swarmctl.fly.geofence import Geofence, braking_lookahead

    fence = Geofence(polygon=np.array([[-20.0, -20.0], [-20.0, 20.0], [20.0, 20.0], [20.0, -20.0]]))
    ne = np.array([[0.0, 16.0], [0.0, 0.0]])
    v = np.array([[0.0, 2.0], [0.0, 2.0]])
    goal = np.array([[0.0, 18.0], [0.0, 30.0]])  # the second's target is outside
    alt = np.array([10.0, 10.0])
    plain = fence.predicted(ne, alt, v, np.zeros(2))
    assert plain[0]  # today's look-ahead: outside
    braking = fence.predicted(ne, alt, v, np.zeros(2), goal)
    assert not braking[0]  # braking onto 18 m east: inside
    assert not braking[1]  # 4 m east of 0, short of its goal: inside either way
    assert np.allclose(braking_lookahead(ne, v, goal, 2.0), [[0.0, 18.0], [0.0, 4.0]])
    # Flying away from the goal is looked ahead in full.
    away = braking_lookahead(ne, -v, goal, 2.0)
    assert np.allclose(away, [[0.0, 12.0], [0.0, -4.0]])
    # A vehicle whose target is outside is still caught once the look-ahead leaves.
    late = fence.predicted(np.array([[0.0, 19.0]]), alt[:1], v[:1], np.zeros(1), goal[1:])
    assert late[0]
