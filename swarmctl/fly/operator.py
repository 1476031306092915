"""What an operator can ask of a flight while it flies: the verbs behind Ctrl-C and MQTT.

Each command answers ``(accepted, reason)`` and changes nothing when it is refused.
They only set what the control loop reads on its next tick (or the operator-abort
event), so they are safe to call from any task on the flight's event loop.
"""

from __future__ import annotations

import numpy as np

from swarmctl.fly.outcomes import CONTROL_PHASES, LAND_ALL, RTL_ALL


class OperatorCommands:
    """Mixed into :class:`~swarmctl.fly.flight.Flight`."""

    def request_abort(self) -> None:
        """First call: hold every vehicle, then land. Second: hold at once and exit."""
        self._abort_count += 1
        if self._abort_count == 1:
            self.emit("abort", "operator abort: holding, then landing", level="warning")
            self._abort.set()
        else:
            self.emit("abort", "second abort: hold sent, exiting now", level="error")
            for v in self.vehicles:
                v.hold_now()
            raise SystemExit(130)

    def _not_controlling(self) -> str | None:
        if self.control is None or self.status.phase not in CONTROL_PHASES:
            return f"not in formation control (phase {self.status.phase})"
        if self._requested is not None:
            return f"the flight is already ending ({self._requested})"
        return None

    def pause(self) -> tuple[bool, str]:
        """Hold every vehicle where it is (zero velocity, still in OFFBOARD/GUIDED)."""
        if (why := self._not_controlling()) is not None:
            return False, why
        if self._paused_at is not None:
            return False, "already paused"
        self._paused_at = self.mission_time()
        self.emit("paused", "operator: paused (holding)")
        return True, "paused"

    def resume(self) -> tuple[bool, str]:
        if (why := self._not_controlling()) is not None:
            return False, why
        if self._paused_at is None:
            return False, "not paused"
        self.control.pause_for(self.mission_time() - self._paused_at)
        self._paused_at = None
        self.emit("resumed", "operator: resumed")
        return True, "resumed"

    def land(self) -> tuple[bool, str]:
        if (why := self._not_controlling()) is not None:
            return False, why
        self._requested = LAND_ALL
        return True, "landing every vehicle"

    def return_to_launch(self) -> tuple[bool, str]:
        if (why := self._not_controlling()) is not None:
            return False, why
        self._requested = RTL_ALL
        return True, "returning every vehicle to launch"

    def abort(self) -> tuple[bool, str]:
        if self._abort.is_set():
            return False, "already aborting"
        self.request_abort()
        return True, "aborting: hold, then land"

    def move_leader(
        self,
        waypoints: list[list[float]] | None = None,
        velocity: list[float] | None = None,
        speed: float | None = None,
    ) -> tuple[bool, str]:
        """A new route for the formation centre: waypoints (north, east) at ``speed``, or a velocity."""
        if (why := self._not_controlling()) is not None:
            return False, why
        cap = self.plan.scenario.leader.speed_cap
        if waypoints is not None:
            speed = speed or self.mission.leader.speed or 0.5 * cap
            if speed > cap:
                return False, f"speed {speed:g} is above the leader's cap {cap:g} m/s"
            fence = self.plan.geofence
            if fence is not None:
                bad = [
                    p
                    for p, w in zip(
                        waypoints,
                        fence.violations(np.array(waypoints), np.full(len(waypoints), np.nan)),
                        strict=True,
                    )
                    if any("polygon" in x or "m from" in x for x in w)
                ]
                if bad:
                    return False, f"waypoint(s) {bad} outside the geofence"
        elif velocity is not None and float(np.linalg.norm(velocity)) > cap:
            return (
                False,
                f"velocity {float(np.linalg.norm(velocity)):g} m/s is above the leader's cap {cap:g}",
            )
        self.control.set_route(self.mission_time(), waypoints, velocity, speed or 0.0)
        what = (
            f"{len(waypoints)} waypoint(s) at {speed:g} m/s"
            if waypoints is not None
            else f"velocity {velocity}"
        )
        self.emit("route", f"operator: new leader route: {what}")
        return True, "new route"

    def change_formation(self, formation) -> tuple[bool, str]:
        if (why := self._not_controlling()) is not None:
            return False, why
        if formation.dim != 2:
            return False, "fly supports planar (2D) formations"
        if formation.n != self.n:
            return False, f"the formation has {formation.n} slots; this flight has {self.n}"
        ned, _ = self._positions(self.plan.frame)
        self.control.set_formation(formation, ned[self.commanded, :2])
        self.emit("formation", f"operator: new formation of {formation.n} slots (reassigned)")
        return True, "new formation"
