"""The figures of an autopilot's velocity loop (eq. T1 of docs/algorithm.md), as a type
of its own.

The control core models the loop (:mod:`swarmctl.control.tracking` derives its gains
from these figures); the link's dialects fill them in per autopilot
(:mod:`swarmctl.link.dialects`). The type lives here, in a module that imports nothing
but the standard library, so that the link can name it without importing the tracking
law (and numpy with it): ``control`` stays the bottom layer (pure math, it imports
nothing of ``link`` or ``fly``), ``link`` may import this leaf of it, and
:mod:`swarmctl.control.tracking` re-exports it for the code that reads it from there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class VelocityLoop:
    """An autopilot's velocity loop as eq. T1: ``delay`` L (s), ``lag`` τ (s), steady
    ``ratio`` ρ of the command, and its acceleration limit (m/s²)."""

    delay: float = 0.0
    lag: float = 0.0
    ratio: float = 1.0
    max_accel: float = math.inf
    #: Where the numbers come from.
    source: str = "ideal (velocity followed at once)"
