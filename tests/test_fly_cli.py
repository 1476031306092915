"""``swarmctl fly`` and ``swarmctl plot`` as a user runs them: processes, signals, files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from test_fly import BASE

from swarmctl.record.flightlog import read_flight_log

# Each flight is a `swarmctl fly` process of its own. The signal tests fly it on
# simulated time paced to the wall (`--simulated-time --pace 1`): a signal arrives on the
# wall's clock, so the flight must not race past it, but a busy machine then slows the
# flight down instead of making its stand-in miss its deadlines (a preflight command
# left unanswered for 12 tries was seen with the machine loaded). The link tests open
# real links on the wall's clock.
pytestmark = [pytest.mark.integration, pytest.mark.realtime]

#: Simulated time that runs at most as fast as the wall.
PACED = ("--simulated-time", "--pace", "1")


def _start(tmp_path: Path, *args: str, **flight) -> subprocess.Popen:
    data = {**BASE, "flight": {**BASE["flight"], **flight}}
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(data))
    return subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"]
        + ["--out", str(tmp_path / "out"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _read_until(proc: subprocess.Popen, kind: str) -> list[dict]:
    seen = []
    for line in proc.stdout:
        ev = json.loads(line)
        seen.append(ev)
        if ev["kind"] == kind:
            return seen
    raise AssertionError(f"no {kind!r} event; stderr: {proc.stderr.read()}")


def test_sigint_holds_then_lands_and_exits_3(tmp_path: Path) -> None:
    proc = _start(tmp_path, *PACED, max_time=600)
    try:
        _read_until(proc, "control")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    events = [json.loads(line) for line in out.splitlines()]
    kinds = [e["kind"] for e in events]
    assert proc.returncode == 3, err
    assert "abort" in kinds
    phases = [e.get("phase") for e in events if e["kind"] == "phase"]
    assert phases.index("abort-hold") < phases.index("landing")
    end = next(e for e in events if e["kind"] == "end")
    assert end["landed"] is True and end["outcome"] == "abort"
    assert events[-1]["kind"] == "summary" and events[-1]["landed"] is True
    # The log has every tick up to the abort and the abort itself.
    log = read_flight_log(tmp_path / "out" / "flight.jsonl")
    assert len(log.t) > 0
    assert any(e["kind"] == "abort" for e in log.events)
    assert log.summary is not None and log.summary["outcome"] == "abort"


def test_second_sigint_lands_every_vehicle_and_exits_at_once(tmp_path: Path) -> None:
    """The second Ctrl-C never interrupts a landing under way: vehicles already landing
    are left to it, the hovering ones are sent LAND where they are (none stacked in
    this square, so none is held), and the bridge exits at once (docs/fly.md)."""
    proc = _start(tmp_path, *PACED, max_time=600)
    try:
        _read_until(proc, "control")
        proc.send_signal(signal.SIGINT)
        _read_until(proc, "abort")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130
    (second,) = [
        ev
        for ev in (json.loads(line) for line in out.splitlines() if line.startswith("{"))
        if ev["kind"] == "abort" and ev["message"].startswith("second abort")
    ]
    assert sorted(second["landing"] + second["land"]) == [1, 2, 3, 4], second
    assert second["hold"] == [], second


def test_sigterm_is_an_abort_too(tmp_path: Path) -> None:
    proc = _start(tmp_path, *PACED, max_time=600)
    try:
        _read_until(proc, "control")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 3, err
    assert '"landed": true' in out.splitlines()[-1]


def test_plot_makes_the_figures_of_a_flight(tmp_path: Path) -> None:
    # The flight is only the plot's input: a dry run on simulated time (no wall to keep).
    proc = _start(tmp_path, "--simulated-time")
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["formed"] and summary["landed"]
    log = tmp_path / "out" / "flight.jsonl"
    figures = tmp_path / "figures"
    done = subprocess.run(
        [sys.executable, "-m", "swarmctl", "plot", str(log), "--out", str(figures)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    for name in ("trajectories.png", "errors.png"):
        assert (figures / name).stat().st_size > 10_000


def _fly_links(tmp_path: Path, links: list[str]) -> subprocess.CompletedProcess:
    data = {k: v for k, v in BASE.items() if k != "sitl"}
    data["vehicles"] = {**BASE["vehicles"], "links": links, "connect_timeout": 2.0}
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(data))
    return subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"]
        + ["--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("link", "reason"),
    [
        ("udpin:999.1.1.1:14550", "does not resolve"),
        ("udpin:127.0.0.1:{busy}", "in use"),
        ("serial:/dev/swarmctl-no-such-tty:57600", "no such device"),
        ("tcp:127.0.0.1:{closed}", "refused"),
    ],
)
def test_a_link_that_cannot_be_opened_is_one_line_and_exit_5(tmp_path: Path, link, reason):
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    closed = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    closed.bind(("127.0.0.1", 0))  # bound, never listening: a connect is refused
    try:
        url = link.format(busy=busy.getsockname()[1], closed=closed.getsockname()[1])
        proc = _fly_links(tmp_path, [url])
    finally:
        busy.close()
        closed.close()
    assert proc.returncode == 5, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert url in lines[0] and reason in lines[0] and "nothing was commanded" in lines[0]
    # Nothing was commanded: no event beyond the link itself, no summary.
    assert all(json.loads(x)["kind"] in ("link",) for x in proc.stdout.splitlines())


def test_pace_is_refused_without_simulated_time_or_when_not_positive(tmp_path: Path) -> None:
    for args in (("--pace", "2"), ("--simulated-time", "--pace", "0")):
        proc = _start(tmp_path, *args)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, err
        assert "--pace" in err and "positive speed for --simulated-time" in err, err
        assert out == ""  # nothing flew
