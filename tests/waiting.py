"""Waiting in tests: on a condition (wall-clock bound) or for simulated time to pass."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from swarmctl import timebase
from swarmctl_sitl.server import Sitl


async def until(pred: Callable[[], bool], timeout: float = 5.0, what: str = "") -> None:
    """Wait until ``pred()`` holds; fail the test after ``timeout`` wall seconds."""
    deadline = timebase.now() + timeout
    while not pred():
        if timebase.now() > deadline:
            raise AssertionError(f"timed out waiting for {what or pred}")
        await asyncio.sleep(0.003)


async def sim_wait(sitl: Sitl, dt: float) -> None:
    """Wait ``dt`` simulated seconds."""
    t = sitl.sim_time + dt
    await until(lambda: sitl.sim_time >= t, 10 * dt / sitl.cfg.speedup + 3, f"sim time {t}")
