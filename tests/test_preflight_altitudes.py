"""One altitude reference (issue 20): a vehicle's home height above the origin, and the
pre-flight refusal of a layer too close above a vehicle's home."""

from __future__ import annotations

from swarmctl.fly.preflight import MIN_CLIMB, home_height
from swarmctl.link.frames import SharedFrame


def test_home_height_is_its_amsl_altitude_less_the_origins() -> None:
    frame = SharedFrame(47.0, 8.0, 488.0)
    assert home_height((47.0, 8.0, 491.0), frame) == 3.0
    assert home_height((47.0, 8.0, 485.0), frame) == -3.0
    assert home_height(None, frame) == 0.0


def test_the_climb_to_a_layer_is_the_layer_less_the_home_height() -> None:
    frame = SharedFrame(47.0, 8.0, 488.0)
    layers = [10.0, 12.0, 14.0, 16.0]
    homes = [488.0, 491.0, 485.0, 489.5]
    climbs = [a - home_height((47.0, 8.0, h), frame) for a, h in zip(layers, homes, strict=True)]
    assert climbs == [10.0, 9.0, 17.0, 14.5]
    # Above the origin, every vehicle ends at its layer, whatever its home.
    tops = [h - 488.0 + c for h, c in zip(homes, climbs, strict=True)]
    assert tops == layers
    assert MIN_CLIMB == 2.0
