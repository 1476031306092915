"""The end's thin executor: applies :func:`~swarmctl.fly.end_plan.plan_end` to the links.

Every judgement (order, retries, holds, how long to listen) is the plan's; this module
only sends the commands, waits, and answers the plan with what it sees. The verdict on
every vehicle armed during the flight is the supervisor's
(:func:`~swarmctl.fly.supervisor.end_report`), told as the flight's last event.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.end_plan import (
    END_NO_PROGRESS,
    Command,
    DownWatch,
    Emit,
    EndRules,
    EndView,
    Listen,
    Observe,
    Plan,
    Reclaim,
    SetPhase,
    SetState,
    Step,
    StopStreams,
    Verb,
    WaitHold,
    ZeroVelocity,
    leave_now,
    plan_end,
    silent,
)
from swarmctl.fly.events import Event, Level
from swarmctl.fly.sensing import SwarmSensor
from swarmctl.fly.states import Outcome, Phase
from swarmctl.fly.supervisor import Notice, Supervisor, VehicleEnd
from swarmctl.fly.supervisor import end_report as judge
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.vehicle import Vehicle


class EndCrew(Protocol):
    """What the end reads and drives of the flight."""

    vehicles: list[Vehicle]
    supervisor: Supervisor
    streamer: SetpointStreamer
    clock: VehicleClock
    #: The swarm's view: its :meth:`~swarmctl.fly.sensing.SwarmSensor.snapshot`.
    sensor: SwarmSensor

    def emit(
        self, kind: str, message: str, sysid: Any = None, level: Level = "info", **data
    ) -> Event: ...

    def set_phase(self, phase: Phase) -> None: ...

    def report(self, notices: list[Notice]) -> None: ...

    def texts(self) -> None: ...


class EndExecutor:
    """``landed, ends = await EndExecutor(crew, rules, abort).run(outcome)``."""

    def __init__(self, crew: EndCrew, rules: EndRules, abort: asyncio.Event) -> None:
        self.crew = crew
        self.rules = rules
        self.abort = abort

    async def run(self, outcome: Outcome) -> tuple[bool, list[VehicleEnd]]:
        """Apply the plan step by step, then judge every vehicle armed."""
        await self.apply(plan_end(outcome, self.rules))
        return self.judge(outcome)

    async def apply(self, plan: Plan) -> None:
        answer: Any = None
        while True:
            try:
                step = plan.send(answer)
            except StopIteration:
                return
            answer = await self.do(step)

    async def do(self, step: Step) -> Any:
        c = self.crew
        match step:
            case Observe():
                return self.view()
            case Reclaim():
                return self.reclaim()
            case SetPhase(phase):
                c.set_phase(phase)
            case Emit(kind, message, sysid, level, data):
                c.emit(kind, message, sysid, level, **data)
            case SetState(ks, state):
                for k in ks:
                    c.supervisor.set_state(k, state)
            case Command(ks, verb):
                return await self.each(ks, verb)
            case ZeroVelocity(ks):
                for k in ks:
                    c.vehicles[k].send_velocity(0.0, 0.0, 0.0)
            case StopStreams(ks):
                for k in ks:
                    await c.vehicles[k].stop_velocity_control()
            case WaitHold(seconds):
                wait = None if seconds is None else c.clock.wall_seconds(seconds)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.abort.wait(), wait)
            case Listen():
                await self.listen(step)
        return None

    def view(self) -> EndView:
        snap = self.crew.sensor.snapshot()
        return EndView(
            states=tuple(self.crew.supervisor.states),
            ned=snap.ned,
            armed=snap.armed,
            relative_altitude=snap.relative_altitude,
            heard_age=snap.heard_age,
            sysids=tuple(v.id for v in self.crew.vehicles),
            ever_armed=np.array([v.telemetry.ever_armed for v in self.crew.vehicles], dtype=bool),
        )

    def reclaim(self) -> list[int]:
        """Lost vehicles heard again: now "back" (reported), so the end brings them down."""
        back, notices = self.crew.supervisor.heard_again(self.crew.sensor.snapshot())
        self.crew.report(notices)
        return back

    async def listen(self, step: Listen) -> None:
        loop = asyncio.get_running_loop()
        until = loop.time() + self.crew.clock.wall_seconds(step.seconds)
        while silent(self.view(), step.judged, step.timeout) and loop.time() < until:
            await asyncio.sleep(0.05)

    async def each(self, ks: Sequence[int], verb: Verb) -> dict[int, bool]:
        """``verb`` to each of ``ks`` together; a failure is an event, and False."""
        vehicles = self.crew.vehicles
        act: Callable[[Vehicle], Any] = {
            Verb.HOLD: lambda v: v.hold(),
            Verb.LAND: lambda v: v.land(),
            Verb.RTL: lambda v: v.return_to_launch(),
            Verb.WAIT_DOWN: self.until_down,
        }[verb]

        async def one(k: int) -> bool:
            v = vehicles[k]
            try:
                await act(v)
                return True
            except Exception as exc:
                self.crew.emit(
                    "command-failed",
                    f"vehicle {v.id}: {verb} failed: {exc}",
                    sysid=v.id,
                    level="error",
                )
                return False

        results = await asyncio.gather(*(one(k) for k in ks))
        return dict(zip(ks, results, strict=True))

    async def until_down(self, v: Vehicle) -> None:
        """Wait until ``v`` is disarmed, for as long as it is on its way
        (:class:`~swarmctl.fly.end_plan.DownWatch`); TimeoutError once it stalled."""
        tel, clock = v.telemetry, self.crew.clock
        watch = DownWatch(tel.relative_altitude or 0.0, tel.geodetic, clock.now())
        while v.armed:
            if watch.stalled(tel.relative_altitude or 0.0, tel.geodetic, clock.now()):
                raise TimeoutError(
                    f"vehicle {v.id} still armed, and has not moved for {END_NO_PROGRESS:g} s"
                )
            v.ch.check()
            await asyncio.sleep(v.poll)

    def judge(self, outcome: Outcome) -> tuple[bool, list[VehicleEnd]]:
        """The truth about every vehicle armed during the flight, from its telemetry.

        Its ``end`` event is the flight's last: the vehicles' last words come before it.
        """
        c = self.crew
        c.texts()
        snap = c.sensor.snapshot()
        tels = [v.telemetry for v in c.vehicles]
        landed, ends, notices = judge(
            c.supervisor.policy.sysids,
            c.supervisor.states,
            # Armed during the flight: as its HEARTBEAT showed, or as its arm's ACK said
            # (an abort can fall between the two).
            np.array(
                [t.ever_armed or v.arm_accepted for t, v in zip(tels, c.vehicles, strict=True)],
                dtype=bool,
            ),
            snap.armed,
            snap.relative_altitude,
            snap.heard_age,
            self.rules.link_timeout,
            c.supervisor.policy.spares,
        )
        c.report(notices)
        down = sum(e.landed for e in ends)
        text = f"{outcome}: {down} of {len(ends)} armed vehicles down and disarmed"
        up = [e.sysid for e in ends if not e.landed]
        if up:
            text += f"; NOT down: {', '.join(map(str, up))}"
        level: Level = "info" if landed else "error"
        c.emit("end", text, level=level, outcome=outcome, landed=landed, not_landed=up)
        return landed, ends

    def leave_now(self, ned: Callable[[], np.ndarray] | None) -> None:
        """A second abort: one command per vehicle, no wait (:func:`leave_now`), and
        the event that names what each got; ``ned()`` the positions (None: no plan)."""
        c = self.crew
        vs = c.vehicles
        where, unjudged = None, False
        try:
            where = None if ned is None else ned()
        except Exception:  # best effort on the way out: hold what cannot be judged
            unjudged = True
        modes, armed = [v.mode for v in vs], [v.armed for v in vs]
        radius = self.rules.column_radius
        plan = leave_now(modes, c.supervisor.states, armed, where, radius, unjudged=unjudged)
        for k in plan.land:
            vs[k].land_now()
        for k in plan.hold:
            vs[k].hold_now()
        for k in plan.landing:
            c.streamer.remove(vs[k])
        ids = [[vs[k].id for k in ks] for ks in (plan.landing, plan.land, plan.hold)]
        names = [", ".join(map(str, these)) or "none" for these in ids]
        c.emit(
            "abort",
            "second abort, exiting now: "
            f"landing on: {names[0]}; LAND sent: {names[1]}; "
            f"held (a vehicle below): {names[2]}",
            level="error",
            landing=ids[0],
            land=ids[1],
            hold=ids[2],
        )
