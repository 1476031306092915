"""The one clock of the flight path: the running event loop's.

The bridge and the stand-in read time here (the stand-in from ``loop.time()`` directly),
never from ``time.monotonic()`` on their own, so that a flight run on simulated time
(:mod:`swarmctl.simtime`) is simulated end to end: a loop whose ``time()`` is virtual
moves every timeout, rate and age of the flight with it. On an ordinary loop
``loop.time()`` *is* ``time.monotonic()``, so a real flight is unchanged.

Outside a running loop (a unit test of pure logic, a synchronous helper) it falls back
to ``time.monotonic()``. Wall-clock stamps (tlog, log records, MQTT ``wall``) stay
``time.time()``: they say when something happened, they do not pace anything.
"""

from __future__ import annotations

import asyncio
import time

__all__ = ["now"]

_get_loop = asyncio._get_running_loop  # the C fast path: no exception when none runs


def now() -> float:
    """Seconds on the flight's clock: the running loop's ``time()``, else monotonic."""
    loop = _get_loop()
    return time.monotonic() if loop is None else loop.time()
