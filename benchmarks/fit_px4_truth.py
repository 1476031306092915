"""PX4 SIH's true motion against what its estimator reports, fitted to the formation recording.

    python benchmarks/fit_px4_truth.py extract [--recordings DIR]   # recordings -> tests/data
    python benchmarks/fit_px4_truth.py measure                       # the recorded figures
    python benchmarks/fit_px4_truth.py fit                           # parameters for sitl/fleet.py
    python benchmarks/fit_px4_truth.py check                         # stand-in vs recording

``extract`` reads ``px4-sih-formation.truth.jsonl.gz`` (PX4's ground truth,
HIL_STATE_QUATERNION, and the GLOBAL_POSITION_INT it reported, of each of four vehicles) and
the bridge's ``px4-sih-formation.tlog.gz`` (its SET_POSITION_TARGET_LOCAL_NED velocity
commands), lines them up on the wall clock and writes
``tests/data/firmware-steps/px4-formation.json``: per vehicle the command stream (``cmd_t``,
``cmd_v`` [n, e]), the truth (``t``, ``true_p``, ``true_v``) and the report (``rep_p``,
``rep_v``) resampled at 20 Hz on the truth's times; positions north/east in metres of each
vehicle's first truth sample. It also writes the position of the step recordings'
LOCAL_POSITION_NED beside their velocity (``*-track.json``) to measure how far each
firmware's reported velocity disagrees with the derivative of its reported position.

``measure`` prints the figures of the README (speed over command at commands >= 1.8 m/s,
read 0.8 s after the command, median per vehicle; true and reported) and the
disagreements. ``fit`` fits the stand-in's horizontal :class:`AxisResponse` to the TRUE
velocity (the commands replayed through :class:`ResponseState`) and the estimator's bias
model (:class:`ReportBias`) to reported minus true. ``check`` replays the commands
through the stand-in's defaults and prints the same figures as ``measure``; the test
``tests/test_sitl_truth.py`` asserts them.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "firmware-steps"
FORMATION = DATA / "px4-formation.json"
R_EARTH = 6378137.0
RATE = 20.0  # Hz of the resampled series
MIN_CMD = 1.8  # m/s: the commands whose response the README measures
READ_AFTER = 0.8  # s after the command


def _ne(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    k = math.radians(1e-7) * R_EARTH
    return np.column_stack(
        [(lat - lat0) * k, (lon - lon0) * k * math.cos(math.radians(lat0 * 1e-7))]
    )


def _tlog(path: Path, tmp: str) -> Path:
    out = Path(tmp) / path.name.removesuffix(".gz")
    with gzip.open(path) as src, open(out, "wb") as dst:
        shutil.copyfileobj(src, dst)
    return out


def extract(recordings: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    rows: dict[int, dict[str, list]] = {}
    with gzip.open(recordings / "px4-sih-formation.truth.jsonl.gz", "rt") as f:
        for line in f:
            d = json.loads(line)
            r = rows.setdefault(d["sys"], {"HIL_STATE_QUATERNION": [], "GLOBAL_POSITION_INT": []})
            if d["mavpackettype"] in r:
                r[d["mavpackettype"]].append((d["wall"], d["lat"], d["lon"], d["vx"], d["vy"]))
    cmds: dict[int, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        m = mavutil.mavlink_connection(str(_tlog(recordings / "px4-sih-formation.tlog.gz", tmp)))
        while (msg := m.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
            if msg.get_srcSystem() == 255 and msg.type_mask & 0b111:  # velocity setpoints
                cmds.setdefault(msg.target_system, []).append((msg._timestamp, msg.vx, msg.vy))
    out = {"source": "px4-sih-formation.truth.jsonl.gz, px4-sih-formation.tlog.gz", "vehicles": {}}
    for sysid in sorted(rows):
        tr = np.array(rows[sysid]["HIL_STATE_QUATERNION"], float)
        gp = np.array(rows[sysid]["GLOBAL_POSITION_INT"], float)
        c = np.array(cmds[sysid], float)
        moving = np.flatnonzero(np.hypot(c[:, 1], c[:, 2]) > 0.05)
        t0, t1 = c[moving[0], 0] - 2.0, c[moving[-1], 0] + 3.0
        lat0, lon0 = tr[0, 1], tr[0, 2]
        t = np.arange(t0, t1, 1.0 / RATE)
        res = {}
        for key, a in (("true", tr), ("rep", gp)):
            p = _ne(a[:, 1], a[:, 2], lat0, lon0)
            res[key + "_p"] = np.column_stack([np.interp(t, a[:, 0], p[:, j]) for j in (0, 1)])
            res[key + "_v"] = np.column_stack(
                [np.interp(t, a[:, 0], a[:, j] / 100) for j in (3, 4)]
            )
        keep = (c[:, 0] >= t0 - 1.0) & (c[:, 0] <= t1)
        out["vehicles"][str(sysid)] = {
            "t0": round(t0, 3),
            "t": [round(x - t0, 3) for x in t],
            "cmd_t": [round(x - t0, 3) for x in c[keep, 0]],
            "cmd_v": [[round(x, 3) for x in r] for r in c[keep, 1:3]],
            **{k: [[round(x, 3) for x in r] for r in v] for k, v in res.items()},
        }
    FORMATION.write_text(json.dumps(out, separators=(",", ":")) + "\n", encoding="utf-8")
    print(f"{FORMATION.relative_to(ROOT)}: {len(out['vehicles'])} vehicles")
    prefixes = {"ardupilot": "arducopter-boot-and-steps", "px4": "px4-sih-boot-and-steps"}
    for flavour, prefix in prefixes.items():
        dialect = "ardupilotmega" if flavour == "ardupilot" else "common"
        with tempfile.TemporaryDirectory() as tmp:
            m = mavutil.mavlink_connection(
                str(_tlog(recordings / f"{prefix}.tlog.gz", tmp)), dialect=dialect
            )
            lp = []
            while (msg := m.recv_match(type="LOCAL_POSITION_NED")) is not None:
                lp.append((msg.time_boot_ms / 1e3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        lp = np.array(lp)
        path = DATA / f"{flavour}-track.json"
        path.write_text(
            json.dumps({"source": f"{prefix}.tlog.gz", "tpv": np.round(lp, 3).tolist()}) + "\n",
            encoding="utf-8",
        )
        print(f"{path.relative_to(ROOT)}: {len(lp)} LOCAL_POSITION_NED samples")


# --- measure --------------------------------------------------------------------------
def load() -> list[dict]:
    d = json.loads(FORMATION.read_text(encoding="utf-8"))
    out = []
    for sysid in sorted(d["vehicles"], key=int):
        v = d["vehicles"][sysid]
        out.append({k: np.array(x, float) if isinstance(x, list) else x for k, x in v.items()})
    return out


def held(cmd_t: np.ndarray, cmd_v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The last command received by each time in ``t`` (zero before the first)."""
    k = np.searchsorted(cmd_t, t, side="right") - 1
    return np.where(k[:, None] >= 0, cmd_v[np.maximum(k, 0)], 0.0)


def _at(t: np.ndarray, x: np.ndarray, tt: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(tt, t, x[:, j]) for j in range(x.shape[1])])


def speed_ratio(cmd_t, cmd_v, t, vel) -> float:
    """Median over the commands of >= MIN_CMD m/s of the velocity along the command,
    READ_AFTER s later, over the command's speed (the README's measure)."""
    sp = np.linalg.norm(cmd_v, axis=1)
    sel = sp >= MIN_CMD
    u = cmd_v[sel] / sp[sel, None]
    along = np.sum(_at(t, vel, cmd_t[sel] + READ_AFTER) * u, axis=1)
    return float(np.median(along / sp[sel]))


def pooled(vs: list[dict]) -> dict:
    """:func:`figures` over all vehicles' samples at once (the fleet's medians)."""
    cat = {k: np.concatenate([v[k] for v in vs]) for k in ("cmd_v", "true_v", "rep_v", "rep_p")}
    # one time axis per vehicle: offset each by a gap longer than READ_AFTER
    span = max(float(v["t"][-1]) for v in vs) + 10.0
    cat["t"] = np.concatenate([v["t"] + i * span for i, v in enumerate(vs)])
    cat["cmd_t"] = np.concatenate([v["cmd_t"] + i * span for i, v in enumerate(vs)])
    if all("true_p" in v for v in vs):
        cat["true_p"] = np.concatenate([v["true_p"] for v in vs])
    return figures(cat)


def figures(v: dict) -> dict:
    """The recorded (or replayed) figures of one vehicle: ``v`` has cmd_t, cmd_v, t,
    true_v, rep_v, rep_p (and true_p)."""
    dis = np.linalg.norm(v["rep_v"] - v["true_v"], axis=1)
    out = {
        "true_ratio": speed_ratio(v["cmd_t"], v["cmd_v"], v["t"], v["true_v"]),
        "rep_ratio": speed_ratio(v["cmd_t"], v["cmd_v"], v["t"], v["rep_v"]),
        "dis_p50": float(np.median(dis)),
        "dis_p95": float(np.percentile(dis, 95)),
    }
    if "true_p" in v:
        out["pos_p95"] = float(np.percentile(np.linalg.norm(v["rep_p"] - v["true_p"], axis=1), 95))
    return out


def track_disagreement(t: np.ndarray, p: np.ndarray, v: np.ndarray, over: float = 1.2):
    """Reported velocity against the derivative of the reported position (central
    difference over 0.5 s), at speeds over ``over`` m/s: (p50, p95) of the norm (N-E)."""
    h = 0.25
    dp = (_at(t, p, t + h) - _at(t, p, t - h)) / (2 * h)
    inner = (t > t[0] + h) & (t < t[-1] - h)
    fast = inner & (np.linalg.norm(v, axis=1) > over)
    dis = np.linalg.norm(v - dp, axis=1)[fast]
    return float(np.median(dis)), float(np.percentile(dis, 95))


def track(flavour: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.array(json.loads((DATA / f"{flavour}-track.json").read_text())["tpv"])
    return a[:, 0], a[:, 1:3], a[:, 4:6]


def measure() -> None:
    print("px4-sih-formation (commands >= 1.8 m/s, read 0.8 s later; median per vehicle):")
    vs = load()
    f = pooled(vs)
    print(f"  all four: true {f['true_ratio']:.3f}, reported {f['rep_ratio']:.3f}")
    for i, v in enumerate(vs, 1):
        f = figures(v)
        print(
            f"  vehicle {i}: true {f['true_ratio']:.3f}, reported {f['rep_ratio']:.3f} of the "
            f"command; |reported - true velocity| p50 {f['dis_p50']:.2f} p95 {f['dis_p95']:.2f} "
            f"m/s; |reported - true position| p95 {f['pos_p95']:.2f} m"
        )
    for flavour in ("px4", "ardupilot"):
        p50, p95 = track_disagreement(*track(flavour))
        print(
            f"{flavour} steps: |LOCAL_POSITION_NED velocity - d/dt position| at > 1.2 m/s: "
            f"p50 {p50:.2f}, p95 {p95:.2f} m/s"
        )


# --- fit -------------------------------------------------------------------------------
def _lowpass(x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    y = np.zeros_like(x)
    a = min(1.0, dt / tau)
    for k in range(1, len(x)):
        y[k] = y[k - 1] + a * (x[k] - y[k - 1])
    return y


def fit() -> dict:
    """The report's bias over the estimate v̂ (the reported velocity): b = rep - true,
    b = b_det + b_gm with τ_b·ḃ_det = k_b·v̂ − b_det (least squares over τ_b, k_b) and b_gm
    a Gauss–Markov process of the residual's std and correlation time."""
    vs = load()
    dt = 1.0 / RATE
    best = None
    for tau in (0.25, 0.5, 1.0, 2.0, 3.0, 5.0):
        x = np.concatenate([_lowpass(v["rep_v"][:, j], tau, dt) for v in vs for j in (0, 1)])
        y = np.concatenate([v["rep_v"][:, j] - v["true_v"][:, j] for v in vs for j in (0, 1)])
        k = float(x @ y / (x @ x))
        r = y - k * x
        if best is None or r.std() < best[2]:
            best = (tau, k, float(r.std()))
    tau, k, _ = best
    resid = []
    for v in vs:
        for j in (0, 1):
            resid.append(
                v["rep_v"][:, j] - v["true_v"][:, j] - k * _lowpass(v["rep_v"][:, j], tau, dt)
            )
    sigma = float(np.sqrt(np.mean(np.concatenate(resid) ** 2)))
    lags = np.arange(1, int(10 * RATE))
    ac = np.mean([[np.corrcoef(r[:-lag], r[lag:])[0, 1] for lag in lags] for r in resid], axis=0)
    corr = float(lags[np.argmax(ac < math.exp(-1))] / RATE)
    print(f"deterministic: tau_b {tau} s, k_b {k:.3f}; residual sigma {sigma:.3f} m/s per axis,")
    print(f"  correlation time {corr:.2f} s (autocorrelation 1/e)")
    print(
        f"    report=ReportBias(gain={k:.3f}, tau={tau}, sigma={sigma:.3f}, corr_time={corr:.2f}),"
    )
    return {"tau": tau, "gain": k, "sigma": sigma, "corr_time": corr}


# --- check -----------------------------------------------------------------------------
def replay(vs: list[dict], response=None, seed: int = 0) -> list[dict]:
    """Fly each vehicle's recorded command stream through the stand-in's physics
    (``Fleet.step``, 50 Hz, the PX4 flavour's calibrated response; all vehicles hovering
    at 10 m at the start) and return the same series as the recording: the true
    velocity and position (``fleet.vel``/``fleet.pos``) and the reported ones."""
    from swarmctl_sitl.fleet import PX4_SIH, Dynamics, Fleet
    from swarmctl_sitl.modes import Mode

    dt = 0.02
    n = len(vs)
    fleet = Fleet(n, Dynamics(F=[0, 0], G=np.eye(2), response=response or PX4_SIH))
    fleet.rng = np.random.default_rng(seed)
    fleet.pos[:] = [0.0, 0.0, -10.0]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.OFFBOARD)
    end = min(float(v["t"][-1]) for v in vs)
    grid = dt * np.arange(1, int(end / dt))
    sp = np.zeros((len(grid), n, 3))
    for i, v in enumerate(vs):
        sp[:, i, :2] = held(v["cmd_t"], v["cmd_v"], grid - dt)
    tv = np.empty((len(grid), n, 3))
    rv = np.empty_like(tv)
    tp = np.empty_like(tv)
    for k in range(len(grid)):
        fleet.step(sp[k], dt)
        tv[k], rv[k], tp[k] = fleet.vel, fleet.reported_vel, fleet.pos
    out = []
    for i, v in enumerate(vs):
        out.append(
            {
                "cmd_t": v["cmd_t"],
                "cmd_v": v["cmd_v"],
                "t": grid,
                "true_v": tv[:, i, :2],
                "rep_v": rv[:, i, :2],
                "rep_p": tp[:, i, :2],
            }
        )
    return out


def replay_steps(response=None, seed: int = 0):
    """The step recording's sequence through the stand-in (PX4): (t, reported position,
    reported velocity), N-E, at the physics rate."""
    from swarmctl_sitl import calibration as cal
    from swarmctl_sitl.fleet import PX4_SIH, Dynamics, Fleet
    from swarmctl_sitl.modes import Mode

    rec = cal.load(DATA / "px4.json")
    fleet = Fleet(1, Dynamics(F=[0, 0], G=np.eye(2), response=response or PX4_SIH))
    fleet.rng = np.random.default_rng(seed)
    fleet.pos[:] = [0.0, 0.0, -10.0]
    fleet.armed[:] = fleet.in_air[:] = True
    fleet.mode[:] = int(Mode.OFFBOARD)
    grid = rec.start + cal.DT * np.arange(1, int(math.ceil((rec.end - rec.start) / cal.DT)) + 1)
    sp = cal.setpoints(rec.steps, grid - cal.DT)
    p = np.empty((len(grid), 2))
    v = np.empty((len(grid), 2))
    for k in range(len(grid)):
        fleet.step(sp[k : k + 1], cal.DT)
        p[k], v[k] = fleet.pos[0, :2], fleet.reported_vel[0, :2]
    # the recording's 20 Hz samples (the derivative's noise depends on the rate)
    t = grid[::2]
    return t, p[::2], v[::2]


def check() -> None:
    vs = load()
    sim = replay(vs)
    print(
        "vehicle | true ratio rec / stand-in | reported ratio rec / stand-in | "
        "|rep - true| p50 rec / stand-in | p95 rec / stand-in"
    )
    for i, (a, b) in enumerate(zip(vs, sim, strict=True), 1):
        fa, fb = figures(a), figures(b)
        print(
            f"{i} | {fa['true_ratio']:.3f} / {fb['true_ratio']:.3f} | "
            f"{fa['rep_ratio']:.3f} / {fb['rep_ratio']:.3f} | "
            f"{fa['dis_p50']:.2f} / {fb['dis_p50']:.2f} | {fa['dis_p95']:.2f} / {fb['dis_p95']:.2f}"
        )
    for seed in (0, 1, 2):
        fa, fb = pooled(vs), pooled(replay(vs, seed=seed))
        print(
            f"all, seed {seed} | {fa['true_ratio']:.3f} / {fb['true_ratio']:.3f} | "
            f"{fa['rep_ratio']:.3f} / {fb['rep_ratio']:.3f} | "
            f"{fa['dis_p50']:.2f} / {fb['dis_p50']:.2f} | {fa['dis_p95']:.2f} / {fb['dis_p95']:.2f}"
        )
    # the loop (fitted to the step recording's reported velocity) against this
    # recording's reported and true velocity: the report model's premise
    err_rep, err_true = [], []
    for a, b in zip(vs, sim, strict=True):
        t = a["t"][(a["t"] > b["t"][0]) & (a["t"] < b["t"][-1])]
        est = _at(b["t"], b["rep_v"], t)
        err_rep.append(_at(a["t"], a["rep_v"], t) - est)
        err_true.append(_at(a["t"], a["true_v"], t) - est)
    rms = [float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for e in (err_rep, err_true)]
    print(
        f"stand-in's reported velocity against the recording's: RMS {rms[0]:.3f} m/s per "
        f"axis (against its true velocity {rms[1]:.3f})"
    )
    rec = track_disagreement(*track("px4"))
    st = track_disagreement(*replay_steps())
    print(
        f"px4 steps, |velocity - d/dt position| at > 1.2 m/s p50 / p95: recorded "
        f"{rec[0]:.2f} / {rec[1]:.2f}, stand-in {st[0]:.2f} / {st[1]:.2f} m/s"
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("cmd", choices=("extract", "measure", "fit", "check"))
    p.add_argument("--recordings", type=Path, default=ROOT.parent / "shared" / "real-firmware")
    a = p.parse_args()
    if a.cmd == "extract":
        extract(a.recordings)
    else:
        {"measure": measure, "fit": fit, "check": check}[a.cmd]()
