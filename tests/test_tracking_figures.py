"""The flight's tracking figures: the bounded accumulator against numpy, and a flight whose
summary must agree with the per-tick errors of its own flight log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_fly import fly, mission

from swarmctl.fly.tracking_figures import (
    BINS,
    TRACKED_PHASES,
    TrackingFigures,
    bin_edges,
    bin_index,
    resolution,
)


def _close(got: float, want: float) -> bool:
    """Within half a bin of the exact order statistic (plus float noise)."""
    return abs(got - want) <= 0.5 * resolution(want) + 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_match_numpy_within_the_bin_resolution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Spans the 1 mm linear bins and the geometric ones: 1 cm ... tens of metres.
    data = rng.lognormal(mean=-0.5, sigma=1.2, size=50_000)
    tf = TrackingFigures()
    for tick in np.array_split(data, 5_000):  # ten vehicles a tick
        tf.add("trajectory", tick)
    f = tf.summary()["trajectory"]
    assert f["samples"] == len(data)
    assert f["max"] == data.max()  # exact
    for key, q in (("p50", 50), ("p95", 95)):
        exact = float(np.percentile(data, q, method="inverted_cdf"))
        assert _close(f[key], exact), (key, f[key], exact)
        # numpy's default (linear) differs from the nearest rank by far less than a bin here
        assert abs(f[key] - float(np.percentile(data, q))) <= resolution(exact)
    assert f["p50"] <= f["p95"] <= f["max"]


def test_small_samples_and_the_nearest_rank() -> None:
    tf = TrackingFigures()
    tf.add("form", [0.10, 0.20, 0.30, 0.40])
    f = tf.figures("form")
    assert f["samples"] == 4 and f["max"] == 0.40
    assert _close(f["p50"], 0.20) and _close(f["p95"], 0.40)
    one = TrackingFigures()
    one.add("hold", [2.5])  # a single sample: every figure is that sample
    assert one.figures("hold") == {"p50": 2.5, "p95": 2.5, "max": 2.5, "samples": 1}


def test_none_nan_and_empty_ticks_are_skipped_and_empty_phases_left_out() -> None:
    tf = TrackingFigures()
    assert tf.summary() == {} and tf.text() is None and tf.headline_phase() is None
    tf.add("gather", [None, float("nan"), math.inf])
    tf.add("form", [])
    tf.add("form", np.array([]))
    assert tf.summary() == {}
    assert tf.figures("trajectory") == {"p50": None, "p95": None, "max": None, "samples": 0}
    tf.add("form", [None, 0.5, float("nan"), 1.5])
    assert list(tf.summary()) == ["form"] and tf.samples("form") == 2
    assert tf.samples("gather") == 0


def test_phases_in_flight_order_and_the_headline() -> None:
    tf = TrackingFigures()
    tf.add("hold", [0.2])
    tf.add("form", [1.0])
    tf.add("gather", [3.0])
    assert list(tf.summary()) == ["gather", "form", "hold"]
    assert tf.headline_phase() == "hold"  # no trajectory: the last phase with samples
    tf.add("trajectory", [0.12, 0.35, 0.61])
    assert list(tf.summary()) == list(TRACKED_PHASES)
    assert tf.headline_phase() == "trajectory"
    text = tf.text()
    assert text.startswith("tracking (trajectory) p50 0.35 / p95 0.61 / max 0.61 m"), text


def test_memory_is_bounded_by_the_histogram() -> None:
    """1000 vehicles: the memory after 3000 ticks is what it was after one."""
    rng = np.random.default_rng(7)
    tf = TrackingFigures()
    tf.add("trajectory", rng.random(1000))
    first = tf.nbytes
    assert first == BINS * 8 and first < 100_000
    for _ in range(3000):
        tf.add("trajectory", rng.exponential(0.3, 1000))
    assert tf.nbytes == first
    assert tf.samples("trajectory") == 3_001_000
    # Four phases: well under half a megabyte, whatever the flight's length.
    for p in TRACKED_PHASES:
        tf.add(p, [0.1])
    assert tf.nbytes == 4 * first < 400_000


def test_overflow_and_bins() -> None:
    assert bin_index(np.array([0.0, 0.0005, 0.999, 1.0, 1.0015, 9_999.0, 10_000.0, 1e9])).tolist()[
        -2:
    ] == [BINS, BINS]
    for v in (0.0, 0.0004, 0.5, 0.9999, 1.0, 1.7, 42.0, 9_000.0):
        lo, hi = bin_edges(int(bin_index(np.array([v]))[0]))
        assert lo - 1e-12 <= v < hi + 1e-12, (v, lo, hi)
        assert hi - lo <= resolution(v) * (1 + 1e-9) + 1e-12
    tf = TrackingFigures()
    tf.add("gather", [0.5, 20_000.0, 30_000.0])  # two in the overflow: p95 is the max
    f = tf.figures("gather")
    assert f["max"] == 30_000.0 and f["p95"] == 30_000.0 and f["samples"] == 3


def _logged_errors(log: Path) -> dict[str, list[float]]:
    """The per-tick, per-vehicle errors of the log's ticks, by phase (nulls dropped)."""
    by_phase: dict[str, list[float]] = {}
    for line in log.read_text().splitlines():
        obj = json.loads(line)
        if obj["type"] == "tick" and obj["ctrl_phase"] and obj["phase"] in TRACKED_PHASES:
            by_phase.setdefault(obj["phase"], []).extend(e for e in obj["errors"] if e is not None)
    return by_phase


@pytest.mark.integration
def test_flight_summary_tracking_agrees_with_the_logged_errors(tmp_path: Path) -> None:
    m = mission(sitl={"autopilot": "px4", "boot": "fast"})
    result, _flight, _truth = fly(m, tmp_path)
    assert result.formed and result.landed, [e.kind for e in result.events]
    lines = (tmp_path / "flight.jsonl").read_text().splitlines()
    summary = json.loads(lines[-1])
    assert summary["type"] == "summary"
    tracking = summary["tracking"]
    assert tracking == json.loads(json.dumps(result.summary()["tracking"]))
    logged = _logged_errors(tmp_path / "flight.jsonl")
    route = tracking.pop("route")  # the route's flown and nominal time (formation feedback)
    assert route["flown_s"] >= route["nominal_s"] > 0
    assert route["ratio"] == pytest.approx(route["flown_s"] / route["nominal_s"], abs=1e-3)
    assert "trajectory" in tracking and set(tracking) == set(logged)
    for phase, errors in logged.items():
        f = tracking[phase]
        assert f["samples"] == len(errors), phase
        assert f["max"] == max(errors), phase
        assert f["p50"] <= f["p95"] <= f["max"], (phase, f)
        for key, q in (("p50", 50), ("p95", 95)):
            exact = float(np.percentile(errors, q, method="inverted_cdf"))
            assert abs(f[key] - exact) <= 0.5 * resolution(exact) + 1e-4, (phase, key)
    text = result.tracking.text()
    assert text is not None and text.startswith("tracking (trajectory) p50 ")
