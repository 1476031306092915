"""Flight modes: one internal set, and how each autopilot encodes them.

The physics and guidance work on :class:`Mode`; each dialect maps its HEARTBEAT
``custom_mode`` to and from it exactly as the firmware does (PX4: main mode in bits
16–23, sub mode in bits 24–31; ArduCopter: a plain number).
"""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    """What the vehicle's own guidance does, whatever the autopilot calls it."""

    MANUAL = 0  # on the ground, or drifting: no guidance
    HOLD = 1  # hold a position (PX4 AUTO.LOITER, ArduCopter LOITER/BRAKE/POSHOLD)
    OFFBOARD = 2  # PX4: follow external setpoints
    GUIDED = 3  # ArduCopter: follow external targets
    TAKEOFF = 4  # PX4 AUTO.TAKEOFF (ArduCopter takes off inside GUIDED)
    LAND = 5
    RTL = 6
    POSCTL = 7  # PX4 position control (hold without RC)
    ALTCTL = 8
    READY = 9  # PX4 AUTO.READY
    MISSION = 10
    BRAKE = 11  # ArduCopter BRAKE: stop and hold


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


#: PX4 (main, sub) → internal mode.
PX4_MODES: dict[tuple[int, int], Mode] = {
    (1, 0): Mode.MANUAL,
    (2, 0): Mode.ALTCTL,
    (3, 0): Mode.POSCTL,
    (4, 1): Mode.READY,
    (4, 2): Mode.TAKEOFF,
    (4, 3): Mode.HOLD,
    (4, 4): Mode.MISSION,
    (4, 5): Mode.RTL,
    (4, 6): Mode.LAND,
    (5, 0): Mode.MANUAL,  # ACRO
    (6, 0): Mode.OFFBOARD,
    (7, 0): Mode.MANUAL,  # STABILIZED
}
PX4_ENCODE: dict[Mode, tuple[int, int]] = {
    Mode.MANUAL: (1, 0),
    Mode.ALTCTL: (2, 0),
    Mode.POSCTL: (3, 0),
    Mode.READY: (4, 1),
    Mode.TAKEOFF: (4, 2),
    Mode.HOLD: (4, 3),
    Mode.MISSION: (4, 4),
    Mode.RTL: (4, 5),
    Mode.LAND: (4, 6),
    Mode.OFFBOARD: (6, 0),
}

#: ArduCopter custom_mode number → internal mode.
ARDUCOPTER_MODES: dict[int, Mode] = {
    0: Mode.MANUAL,  # STABILIZE
    2: Mode.ALTCTL,  # ALT_HOLD
    3: Mode.MISSION,  # AUTO
    4: Mode.GUIDED,
    5: Mode.HOLD,  # LOITER
    6: Mode.RTL,
    9: Mode.LAND,
    16: Mode.POSCTL,  # POSHOLD
    17: Mode.BRAKE,
}
ARDUCOPTER_ENCODE: dict[Mode, int] = {
    Mode.MANUAL: 0,
    Mode.ALTCTL: 2,
    Mode.MISSION: 3,
    Mode.GUIDED: 4,
    Mode.HOLD: 5,
    Mode.RTL: 6,
    Mode.LAND: 9,
    Mode.POSCTL: 16,  # POSHOLD
    Mode.BRAKE: 17,
}
