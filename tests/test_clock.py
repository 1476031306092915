"""The vehicle clock (swarmctl.fly.clock): rate from one vehicle's timestamps, continuous
across a change of reference vehicle (issue 20: vehicles powered on at different times)."""

from __future__ import annotations

import pytest

from swarmctl.fly import clock as clock_module
from swarmctl.fly.clock import VehicleClock


@pytest.fixture
def clock(monkeypatch) -> VehicleClock:
    monkeypatch.setattr(clock_module.timebase, "now", lambda: 0.0)
    return VehicleClock()


def feed(c: VehicleClock, boot: float, source, wall0: float, wall1: float, speedup: float):
    """Positions every 20 ms of wall from ``source``, whose clock read ``boot`` at wall 0."""
    w = wall0
    while w <= wall1 + 1e-9:
        c.observe(boot + w * speedup, w, source=source)
        w += 0.02


def test_the_rate_is_learnt_from_the_reference_vehicle(clock) -> None:
    feed(clock, 100.0, 0, 0.0, 2.0, 5.0)
    assert clock.calibrated and clock.rate == pytest.approx(5.0)


def test_a_new_reference_booted_earlier_keeps_the_rate_and_the_time(clock) -> None:
    """Vehicle 0 booted 60 s after vehicle 1: its time_boot_ms reads 60 s less. The
    reference passes from 0 to 1 at wall 3 s: neither the rate nor the time may jump."""
    feed(clock, 0.0, 0, 0.0, 3.0, 5.0)
    before = clock.now(3.0)
    rates = []
    w = 3.02
    while w <= 8.0:
        clock.observe(60.0 + w * 5.0, w, source=1)
        rates.append(clock.rate)
        w += 0.02
    assert max(rates) == pytest.approx(5.0) and min(rates) == pytest.approx(5.0)
    assert clock.now(3.02) - before == pytest.approx(0.02 * 5.0)
    assert clock.now(8.0) - before == pytest.approx(5.0 * 5.0)
    assert clock.restarts == 1


def test_a_new_reference_booted_later_keeps_the_rate_too(clock) -> None:
    """Its clock reads less: restarted as a reboot is, without a step."""
    feed(clock, 60.0, 0, 0.0, 3.0, 5.0)
    t = clock.now(3.0)
    feed(clock, 0.0, 1, 3.02, 6.0, 5.0)
    assert clock.rate == pytest.approx(5.0)
    assert clock.now(6.0) - t == pytest.approx(3.0 * 5.0)


def test_an_unnamed_source_is_one_vehicle_as_before(clock) -> None:
    """Unnamed sources are one vehicle (the caller's own business), as before: a forward
    jump in its clock is then read as a rate. Named ones never are."""
    feed(clock, 0.0, None, 0.0, 3.0, 5.0)
    clock.observe(3.02 * 5.0 + 20.0, 3.02, source=None)
    clock.observe(3.6 * 5.0 + 20.0, 3.6, source=None)
    assert clock.rate > 6.0  # one source, its clock leapt: the estimate follows it


def test_a_reboot_restarts_the_samples(clock) -> None:
    feed(clock, 100.0, 0, 0.0, 2.0, 5.0)
    t = clock.now(2.0)
    feed(clock, -2.0 * 5.0, 0, 2.02, 4.0, 5.0)  # booted again at wall 2 s
    assert clock.restarts == 1 and clock.rate == pytest.approx(5.0)
    assert clock.now(4.0) - t == pytest.approx(10.0)
