"""Backing off a link's rates in flight when its radio fills or loses frames (issue 25).

The pre-flight plan (:mod:`swarmctl.link.budget`) fits the expected traffic in a share
of the link; what it cannot foresee is someone else's: a ground station forwarded
through the bridge downloading parameters, a burst of commands, a radio whose range is
falling. Two signs tell of it:

- the ground radio's RADIO_STATUS ``txbuf``, the *free* part of its serial buffer in
  percent (MAVLink common.xml): it falls while frames wait for the air. ArduPilot slows
  its own streams below 50 % and more below 20 % (its ``GCS_MAVLINK`` pacing); so do we;
- frames lost on the way down: gaps in each sender's sequence numbers
  (:class:`SequenceLoss`).

:class:`RateBackoff` keeps one ``scale`` in ``[0, 1]`` of the planned rates for the link
(setpoints and positions together: the link is half duplex, so the air either direction
gives back is the other's), rounded as the planner rounds and never below the floors
(:data:`~swarmctl.link.budget.MIN_SETPOINT_HZ`, :data:`~swarmctl.link.budget.MIN_POSITION_HZ`).
It steps down at once on a sign (by :attr:`BackoffRules.step`, twice as far below the
hard limit), at most once per :attr:`BackoffRules.settle` seconds (a step needs that
long to show in the next reports), and steps back up one step at a time after
:attr:`BackoffRules.recover_after` seconds without a sign. Pure: no I/O, times given.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from swarmctl.link.budget import MIN_POSITION_HZ, MIN_SETPOINT_HZ, round_rate


@dataclass(frozen=True)
class BackoffRules:
    """When to step down and up (txbuf in percent free, loss as a share of frames)."""

    #: txbuf below this: step down (ArduPilot slows its streams below 50 %).
    slow_below: int = 50
    #: ... below this: two steps (ArduPilot: below 20 %).
    hard_below: int = 20
    #: txbuf at least this, and loss under half of ``loss_above``: clear.
    clear_above: int = 80
    #: A share of frames lost over ``loss_window`` s above this: step down.
    loss_above: float = 0.05
    loss_window: float = 2.0
    #: Each step multiplies the scale by this.
    step: float = 0.75
    #: Seconds after a step before another step down.
    settle: float = 1.5
    #: Seconds without a sign before one step up.
    recover_after: float = 3.0

    def __post_init__(self) -> None:
        if not 0 < self.step < 1:
            raise ValueError(f"backoff step must be between 0 and 1, not {self.step}")
        if not 0 <= self.hard_below <= self.slow_below <= self.clear_above <= 100:
            raise ValueError("backoff txbuf limits must be 0 ≤ hard ≤ slow ≤ clear ≤ 100")


@dataclass(frozen=True)
class LinkRates:
    """The rates a link runs at now (Hz)."""

    setpoint_hz: float
    position_hz: float


@dataclass(frozen=True)
class RateChange:
    """A change of rates and why (the flight's ``link-rate`` event)."""

    before: LinkRates
    after: LinkRates
    scale: float
    reason: str


class SequenceLoss:
    """Frames lost on the way to us, from each sender's MAVLink sequence numbers.

    A sender (system, component) numbers its frames 0..255 round; a step of ``d`` > 1
    forward lost ``d - 1`` frames. A step of 128 or more forward is taken for a frame
    late or repeated (reordering, a duplicate), not for 127 lost, and is not counted."""

    def __init__(self) -> None:
        self._last: dict[tuple[int, int], int] = {}
        self.received = 0
        self.lost = 0

    def frame(self, sysid: int, compid: int, seq: int) -> None:
        key = (sysid, compid)
        last = self._last.get(key)
        self._last[key] = seq
        self.received += 1
        if last is None:
            return
        step = (seq - last) % 256
        if 1 < step < 128:
            self.lost += step - 1


class RateBackoff:
    """One link's backoff: feed it :meth:`radio_status` and :meth:`loss` as they come
    and :meth:`tick` now and then; each returns a :class:`RateChange` or None."""

    def __init__(self, planned: LinkRates, rules: BackoffRules | None = None) -> None:
        self.planned = planned
        self.rules = rules or BackoffRules()
        self.scale = 1.0
        self.rates = planned
        self._last_step = -1e9
        self._last_sign = -1e9
        #: The latest txbuf reported (None: no radio has reported).
        self.txbuf: int | None = None
        #: (time, received, lost) samples of the loss counters, oldest first.
        self._loss: deque[tuple[float, int, int]] = deque()

    @property
    def floor(self) -> LinkRates:
        p = self.planned
        return LinkRates(min(MIN_SETPOINT_HZ, p.setpoint_hz), min(MIN_POSITION_HZ, p.position_hz))

    @property
    def at_floor(self) -> bool:
        return self.rates == self.floor

    def rates_at(self, scale: float) -> LinkRates:
        """The planned rates times ``scale``, rounded down, never below the floors."""
        p, f = self.planned, self.floor
        return LinkRates(
            max(f.setpoint_hz, min(p.setpoint_hz, round_rate(p.setpoint_hz * scale))),
            max(f.position_hz, min(p.position_hz, round_rate(p.position_hz * scale))),
        )

    def radio_status(self, t: float, txbuf: int) -> RateChange | None:
        r = self.rules
        self.txbuf = txbuf
        if txbuf < r.hard_below:
            return self._down(t, 2, f"radio buffer {100 - txbuf} % full (txbuf {txbuf} %)")
        if txbuf < r.slow_below:
            return self._down(t, 1, f"radio buffer {100 - txbuf} % full (txbuf {txbuf} %)")
        if txbuf < r.clear_above:
            self._last_sign = t  # not clear: no recovery yet
        return None

    def loss(self, t: float, received: int, lost: int) -> RateChange | None:
        """The link's running frame counters (:class:`SequenceLoss`) at ``t``."""
        r = self.rules
        self._loss.append((t, received, lost))
        while len(self._loss) > 1 and self._loss[1][0] <= t - r.loss_window:
            self._loss.popleft()
        t0, rec0, lost0 = self._loss[0]
        if t - t0 < 0.5 * r.loss_window:
            return None
        got, gone = received - rec0, lost - lost0
        share = gone / max(got + gone, 1)
        if share > r.loss_above:
            return self._down(t, 1, f"{100 * share:.0f} % of frames lost")
        if share > 0.5 * r.loss_above:
            self._last_sign = t
        return None

    def tick(self, t: float) -> RateChange | None:
        """One step up once the link has been clear for ``recover_after`` seconds and the
        radio's latest report (they come about once a second) says its buffer drained."""
        r = self.rules
        if self.scale >= 1.0 or t - max(self._last_sign, self._last_step) < r.recover_after:
            return None
        if self.txbuf is not None and self.txbuf < r.clear_above:
            return None
        return self._set(t, min(1.0, self.scale / r.step), "the link is clear again")

    def _down(self, t: float, steps: int, reason: str) -> RateChange | None:
        self._last_sign = t
        if t - self._last_step < self.rules.settle or self.at_floor:
            return None
        return self._set(t, self.scale * self.rules.step**steps, reason)

    def _set(self, t: float, scale: float, reason: str) -> RateChange | None:
        before = self.rates
        self.scale = 1.0 if scale > 0.999 else max(scale, 0.0)  # no 19 Hz from float dust
        self.rates = self.rates_at(self.scale)
        self._last_step = t
        if self.rates == before:
            return None
        return RateChange(before, self.rates, self.scale, reason)
