"""The in-flight backoff (swarmctl/link/backoff.py) and the tracking law told the link's rate
(swarmctl/fly/setup.py): pure, times given."""

from __future__ import annotations

import pytest

from swarmctl.fly.setup import with_setpoint_rate
from swarmctl.link.backoff import BackoffRules, LinkRates, RateBackoff, SequenceLoss
from swarmctl.link.dialects import Px4

PLAN = LinkRates(setpoint_hz=12.0, position_hz=10.0)


def test_a_filling_buffer_steps_down_once_per_settle_and_a_full_one_twice() -> None:
    b = RateBackoff(PLAN)
    change = b.radio_status(0.0, txbuf=40)  # 60 % full: one step of 0.75
    assert change is not None and change.after == LinkRates(9.0, 7.0)
    assert "txbuf 40 %" in change.reason
    assert b.radio_status(1.0, txbuf=40) is None  # within settle: no second step yet
    change = b.radio_status(2.0, txbuf=10)  # 90 % full: two steps
    assert change.after == b.rates_at(0.75**3) == LinkRates(5.0, 4.0)


def test_never_below_the_floors() -> None:
    b = RateBackoff(PLAN)
    for k in range(20):
        b.radio_status(2.0 * k, txbuf=0)
    assert b.rates == LinkRates(4.0, 2.0) and b.at_floor
    assert b.radio_status(100.0, txbuf=0) is None  # at the floor: nothing left to give


def test_recovers_one_step_at_a_time_only_once_the_buffer_drained() -> None:
    b = RateBackoff(PLAN)
    b.radio_status(0.0, txbuf=10)
    low = b.rates
    assert b.tick(2.9) is None  # not clear for recover_after yet
    assert b.tick(3.5) is None  # the latest report still says 10 %: not drained
    assert b.radio_status(3.6, txbuf=100) is None
    up = b.tick(3.7)
    assert up is not None and up.before == low and up.after.setpoint_hz > low.setpoint_hz
    assert b.tick(4.0) is None  # one step per recover_after
    t = 4.0
    while b.scale < 1.0:
        t += 3.1
        b.tick(t)
    assert b.rates == PLAN
    assert b.tick(t + 10) is None


def test_loss_over_its_window_steps_down() -> None:
    b = RateBackoff(PLAN, BackoffRules(loss_above=0.05, loss_window=2.0))
    assert b.loss(0.0, received=0, lost=0) is None
    assert b.loss(0.5, received=50, lost=1) is None  # under half a window of samples
    assert b.loss(1.0, received=100, lost=2) is None  # 2 %: fine
    change = b.loss(2.0, received=190, lost=20)  # 20 of 210 lost in the window: 9.5 %
    assert change is not None and "10 % of frames lost" in change.reason


def test_sequence_loss_counts_gaps_per_sender_and_ignores_reordering() -> None:
    s = SequenceLoss()
    for seq in (250, 251, 254, 255, 0, 3):  # 2 lost, wrap, 2 lost
        s.frame(1, 1, seq)
    s.frame(2, 1, 7)  # another sender starts its own count
    s.frame(2, 1, 8)
    s.frame(1, 1, 2)  # one frame late: a step back, not 255 lost
    assert (s.received, s.lost) == (9, 4)


def test_rules_are_checked() -> None:
    with pytest.raises(ValueError, match="step"):
        BackoffRules(step=1.0)
    with pytest.raises(ValueError, match="txbuf"):
        BackoffRules(slow_below=10, hard_below=20)


def test_the_tracking_law_sees_a_slower_stream_as_more_delay() -> None:
    loop = Px4.velocity_loop
    assert with_setpoint_rate(loop, 20.0, None) is loop
    assert with_setpoint_rate(loop, 20.0, 20.0) is loop
    slow = with_setpoint_rate(loop, 20.0, 4.0)
    assert slow.delay == pytest.approx(loop.delay + 0.125 - 0.025)
    assert (slow.lag, slow.ratio) == (loop.lag, loop.ratio) and "4 Hz" in slow.source
