"""What a flight shows and keeps: the status every view reads, and the flight log.

The status is refreshed at the views' rate (and, outside the control loop, from the
latest telemetry); the log gets one line per tick, flushed at once, and the MAVLink
log is flushed with it, so a crash loses at most the last tick.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl import timebase
from swarmctl.control.frames import flip_vertical
from swarmctl.control.metrics import min_separation, nearest_slot_distance
from swarmctl.fly.events import Event, FlightStatus
from swarmctl.fly.states import Phase, VehicleState
from swarmctl.fly.tracking_figures import TRACKED_PHASES, TrackingFigures
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.schema import Mission

#: Wall seconds between two ``interfaces`` records of the log (what interfaces report).
INTERFACES_PERIOD = 1.0
#: Wall seconds over which the link quality (share of expected positions) is counted.
QUALITY_WINDOW = 1.0


@dataclass(frozen=True)
class TickRecord:
    """One control tick as the recorder logs it."""

    t: float  # mission time (vehicle seconds)
    wall: float  # when the tick began (timebase)
    phase: Phase
    vehicles: Sequence[Vehicle]
    states: Sequence[VehicleState]
    commanded: Sequence[int]
    ned: np.ndarray
    step: Any = None  # the controller's step, if it ran
    #: When its last setpoint went out (None: none was sent), for the latency.
    sent: float | None = None
    separation: float | None = None
    rate: float = 1.0  # the vehicles' clock rate


def _per_vehicle(
    vehicles: Sequence[Vehicle], commanded: list[int], errs: list
) -> tuple[list, list[bool], list]:
    """Each vehicle's velocity, whether it is commanded, and its error (None: not
    commanded), in slot order from the commanded vehicles' ``errs``."""
    n = len(vehicles)
    if commanded == list(range(n)):  # every vehicle, in slot order (the usual case)
        return [list(veh.velocity) for veh in vehicles], [True] * n, errs + [None] * (n - len(errs))
    v: list = [None] * n
    errors: list = [None] * n
    active = [False] * n
    for k in commanded:
        v[k] = list(vehicles[k].velocity)
        active[k] = True
    for k, e in zip(commanded, errs, strict=False):
        errors[k] = e
    return v, active, errors


class FlightRecorder:
    """The flight's status rows, its ``flight.jsonl`` and the tlog flushes (``flight.tlog``,
    or one ``flight-<network>.tlog`` per MAVLink network)."""

    def __init__(self, mission: Mission, status: FlightStatus, out_dir: Path | None) -> None:
        self.mission = mission
        self.status = status
        self.out_dir = out_dir
        self.tlogs: list[Any] = []
        self.log: Any = None
        self.ticks = 0
        #: The position rate the link allows (None: the mission's), for link quality.
        self.position_rate: float | None = None
        #: Wall seconds between rebuilds of the per-vehicle status (view: 4 Hz, MQTT).
        mqtt_rate = mission.mqtt.telemetry_rate if mission.mqtt is not None else 0.0
        self.status_period = 1.0 / max(4.0, mqtt_rate)
        self._status_at = 0.0
        self._interfaces_at = 0.0
        #: ``on_rebuild(t)`` after each rebuild of the status in the control loop (the
        #: flight refreshes the map's moving obstacles there).
        self.on_rebuild: Callable[[float], None] | None = None
        self._pending: list[Event] = []
        #: (wall time, position messages received per vehicle) at the last count.
        self._counts_at: tuple[float, list[int]] | None = None
        #: Per-phase tracking error figures of the ticks with a control step (the
        #: logged ``errors``), in bounded memory: the summary's ``tracking``.
        self.tracking = TrackingFigures()

    # --- the log ------------------------------------------------------------------------
    def event(self, ev: Event) -> None:
        """Into the log; events before it opens wait and go in first."""
        if self.log is None:
            self._pending.append(ev)
        else:
            self.log.event(ev.kind, ev.message, t=ev.t, sysid=ev.sysid, level=ev.level, **ev.data)

    def open_log(self, header: dict[str, Any]) -> None:
        if self.out_dir is None:
            return
        from swarmctl.record.flightlog import FlightLog

        self.log = FlightLog(self.out_dir / "flight.jsonl", header)
        pending, self._pending = self._pending, []
        for ev in pending:
            self.event(ev)

    def close(self, summary: dict[str, Any]) -> None:
        if self.log is not None:
            self.log.close(summary)

    def tick(self, r: TickRecord) -> None:
        """Log one tick: its figures, the status (at the views' rate), its log line."""
        latency = ((timebase.now() if r.sent is None else r.sent) - r.wall) * 1000.0
        self.ticks += 1
        unknown = np.isnan(r.ned).any(axis=1)
        x = flip_vertical(r.ned).tolist()
        if unknown.any():
            x = [None if u else p for u, p in zip(unknown.tolist(), x, strict=True)]
        commanded = list(r.commanded)
        errs: list = []
        if r.step is not None:
            # The errors of the commanded vehicles (in their order), as Python floats.
            errs = np.asarray(r.step.errors[: len(commanded)], dtype=float).tolist()
        v, active, errors = _per_vehicle(r.vehicles, commanded, errs)
        if r.step is not None and r.phase in TRACKED_PHASES:  # independent of order
            self.tracking.add(str(r.phase), np.asarray(errs, dtype=float))
        if r.step is not None and getattr(r.step, "route_time", None) is not None:
            self.tracking.route = r.step.route_time
        sep = r.separation
        if sep is None:
            pts = r.ned[~unknown]
            sep = float(min_separation(flip_vertical(pts))) if len(pts) > 1 else None
        self._tick_status(r, sep, v, errors, commanded)
        if self.log is not None:
            step = r.step
            self.log.tick(
                t=r.t,
                wall=time.time(),
                phase=str(r.phase),
                ctrl_phase=0 if step is None else step.ctrl_phase,
                active=active,
                x=x,
                v=v,
                leader=None if step is None else step.leader,
                nominal=None if step is None else step.nominal,
                errors=errors,
                formation_error=None if step is None else step.formation_error,
                min_separation=sep,
                latency_ms=latency,
                modes=[veh.mode for veh in r.vehicles],
            )
            st = self.status
            if st.interfaces and r.wall - self._interfaces_at >= INTERFACES_PERIOD:
                self._interfaces_at = r.wall
                self.log.interfaces(r.t, st.interfaces)
        for tlog in self.tlogs:
            tlog.flush()

    def _tick_status(
        self, r: TickRecord, sep: float | None, v: list, errors: list, commanded: list[int]
    ) -> None:
        """The status's figures of this tick; its vehicle rows at the views' rate."""
        st = self.status
        st.t, st.ticks = r.t, self.ticks
        if r.step is not None:
            st.formation_error = r.step.formation_error
            st.leader = (float(r.step.leader[0]), float(r.step.leader[1]))
        st.min_separation = sep
        # The views read the status a few times a second: no need to rebuild it per tick.
        if r.wall - self._status_at >= self.status_period:
            self._status_at = r.wall
            self.vehicle_rows(r.vehicles, r.states, r.ned, v, errors, r.rate)
            self._targets(r.step, commanded, r.ned)
            if self.on_rebuild is not None:
                self.on_rebuild(r.t)

    # --- the status ---------------------------------------------------------------------
    def vehicle_rows(
        self,
        vehicles: Sequence[Vehicle],
        states: Sequence[VehicleState],
        ned: np.ndarray | None,
        v: Sequence | None = None,
        errors: Sequence | None = None,
        rate: float = 1.0,
    ) -> None:
        """Each vehicle's row from its telemetry; ``v``/``errors`` None keeps the last ones."""
        rows = self.status.vehicles
        if v is None:
            v = [r.setpoint for r in rows]
        if errors is None:
            errors = [r.error for r in rows]
        self._link_quality(vehicles, rate)
        if ned is None:
            positions: list = [None] * len(rows)
        else:
            ned = np.asarray(ned, dtype=float)
            unknown = np.isnan(ned).any(axis=1).tolist()
            positions = [
                None if u else tuple(p)
                for u, p in zip(unknown, flip_vertical(ned).tolist(), strict=True)
            ]
        for k, r in enumerate(rows):
            tel = vehicles[k].telemetry
            r.state = str(states[k])
            r.mode = tel.mode
            r.armed = tel.armed
            r.position = positions[k]
            r.setpoint = None if v[k] is None else tuple(v[k])
            r.error = errors[k]
            if tel.geodetic is not None:
                r.geodetic = tel.geodetic
                r.velocity = tel.velocity
                r.heading = tel.heading
            r.battery = tel.battery

    def _targets(self, step: Any, commanded: list[int], ned: np.ndarray) -> None:
        """Each commanded vehicle's slot in its status row: the slot its error is measured
        to (the nearest one, :func:`formation_status`); None for the others."""
        rows = self.status.vehicles
        for r in rows:
            r.target = None
        slots = None if step is None else step.slots
        if slots is None or not commanded:
            return
        slots = np.asarray(slots, dtype=float)
        x = flip_vertical(ned)[commanded]
        x = x[:, : slots.shape[1]]
        known = ~np.isnan(x).any(axis=1)
        if not known.any():
            return
        _, nearest = nearest_slot_distance(x[known], slots)
        for k, j in zip(np.asarray(commanded)[known].tolist(), nearest.tolist(), strict=True):
            p = slots[j].tolist()
            rows[k].target = (p[0], p[1], p[2] if len(p) > 2 else None)

    def _link_quality(self, vehicles: Sequence[Vehicle], rate: float) -> None:
        wall = timebase.now()
        fl = self.mission.flight
        expected = (self.position_rate or fl.telemetry_rate or fl.rate) * QUALITY_WINDOW
        if self._counts_at is not None and wall - self._counts_at[0] < QUALITY_WINDOW:
            return
        counts = [veh.telemetry.positions for veh in vehicles]
        if self._counts_at is not None:
            then, before = self._counts_at
            span = (wall - then) * rate
            for k, r in enumerate(self.status.vehicles):
                got = counts[k] - before[k]
                r.link_quality = min(1.0, got / max(expected * span / QUALITY_WINDOW, 1e-9))
        self._counts_at = (wall, counts)
