"""The swarm as the supervisor sees it: the vehicles' typed telemetry read into arrays
(:class:`~swarmctl.fly.supervisor.Snapshot`), positions in the shared frame, and the
vehicles' clock learnt from their position timestamps.

One pass over the vehicles per snapshot (a thousand vehicles are read ten or twenty
times a second); everything else is array arithmetic.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl import timebase
from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.events import Level
from swarmctl.fly.supervisor import GAP_LOOKBACK, Snapshot
from swarmctl.link.frames import SharedFrame
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.vehicle import Vehicle

#: Silences of a link fewer than this many setpoint periods apart are judged as one
#: (``Telemetry.silence_since``): a fade that lets a position through in a blip may let
#: no setpoint through (found by the bursty-loss study, docs/reliability.md).
SILENCE_MERGE_PERIODS = 2.0

_NAN = float("nan")
_NAN3 = (_NAN, _NAN, _NAN)


class SwarmSensor:
    """``sensor.snapshot()``: the swarm now; ``sensor.positions()``: where it is."""

    def __init__(
        self,
        vehicles: Sequence[Vehicle],
        clock: VehicleClock,
        streamer: SetpointStreamer,
        mission_time: Callable[..., float],
    ) -> None:
        self.vehicles = vehicles
        self.clock = clock
        self.streamer = streamer
        self.mission_time = mission_time
        #: The shared frame positions are in by default (the plan's, once made).
        self.frame: SharedFrame | None = None
        #: Each vehicle's velocity mode (OFFBOARD, GUIDED), to compare its mode with.
        self.velocity_modes = np.array([], dtype=object)
        #: Wall time the vehicles were sent into the velocity mode (control start).
        self.velocity_since: float | None = None
        self._ref: tuple[int, int] | None = None  # (vehicle, position count) of the clock

    def identified(self) -> None:
        """The vehicles are known: their velocity modes."""
        self.velocity_modes = np.array(
            [v.dialect.velocity_mode for v in self.vehicles], dtype=object
        )

    def observe_clock(self, commanded: Sequence[int]) -> None:
        """Feed the clock each new position timestamp of the reference vehicle (the
        first commanded one heard, else the first heard)."""
        for k in commanded or range(len(self.vehicles)):
            tel = self.vehicles[k].telemetry
            if tel.position_at is None:
                continue
            if self._ref != (k, tel.positions):
                self._ref = (k, tel.positions)
                self.clock.observe(tel.boot_time, tel.position_at, source=k)
            return

    def snapshot(self, wall: float | None = None, since_last_tick: float = 0.0) -> Snapshot:
        """The swarm now, for the supervisor (ages and gaps in vehicle seconds)."""
        wall = timebase.now() if wall is None else wall
        rate = self.clock.rate
        tels = [v.telemetry for v in self.vehicles]
        n = len(tels)
        ned, has_fix = self.positions(telemetry=tels)
        rows = np.array(
            [
                (
                    _NAN if t.position_at is None else t.position_at,
                    t.heartbeat_at,
                    t.armed,
                    _NAN if t.relative_altitude is None else t.relative_altitude,
                    *(_NAN3 if t.velocity is None else t.velocity),
                )
                for t in tels
            ],
            dtype=float,
        ).reshape(n, 7)
        position_age = (wall - rows[:, 0]) * rate
        position_age[np.isnan(position_age)] = np.inf
        mode = tuple(t.mode for t in tels)
        lookback = wall - GAP_LOOKBACK / rate
        quiet_since = self._silence_since(lookback)
        # Silences closer than two setpoint periods are one: no setpoint need have got
        # through between them, so the autopilot's timeout saw them as one.
        merge = SILENCE_MERGE_PERIODS * self.streamer.period / rate
        return Snapshot(
            t=self.mission_time(wall),
            since_last_tick=since_last_tick,
            rate=rate,
            ned=ned,
            has_fix=has_fix,
            position_age=position_age,
            heard_age=(wall - np.fmax(rows[:, 0], rows[:, 1])) * rate,
            armed=rows[:, 2].astype(bool),
            in_velocity_mode=np.array(mode, dtype=object) == self.velocity_modes,
            mode=mode,
            relative_altitude=rows[:, 3].copy(),
            stream_gap=np.array([v.stream_gap(lookback, wall) * rate for v in self.vehicles]),
            silence=np.array([t.silence_since(quiet_since, wall, merge) for t in tels]) * rate,
            battery=np.array([_NAN if t.battery is None else t.battery for t in tels], float),
            velocity=rows[:, 4:7].copy(),
        )

    def _silence_since(self, lookback: float) -> float:
        """Wall time from which a link's silence explains a vehicle leaving the velocity
        mode: the lookback, but in the first GAP_LOOKBACK s of control from when the
        vehicles entered it (a cut while the others still did is seen at the start)."""
        began = self.velocity_since
        if began is None or self.mission_time() > GAP_LOOKBACK:
            return lookback
        return min(lookback, began)

    def positions(
        self, frame: SharedFrame | None = None, telemetry: list | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """NED positions ``(n, 3)`` in the shared frame (NaN where unknown) and a has-fix
        mask: every vehicle's geodetic position converted in one array operation."""
        frame = frame or self.frame
        if frame is None:
            raise ValueError("no shared frame yet: positions are known from pre-flight on")
        tels = telemetry if telemetry is not None else [v.telemetry for v in self.vehicles]
        lla = np.array([_NAN3 if t.geodetic is None else t.geodetic for t in tels], dtype=float)
        lla = lla.reshape(len(tels), 3)
        ok = ~np.isnan(lla[:, 0])
        ned = np.full((len(tels), 3), np.nan)
        if ok.all():
            ned[:] = frame.to_ned(lla[:, 0], lla[:, 1], lla[:, 2])
        elif ok.any():
            ned[ok] = frame.to_ned(lla[ok, 0], lla[ok, 1], lla[ok, 2])
        return ned, ok


def statustexts(vehicles: Sequence[Vehicle]) -> Iterator[tuple[Vehicle, int, str, Level]]:
    """Every STATUSTEXT the vehicles sent since the last call, with its event level
    (MAV_SEVERITY ERROR and worse: error; WARNING: warning; the rest: info)."""
    for v in vehicles:
        texts = v.telemetry.texts
        while texts:
            severity, text, _wall = texts.popleft()
            level: Level = (
                "error"
                if severity <= M.MAV_SEVERITY_ERROR
                else "warning"
                if severity == M.MAV_SEVERITY_WARNING
                else "info"
            )
            yield v, severity, text, level
