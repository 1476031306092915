"""Formation tracking figures of a flight: per phase p50, p95 and max of the tracking error.

The tracking error of a vehicle at a tick is its distance to its slot, the per-vehicle
``errors`` of the tick's flight-log line (``docs/flight-log.md``). :class:`TrackingFigures`
takes one :meth:`~TrackingFigures.add` per tick and phase and answers the figures at
any time; it is pure (no I/O) and knows nothing of flights.

Why a histogram and not the samples: a flight of 1000 vehicles at 10 Hz for 30 min is
18 million samples (144 MB as float64), and the bridge must not grow with the length
of a flight. Each phase keeps instead a fixed histogram of :data:`BINS` counters
(int64, ~82 KB), whatever the number of samples:

* 1 mm wide bins from 0 to 1 m (:data:`LINEAR_TOP`), then
* bins growing by 0.1 % (:data:`RATIO`) up to 10 km (:data:`TOP`), i.e. 1 mm at 1 m,
  1 cm at 10 m, 10 cm at 100 m: finer than any GPS-based figure needs, and the
  percentiles are still read in one pass over ~10 000 counters;
* above 10 km, an overflow counter.

The maximum (and the minimum) are kept exactly. A percentile is the nearest-rank
(``numpy.percentile(..., method="inverted_cdf")``) order statistic, read as the centre
of the bin that holds it and clipped to the exact [min, max]: it is off by at most half
a bin (0.5 mm below 1 m, 0.05 % above). A percentile whose rank falls in the overflow
is reported as the exact max (an upper bound).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The phases of formation control whose ticks carry a control step, in flight order.
TRACKED_PHASES: tuple[str, ...] = ("gather", "form", "trajectory", "hold")
#: The phase the one-line text prefers: the formation flying its route.
PREFERRED_PHASE = "trajectory"

#: Width (m) of the linear bins, from 0 to LINEAR_TOP.
LINEAR_BIN = 0.001
#: Top (m) of the linear bins; above it the bins grow geometrically.
LINEAR_TOP = 1.0
#: Ratio of two consecutive geometric bins' edges (0.1 % relative resolution).
RATIO = 1.001
#: Top (m) of the histogram; larger errors go to the overflow counter.
TOP = 10_000.0

_N_LINEAR = round(LINEAR_TOP / LINEAR_BIN)
_LOG_RATIO = math.log(RATIO)
_N_LOG = math.ceil(math.log(TOP / LINEAR_TOP) / _LOG_RATIO)
#: Number of counters of one phase's histogram (the overflow not included).
BINS = _N_LINEAR + _N_LOG


def bin_index(values: np.ndarray) -> np.ndarray:
    """The bin of each (finite, non-negative) value; ``BINS`` for the overflow."""
    values = np.asarray(values, dtype=float)
    linear = np.clip(np.floor(values / LINEAR_BIN), 0, _N_LINEAR - 1)
    with np.errstate(divide="ignore"):
        geometric = _N_LINEAR + np.floor(np.log(np.maximum(values, LINEAR_TOP)) / _LOG_RATIO)
    idx = np.where(values < LINEAR_TOP, linear, np.clip(geometric, _N_LINEAR, BINS))
    idx[values >= TOP] = BINS
    return idx.astype(np.intp)


def bin_edges(index: int) -> tuple[float, float]:
    """The lower and upper edge (m) of bin ``index`` (< ``BINS``)."""
    if index < _N_LINEAR:
        return index * LINEAR_BIN, (index + 1) * LINEAR_BIN
    k = index - _N_LINEAR
    return LINEAR_TOP * RATIO**k, min(LINEAR_TOP * RATIO ** (k + 1), TOP)


def resolution(value: float) -> float:
    """The width (m) of the bin holding ``value``: a percentile is within half of it."""
    return max(LINEAR_BIN, value * (RATIO - 1.0))


@dataclass
class PhaseTally:
    """One phase's histogram, sample count and exact extremes."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(BINS, dtype=np.int64))
    overflow: int = 0
    samples: int = 0
    max: float = -math.inf
    min: float = math.inf

    def add(self, values: np.ndarray) -> None:
        """Count finite, non-negative ``values`` (the caller has filtered them)."""
        if not len(values):
            return
        idx = bin_index(values)
        inside = idx < BINS
        np.add.at(self.counts, idx[inside], 1)
        self.overflow += int(len(idx) - inside.sum())
        self.samples += len(values)
        self.max = max(self.max, float(values.max()))
        self.min = min(self.min, float(values.min()))

    def percentile(self, q: float) -> float | None:
        """The nearest-rank ``q``-th percentile (0 < q ≤ 100), to half a bin; None if empty."""
        if self.samples == 0:
            return None
        rank = min(max(math.ceil(q / 100.0 * self.samples), 1), self.samples)
        cum = np.cumsum(self.counts)
        if rank > cum[-1]:  # in the overflow: all we know is that it is at most the max
            return self.max
        lo, hi = bin_edges(int(np.searchsorted(cum, rank)))
        return min(max(0.5 * (lo + hi), self.min), self.max)


@dataclass
class TrackingFigures:
    """Per phase p50, p95 and max of the tracking error, in bounded memory.

    ``add(phase, errors)`` once per tick (the errors of the vehicles commanded in it;
    None and NaN are skipped); ``summary()`` for the records, ``text()`` for a person.
    Memory is one :class:`PhaseTally` (~82 KB) per phase seen, whatever the flight's length
    and swarm size.
    """

    phases: dict[str, PhaseTally] = field(default_factory=dict)
    #: The route's nominal and flown time (s) and their ratio, as the formation's pace
    #: made it (swarmctl.control.pacing); None: no finite route flown.
    route: dict[str, float] | None = None

    def add(self, phase: str, errors: Iterable[float | None] | np.ndarray) -> None:
        """One tick's errors (m) in ``phase``; non-finite or negative ones are skipped."""
        values = np.asarray(
            errors if isinstance(errors, np.ndarray) else list(errors), dtype=float
        ).ravel()
        values = values[np.isfinite(values) & (values >= 0.0)]
        if not len(values):
            return
        tally = self.phases.get(phase)
        if tally is None:
            tally = self.phases[phase] = PhaseTally()
        tally.add(values)

    def samples(self, phase: str) -> int:
        tally = self.phases.get(phase)
        return 0 if tally is None else tally.samples

    def figures(self, phase: str) -> dict[str, float | int | None]:
        """``{"p50", "p95", "max", "samples"}`` of one phase (None values if it has none)."""
        tally = self.phases.get(phase)
        if tally is None or tally.samples == 0:
            return {"p50": None, "p95": None, "max": None, "samples": 0}
        top = tally.max
        return {
            # The percentiles are good to half a bin: 0.1 mm of rounding adds nothing
            # false, and keeps the JSON short. The max is exact and stays so.
            "p50": min(round(tally.percentile(50.0), 4), top),
            "p95": min(round(tally.percentile(95.0), 4), top),
            "max": top,
            "samples": tally.samples,
        }

    def ordered_phases(self) -> list[str]:
        """The phases with samples: the control phases in flight order, then any others."""
        known = [p for p in TRACKED_PHASES if self.samples(p)]
        return known + [p for p in self.phases if p not in TRACKED_PHASES and self.samples(p)]

    def summary(self) -> dict[str, dict[str, Any]]:
        """``{phase: {"p50": m, "p95": m, "max": m, "samples": k}}``, phases with samples
        only; and ``route`` (``nominal_s``, ``flown_s``, ``ratio``) if a route was flown."""
        out: dict[str, dict[str, Any]] = {p: self.figures(p) for p in self.ordered_phases()}
        if self.route is not None:
            out["route"] = dict(self.route)
        return out

    def headline_phase(self) -> str | None:
        """The trajectory phase if it has samples, else the last phase that has some."""
        phases = self.ordered_phases()
        if not phases:
            return None
        return PREFERRED_PHASE if PREFERRED_PHASE in phases else phases[-1]

    def text(self) -> str | None:
        """E.g. ``tracking (trajectory) p50 0.12 / p95 0.35 / max 0.61 m``; None if empty."""
        phase = self.headline_phase()
        if phase is None:
            return None
        f = self.figures(phase)
        text = f"tracking ({phase}) p50 {f['p50']:.2f} / p95 {f['p95']:.2f} / max {f['max']:.2f} m"
        if self.route is not None:
            r = self.route
            text += f"; route {r['flown_s']:.1f} s flown / {r['nominal_s']:.1f} s nominal"
        return text

    @property
    def nbytes(self) -> int:
        """Bytes held by the histograms (bounded: BINS × 8 per phase seen)."""
        return sum(t.counts.nbytes for t in self.phases.values())


__all__ = [
    "BINS",
    "TRACKED_PHASES",
    "PhaseTally",
    "TrackingFigures",
    "bin_edges",
    "bin_index",
    "resolution",
]
