"""What a flight shows and keeps: the status every view reads, and the flight log.

The status is refreshed by every control tick (and, outside the control loop, from the
latest telemetry); the log gets one line per tick, flushed at once, and the MAVLink
log is flushed with it, so a crash loses at most the last tick.
"""

from __future__ import annotations

import time

import numpy as np

from swarmctl.control.metrics import min_separation
from swarmctl.fly.formation_control import Step
from swarmctl.link.frames import SharedFrame, has_fix


class FlightRecording:
    """Mixed into :class:`~swarmctl.fly.flight.Flight`."""

    def _refresh_status(self) -> None:
        """Vehicle rows from the latest telemetry, outside the control loop."""
        if not self.status.vehicles:
            return
        frame = self.plan.frame if self.plan is not None else None
        if frame is None and "HOME_POSITION" in self.vehicles[0].ch.latest:
            frame = self._frame()
        if frame is None:
            return
        ned, _ = self._positions(frame)
        keep = [s.setpoint for s in self.status.vehicles], [s.error for s in self.status.vehicles]
        self._update_vehicle_status(ned, *keep)

    def _open_log(self, frame: SharedFrame) -> None:
        if self.out_dir is None:
            return
        from swarmctl.record.flightlog import FlightLog

        m = self.mission
        header = {
            "mission": m.name,
            "method": m.method,
            "units": m.units,
            "sysids": [v.sysid for v in self.vehicles],
            "autopilots": [v.dialect.name for v in self.vehicles],
            "offsets": self.plan.scenario.formation.offsets.tolist(),
            "tolerance": m.tolerance,
            "origin": [frame.lat, frame.lon, frame.alt],
            "obstacles": [o.model_dump() for o in m.obstacles],
            "rate": m.flight.rate,
        }
        self.log = FlightLog(self.out_dir / "flight.jsonl", header)
        for ev in self._pending_events:
            self.log.event(ev.kind, ev.message, t=ev.t, sysid=ev.sysid, level=ev.level, **ev.data)
        self._pending_events.clear()

    def _record(
        self,
        t,
        wall,
        step: Step | None,
        idx,
        ned,
        phase: str,
        sent: float | None = None,
        separation: float | None = None,
    ) -> None:
        """Log the tick; ``sent``: when its last setpoint went out (for the latency)."""
        latency = ((time.monotonic() if sent is None else sent) - wall) * 1000.0
        self.ticks += 1
        n = self.n
        unknown = np.isnan(ned).any(axis=1)
        x = [None if u else p for u, p in zip(unknown, (ned * [1, 1, -1]).tolist(), strict=True)]
        v: list = [None] * n
        errors: list = [None] * n
        for j, k in enumerate(idx):
            vel = self.vehicles[k].velocity
            v[k] = list(vel)
            if step is not None and j < len(step.errors):
                errors[k] = float(step.errors[j])
        active = [False] * n
        for k in self.commanded:
            active[k] = True
        sep = separation
        if sep is None:
            pts = ned[~np.isnan(ned).any(axis=1)]
            sep = float(min_separation(pts * [1, 1, -1])) if len(pts) > 1 else None
        st = self.status
        st.t, st.ticks = t, self.ticks
        if step is not None:
            st.formation_error = step.formation_error
            st.leader = (float(step.leader[0]), float(step.leader[1]))
        st.min_separation = sep
        # The views read the status a few times a second: no need to rebuild it per tick.
        if wall - self._status_at >= self.status_period:
            self._status_at = wall
            self._update_vehicle_status(ned, v, errors)
        if self.log is not None:
            self.log.tick(
                t=t,
                wall=time.time(),
                phase=phase,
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
                modes=[veh.mode for veh in self.vehicles],
            )
        if self.tlog is not None:
            self.tlog.flush()

    def _update_vehicle_status(self, ned, v, errors) -> None:
        wall = time.monotonic()
        window = 1.0
        expected = (self.mission.flight.telemetry_rate or self.mission.flight.rate) * window
        if self._counts_at is None or wall - self._counts_at[0] >= window:
            counts = [veh.ch.counts.get("GLOBAL_POSITION_INT", 0) for veh in self.vehicles]
            if self._counts_at is not None:
                then, before = self._counts_at
                span = (wall - then) * self.clock.rate
                for k, s in enumerate(self.status.vehicles):
                    got = counts[k] - before[k]
                    s.link_quality = min(1.0, got / max(expected * span / window, 1e-9))
            self._counts_at = (wall, counts)
        for k, s in enumerate(self.status.vehicles):
            veh = self.vehicles[k]
            s.state = self.state[k]
            s.mode = veh.mode
            s.armed = veh.armed
            p = ned[k]
            s.position = None if np.isnan(p).any() else (float(p[0]), float(p[1]), float(-p[2]))
            s.setpoint = v[k] if v[k] is None else tuple(v[k])
            s.error = errors[k]
            m = veh.ch.latest.get("GLOBAL_POSITION_INT")
            if has_fix(m):
                s.geodetic = (m.lat / 1e7, m.lon / 1e7, m.alt / 1e3)
                s.velocity = (m.vx / 100.0, m.vy / 100.0, m.vz / 100.0)
            st = veh.ch.latest.get("SYS_STATUS")
            s.battery = (
                None if st is None or st.battery_remaining < 0 else float(st.battery_remaining)
            )
