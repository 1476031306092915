"""Simulated time: an asyncio loop whose clock moves only when every task is waiting.

A flight of the bridge against the in-process stand-in is one event loop: the
stand-in's physics ticker, its sockets, the bridge's control loop and its links. On an
ordinary loop, time is the wall's, so the machine's speed and load decide how much
vehicle time passes between two lines of code: at a speedup of 10, a 50 ms hiccup of a
busy machine is half of PX4's setpoint timeout. On this loop it is the other way round,
as in a lockstep simulator: time stands still while anything is ready to run, and when
nothing is, it jumps straight to the next timer. A 100 s mission then takes only the CPU
time it needs, and the same seed gives the same flight on a fast or a slow machine.

How: ``asyncio``'s selector loop asks its selector to wait ``timeout`` seconds for the
sockets (``timeout`` is the time to its next timer). :class:`_SimulatedSelector` first
polls the real sockets without waiting; if any datagram is there, it is handled at the
current time. If none is, the wait is not waited: the loop's clock is moved on by
``timeout`` and the timer fires. Datagrams between two sockets of this process on
loopback are in the receiver's queue when ``sendto`` returns (Linux delivers loopback
UDP and TCP in the sender's system call), so nothing in flight between two of the
loop's own sockets is skipped over. A loop with no timer at all (``timeout`` None) can
only be woken from outside, and waits for real.

Peers outside the process (a broker, MAVSDK, a browser) keep the wall's time, and on a
loop that jumps they would see the flight race by. ``pace`` bounds that: with
``pace=k`` an idle wait of ``t`` simulated seconds takes ``t / k`` of the wall, during
which the real sockets are watched, so an outside peer sees the flight at most ``k``
times faster than real time, while a stall of this process still never leaps: the
clock does not move while anything of ours runs.

The clock starts at :data:`EPOCH`, not at the machine's monotonic time, so two runs
see the same times. Everything on the flight path reads ``loop.time()``
(:func:`swarmctl.timebase.now`); wall stamps in the logs stay wall time.

No library was used for this: see ``docs/dependencies.md``.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

__all__ = ["EPOCH", "SimulatedTimeLoop", "SimulatedTimePolicy", "run"]

T = TypeVar("T")

#: Where a simulated clock starts: a fixed, positive time, so that "0 means never" in
#: any code that keeps times cannot mistake the start for never.
EPOCH = 100_000.0


class _SimulatedSelector(selectors.BaseSelector):
    """A real selector whose waits are jumps of the loop's simulated clock."""

    def __init__(self, inner: selectors.BaseSelector, loop: SimulatedTimeLoop) -> None:
        self._inner = inner
        self._loop = loop

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.modify(fileobj, events, data)

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.get_key(fileobj)

    def get_map(self) -> Any:
        return self._inner.get_map()

    def close(self) -> None:
        self._inner.close()

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = self._inner.select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            return self._inner.select(None)  # no timer: only the outside can wake us
        pace = self._loop.pace
        if pace is None:
            self._loop.advance(timeout)
            return []
        start = time.monotonic()
        ready = self._inner.select(timeout / pace)
        waited = (time.monotonic() - start) * pace
        self._loop.advance(min(waited, timeout) if ready else timeout)
        return ready


class SimulatedTimeLoop(asyncio.SelectorEventLoop):
    """A selector event loop on simulated time (module docstring).

    ``pace``: None jumps every idle wait at once; ``k`` lets each take ``1/k`` of the
    wall, for flights with peers outside the process.
    """

    def __init__(self, pace: float | None = None) -> None:
        self.pace = pace
        self._now = EPOCH
        super().__init__(_SimulatedSelector(selectors.DefaultSelector(), self))
        if pace is not None and not pace > 0:
            self.close()
            raise ValueError(f"simulated time: pace must be > 0 or None, not {pace!r}")

    def time(self) -> float:
        return self._now

    def call_at(self, when: float, callback: Any, *args: Any, context: Any = None) -> Any:
        """As the base loop, except that a timer is never due "now" but one clock
        resolution (1 ns) on at the soonest.

        The base loop runs every timer due within one resolution of ``now``. On a real
        loop the clock moves on between two turns; here it stands still, so a task that
        sleeps "the rest" of an interval that float rounding left at 1e-13 s (``now +
        1e-13`` is ``now``) would be woken at once, find the interval not over, and
        sleep again, forever. Made due one resolution on, the timer is run only after
        the clock has moved."""
        soonest = self._now + self._clock_resolution
        if self._now <= when < soonest:
            when = soonest
        return super().call_at(when, callback, *args, context=context)

    def advance(self, seconds: float) -> None:
        """Move the clock on (only the selector does, when every task waits)."""
        if seconds > 0:
            self._now += seconds


class SimulatedTimePolicy(asyncio.DefaultEventLoopPolicy):
    """An event loop policy whose new loops are :class:`SimulatedTimeLoop`: with it set,
    ``asyncio.run`` (and anything else that asks the policy for a loop) runs on
    simulated time. The test suite sets it for every test not marked ``realtime``."""

    def __init__(self, pace: float | None = None) -> None:
        super().__init__()
        self.pace = pace

    def new_event_loop(self) -> SimulatedTimeLoop:
        return SimulatedTimeLoop(self.pace)


def run(main: Coroutine[Any, Any, T], *, pace: float | None = None, debug: bool = False) -> T:
    """``asyncio.run(main)`` on a :class:`SimulatedTimeLoop` (Python 3.11 has no
    ``loop_factory``): the same setup and the same clean-up of tasks, async generators
    and the default executor."""
    loop = SimulatedTimeLoop(pace)
    loop.set_debug(debug)
    asyncio.set_event_loop(loop)
    try:
        return loop.run_until_complete(main)
    finally:
        try:
            _cancel_all_tasks(loop)
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.run_until_complete(loop.shutdown_default_executor())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def _cancel_all_tasks(loop: asyncio.AbstractEventLoop) -> None:
    """As ``asyncio.run`` does: cancel what is left and let it finish its clean-up."""
    tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
    if not tasks:
        return
    for task in tasks:
        task.cancel()
    loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
    for task in tasks:
        if not task.cancelled() and task.exception() is not None:
            loop.call_exception_handler(
                {
                    "message": "unhandled exception during simulated-time run() shutdown",
                    "exception": task.exception(),
                    "task": task,
                }
            )
