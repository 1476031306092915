"""Fit the stand-in's velocity response per flavour to the recordings of the real firmware.

    python benchmarks/fit_velocity_response.py extract [--recordings DIR]   # tlogs -> tests/data
    python benchmarks/fit_velocity_response.py fit                           # parameters
    python benchmarks/fit_velocity_response.py table                         # docs/sitl.md table

``extract`` reads ``*.tlog.gz`` and ``*.commands.jsonl`` of the recordings (default
``../shared/real-firmware`` next to the repository, see its README) and writes
``tests/data/firmware-steps/{ardupilot,px4}.json``: the ground station's setpoint sequence
(each step's start in *vehicle* time, from the vehicle's LOCAL_POSITION_NED clock: PX4 SIH
ran 1.2 % slower than wall time) and the vehicle's LOCAL_POSITION_NED velocity.

``fit`` is a bounded least-squares fit (scipy) of :class:`swarmctl_sitl.fleet.AxisResponse`
to the whole recorded sequence (steps, stops and the turning 2 m/s leg), horizontal (N and
E residuals) and vertical (D) separately, at the stand-in's 50 Hz physics step. ArduCopter
shows no steady-state deficit, so its loops have no drag and no integral (free: dead time,
kp, tau, max_accel); PX4 SIH's loops fit all six. Parameters the recording cannot identify
(an acceleration limit never reached) are fixed and say so. It prints the parameters to
paste into ``sitl/fleet.py`` (``ARDUCOPTER``, ``PX4_SIH``).

``table`` prints the comparison published in docs/sitl.md with the parameters in
``sitl/fleet.py``; ``tests/test_sitl_fidelity.py`` checks the same figures.
"""

from __future__ import annotations

import argparse
import gzip
import itertools
import json
import math
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from swarmctl_sitl import calibration as cal
from swarmctl_sitl.fleet import RESPONSES, AxisResponse, Dynamics, VelocityResponse

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "firmware-steps"
PREFIX = {"ardupilot": "arducopter-boot-and-steps", "px4": "px4-sih-boot-and-steps"}
FIRMWARE = {
    "ardupilot": "ArduCopter V4.7.0-dev (git 2598e9d4) SITL, quad +",
    "px4": "PX4 master (git 289f3203) SIH, sihsim_quadx",
}
FIELDS = ("dead_time", "kp", "ki", "drag", "tau", "max_accel")
BOUNDS = {
    "dead_time": (0.0, 1.0),
    "kp": (0.2, 20.0),
    "ki": (0.0, 10.0),
    "drag": (0.0, 5.0),
    "tau": (0.0, 1.0),
    "max_accel": (0.5, 30.0),
}
#: Per flavour and axis group: the fixed parameters (the rest are fitted). Acceleration
#: limits the recorded steps never reach are the firmware's defaults: ArduCopter
#: PILOT_ACCEL_Z 250 cm/s²; PX4 the 45° tilt limit (MPC_TILTMAX_AIR: g·tan 45°) and, up
#: and down, about g (hover at half thrust).
FIXED = {
    "ardupilot": {
        "horizontal": {"ki": 0.0, "drag": 0.0},
        "vertical": {"ki": 0.0, "drag": 0.0, "max_accel": 2.5},
    },
    "px4": {"horizontal": {"max_accel": 9.81}, "vertical": {"max_accel": 9.81}},
}


# --- extract -------------------------------------------------------------------------
def extract(recordings: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    DATA.mkdir(parents=True, exist_ok=True)
    for flavour, prefix in PREFIX.items():
        with tempfile.TemporaryDirectory() as tmp:
            tlog = Path(tmp) / f"{prefix}.tlog"
            with gzip.open(recordings / f"{prefix}.tlog.gz") as src, open(tlog, "wb") as dst:
                shutil.copyfileobj(src, dst)
            dialect = "ardupilotmega" if flavour == "ardupilot" else "common"
            m = mavutil.mavlink_connection(str(tlog), dialect=dialect)
            rows = []
            while (msg := m.recv_match(type="LOCAL_POSITION_NED")) is not None:
                rows.append((msg._timestamp, msg.time_boot_ms / 1e3, msg.vx, msg.vy, msg.vz))
        lp = np.array(rows)
        jsonl = (recordings / f"{prefix}.commands.jsonl").read_text(encoding="utf-8")
        events = [json.loads(line) for line in jsonl.splitlines() if line.strip()]
        steps = []
        for e in events:
            if e["what"] not in ("setpoint", "circle"):
                continue
            # Vehicle time of the command: the last sample's vehicle time + wall time since.
            k = int(np.searchsorted(lp[:, 0], e["wall"])) - 1
            start = round(float(lp[k, 1] + e["wall"] - lp[k, 0]), 3)
            step = {"start": start, "duration": e["duration"]}
            if e["what"] == "circle":
                step["circle"] = {"speed": e["speed"], "omega": e["omega"]}
            else:
                step["v"] = e["v"]
            steps.append(step)
        # A step lasts until the next one starts (vehicle time); the last keeps its duration.
        for a, b in itertools.pairwise(steps):
            a["duration"] = round(b["start"] - a["start"], 3)
        t0, t1 = steps[0]["start"] - 1.0, steps[-1]["start"] + steps[-1]["duration"] + 0.5
        keep = (lp[:, 1] >= t0) & (lp[:, 1] <= t1)
        out = {
            "flavour": flavour,
            "firmware": FIRMWARE[flavour],
            "source": f"{prefix}.tlog.gz, {prefix}.commands.jsonl (shared/real-firmware)",
            "steps": steps,
            "t": [round(x, 3) for x in lp[keep, 1]],
            "v": [[round(x, 3) for x in r] for r in lp[keep, 2:5]],
        }
        path = DATA / f"{flavour}.json"
        path.write_text(json.dumps(out, separators=(",", ":")) + "\n", encoding="utf-8")
        print(f"{path.relative_to(ROOT)}: {len(steps)} steps, {int(keep.sum())} samples")


# --- fit -----------------------------------------------------------------------------
def _axis(x: np.ndarray, free: list[str], fixed: dict) -> AxisResponse:
    vals = dict(fixed)
    vals.update({f: x[..., i] for i, f in enumerate(free)})
    return AxisResponse(**vals)


def fit_axis(rec: cal.Recording, group: str, start: AxisResponse) -> AxisResponse:
    from scipy.optimize import least_squares

    fixed = FIXED[rec.flavour][group]
    free = [f for f in FIELDS if f not in fixed]
    axes = [0, 1] if group == "horizontal" else [2]
    target = rec.v[cal.window(rec)][:, axes]
    x0 = np.array([getattr(start, f) for f in free], float)
    lo = np.array([BOUNDS[f][0] for f in free])
    hi = np.array([BOUNDS[f][1] for f in free])
    x0 = np.clip(x0, lo + 1e-6, hi - 1e-6)
    other = start  # the other group is irrelevant to these axes

    def run(xs: np.ndarray) -> np.ndarray:  # xs: (k, p) candidates -> (k, residuals)
        ax = _axis(xs, free, fixed)
        r = VelocityResponse(ax, other) if group == "horizontal" else VelocityResponse(other, ax)
        sim = cal.replay_response(rec, r, n=len(xs))[:, :, axes]
        return (sim - target[:, None, :]).transpose(1, 0, 2).reshape(len(xs), -1)

    def fun(x: np.ndarray) -> np.ndarray:
        return run(x[None])[0]

    def jac(x: np.ndarray) -> np.ndarray:
        h = np.maximum(1e-4, 1e-3 * np.abs(x))
        xs = np.vstack([x, x + np.diag(h)])
        xs = np.minimum(xs, hi)
        res = run(xs)
        return ((res[1:] - res[0]) / (xs[1:] - x)[np.arange(len(x)), np.arange(len(x))][:, None]).T

    sol = least_squares(fun, x0, jac=jac, bounds=(lo, hi), x_scale="jac", max_nfev=200)
    fitted = {**fixed, **dict(zip(free, (float(v) for v in sol.x), strict=True))}
    at_bound = [
        f
        for f, v in zip(free, sol.x, strict=True)
        if min(v - BOUNDS[f][0], BOUNDS[f][1] - v) < 1e-3
    ]
    note = f" (at its bound: {', '.join(at_bound)})" if at_bound else ""
    rmse = math.sqrt(np.mean(sol.fun**2))
    print(f"  {group}: rms {rmse:.3f} m/s over {len(axes)} axes, {sol.nfev} evaluations{note}")
    return AxisResponse(**fitted)


def fit() -> dict[str, VelocityResponse]:
    out = {}
    for flavour in PREFIX:
        rec = cal.load(DATA / f"{flavour}.json")
        print(f"{flavour}: {rec.firmware}")
        start = RESPONSES[flavour]
        h = fit_axis(rec, "horizontal", start.horizontal)
        v = fit_axis(rec, "vertical", start.vertical)
        out[flavour] = replace(start, horizontal=h, vertical=v)
        for name, ax in (("horizontal", h), ("vertical", v)):
            args = ", ".join(f"{f}={round(getattr(ax, f), 3)!r}" for f in FIELDS)
            print(f"    {name}=AxisResponse({args}),")
    return out


# --- table ---------------------------------------------------------------------------
def _fmt(x: float) -> str:
    return "—" if math.isnan(x) else f"{x:.2f}"


def table() -> str:
    lines = []
    for flavour in PREFIX:
        rec = cal.load(DATA / f"{flavour}.json")
        sim = cal.replay_fleet(rec, Dynamics(F=[0, 0], G=np.eye(2), response=RESPONSES[flavour]))
        e = cal.rms(rec, sim)
        w = cal.window(rec)
        mr = cal.step_metrics(rec.steps, rec.t[w], rec.v[w])
        ms = cal.step_metrics(rec.steps, rec.t[w], sim)
        lines.append(
            f"**{rec.firmware}**: RMS error N / E / D {e[0]:.3f} / {e[1]:.3f} / {e[2]:.3f} m/s"
        )
        lines.append("")
        lines.append(
            "| step | t10 (s) rec / sim | t63 (s) rec / sim | t90 (s) rec / sim | overshoot rec / sim | final ratio rec / sim |"
        )
        lines.append("|---|---|---|---|---|---|")
        for a, b in zip(mr, ms, strict=True):
            lines.append(
                f"| {a.v} | {_fmt(a.t10)} / {_fmt(b.t10)} | {_fmt(a.t63)} / {_fmt(b.t63)} "
                f"| {_fmt(a.t90)} / {_fmt(b.t90)} | {a.overshoot:.0%} / {b.overshoot:.0%} "
                f"| {a.final:.2f} / {b.final:.2f} |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("extract")
    ex.add_argument("--recordings", type=Path, default=ROOT.parent / "shared" / "real-firmware")
    sub.add_parser("fit")
    sub.add_parser("table")
    a = p.parse_args()
    if a.cmd == "extract":
        extract(a.recordings)
    elif a.cmd == "fit":
        fit()
    else:
        print(table())


if __name__ == "__main__":
    main()
