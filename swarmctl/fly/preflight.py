"""Pre-flight checks: everything that must hold before any vehicle is armed."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as M

from swarmctl.fly.plan import FlightPlan
from swarmctl.link.frames import SharedFrame
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.flight import FailsafeSpec


def preflight_problems(
    vehicles: list[Vehicle], ned: np.ndarray, frame: SharedFrame, plan: FlightPlan, fs: FailsafeSpec
) -> list[tuple[int, str]]:
    """``(sysid, what)`` for every check a vehicle fails: battery, home, armed, geofence."""
    problems: list[tuple[int, str]] = []
    for k, v in enumerate(vehicles):
        st = v.ch.latest.get("SYS_STATUS")
        if fs.min_battery > 0 and st is not None and 0 <= st.battery_remaining < fs.min_battery:
            problems.append((v.sysid, f"battery {st.battery_remaining} % < {fs.min_battery:g} %"))
        home = v.ch.latest["HOME_POSITION"]
        home_ned = frame.to_ned(home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1e3)
        if np.linalg.norm(ned[k, :2] - home_ned[:2]) > fs.max_home_distance:
            problems.append((v.sysid, f"more than {fs.max_home_distance:g} m from its home"))
        if v.armed:
            problems.append((v.sysid, "already armed (someone else is flying it?)"))
    if plan.geofence is not None:
        # On the ground only the horizontal limits apply (it is below min_altitude).
        flat = plan.geofence.violations(ned[:, :2], np.full(len(vehicles), np.nan))
        for k, what in enumerate(flat):
            for w in what:
                if "m from" in w or "polygon" in w:
                    problems.append((vehicles[k].sysid, f"starts {w}"))
    return problems


def not_ready(v: Vehicle) -> str:
    st = v.ch.latest.get("SYS_STATUS")
    if st is None:
        return "no SYS_STATUS (telemetry streams not arriving?)"
    problems = []
    if not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS:
        problems.append("GPS unhealthy")
    if not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK:
        problems.append("pre-arm checks failing")
    if "HOME_POSITION" not in v.ch.latest:
        problems.append("no home position")
    if "GLOBAL_POSITION_INT" not in v.ch.latest:
        problems.append("no position")
    return ", ".join(problems) or "not ready"
