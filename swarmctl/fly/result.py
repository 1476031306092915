"""What a flight ends with: its outcome, each vehicle's end, its figures."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmctl.fly.events import Event
from swarmctl.fly.states import Outcome
from swarmctl.fly.supervisor import VehicleEnd
from swarmctl.fly.tracking_figures import TrackingFigures


@dataclass
class FlightResult:
    outcome: Outcome
    formed: bool
    formed_at: float | None
    #: Every vehicle armed during the flight is on the ground and disarmed.
    landed: bool
    out_dir: Path | None
    events: list[Event] = field(default_factory=list)
    #: Each vehicle armed during the flight, at the end.
    vehicles: list[VehicleEnd] = field(default_factory=list)
    late_ticks: int = 0
    #: Link counters summed over the flight's connections (frames, garbage, signing).
    link: dict[str, int] = field(default_factory=dict)
    ticks: int = 0
    #: Per-phase tracking error (each commanded vehicle's distance to its slot).
    tracking: TrackingFigures = field(default_factory=TrackingFigures)
    #: Rejoins per vehicle name (issue 24); empty: none, and the summary says nothing.
    rejoins: dict[str, int] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.outcome == Outcome.DONE and self.formed and self.landed

    def summary(self) -> dict[str, Any]:
        """What the flight log's last line and ``--json``'s summary both say."""
        out = {
            "outcome": self.outcome,
            "formed": self.formed,
            "formed_at": self.formed_at,
            "landed": self.landed,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "vehicles": [e.to_dict() for e in self.vehicles],
            "link": self.link,
            "tracking": self.tracking.summary(),
        }
        if self.rejoins:  # only flights that had some: the others' bytes are unchanged
            out["rejoins"] = dict(self.rejoins)
        return out
