"""From virtual force to vehicle command (eqs. 25 and 36; paper notes, item 1:
docs/paper-notes.md#item-1).

The commanded velocity is ``v_i = F_i^for + ẋ^r*``, scaled down by its norm (not per
component, which would turn it) to ``|v_i| ≤ S_max``. The LTI plant ``ẋ = F + G u``
then gets ``u_i = G⁺(-F + v_i)`` so that ``ẋ_i = v_i``. The bridge stops at ``v_i``
and sends it as a velocity setpoint; the vehicle's own velocity loop plays ``G⁺``.
"""

from __future__ import annotations

import numpy as np

from swarmctl.control.tasks import Array


def saturate(v: Array, s_max: float) -> Array:
    """Scale each vector in ``v`` (shape ``(..., d)``) down to norm ``≤ s_max``."""
    norm = np.sqrt(np.einsum("...i,...i->...", v, v))
    scale = np.minimum(1.0, s_max / np.maximum(norm, 1e-300))
    return v * scale[..., None]


def velocity_command(force: Array, leader_velocity: Array, s_max: float) -> Array:
    """``v_i = sat(F_i^for + ẋ^r*)``: the velocity each agent must fly."""
    return saturate(force + np.asarray(leader_velocity)[..., None, :], s_max)


def lti_control(v: Array, F: Array, G_pinv: Array) -> Array:
    """Eq. 25/36: ``u = G⁺(-F + v)``, with ``G⁺`` the (SVD) pseudo-inverse of G."""
    return (v - F) @ G_pinv.T
