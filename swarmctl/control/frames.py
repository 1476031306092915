"""The controller's frame against MAVLink's: north-east-up against north-east-down.

MAVLink's local frame, and the shared frame the bridge puts every vehicle in
(``swarmctl/link/frames.py``), is NED: north, east, down. The controller flies [north,
east] (a planar formation, each vehicle holding its layer) or [north, east, up] (a 3D
one; ``docs/algorithm.md``). One flip of the vertical turns either into the other: it is
its own inverse. Every conversion goes through here, so the sign is written once.
"""

from __future__ import annotations

import numpy as np

#: Multiplies a NED vector into north-east-up, and back.
FLIP_VERTICAL = np.array([1.0, 1.0, -1.0])


def flip_vertical(v: np.ndarray) -> np.ndarray:
    """NED → north-east-up (or back): (..., 3) with the third axis negated."""
    return np.asarray(v, dtype=float) * FLIP_VERTICAL


def up(ned: np.ndarray) -> np.ndarray:
    """Height above the frame's origin of NED position(s) (..., 3): minus down."""
    return -np.asarray(ned, dtype=float)[..., 2]


def controller_frame(ned: np.ndarray, dim: int) -> np.ndarray:
    """NED vector(s) in the controller's frame: [north, east] when ``dim`` is 2,
    [north, east, up] when 3."""
    ned = np.asarray(ned, dtype=float)
    return flip_vertical(ned) if dim == 3 else ned[..., :2]
