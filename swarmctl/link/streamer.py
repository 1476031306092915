"""One task that keeps every vehicle's velocity setpoint fresh.

PX4 leaves OFFBOARD once setpoints stop for COM_OF_LOSS_T, and ArduCopter stops after
3 s without a GUIDED velocity target, so a setpoint must be re-sent even when the
controller has nothing new to say. One task serves the whole swarm (a task per vehicle
costs about three times the CPU). It re-sends only what the controller did not send
itself within the period, and it never re-sends a stale command: a velocity not
renewed for ``max_age`` is replaced by zero, so a stalled or crashed control loop
leaves every vehicle stopped, not flying on.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from swarmctl.link.vehicle import Vehicle


class SetpointStreamer:
    def __init__(self, period: float = 0.05, max_age: float = 0.5, rate: float = 1.0) -> None:
        #: Vehicle seconds between re-sends (MAVSDK: 20 Hz).
        self.period = period
        #: Vehicle seconds after which an unrenewed non-zero velocity is replaced by zero.
        self.max_age = max_age
        #: Vehicle seconds per wall second (a SITL speedup); the flight keeps it current.
        self.rate = rate
        self.vehicles: dict[int, Vehicle] = {}
        self.zeroed = 0  # how many stale velocities were replaced by zero
        self._task: asyncio.Task | None = None

    def add(self, vehicle: Vehicle) -> None:
        self.vehicles[id(vehicle)] = vehicle
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._run(), name="setpoint-streamer")

    def remove(self, vehicle: Vehicle) -> None:
        self.vehicles.pop(id(vehicle), None)

    def __contains__(self, vehicle: Vehicle) -> bool:
        return id(vehicle) in self.vehicles

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def service(self, now: float | None = None) -> None:
        """Re-send what is due (and zero what is stale); called every period."""
        now = time.monotonic() if now is None else now
        max_age, period = self.max_age / self.rate, self.period / self.rate
        for v in list(self.vehicles.values()):
            if v.velocity != (0.0, 0.0, 0.0) and now - v.velocity_set_at > max_age:
                v.velocity = (0.0, 0.0, 0.0)
                self.zeroed += 1
            if now - v.setpoint_sent_at >= 0.9 * period:
                try:
                    v.send_setpoint()
                except Exception:  # a vehicle whose link failed must not stop the others
                    continue

    async def _run(self) -> None:
        while True:
            self.service()
            await asyncio.sleep(self.period / self.rate)
