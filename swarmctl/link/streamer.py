"""One task that keeps every vehicle's velocity setpoint fresh.

PX4 leaves OFFBOARD once setpoints stop for COM_OF_LOSS_T, and ArduCopter stops after
3 s without a GUIDED velocity target, so a setpoint must be re-sent even when the
controller has nothing new to say. One task serves the whole swarm (a task per vehicle
costs about three times the CPU). It re-sends only what the controller did not send
itself within the period, and it never re-sends a stale command: a velocity not
renewed for ``max_age`` is replaced by zero, so a stalled or crashed control loop
leaves every vehicle stopped, not flying on.

Setpoints go out in batches: :meth:`SetpointStreamer.send_many` (a control tick) and
each re-send round encode every vehicle's setpoint of one connection in one pass
(:meth:`~swarmctl.link.connection.Connection.send_frames`, frames encoded by :mod:`swarmctl.link.fastpath`).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from swarmctl import timebase
from swarmctl.link import fastpath

if TYPE_CHECKING:
    from swarmctl.link.connection import Connection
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
        now = timebase.now() if now is None else now
        max_age, period = self.max_age / self.rate, self.period / self.rate
        due = []
        for v in list(self.vehicles.values()):
            if v.velocity != (0.0, 0.0, 0.0) and now - v.velocity_set_at > max_age:
                v.velocity = (0.0, 0.0, 0.0)
                self.zeroed += 1
            if now - v.setpoint_sent_at >= 0.9 * period and v.ch.conflict is None:
                due.append(v)
        # A vehicle whose link failed (or whose id turned out shared) must not stop the others.
        self._send(due, now)

    def send_many(self, vehicles: Sequence[Vehicle], velocity: np.ndarray) -> None:
        """Command vehicle ``vehicles[j]`` the velocity ``velocity[j]`` (north, east, down
        m/s), as :meth:`Vehicle.send_velocity` for each but encoded in one pass per
        connection. Raises the first vehicle's :class:`DuplicateSystemId` after sending
        to the others."""
        now = timebase.now()
        conflict = None
        ok = []
        for v, row in zip(vehicles, np.asarray(velocity, dtype=float).tolist(), strict=True):
            v.velocity = (row[0], row[1], row[2])
            v.velocity_set_at = now
            if v.ch.conflict is not None:
                conflict = conflict or v.ch.conflict
                continue
            ok.append(v)
        self._send(ok, now)
        if conflict is not None:
            raise conflict

    def _send(self, vehicles: Sequence[Vehicle], now: float) -> None:
        """Each vehicle's current velocity: all encoded in one pass (each connection with
        its own sequence numbers and signing), then sent connection by connection."""
        if not vehicles:
            return
        conns: dict[int, Connection] = {}
        sender = np.empty(len(vehicles), dtype=np.int64)
        for i, v in enumerate(vehicles):
            v.note_sent(now)
            conn = v.ch.connection
            sender[i] = conns.setdefault(id(conn), (len(conns), conn))[0]
        order = list(conns.values())
        frames = fastpath.encode_velocity_setpoints_from(
            [conn.codec for _j, conn in order],
            sender,
            np.array([v.sysid for v in vehicles]),
            np.array([v.setpoint_time_ms for v in vehicles]),
            np.array([v.velocity for v in vehicles], dtype=float),
        )
        if len(order) == 1:
            order[0][1].send_frames(frames, [v.ch.address for v in vehicles])
            return
        by: dict[int, tuple[list[bytes], list]] = {}
        for buf, j, v in zip(frames, sender.tolist(), vehicles, strict=True):
            entry = by.setdefault(j, ([], []))
            entry[0].append(buf)
            entry[1].append(v.ch.address)
        for j, (bufs, addresses) in by.items():
            try:
                order[j][1].send_frames(bufs, addresses)
            except Exception:  # one connection's failure must not stop the others
                continue

    async def _run(self) -> None:
        while True:
            self.service()
            await asyncio.sleep(self.period / self.rate)
