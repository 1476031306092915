"""The end of the flight judged: who the end action brings down, and whether every
vehicle is down (pure, no I/O, no clock).

Both judge every vehicle that was armed during the flight (and the spares), whatever
state the bridge has it in: the bridge's state says whose a vehicle is to command
(:func:`to_bring_down`), the telemetry says where it really is (:func:`end_report`), so
a vehicle the bridge stopped commanding (taken over, lost and back) is still reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmctl.fly.snapshot import AIRBORNE_ABOVE, Notice
from swarmctl.fly.states import OURS, VehicleState


def to_bring_down(states: Sequence[VehicleState], armed: np.ndarray) -> list[int]:
    """The vehicles the end action lands (or returns): those we fly, and any other we
    have that is armed (not yet commanded, or lost and heard again). A pilot's vehicle
    (taken over) and a vehicle not heard (lost) are not ours to command."""
    waiting = (VehicleState.CONNECTED, VehicleState.READY, VehicleState.BACK, VehicleState.SPARE)
    # A spare whose launch the end cut short before it armed stands where it was.
    grounded = VehicleState.JOINING
    return [
        k
        for k, st in enumerate(states)
        if (st in OURS and not (st == grounded and not armed[k]))
        or (st in waiting and bool(armed[k]))
    ]


@dataclass(frozen=True)
class VehicleEnd:
    """One vehicle at the end of a flight: the bridge's state and the telemetry's truth."""

    sysid: int | str  # its name: the system id, or "net:sysid"
    state: VehicleState
    landed: bool  # on the ground and disarmed
    #: "on the ground", "in the air", "armed on the ground" or "unknown" (not heard).
    where: str
    armed: bool
    relative_altitude: float | None
    heard: bool  # heard within failsafe.link_timeout
    #: A spare's part: "never flew" or "flew" (None: not a spare; left out of the dict,
    #: so a flight without spares reports as before).
    spare: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {
            "sysid": self.sysid,
            "state": str(self.state),
            "landed": self.landed,
            "where": self.where,
            "armed": self.armed,
            "relative_altitude": self.relative_altitude,
            "heard": self.heard,
        }
        if self.spare is not None:
            out["spare"] = self.spare
        return out


def judged_at_end(states: Sequence[VehicleState], ever_armed: np.ndarray) -> np.ndarray:
    """The vehicles the end judges: every one armed during the flight or still ours, and
    the spares (one that never flew is reported on the ground, as it is)."""
    return np.array(
        [
            bool(ever_armed[k]) or st in OURS or st == VehicleState.SPARE
            for k, st in enumerate(states)
        ]
    )


def end_report(
    sysids: Sequence[int | str],
    states: Sequence[VehicleState],
    ever_armed: np.ndarray,
    armed: np.ndarray,
    relative_altitude: np.ndarray,
    heard_age: np.ndarray,
    link_timeout: float,
    spares: Sequence[int] = (),
) -> tuple[bool, list[VehicleEnd], list[Notice]]:
    """Whether every vehicle armed during the flight is down and disarmed, each one's
    end, and a warning naming each that is not (in the air, armed, or not heard).

    ``states`` are the bridge's; the truth is the telemetry: a vehicle the bridge
    stopped commanding (taken over, lost and back) is judged like any other.
    """
    ends: list[VehicleEnd] = []
    notices: list[Notice] = []
    judged = judged_at_end(states, ever_armed) | np.isin(np.arange(len(states)), list(spares))
    for k, sid in enumerate(sysids):
        st = states[k]
        if not judged[k]:
            continue
        heard = bool(heard_age[k] < link_timeout)
        alt = None if np.isnan(relative_altitude[k]) else float(relative_altitude[k])
        is_armed = bool(armed[k])
        spare = None if k not in spares else ("flew" if ever_armed[k] else "never flew")
        # A spare never armed is on the ground where it stood, even if silent now.
        if (heard and not is_armed) or spare == "never flew":
            ends.append(VehicleEnd(sid, st, True, "on the ground", False, alt, heard, spare))
            continue
        if not heard:
            where = "unknown"
            what = f"vehicle {sid} ({st}) not heard for {heard_age[k]:.1f} s: state unknown"
        elif alt is not None and alt > AIRBORNE_ABOVE:
            where = "in the air"
            what = f"vehicle {sid} ({st}) is armed and in the air at {alt:.1f} m"
        else:
            where = "armed on the ground"
            what = f"vehicle {sid} ({st}) is still armed on the ground"
        ends.append(VehicleEnd(sid, st, False, where, is_armed, alt, heard, spare))
        notices.append(Notice("not-landed", what, "warning", sid, {"where": where}))
    return all(e.landed for e in ends), ends, notices
