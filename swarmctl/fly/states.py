"""The flight's states as enums: the swarm's phase, each vehicle's state, how control ends.

Their values are the strings the flight log, ``--json`` and MQTT have always carried
(a ``StrEnum`` member *is* its string), so readers of those records see no change.
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    """Where the whole flight is."""

    CONNECT = "connect"
    PREFLIGHT = "preflight"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    # formation control (the controller's own phases, then ours)
    GATHER = "gather"
    FORM = "form"
    TRAJECTORY = "trajectory"
    HOLD = "hold"
    PAUSED = "paused"
    STALE_HOLD = "stale-hold"
    # the end
    #: A 3D formation flies to its landing layout (no two vehicles in one column).
    TO_LANDING = "to-landing"
    FAILSAFE_HOLD = "failsafe-hold"
    ABORT_HOLD = "abort-hold"
    LANDING = "landing"
    RTL = "rtl"
    DONE = "done"


#: Phases in which formation control runs (the operator's verbs apply).
CONTROL_PHASES = frozenset(
    {Phase.GATHER, Phase.FORM, Phase.TRAJECTORY, Phase.HOLD, Phase.PAUSED, Phase.STALE_HOLD}
)


class VehicleState(StrEnum):
    """One vehicle, as the flight has it."""

    CONNECTING = "connecting"
    CONNECTED = "connected"
    READY = "ready"
    AIRBORNE = "airborne"
    #: Flown by the controller.
    CONTROLLED = "controlled"
    HOLDING = "holding"
    LANDING = "landing"
    RETURNING = "returning"
    LANDED = "landed"
    #: No position (nor anything else) for failsafe.link_timeout.
    LOST = "lost"
    #: Lost, heard again, not re-used (landed with the others at the end).
    BACK = "back"
    #: Left the velocity mode by a pilot's hand: no longer commanded.
    TAKEN_OVER = "taken-over"
    #: Lost to its link, heard again, on its way back into the formation (issue 24).
    REJOINING = "rejoining"
    #: Leaving the formation (a low battery): climbing to a free layer, then landing.
    LEAVING = "leaving"
    #: A spare (``vehicles.spares``): ready on the ground, not flown (yet).
    SPARE = "spare"
    #: A spare on its way into a vacated slot: arming, taking off, flying to it.
    JOINING = "joining"


#: States in which the bridge flies a vehicle or brings it down at the end.
OURS = frozenset(
    {
        VehicleState.AIRBORNE,
        VehicleState.CONTROLLED,
        VehicleState.HOLDING,
        VehicleState.LANDING,
        VehicleState.RETURNING,
        VehicleState.REJOINING,
        VehicleState.LEAVING,
        VehicleState.JOINING,
    }
)


class Outcome(StrEnum):
    """How formation control ended."""

    DONE = "done"
    FAILSAFE_HOLD = "failsafe-hold"
    #: Our own setpoint stream stalled and vehicles left the velocity mode because of it.
    STREAM_GAP = "stream-gap"
    LAND_ALL = "land-all"
    RTL_ALL = "rtl-all"
    ABORT = "abort"
    MAX_TIME = "max-time"
    NO_VEHICLES = "no-vehicles"


#: Outcomes that hold every vehicle first (then land, per failsafe.after_hold).
HOLD_FIRST = frozenset({Outcome.FAILSAFE_HOLD, Outcome.STREAM_GAP, Outcome.ABORT})
#: Outcomes after which the mission's own end action (flight.end) applies.
MISSION_END = frozenset({Outcome.DONE, Outcome.MAX_TIME, Outcome.NO_VEHICLES})
