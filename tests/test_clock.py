"""The vehicle clock (swarmctl/fly/clock.py): pure, on given wall times."""

from __future__ import annotations

import pytest

from swarmctl.fly.clock import VehicleClock


def test_an_assumed_rate_holds_until_the_clock_measures_its_own() -> None:
    c = VehicleClock()
    c.assume(10.0, wall=100.0)  # a bundled SITL at speedup 10
    assert c.rate == 10.0 and not c.calibrated
    assert c.now(100.5) - c.now(100.0) == pytest.approx(5.0)
    # Samples say 4 (the stand-in is slower than configured): measured wins, and stays.
    for k in range(11):
        c.observe(1.0 + 0.4 * k, 100.0 + 0.1 * k)
    assert c.calibrated and c.rate == pytest.approx(4.0)
    c.assume(10.0, wall=102.0)
    assert c.rate == pytest.approx(4.0)
