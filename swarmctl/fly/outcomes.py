"""How a flight's control loop can end, and the phases in which it is controlling."""

from __future__ import annotations

#: Control-loop outcomes.
DONE, FAILSAFE_HOLD, LAND_ALL, RTL_ALL, ABORT, MAX_TIME, NO_VEHICLES = (
    "done",
    "failsafe-hold",
    "land-all",
    "rtl-all",
    "abort",
    "max-time",
    "no-vehicles",
)
#: Wall seconds between two ticks beyond which the bridge itself was late.
LATE_TICK = 0.25
CONTROL_PHASES = ("gather", "form", "trajectory", "hold", "paused", "stale-hold")
