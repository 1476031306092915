"""The flight log: round trip, crash safety (a real SIGKILLed writer), and its figures."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from swarmctl.record import FlightLog, FlightLogError, FlightRecord, read_flight_log
from swarmctl.record.flightlog import HEADER_KEYS, dumps

ROOT = Path(__file__).resolve().parent.parent
SQUARE = [[-2.0, -2.0], [-2.0, 2.0], [2.0, -2.0], [2.0, 2.0]]


def header(n: int = 4, **extra) -> dict:
    return {
        "mission": "square",
        "method": "mapf",
        "units": "si",
        "sysids": list(range(1, n + 1)),
        "offsets": SQUARE if n == 4 else [[float(k), 0.0] for k in range(n)],
        "tolerance": 0.3,
        "origin": [47.397742, 8.545594, 488.0],
        "obstacles": [{"type": "circle", "center": [10, 60], "radius": 6}],
        **extra,
    }


def strict_lines(path: Path) -> list[dict]:
    """Every line parsed by a parser that refuses NaN and Infinity (strict JSON)."""

    def refuse(token: str):
        raise ValueError(f"non-standard JSON token {token}")

    return [json.loads(line, parse_constant=refuse) for line in path.read_text().splitlines()]


# --- writing and reading back -------------------------------------------------------


def test_round_trip_with_nan_numpy_types_and_inactive_vehicles(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "er" / "flight.jsonl"  # parent folders are created
    x0 = np.array([[0.0, 0.0, 10.0], [1.0, 2.0, 10.5], [3.0, -1.0, 9.5], [-2.0, 4.0, 10.0]])
    with FlightLog(path, header(pilot="test", origin=np.array([47.4, 8.5, 488.0]))) as log:
        log.event("start", "control starts", t=0.0)
        for k in range(5):
            x = x0 + 0.1 * k
            v = np.full((4, 3), 0.5, dtype=np.float32)
            err = np.linalg.norm(x[:, :2], axis=1)
            x_list: list = list(x)
            active = [True, True, True, k < 3]
            if k >= 3:  # vehicle 4 lost: no position, no error
                x_list[3] = None
                err[3] = np.nan
            log.tick(
                t=np.float64(0.05 * k),
                wall=1.7e9 + k,
                phase="form",
                ctrl_phase=np.int64(1 if k < 2 else 2),
                active=np.array(active),
                x=x_list,
                v=v,
                leader=np.array([0.1 * k, 0.0]),
                nominal=[0.1 * k, math.inf],
                errors=err,
                formation_error=float(np.nansum(err)),
                min_separation=np.float32(np.nan) if k == 0 else 1.5,
                latency_ms=np.float64(2.5),
            )
        log.event("link-lost", "no heartbeat for 3 s", t=0.15, sysid=np.int64(4), last_seen=0.1)
        log.close({"converged": False, "ticks": np.int64(5), "worst": [1.0, math.nan]})
    assert log.closed

    lines = strict_lines(path)  # strict JSON: no NaN/Infinity tokens anywhere
    assert [ln["type"] for ln in lines] == ["header", "event"] + ["tick"] * 5 + ["event", "summary"]
    assert all(next(iter(ln)) == "type" for ln in lines)  # "type" is the first key
    assert lines[2]["min_separation"] is None and lines[2]["nominal"][1] is None

    rec = read_flight_log(path)
    assert isinstance(rec, FlightRecord) and not rec.truncated and len(rec) == 5
    assert rec.header["pilot"] == "test" and rec.header["version"] == 1
    assert rec.header["origin"] == [47.4, 8.5, 488.0] and rec.header["started"].startswith("20")
    assert rec.sysids == [1, 2, 3, 4] and rec.n == 4
    np.testing.assert_allclose(rec.t, 0.05 * np.arange(5))
    np.testing.assert_array_equal(rec.wall, 1.7e9 + np.arange(5))
    np.testing.assert_array_equal(rec.ctrl_phase, [1, 1, 2, 2, 2])
    assert rec.phase == ["form"] * 5
    np.testing.assert_array_equal(rec.active[:, 3], [True, True, True, False, False])
    assert rec.active[:, :3].all()
    np.testing.assert_allclose(rec.x[:3], x0 + 0.1 * np.arange(3)[:, None, None])
    np.testing.assert_allclose(rec.x[3:, :3], (x0 + 0.1 * np.arange(3, 5)[:, None, None])[:, :3])
    assert np.isnan(rec.x[3:, 3]).all()
    np.testing.assert_allclose(rec.v, 0.5)
    assert rec.x.shape == rec.v.shape == (5, 4, 3) and rec.errors.shape == (5, 4)
    assert np.isnan(rec.errors[3:, 3]).all() and np.isfinite(rec.errors[:3]).all()
    assert np.isnan(rec.nominal[:, 1]).all()
    assert np.isnan(rec.min_separation[0]) and rec.min_separation[1] == 1.5
    np.testing.assert_allclose(rec.latency_ms, 2.5)
    np.testing.assert_allclose(rec.formation_error, np.nansum(rec.errors, axis=1))
    assert [e["kind"] for e in rec.events] == ["start", "link-lost"]
    lost = rec.events[1]
    assert lost["sysid"] == 4 and lost["t"] == 0.15 and lost["last_seen"] == 0.1
    assert rec.summary == {"type": "summary", "converged": False, "ticks": 5, "worst": [1.0, None]}

    h = rec.hist()
    assert set(h) == {"t", "x", "v", "leader", "nominal", "phase", "errors"}
    assert h["x"].shape == (5, 4, 2) and h["v"].shape == (5, 4, 2)
    np.testing.assert_array_equal(h["x"], rec.x[..., :2])
    np.testing.assert_array_equal(h["phase"], rec.ctrl_phase)


def test_dumps_never_writes_nan_or_inf() -> None:
    record = {
        "type": "tick",
        "a": [math.nan, 1.0, [math.inf, -math.inf]],
        "b": np.array([[np.nan, 1.0], [np.inf, 2.0]]),
        "c": np.float32(np.inf),
        "d": (np.int8(3), np.bool_(True)),
        "e": {"f": np.array([1, 2], dtype=np.uint16)},
        "x": np.array([[1.0, np.nan, 3.0], [np.nan, np.nan, np.nan]]),
    }
    out = json.loads(dumps(record))
    assert out == {
        "type": "tick",
        "a": [None, 1.0, [None, None]],
        "b": [[None, 1.0], [None, 2.0]],
        "c": None,
        "d": [3, True],
        "e": {"f": [1, 2]},
        "x": [[1.0, None, 3.0], None],  # a vector without any value (a lost vehicle) is null
    }


def test_header_must_carry_the_format_keys(tmp_path: Path) -> None:
    bad = header()
    del bad["offsets"], bad["tolerance"]
    with pytest.raises(ValueError, match="offsets, tolerance"):
        FlightLog(tmp_path / "f.jsonl", bad)
    assert set(HEADER_KEYS) <= set(header())


def test_an_exception_in_the_with_block_is_logged_and_leaves_no_summary(tmp_path: Path) -> None:
    path = tmp_path / "f.jsonl"
    with pytest.raises(RuntimeError), FlightLog(path, header()) as log:
        log.tick(t=0.0, x=[[0, 0, 1]] * 4)
        raise RuntimeError("link went away")
    rec = read_flight_log(path)
    assert rec.summary is None and len(rec) == 1
    assert rec.events[-1]["kind"] == "exception" and "link went away" in rec.events[-1]["message"]
    with pytest.raises(ValueError, match="closed"):
        log.tick(t=1.0)


# --- crashes ------------------------------------------------------------------------


CRASHING_WRITER = textwrap.dedent(
    """
    import json, os, signal, sys
    import numpy as np
    from swarmctl.record import FlightLog

    path, n_ticks, header = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
    log = FlightLog(path, header)
    for k in range(n_ticks):
        log.tick(t=0.05 * k, phase="form", ctrl_phase=1, x=np.full((4, 3), float(k)),
                 errors=np.full(4, np.nan), latency_ms=1.0)
        if k == 2:
            log.event("failsafe", "separation below 1 m", t=0.05 * k, sysid=3)
    os.kill(os.getpid(), signal.SIGKILL)  # no close(), no atexit, no buffer flushed on exit
    """
)


@pytest.mark.parametrize("n_ticks", [0, 1, 37])
def test_a_killed_writer_loses_nothing_it_wrote(tmp_path: Path, n_ticks: int) -> None:
    path = tmp_path / "flight.jsonl"
    proc = subprocess.run(
        [sys.executable, "-c", CRASHING_WRITER, str(path), str(n_ticks), json.dumps(header())],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    rec = read_flight_log(path)
    assert len(rec) == n_ticks and rec.summary is None and not rec.truncated
    np.testing.assert_array_equal(rec.x[:, :, 0], np.repeat(np.arange(n_ticks), 4).reshape(-1, 4))
    assert [e["kind"] for e in rec.events] == (["failsafe"] if n_ticks > 2 else [])


def _log_with_ticks(path: Path, n: int) -> None:
    log = FlightLog(path, header())
    for k in range(n):
        log.tick(t=float(k), x=[[k, 0, 1]] * 4, ctrl_phase=1)
    log.close()


def test_a_line_cut_short_at_the_end_is_dropped(tmp_path: Path) -> None:
    path = tmp_path / "flight.jsonl"
    _log_with_ticks(path, 3)
    complete = path.read_bytes()
    last = complete.splitlines(keepends=True)[-1]
    for cut in (1, len(last) // 2, len(last) - 2):  # cut inside the next tick
        path.write_bytes(complete + last[:cut])
        rec = read_flight_log(path)
        assert len(rec) == 3 and rec.truncated
        np.testing.assert_array_equal(rec.t, [0, 1, 2])
    # The whole object but not its newline: a complete line, kept.
    path.write_bytes(complete + last.rstrip(b"\n"))
    rec = read_flight_log(path)
    assert len(rec) == 4 and not rec.truncated
    # Zeros the file system left after a power cut: one garbage last line.
    path.write_bytes(complete + b"\0" * 64)
    assert len(read_flight_log(path)) == 3


def test_a_corrupt_line_in_the_middle_names_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "flight.jsonl"
    _log_with_ticks(path, 4)
    lines = path.read_bytes().splitlines(keepends=True)
    lines[2] = lines[2][:20] + b"\n"  # line 3 (the second tick) cut short
    path.write_bytes(b"".join(lines))
    with pytest.raises(FlightLogError, match=r"flight\.jsonl:3: corrupt line") as info:
        read_flight_log(path)
    assert info.value.line == 3 and info.value.path == path


def test_a_log_without_a_header_or_with_a_bad_tick_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "flight.jsonl"
    path.write_bytes(b'{"type":"hea')  # crashed while writing the header
    with pytest.raises(FlightLogError, match="no header"):
        read_flight_log(path)
    path.write_text('{"type":"tick","t":0}\n{"type":"tick","t":1}\n')
    with pytest.raises(FlightLogError, match=":1: the first line is not a header"):
        read_flight_log(path)
    _log_with_ticks(path, 1)
    with path.open("a") as f:
        f.write('{"type":"tick","t":1,"x":[[0,0,1],[0,0,1]]}\n')
        f.write('{"type":"tick","t":2}\n')
    with pytest.raises(FlightLogError, match=r":3: 'x' has 2 entries for 4 vehicles"):
        read_flight_log(path)


# --- figures ------------------------------------------------------------------------


def square_flight(path: Path, lose_at: int | None = None, obstacles=None) -> Path:
    """4 vehicles converging exponentially onto a square about a leader flying north.

    Vehicle 4 is lost (inactive, no position, no error) from tick ``lose_at`` on.
    """
    slots = np.array(SQUARE)
    starts = np.array([[-9.0, -7.0], [8.0, -4.0], [6.0, 9.0], [-7.0, 7.0]])
    extra = {} if obstacles is None else {"obstacles": obstacles}
    K, dt = 120, 0.25
    with FlightLog(path, header(**extra)) as log:
        for k in range(K):
            t = k * dt
            leader = np.array([0.0 if t < 10 else 0.3 * (t - 10), 0.0])
            target = leader + slots
            x2 = target + (starts - slots) * np.exp(-t / 3.0)
            x = np.column_stack([x2, np.full(4, 10.0)])
            err = np.linalg.norm(x2 - target, axis=1)
            active = np.ones(4, bool)
            xs: list = list(x)
            if lose_at is not None and k >= lose_at:
                active[3], xs[3], err[3] = False, None, np.nan
            log.tick(
                t=t,
                phase="gather" if t < 5 else "form",
                ctrl_phase=1 if t < 5 else 2,
                active=active,
                x=xs,
                v=np.zeros((4, 3)),
                leader=leader,
                nominal=leader,
                errors=err,
                formation_error=float(np.nanmax(err)),
                min_separation=4.0,
                latency_ms=1.0,
            )
        log.close({"converged": True})
    return path


def _png_ok(path: Path) -> None:
    from PIL import Image

    assert path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == "PNG" and im.width > 100 and im.height > 100


def test_plot_flight_writes_the_two_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from swarmctl.mission.schema import BallSpec, BoxSpec, PolygonSpec
    from swarmctl.record.plot_flight import plot_flight, switch_time

    # As the mission file has them, and as `swarmctl fly` dumps them (None for unset keys).
    obstacles = [
        {"type": "circle", "center": [10, 60], "radius": 6},
        BallSpec(type="circle", center=[4.0, -12.0], radius=2.0).model_dump(),
        BoxSpec(type="box", lower=[12.0, 4.0], upper=[14.0, 8.0], velocity=[0.1, 0]).model_dump(),
        PolygonSpec(type="polygon", vertices=[[-14, 0], [-12, 0], [-13, 3]]).model_dump(),
    ]
    log = square_flight(tmp_path / "flight.jsonl", obstacles=obstacles)
    assert obstacles[1]["velocity"] is None
    out = plot_flight(log, tmp_path / "figs")
    assert [p.name for p in out] == ["trajectories.png", "errors.png"]
    for p in out:
        _png_ok(p)
    assert switch_time(read_flight_log(log)) == 5.0


def test_plot_flight_with_a_vehicle_lost_half_way(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from swarmctl.record.plot_flight import plot_flight, plot_history

    rec = read_flight_log(square_flight(tmp_path / "flight.jsonl", lose_at=60))
    h = plot_history(rec)
    assert np.isnan(h["errors"][60:, 3]).all() and np.isfinite(h["errors"][:60]).all()
    # Its path ends, flat, where it was last seen (so its end marker is there).
    np.testing.assert_array_equal(h["x"][-1, 3], rec.x[59, 3, :2])
    np.testing.assert_array_equal(h["x"][-1, :3], rec.x[-1, :3, :2])
    anim = plot_history(rec, animation=True)
    assert np.isfinite(anim["x"]).all() and anim["x"].shape == (120, 4, 2)

    out = plot_flight(rec, tmp_path / "figs", gif=True)
    assert [p.name for p in out] == ["trajectories.png", "errors.png", "flight.gif"]
    for p in out[:2]:
        _png_ok(p)
    from PIL import Image

    with Image.open(out[2]) as im:
        assert im.format == "GIF" and im.n_frames > 10


def test_plot_flight_refuses_an_invalid_obstacle(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from swarmctl.record.plot_flight import plot_flight

    bad = [{"type": "circle", "center": [10, 60], "radius": 6}, {"type": "circle", "radius": -1}]
    log = square_flight(tmp_path / "flight.jsonl", obstacles=bad)
    with pytest.raises(ValueError, match=r"obstacles\[1\]\.center.*obstacles\[1\]\.radius"):
        plot_flight(log, tmp_path / "figs")
    assert not (tmp_path / "figs" / "trajectories.png").exists()


def test_cut_short_log_still_plots(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from swarmctl.record.plot_flight import plot_flight

    log = square_flight(tmp_path / "flight.jsonl")
    data = log.read_bytes()
    log.write_bytes(data[: len(data) * 2 // 3])  # the crash cut a tick in two
    rec = read_flight_log(log)
    assert rec.truncated and 0 < len(rec) < 120 and rec.summary is None
    for p in plot_flight(rec, tmp_path / "figs"):
        _png_ok(p)


def test_events_and_ticks_order_follows_writes(tmp_path: Path) -> None:
    path = tmp_path / "f.jsonl"
    with FlightLog(path, header()) as log:
        log.tick(t=0.0)
        log.event("phase", "form -> trajectory", t=0.0)
        log.tick(t=0.05)
    kinds = [ln["type"] for ln in strict_lines(path)]
    assert kinds == ["header", "tick", "event", "tick"]
    rec = read_flight_log(path)
    assert np.isnan(rec.x).all() and not rec.active.any() and rec.summary is None
