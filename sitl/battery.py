"""A flight battery that drains with flight time and load, reported as the firmware does.

Off by default (``SitlConfig.battery`` None): the fleet's battery then drains as it
always has (armed, 1800 s from full) and SYS_STATUS / BATTERY_STATUS keep their bytes.
With a :class:`BatteryConfig` the charge drains at ``1 / capacity_s`` per second of
hover, ``idle_share`` of that while armed on the ground, and more with speed
(``load``: the share added per m/s of horizontal speed, drag and tilt), and the reports
follow how PX4's battery estimator and ArduPilot's monitor report a LiPo:

* the resting cell voltage runs from ``v_charged`` (PX4 ``BAT1_V_CHARGED``, 4.05 V) at
  full to ``v_empty`` (``BAT1_V_EMPTY``, 3.5 V) at empty, and sags under load by the
  current times the pack's internal resistance (``BAT1_R_INTERNAL``);
* SYS_STATUS ``voltage_battery`` (mV), ``current_battery`` (cA) and
  ``battery_remaining`` (%) are the pack's; BATTERY_STATUS carries each cell's
  voltage (unused cells UINT16_MAX), the current, the mAh drawn and the same %.

The fault ``battery_after_target`` (:mod:`swarmctl_sitl.faults`) sets the charge of a
vehicle at a time, as a pack that was not full or a cell that failed would read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The cells BATTERY_STATUS has room for.
MAX_CELLS = 10
#: A cell voltage that says "no such cell".
NO_CELL = 65535


@dataclass(frozen=True)
class BatteryConfig:
    """One pack per vehicle, all alike."""

    #: Seconds of hover from full to empty.
    capacity_s: float = 1200.0
    #: Drain while armed on the ground, as a share of the hover drain (spinning idle).
    idle_share: float = 0.1
    #: Extra drain per m/s of horizontal speed, as a share of the hover drain.
    load: float = 0.05
    cells: int = 4
    capacity_mah: float = 5000.0
    v_charged: float = 4.05
    v_empty: float = 3.5
    r_internal: float = 0.005  # ohm per cell

    def __post_init__(self) -> None:
        if not (np.isfinite(self.capacity_s) and self.capacity_s > 0):
            raise ValueError(f"battery capacity_s is seconds > 0, not {self.capacity_s!r}")
        if not 0 <= self.idle_share <= 1 or not 0 <= self.load <= 10:
            raise ValueError("battery idle_share is in [0, 1] and load in [0, 10]")
        if not 1 <= self.cells <= MAX_CELLS:
            raise ValueError(f"battery cells is 1..{MAX_CELLS}, not {self.cells!r}")
        if not self.v_empty < self.v_charged:
            raise ValueError("battery v_empty must be below v_charged")

    @property
    def hover_current(self) -> float:
        """Amperes drawn in hover: the capacity spent in ``capacity_s``."""
        return self.capacity_mah / 1000.0 * 3600.0 / self.capacity_s


@dataclass(frozen=True)
class BatteryReading:
    """What the autopilot reports of one pack."""

    voltage_mv: int
    current_ca: int
    remaining: int  # percent
    consumed_mah: int
    cells_mv: list[int]


class BatteryModel:
    """The packs of ``n`` vehicles: charge (0..1) and what was drawn."""

    def __init__(self, n: int, config: BatteryConfig) -> None:
        self.cfg = config
        self.load_share = np.zeros(n)  # the drain now, as a share of hover's
        self.consumed_mah = np.zeros(n)

    def drain(self, charge: np.ndarray, armed: np.ndarray, in_air: np.ndarray,
              velocity: np.ndarray, dt: float) -> np.ndarray:  # fmt: skip
        """The charge after ``dt`` seconds: hover drain in the air (more with speed),
        ``idle_share`` of it armed on the ground, none disarmed."""
        c = self.cfg
        speed = np.hypot(velocity[:, 0], velocity[:, 1])
        share = np.where(in_air, 1.0 + c.load * speed, c.idle_share) * armed
        self.load_share = share
        self.consumed_mah += share * c.hover_current * dt / 3.6
        return np.maximum(0.0, charge - share * dt / c.capacity_s)

    def reading(self, i: int, charge: float) -> BatteryReading:
        """Vehicle ``i``'s report: the resting voltage of its charge less the sag."""
        c = self.cfg
        current = float(self.load_share[i]) * c.hover_current
        cell = c.v_empty + (c.v_charged - c.v_empty) * charge - current * c.r_internal
        cell_mv = int(round(max(cell, 0.0) * 1000))
        return BatteryReading(
            voltage_mv=cell_mv * c.cells,
            current_ca=int(round(current * 100)),
            remaining=int(round(100 * charge)),
            consumed_mah=int(round(float(self.consumed_mah[i]))),
            cells_mv=[cell_mv] * c.cells + [NO_CELL] * (MAX_CELLS - c.cells),
        )
