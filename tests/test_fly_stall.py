"""Issue 9, bug 1: a stalled bridge process must not report a landing that did not happen.

As a user runs it: the SITL stand-in in its own process (``swarmctl sitl``, PX4, speedup
10), ``swarmctl fly --no-sitl --json`` on a copy of ``configs/rect4.yaml`` in another, and
the fly process stopped (SIGSTOP/SIGCONT) for 0.4 s of wall time, three times, while it
is in formation control. 0.4 s of wall time is 4 s of vehicle time, past PX4's
COM_OF_LOSS_T (1 s), so every vehicle leaves OFFBOARD for its own failsafe (HOLD). The
bridge must treat the gap in its own stream as its own failsafe (a ``stream-gap`` event),
hold and land every vehicle, and its summary's ``landed`` must be what the vehicles say.

What the vehicles say is read from the stand-in itself, as a second client on its TCP
server port (``tests/standin_truth.py``, pymavlink only), never from the bridge.

The stand-in runs the ``shared`` layout (every vehicle on one UDP socket that sends to
one free port, where the bridge listens, as ``configs/rect4.yaml``'s one link and the
in-process SITL do): the default PX4 layout binds the fixed ports 14580 + i, which
another test or tool on the machine may hold.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest
import yaml
from standin_truth import StandinTruth, VehicleTruth, describe
from udp_ports import free_udp_base

# Real time: an outside client or a process of its own keeps the wall's clock.
pytestmark = [pytest.mark.integration, pytest.mark.realtime]

ROOT = Path(__file__).resolve().parent.parent
RECT4 = ROOT / "configs" / "rect4.yaml"
SYSIDS = [1, 2, 3, 4]
SPEEDUP = 10
#: The unstalled flight's speedup: a 100 ms hiccup of either process is 0.4 s of
#: vehicle time, under PX4's COM_OF_LOSS_T (1 s).
QUIET_SPEEDUP = 4
#: The phases of formation control (``swarmctl fly``'s gather / form / trajectory).
CONTROL_PHASES = {"gather", "form", "trajectory"}
STALL = 0.4  # wall seconds per SIGSTOP: 4 s of vehicle time at speedup 10
STALLS = 3
STALL_SPACING = 1.5  # wall seconds between the end of one stall and the next

# Wall-clock bounds (the whole rect4 flight is about 8 s of wall time at speedup 10).
STANDIN_START = 20.0
CONTROL_START = 60.0
FLIGHT_END = 120.0


class _Lines:
    """Every line a process writes to a pipe, read by a thread (never blocks the test)."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._new: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            self._new.put(self.lines[-1])
        self._new.put(None)  # end of stream

    def wait_for(self, pred, timeout: float) -> str | None:
        """The first new line that satisfies ``pred``; None at end of stream or timeout."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._new.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:
                return None
            if pred(line):
                return line
        return None

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def _json(line: str) -> dict[str, Any] | None:
    try:
        ev = json.loads(line)
    except ValueError:
        return None
    return ev if isinstance(ev, dict) else None


@dataclass
class Flown:
    returncode: int
    events: list[dict[str, Any]]
    other_stdout: list[str]
    stderr: str
    truth: dict[int, VehicleTruth]
    max_alt: dict[int, float]
    stalls: list[str] = field(default_factory=list)  # the phase each stall began in

    @property
    def summary(self) -> dict[str, Any]:
        assert self.events and self.events[-1].get("kind") == "summary", (
            f"the last line of fly's stdout is no summary; {self.report()}"
        )
        return self.events[-1]

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("kind") == kind]

    def report(self) -> str:
        tail = [f"{e.get('kind')}: {e.get('message', '')}" for e in self.events[-12:]]
        return (
            f"exit code {self.returncode}; stalls began in phases {self.stalls}; "
            f"last events: {tail}; other stdout: {self.other_stdout[-5:]}; "
            f"stderr tail: {self.stderr[-1500:]}"
        )


def _mission(tmp_path: Path, port: int, route: list | None = None) -> Path:
    """configs/rect4.yaml, flying the stand-in's vehicles: its link, no sitl: section
    (and ``route`` for its leader's waypoints, when given)."""
    data = yaml.safe_load(RECT4.read_text())
    data.pop("sitl", None)
    if route is not None:
        data["leader"]["waypoints"] = route
    data["vehicles"]["links"] = [f"udpin:127.0.0.1:{port}"]
    path = tmp_path / "rect4-standin.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGCONT)  # a stopped process would not act on SIGTERM
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)


def fly_against_standin(
    tmp_path: Path, stalls: int, route: list | None = None, speedup: float = SPEEDUP
) -> Flown:
    """Fly rect4 on a stand-in process; stop the fly process ``stalls`` times in control."""
    port = free_udp_base(1)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    standin_cmd = [sys.executable, "-m", "swarmctl", "sitl", "--count", "4"]
    standin_cmd += ["--autopilot", "px4", "--speedup", f"{speedup:g}"]
    standin_cmd += ["--boot", "fast", "--ready-after", "2.0"]
    # rect4's plant (F = 0, G = I) and start square (vehicles 6 m apart).
    standin_cmd += ["--F", "0,0", "--G", "1", "--spacing", "6"]
    standin_cmd += ["--layout", "shared", "--shared-port", str(port), "--tcp", "0"]
    fly_cmd = [sys.executable, "-m", "swarmctl", "fly", "--no-sitl", "--json", "--no-plots"]
    fly_cmd += ["--mission", str(_mission(tmp_path, port, route)), "--out", str(tmp_path / "out")]
    standin_log = tmp_path / "standin.log"
    fly_err = tmp_path / "fly.stderr"

    standin = fly = None
    truth_link: StandinTruth | None = None
    try:
        with standin_log.open("w") as log:
            standin = subprocess.Popen(
                standin_cmd,
                cwd=ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=log,
                text=True,
            )
        standin_out = _Lines(standin.stdout)
        tcp_line = standin_out.wait_for(lambda s: "TCP server on" in s, STANDIN_START)
        assert tcp_line is not None, (
            f"the stand-in printed no TCP server line within {STANDIN_START:g} s; "
            f"exit code {standin.poll()}; stdout: {standin_out.lines}; "
            f"stderr: {standin_log.read_text()[-1500:]}"
        )
        host, tcp_port = re.search(r"TCP server on ([\d.]+):(\d+)", tcp_line).groups()
        truth_link = StandinTruth(host, int(tcp_port))
        before = truth_link.snapshot(SYSIDS, timeout=10.0)
        assert all(v.down for v in before.values()), f"not all down at start: {describe(before)}"

        with fly_err.open("w") as err:
            fly = subprocess.Popen(
                fly_cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err, text=True
            )
        fly_out = _Lines(fly.stdout)
        phase = {"now": "connect"}

        def in_control(line: str) -> bool:
            ev = _json(line)
            if ev is not None and ev.get("kind") == "phase":
                phase["now"] = ev.get("phase")
                return ev.get("phase") in CONTROL_PHASES
            return False

        started = fly_out.wait_for(in_control, CONTROL_START)
        assert started is not None, (
            f"fly reached no control phase {sorted(CONTROL_PHASES)} within {CONTROL_START:g} s; "
            f"exit code {fly.poll()}; stdout: {fly_out.lines[-15:]}; "
            f"stderr: {fly_err.read_text()[-2000:]}"
        )

        stalled_in: list[str] = []
        time.sleep(0.5)  # well inside formation control
        for _ in range(stalls):
            if fly.poll() is not None:
                break
            events_so_far = [e for e in map(_json, list(fly_out.lines)) if e is not None]
            phases = [e.get("phase") for e in events_so_far if e.get("kind") == "phase"]
            stalled_in.append(phases[-1] if phases else "?")
            fly.send_signal(signal.SIGSTOP)
            try:
                time.sleep(STALL)
            finally:
                fly.send_signal(signal.SIGCONT)
            time.sleep(STALL_SPACING)

        try:
            fly.wait(FLIGHT_END)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"fly did not end within {FLIGHT_END:g} s of wall time; "
                f"stdout: {fly_out.lines[-15:]}; stderr: {fly_err.read_text()[-2000:]}"
            ) from None
        fly_out.join(5.0)
        # The vehicles' state once the bridge has ended, fresh from the stand-in.
        truth = truth_link.snapshot(SYSIDS, timeout=5.0)
        events, other = [], []
        for line in fly_out.lines:
            ev = _json(line)
            (events if ev is not None else other).append(ev if ev is not None else line)
        return Flown(
            returncode=fly.returncode,
            events=events,
            other_stdout=other,
            stderr=fly_err.read_text(),
            truth=truth,
            max_alt=dict(truth_link.max_alt),
            stalls=stalled_in,
        )
    finally:
        if fly is not None and fly.poll() is None:
            fly.send_signal(signal.SIGCONT)
            fly.kill()
            fly.wait(5.0)
        if truth_link is not None:
            truth_link.close()
        if standin is not None:
            _stop(standin)


def _assert_landed_is_the_truth(flown: Flown) -> None:
    down = all(v.down for v in flown.truth.values())
    landed = flown.summary.get("landed")
    assert landed is down, (
        f"fly's summary says landed: {landed}, but per the stand-in every vehicle down "
        f"(on the ground and disarmed) is {down}: {describe(flown.truth)}; {flown.report()}"
    )


def test_stalled_bridge_lands_every_vehicle_and_reports_the_truth(tmp_path: Path) -> None:
    """Three 0.4 s SIGSTOPs of the fly process in formation control: PX4's offboard loss
    (COM_OF_LOSS_T) puts every vehicle in HOLD. That is a ``stream-gap`` of the bridge's
    own, not a pilot takeover: it holds and lands them all, ends non-zero (the mission
    did not complete), and its ``landed`` is what the stand-in says."""
    flown = fly_against_standin(tmp_path, stalls=STALLS)
    assert flown.stalls and flown.stalls[0] in CONTROL_PHASES, flown.report()
    flew = {s: a for s, a in flown.max_alt.items() if a > 5.0}
    assert sorted(flew) == SYSIDS, f"not every vehicle flew: {flown.max_alt}; {flown.report()}"

    _assert_landed_is_the_truth(flown)
    assert all(v.down for v in flown.truth.values()), (
        f"vehicles left in the air or armed after the flight: {describe(flown.truth)}; "
        f"{flown.report()}"
    )
    gaps = flown.of_kind("stream-gap")
    assert gaps, f"no stream-gap event: the bridge did not see its own stall; {flown.report()}"
    assert all(e.get("level") in ("warning", "error") for e in gaps), gaps
    assert flown.returncode > 0, (
        f"exit code {flown.returncode}: the mission did not complete; {flown.report()}"
    )


def test_unstalled_flight_on_the_standin_lands_and_exits_0(tmp_path: Path) -> None:
    """The control case for the harness: the same setup, no stall, a clean flight (on a
    20 m route: the stalls need rect4's whole route, a clean landing does not), at a
    speedup where a 100 ms stall of a busy machine is harmless (0.4 s of vehicle time,
    under COM_OF_LOSS_T): this flight must not depend on the machine's load."""
    flown = fly_against_standin(tmp_path, stalls=0, route=[[20, 0]], speedup=QUIET_SPEEDUP)
    flew = {s: a for s, a in flown.max_alt.items() if a > 5.0}
    assert sorted(flew) == SYSIDS, f"not every vehicle flew: {flown.max_alt}; {flown.report()}"
    assert flown.returncode == 0, flown.report()
    summary = flown.summary
    assert summary["formed"] is True and summary["landed"] is True, flown.report()
    _assert_landed_is_the_truth(flown)
    assert all(v.down for v in flown.truth.values()), describe(flown.truth)
    assert not flown.of_kind("stream-gap"), f"a stream-gap without a stall; {flown.report()}"
