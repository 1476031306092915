"""Replaying recorded velocity steps through the stand-in's dynamics, and their step metrics.

A recording (``tests/data/firmware-steps/<flavour>.json``, extracted from the real
firmware's tlogs by ``benchmarks/fit_velocity_response.py``) holds the ground station's
setpoint sequence (``steps``: vehicle-time ``start``, ``v`` [n, e, d] m/s or a ``circle``,
``duration``) and the vehicle's LOCAL_POSITION_NED velocity (``t``, ``v``). The fit and the
fidelity test both use these functions, so the figures in docs/sitl.md are the test's.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmctl_sitl.fleet import Dynamics, Fleet, ResponseState, VelocityResponse
from swarmctl_sitl.modes import Mode

#: Physics step of the replay (the stand-in's default 50 Hz).
DT = 0.02


@dataclass
class Recording:
    flavour: str  # "ardupilot" or "px4"
    firmware: str
    steps: list[dict]
    t: np.ndarray  # vehicle seconds
    v: np.ndarray  # (len(t), 3) recorded [vn, ve, vd]

    @property
    def start(self) -> float:
        return float(self.steps[0]["start"])

    @property
    def end(self) -> float:
        last = self.steps[-1]
        return float(last["start"] + last["duration"])


def load(path: str | Path) -> Recording:
    d = json.loads(Path(path).read_text(encoding="utf-8"))
    return Recording(d["flavour"], d["firmware"], d["steps"], np.array(d["t"]), np.array(d["v"]))


def setpoints(steps: list[dict], t: np.ndarray) -> np.ndarray:
    """The commanded [n, e, d] velocity at times ``t``: each step from its start on."""
    out = np.zeros((len(t), 3))
    for s in steps:
        on = t >= s["start"]
        if "circle" in s:  # speed · (cos ωτ, sin ωτ, 0), τ since the start
            c = s["circle"]
            tau = t[on] - s["start"]
            out[on] = 0.0
            out[on, 0] = c["speed"] * np.cos(c["omega"] * tau)
            out[on, 1] = c["speed"] * np.sin(c["omega"] * tau)
        else:
            out[on] = s["v"]
    return out


def _grid(rec: Recording) -> np.ndarray:
    return rec.start + DT * np.arange(1, int(math.ceil((rec.end - rec.start) / DT)) + 1)


def replay_fleet(rec: Recording, dynamics: Dynamics) -> np.ndarray:
    """Fly the recorded setpoints through ``Fleet.step`` (one vehicle hovering at 10 m);
    returns the reported velocity at the recording's sample times within the sequence."""
    fleet = Fleet(1, dynamics)
    fleet.pos[:] = [0.0, 0.0, -10.0]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.OFFBOARD)
    grid = _grid(rec)
    sp = setpoints(rec.steps, grid - DT)  # the setpoint held over each step
    vel = np.empty((len(grid), 3))
    for k in range(len(grid)):
        fleet.step(sp[k : k + 1], DT)
        vel[k] = fleet.reported_vel[0]  # as LOCAL_POSITION_NED reports it
    return _at_samples(rec, grid, vel[:, None, :])[:, 0]


def replay_response(rec: Recording, response: VelocityResponse, n: int = 1) -> np.ndarray:
    """The response alone (``n`` vehicles: parameters may be arrays of candidates);
    returns (samples, n, 3) at the recording's sample times within the sequence."""
    state = ResponseState(n)
    grid = _grid(rec)
    sp = setpoints(rec.steps, grid - DT)
    vel = np.empty((len(grid), n, 3))
    for k in range(len(grid)):
        vel[k] = state.step(response, np.broadcast_to(sp[k], (n, 3)), DT)
    return _at_samples(rec, grid, vel)


def window(rec: Recording) -> np.ndarray:
    """Mask of the recorded samples within the setpoint sequence."""
    return (rec.t > rec.start) & (rec.t <= rec.end)


def _at_samples(rec: Recording, grid: np.ndarray, vel: np.ndarray) -> np.ndarray:
    t = rec.t[window(rec)]
    out = np.empty((len(t),) + vel.shape[1:])
    for j in range(vel.shape[1]):
        for ax in range(3):
            out[:, j, ax] = np.interp(t, grid, vel[:, j, ax])
    return out


def rms(rec: Recording, sim: np.ndarray) -> np.ndarray:
    """RMS error per axis [n, e, d] (m/s) over the whole sequence."""
    err = sim - rec.v[window(rec)]
    return np.sqrt(np.mean(err**2, axis=0))


@dataclass
class StepMetrics:
    v: list[float]
    t10: float  # s after the step (nan: not reached within it)
    t63: float
    t90: float
    overshoot: float  # fraction above 1 of the largest ratio (0 if none)
    final: float  # mean ratio over the step's last 0.5 s


def step_metrics(steps: list[dict], t: np.ndarray, v: np.ndarray) -> list[StepMetrics]:
    """Per non-zero straight step: the velocity along the commanded direction over its speed
    (horizontal steps: the N-E projection; vertical ones: vd), as in the recordings' README."""
    out = []
    for s in steps:
        if "circle" in s or not np.any(s["v"]):
            continue
        c = np.array(s["v"], float)
        on = (t > s["start"]) & (t <= s["start"] + s["duration"])
        tt = t[on] - s["start"]
        r = v[on, 2] / c[2] if c[2] != 0 else v[on, :2] @ c[:2] / (c[:2] @ c[:2])

        def first(level: float, tt=tt, r=r) -> float:
            hit = np.flatnonzero(r >= level)
            if not len(hit):
                return math.nan
            k = hit[0]
            if k == 0:
                return float(tt[0])
            # linear between the samples either side of the crossing
            f = (level - r[k - 1]) / (r[k] - r[k - 1])
            return float(tt[k - 1] + f * (tt[k] - tt[k - 1]))

        final = float(np.mean(r[tt > s["duration"] - 0.5]))
        out.append(
            StepMetrics(
                list(s["v"]),
                first(0.1),
                first(0.63),
                first(0.9),
                max(0.0, float(r.max()) - 1.0),
                final,
            )
        )
    return out
