"""The arming phase: every vehicle armed, or none.

A refused arm is "not yet" (the autopilot's checks are not done) until the pre-flight's
ready deadline; whatever ends the arming early disarms on the ground every vehicle an
arm was sent to, so no partial swarm is left armed.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.fly.errors import PreflightFailed
from swarmctl.fly.events import VehicleStatus
from swarmctl.link.errors import CommandRejected, CommandTimeout, ModeTimeout
from swarmctl.link.vehicle import Vehicle

#: Wall seconds between two tries of an arm the autopilot refused as "not yet".
ARM_RETRY = 1.5
#: The COMMAND_ACK results of an arm that mean "not yet" (its checks are not done).
NOT_YET = (M.MAV_RESULT_FAILED, M.MAV_RESULT_TEMPORARILY_REJECTED)

Problems = list[tuple[int | str, str]]


class Arming:
    """The vehicles' way to armed: their arm mode, the "waiting: <why>" rows, the arm."""

    def __init__(
        self, vehicles: Sequence[Vehicle], rows: Sequence[VehicleStatus], emit: Callable[..., Any]
    ) -> None:
        self.vehicles = vehicles
        self.rows = rows
        self.emit = emit
        #: Loop time by which every vehicle must be armable (set at pre-flight).
        self.ready_by = 0.0
        #: Vehicles an arm command was sent to (disarmed if the arming stops early).
        self.sent: set[int] = set()
        #: Vehicles not armed with the others: the spares, armed by their take-off.
        self.skip: set[int] = set()

    async def into_arm_mode(self, tried: dict[int, float]) -> None:
        """Put each vehicle in the mode it is armed in (ArduCopter: GUIDED); a refusal
        is "not yet" like a refused arm, tried again every ARM_RETRY s."""
        now = asyncio.get_running_loop().time()
        want = [
            (k, v)
            for k, v in enumerate(self.vehicles)
            if v.dialect.arm_mode is not None
            and v.mode != v.dialect.arm_mode
            and now - tried.get(k, -np.inf) >= ARM_RETRY
        ]

        async def one(k: int, v: Vehicle) -> None:
            tried[k] = now
            with contextlib.suppress(CommandRejected, ModeTimeout):
                await v.set_mode(v.dialect.arm_mode)

        await asyncio.gather(*(one(k, v) for k, v in want))

    def show_waiting(self, reasons: dict[int, str | None] | None = None) -> None:
        """Each vehicle's "waiting: <why>" in its status row, and an event when it changes."""
        for k, v in enumerate(self.vehicles):
            why = v.not_ready if reasons is None else reasons.get(k)
            row = self.rows[k]
            if why != row.waiting:
                row.waiting = why
                if why is not None:
                    self.emit("waiting", f"vehicle {v.id} waiting: {why}", v.id, reason=why)

    async def arm_all(self) -> None:
        """Arm every vehicle, or none: a refused arm is "not yet" until ready_by.

        Retried every ARM_RETRY s while the autopilot refuses (result FAILED or
        TEMPORARILY_REJECTED: its checks are not done). Past the deadline, or when one
        vehicle's arm fails otherwise (a CommandTimeout, a ModeTimeout: the others stop
        trying), the flight ends naming each vehicle's problem (PreflightFailed). Whatever
        ends the arming early (that, the operator's abort, which cancels it, or an error)
        disarms on the ground every vehicle an arm was sent to first.
        """
        try:
            problems = await self._arm_each()
        except BaseException:
            # Cancelled (the operator aborted) or an error: none may stay armed.
            with contextlib.suppress(Exception):
                await self.disarm_on_the_ground()
            raise
        if not problems:
            return
        problems += await self.disarm_on_the_ground()
        raise PreflightFailed(problems)

    async def _arm_each(self) -> Problems:
        """Try to arm each vehicle until armed, refused for good, or another one failed;
        the problems, one per vehicle not armed."""
        loop = asyncio.get_running_loop()
        reasons: dict[int, str | None] = {}
        failed: list[int | str] = []

        async def one(k: int, v: Vehicle) -> str | None:
            while True:
                self.sent.add(k)
                try:
                    await v.arm()
                    reasons[k] = None
                    self.show_waiting(reasons)
                    return None
                except CommandRejected as exc:
                    why = v.telemetry.arm_reason or v.not_ready or f"arm refused ({exc})"
                    reasons[k] = why
                    self.show_waiting(reasons)
                    if exc.result not in NOT_YET or loop.time() > self.ready_by:
                        return f"arm refused: {why}"
                except (CommandTimeout, ModeTimeout) as exc:
                    failed.append(v.id)
                    return f"arm failed: {exc}"
                await asyncio.sleep(ARM_RETRY)
                if failed:
                    return f"not armed: arming stopped (vehicle {failed[0]}'s arm failed)"

        armed = [(k, v) for k, v in enumerate(self.vehicles) if k not in self.skip]
        results = await asyncio.gather(*(one(k, v) for k, v in armed))
        return [(v.id, why) for (_, v), why in zip(armed, results, strict=True) if why]

    async def disarm_on_the_ground(self) -> Problems:
        """Disarm every vehicle an arm was sent to, and look again: an arm still on its
        way when the arming stopped arms a vehicle after the look that found it
        disarmed (both autopilots accept a disarm of a disarmed vehicle, and one link
        keeps the order of our commands). The problems: each vehicle still armed."""
        vs = self.vehicles
        problems: Problems = []
        told: set[int] = set()
        ks = sorted(self.sent | {k for k, v in enumerate(vs) if v.armed})
        for _ in range(3):
            if not ks:
                break
            for k in ks:
                if vs[k].armed and k not in told:
                    told.add(k)
                    self.emit(
                        "disarm",
                        f"vehicle {vs[k].id}: disarmed on the ground (no partial swarm)",
                        vs[k].id,
                        "warning",
                    )
            results = await asyncio.gather(*(vs[k].disarm() for k in ks), return_exceptions=True)
            problems = [
                (vs[k].id, f"disarm failed: {r}; it is still armed")
                for k, r in zip(ks, results, strict=True)
                if isinstance(r, BaseException)
            ]
            # One command wait more for an arm that was on its way.
            await asyncio.sleep(max(v.ack_wait() for v in vs))
            ks = [k for k, v in enumerate(vs) if v.armed]
        self.sent.clear()
        named = {sid for sid, _ in problems}
        problems += [
            (vs[k].id, "disarmed, but armed again: it is still armed")
            for k in ks
            if vs[k].id not in named
        ]
        return problems
