"""The bridge's model of each autopilot's velocity loop (eq. T1 of swarmctl.control.tracking:
first order plus dead time, ``ρ e^{−Ls} / (τ s + 1)``), from the real firmware's steps.

For every horizontal velocity step of the recordings (tests/data/firmware-steps/, extracted
from /work/shared/real-firmware by fit_velocity_response.py) it measures, along the step:

* the final ratio ρ (mean over the step's last second, over the command),
* the response normalised from the velocity flown at the step's start (PX4 flies
  short of the previous command) to its final value,
* the dead time L: when the response first reaches 10 % of its final change, less the
  0.105 τ a first-order lag takes to get there,
* the mean delay L + τ: the area between the step and the response normalised to its
  final value, ∫(1 − y/y∞) dt. That is the lag with which the loop follows a ramp, which
  is what the tracking law's feed-forward must lead by (a t63 would fit the step's
  middle, not its ramp-following lag).

and prints the medians per flavour, which `swarmctl/link/dialects.py` carries as
``Dialect.velocity_loop`` (the firmware's), next to the same figures of the stand-in's
fitted response flying the same setpoints (its fidelity in these terms). Steps limited by acceleration (4 m/s) are reported but left
out of the medians: the reference smoothing keeps the route below the limit.

    python benchmarks/fit_velocity_loop.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from swarmctl_sitl.calibration import Recording, load, replay_response, window
from swarmctl_sitl.fleet import RESPONSES

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "firmware-steps"


def stand_in(rec: Recording) -> Recording:
    """The same setpoint sequence flown by the stand-in's fitted response of the flavour."""
    inside = window(rec)
    v = replay_response(rec, RESPONSES[rec.flavour])[:, 0]
    return Recording(rec.flavour, "stand-in", rec.steps, rec.t[inside], v)


def step_figures(rec: Recording) -> list[dict]:
    out, prev = [], np.zeros(3)
    for s in rec.steps:
        if "circle" in s:
            prev = None
            continue
        v = np.array(s["v"], dtype=float)
        if prev is None:
            prev = v
            continue
        dv = v - prev
        horizontal = np.linalg.norm(dv[:2]) >= 0.1 and abs(dv[2]) < 0.01
        if horizontal:
            size = float(np.linalg.norm(dv))
            u = dv / size
            m = (rec.t > s["start"]) & (rec.t < s["start"] + s["duration"])
            t = rec.t[m] - s["start"]
            # From the velocity flown at the step (PX4 flies short of the last command).
            before = (rec.t < s["start"]) & (rec.t >= s["start"] - 0.2)
            # (The first step of a replay has no sample before it: it starts from rest.)
            start = rec.v[before].mean(axis=0) @ u if before.any() else prev @ u
            y = (rec.v[m] @ u - start) / size
            ratio = float((rec.v[m] @ u)[t > t[-1] - 1.0].mean() - prev @ u) / size
            final = float(y[t > t[-1] - 1.0].mean())
            mean_delay = float(np.trapezoid(1.0 - y / final, t))
            t10 = float(t[np.argmax(y >= 0.1 * final)])
            tau = max(mean_delay - t10, 0.0) / (1.0 - 0.105)
            out.append(
                {
                    "step": s["v"],
                    "change": size,
                    "ratio": ratio,
                    "delay": max(t10 - 0.105 * tau, 0.0),
                    "lag": tau,
                    "mean_delay": mean_delay,
                    "accel_limited": size > 3.0,
                }
            )
        prev = v
    return out


def medians(rows: list[dict]) -> dict[str, float]:
    used = [r for r in rows if not r["accel_limited"]]
    return {
        k: round(float(np.median([r[k] for r in used])), 2)
        for k in ("ratio", "delay", "lag", "mean_delay")
    } | {"steps": len(used)}


def main() -> None:
    print(f"{'flavour':10s} {'source':9s} {'step':>16s} {'ρ':>5s} {'L':>5s} {'τ':>5s} {'L+τ':>5s}")
    for flavour in ("ardupilot", "px4"):
        firmware = load(DATA / f"{flavour}.json")
        for source, rec in (("firmware", firmware), ("stand-in", stand_in(firmware))):
            rows = step_figures(rec)
            for r in rows:
                mark = " (accel-limited)" if r["accel_limited"] else ""
                print(
                    f"{flavour:10s} {source:9s} {r['step']!s:>16s} {r['ratio']:5.2f} "
                    f"{r['delay']:5.2f} {r['lag']:5.2f} {r['mean_delay']:5.2f}{mark}"
                )
            fit = medians(rows)
            print(
                f"{flavour:10s} {source:9s} {'median':>16s} {fit['ratio']:5.2f} "
                f"{fit['delay']:5.2f} {fit['lag']:5.2f} {fit['mean_delay']:5.2f}"
            )
            print(json.dumps({"flavour": flavour, "source": source, **fit}))


if __name__ == "__main__":
    main()
