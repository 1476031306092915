"""Fault injection on one vehicle's link and sensors, settable at run time."""

from __future__ import annotations

import random
from dataclasses import dataclass, field


@dataclass
class Faults:
    """Faults of one vehicle. Times are simulated seconds; rates are fractions (0–1).

    ``loss``, ``cut`` and ``latency`` act on both directions of the link;
    ``duplicate`` and ``reorder`` on what the vehicle sends.
    """

    loss: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    #: Windows ``(start, end)`` of simulated time during which the link is cut.
    cuts: list[tuple[float, float]] = field(default_factory=list)
    gps_noise: float = 0.0
    gps_lost: bool = False
    #: "" (healthy), "silent" (stops sending and listening) or "falls" (motors stop).
    failure: str = ""

    def link_down(self, t: float) -> bool:
        return (self.failure != "" and self.failure != "falls") or any(
            a <= t < b for a, b in self.cuts
        )

    def drops(self, rng: random.Random) -> bool:
        return self.loss > 0 and rng.random() < self.loss

    def delay(self, rng: random.Random) -> float:
        """Simulated seconds this datagram is held back."""
        d = self.latency + (rng.uniform(-self.jitter, self.jitter) if self.jitter else 0.0)
        if self.reorder and rng.random() < self.reorder:
            d += max(self.latency, 0.02) * 2  # overtaken by the next ones
        return max(0.0, d)

    def copies(self, rng: random.Random) -> int:
        return 2 if self.duplicate and rng.random() < self.duplicate else 1

    @property
    def active(self) -> bool:
        return bool(
            self.loss
            or self.latency
            or self.jitter
            or self.duplicate
            or self.reorder
            or self.cuts
            or self.failure
        )
