"""Fault injection on one vehicle's link and sensors, settable at run time.

Set fields of ``sitl.vehicles[i].faults`` directly (they act from the next message or
physics step), or script them over simulated time::

    sitl.vehicles[2].faults.at(10.0, loss=0.3).at(20.0, failure="silent").at(25.0, reset=True)
    apply_schedule(sitl.vehicles, [{"t": 5, "sysid": "all", "latency": 0.2}])
    task = asyncio.create_task(drive(sitl))  # optional: apply them on the dot

A scheduled change is applied by :meth:`Faults.advance`, which :meth:`Faults.link_down`
calls, and the server calls ``link_down`` before every message it sends or receives, so
link faults (loss, latency, cuts, ``silent`` ...) switch exactly at their time even
without :func:`drive`. Sensor and physics faults (``gps_*``, ``falls``) are read by the
server without a time; they switch at the vehicle's next message (telemetry streams at
10 Hz by default), or on the dot with :func:`drive` running.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import numbers
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

#: Values of :attr:`Faults.failure`.
FAILURES = ("", "silent", "falls")


@dataclass
class Faults:
    """Faults of one vehicle. Times are simulated seconds; rates are fractions (0–1).

    ``loss``, ``cut`` and ``latency`` / ``jitter`` act on both directions of the link
    (each direction draws its own loss and delay); ``duplicate`` and ``reorder`` on what
    the vehicle sends. Delays are simulated seconds (wall time: divided by the speedup).
    """

    loss: float = 0.0
    #: Mean length (simulated s) of a fade: with it, ``loss`` comes in bursts (below);
    #: 0: every datagram is lost or not on its own.
    burst: float = 0.0
    latency: float = 0.0
    #: Each datagram's delay is ``latency`` ± uniform(``jitter``), never below zero.
    jitter: float = 0.0
    duplicate: float = 0.0
    #: Fraction of sent datagrams held back by ``reorder_delay`` so later ones overtake.
    reorder: float = 0.0
    #: Extra hold-back of a reordered datagram (0: twice the latency, at least 20 ms).
    reorder_delay: float = 0.0
    #: Windows ``(start, end)`` of simulated time during which the link is cut.
    cuts: list[tuple[float, float]] = field(default_factory=list)
    #: Cut windows ``(start, end)`` in seconds after the first position/velocity target
    #: (SET_POSITION_TARGET_*) the vehicle receives, i.e. after its offboard control
    #: starts, which no fixed time can say: they join ``cuts`` then (:meth:`on_target`).
    cuts_after_target: list[tuple[float, float]] = field(default_factory=list)
    #: The battery set to ``percent`` ``at`` seconds after the first target, as
    #: ``cuts_after_target`` counts (``(at, percent)`` pairs; :meth:`on_target`).
    battery_after_target: list[tuple[float, float]] = field(default_factory=list)
    #: The battery settings due, ``(simulated s, percent)``; :meth:`battery_due`.
    battery_sets: list[tuple[float, float]] = field(default_factory=list)
    #: Standard deviation (m) of the GPS position error on each axis (north, east, down).
    gps_noise: float = 0.0
    #: Its correlation time (s): the error is a first-order Gauss–Markov process
    #: (:func:`gauss_markov`), as a receiver's is, which wanders over about a minute
    #: rather than jumping from fix to fix; 0: white noise, a new draw every message.
    gps_noise_tau: float = 60.0
    #: No fix: GLOBAL_POSITION_INT all zeros, GPS health bit clear, arming refused.
    gps_lost: bool = False
    #: "" (healthy), "silent" (stops sending and listening) or "falls" (motors stop).
    failure: str = ""
    #: A pre-arm check that never passes (e.g. "Compass not calibrated"; a leading
    #: "PreArm: " or "Arm: " is dropped): arming is refused with this reason for as long
    #: as it is set, and the SYS_STATUS pre-arm bit stays clear. "": healthy.
    prearm_fail: str = ""
    #: Arming refused for this many seconds of the vehicle's clock although it reports
    #: ready (the SYS_STATUS pre-arm bit stays set): counted from the first arm command
    #: after the fault is set that nothing else refuses; every arm in that window is
    #: refused as the firmware refuses one (ArduCopter: result 4 FAILED with the recorded
    #: "Arm: Need Position Estimate"; PX4: result 1 TEMPORARILY_REJECTED and, as
    #: recorded, no text), later ones are accepted. Setting it again restarts it. 0: off.
    arm_refused_for: float = 0.0
    #: Pending changes ``(time, {field: value})`` in time order; see :meth:`at`.
    schedule: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    #: The fade process (``burst``): in a fade now, and until when (simulated s).
    _fading: bool = field(default=False, init=False, repr=False)
    _fade_flip: float | None = field(default=None, init=False, repr=False)
    #: When (vehicle s) the ``arm_refused_for`` window began; None: not yet.
    _arm_refused_since: float | None = field(default=None, init=False, repr=False)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "failure" and value not in FAILURES:
            raise ValueError(f"failure must be one of {FAILURES}, not {value!r}")
        if name == "prearm_fail" and not isinstance(value, str):
            raise ValueError(f"prearm_fail is the reason arming is refused (text), not {value!r}")
        if name in _RATES and not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"{name} is a fraction in [0, 1], not {value!r}")
        if name in _NON_NEGATIVE and (float(value) < 0 or not math.isfinite(value)):
            raise ValueError(f"{name} is a non-negative number of seconds, not {value!r}")
        object.__setattr__(self, name, value)
        if name == "arm_refused_for":
            object.__setattr__(self, "_arm_refused_since", None)  # a new window

    def arm_refused(self, t: float) -> bool:
        """Whether ``arm_refused_for`` refuses an arm at vehicle time ``t`` (the first
        such arm starts the window)."""
        if self.arm_refused_for <= 0:
            return False
        if self._arm_refused_since is None:
            self._arm_refused_since = t
        return t < self._arm_refused_since + self.arm_refused_for

    # --- the link ---------------------------------------------------------------------
    def link_down(self, t: float) -> bool:
        """Nothing passes at simulated time ``t`` (applies the schedule up to ``t`` first)."""
        if self.schedule and self.schedule[0][0] <= t:
            self.advance(t)
        if self.failure == "silent":
            return True
        return bool(self.cuts) and any(a <= t < b for a, b in self.cuts)

    def on_target(self, t: float) -> None:
        """A position/velocity target arrived at simulated time ``t``: the first one
        starts the ``cuts_after_target`` clock."""
        if self.cuts_after_target:
            pending, self.cuts_after_target = self.cuts_after_target, []
            self.cuts = [*self.cuts, *((t + a, t + b) for a, b in pending)]
        if self.battery_after_target:
            pending, self.battery_after_target = self.battery_after_target, []
            self.battery_sets = sorted([*self.battery_sets, *((t + a, p) for a, p in pending)])

    def battery_due(self, t: float) -> float | None:
        """The charge (percent) a battery fault sets by simulated time ``t``, once."""
        due = None
        while self.battery_sets and self.battery_sets[0][0] <= t:
            due = float(self.battery_sets.pop(0)[1])
        return due

    def drops(self, rng: random.Random, t: float) -> bool:
        """Whether a datagram at simulated time ``t`` is lost (either direction)."""
        if self.loss <= 0:
            return False
        if not self.burst:
            return rng.random() < self.loss
        return self._in_fade(rng, t)

    def _in_fade(self, rng: random.Random, t: float) -> bool:
        """Bursty loss, the simple Gilbert model in time: the vehicle's radio path is
        either clear (everything passes) or in a fade (nothing does, either way), for
        exponentially distributed spells, fades of mean ``burst`` and clear spells of
        mean ``burst (1 - loss) / loss``, so that ``loss`` is the share of time in a
        fade and so the long-run share of datagrams lost. Radio links lose frames in
        runs (multipath fades, interference), not one at a time: at the same mean loss,
        a fade of a second silences every stream of the vehicle at once."""
        clear = self.burst * (1.0 - self.loss) / self.loss
        if self._fade_flip is None:  # start in the stationary distribution
            self._fading = rng.random() < self.loss
            self._fade_flip = t + rng.expovariate(1.0 / (self.burst if self._fading else clear))
        while t >= self._fade_flip:
            self._fading = not self._fading
            self._fade_flip += rng.expovariate(1.0 / (self.burst if self._fading else clear))
        return self._fading

    def delay(self, rng: random.Random) -> float:
        """Simulated seconds this datagram is held back."""
        d = self.latency + (rng.uniform(-self.jitter, self.jitter) if self.jitter else 0.0)
        if self.reorder and rng.random() < self.reorder:
            d += self.reorder_delay or max(self.latency, 0.02) * 2  # overtaken by later ones
        return max(0.0, d)

    def copies(self, rng: random.Random) -> int:
        return 2 if self.duplicate and rng.random() < self.duplicate else 1

    @property
    def active(self) -> bool:
        """Any link fault set (the server then draws delays)."""
        return bool(
            self.loss
            or self.latency
            or self.jitter
            or self.duplicate
            or self.reorder
            or self.cuts
            or self.failure
        )

    # --- scripting over simulated time ------------------------------------------------
    def at(self, t: float, *, reset: bool = False, **changes: Any) -> Faults:
        """Schedule ``changes`` (field=value) at simulated time ``t``; chainable.

        ``reset=True`` first restores every fault to healthy (the schedule is kept).
        Changes at the same time apply in the order they were scheduled.
        """
        bad = set(changes) - _SETTABLE
        if bad:
            raise ValueError(f"not a fault: {', '.join(sorted(bad))}")
        probe = Faults()  # validate the values now rather than when they apply
        for k, v in changes.items():
            setattr(probe, k, v)
        entry = dict(_HEALTHY) if reset else {}
        entry.update(changes)
        for name in _WINDOWS & set(entry):
            entry[name] = [tuple(c) for c in entry[name]]
        times = [s[0] for s in self.schedule]
        self.schedule.insert(bisect.bisect_right(times, t), (float(t), entry))
        return self

    def cut(self, start: float, end: float) -> Faults:
        """Cut the link during ``[start, end)`` of simulated time; chainable."""
        if end <= start:
            raise ValueError("a cut ends after it starts")
        self.cuts.append((float(start), float(end)))
        return self

    def advance(self, t: float) -> int:
        """Apply the scheduled changes due by simulated time ``t``; returns how many."""
        n = 0
        while self.schedule and self.schedule[0][0] <= t:
            _, changes = self.schedule.pop(0)
            for k, v in changes.items():
                setattr(self, k, list(v) if k in _WINDOWS else v)
            n += 1
        return n

    def clear(self) -> None:
        """Healthy again now, and nothing scheduled."""
        for k, v in _HEALTHY.items():
            setattr(self, k, list(v) if k in _WINDOWS else v)
        self.schedule.clear()
        self._fade_flip = None


_RATES = {"loss", "duplicate", "reorder"}
_NON_NEGATIVE = {
    "latency",
    "jitter",
    "reorder_delay",
    "gps_noise",
    "gps_noise_tau",
    "burst",
    "arm_refused_for",
}
_WINDOWS = {"cuts", "cuts_after_target", "battery_after_target", "battery_sets"}
_SETTABLE = {f.name for f in fields(Faults) if not f.name.startswith("_")} - {"schedule"}
_HEALTHY: dict[str, Any] = {
    f.name: ([] if f.name in _WINDOWS else f.default) for f in fields(Faults) if f.name in _SETTABLE
}


def gauss_markov(
    error: np.ndarray, dt: float, sigma: np.ndarray, tau: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """The error ``dt`` seconds on: ``e' = a e + sigma sqrt(1 - a²) w`` with
    ``a = exp(-dt / tau)`` (an Ornstein–Uhlenbeck process sampled exactly), whose
    stationary standard deviation is ``sigma`` and whose autocorrelation at lag ``s`` is
    ``exp(-s / tau)``. Rows (vehicles) with ``tau`` 0 are white: ``sigma w``.

    Why not white noise: the position an autopilot reports is its estimator's, which
    smooths the receiver's jitter away but keeps its slow wander (single-frequency
    receivers: an autocorrelation that bends at about a minute). White noise of the
    same size would shake every position by metres between two messages, which no
    flight controller reports.
    """
    tau = np.asarray(tau, float)[:, None]
    sigma = np.asarray(sigma, float)[:, None]
    with np.errstate(divide="ignore"):
        a = np.where(tau > 0, np.exp(-dt / np.where(tau > 0, tau, 1.0)), 0.0)
    return a * error + sigma * np.sqrt(1.0 - a * a) * w


#: Time constant (s) of the autopilot's estimator on the GPS error: the reported
#: position follows a jump of its GPS fix over about this long (EKF2 and ArduPilot's EKF3
#: fuse GPS against the IMU; the receiver's error reaches the telemetry smoothed). An
#: assumption, not measured: the recordings in shared/real-firmware have a simulated GPS
#: without error.
ESTIMATOR_LAG = 2.0


def estimator_smoothing(reported: np.ndarray, error: np.ndarray, dt: float) -> np.ndarray:
    """The reported error ``dt`` seconds on, as a first-order lag of ``ESTIMATOR_LAG`` s
    behind the receiver's ``error``: a Gauss–Markov path is continuous but rough (its
    increments are white), which no estimator's output is."""
    return reported + (error - reported) * (1.0 - math.exp(-dt / ESTIMATOR_LAG))


class UnknownVehicle(ValueError):
    """A fault schedule names a vehicle the stand-in does not have."""

    def __init__(self, field: str, value: Any, known: str) -> None:
        self.field, self.value = field, value
        super().__init__(f"fault schedule: {field} {value!r}: no such vehicle ({known})")


def _is_int(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _targets(vehicles: Sequence[Any], ev: dict[str, Any]) -> list[Any]:
    """The vehicles an event names (and removes the naming key from ``ev``)."""
    if "sysid" in ev and "vehicle" in ev:
        raise ValueError(f"fault event names its vehicles by sysid or by vehicle, not both: {ev}")
    if "sysid" in ev:
        who = ev.pop("sysid")
        if who == "all":
            return list(vehicles)
        by_sysid = {v.sysid: v for v in vehicles}
        known = f"sysids {', '.join(str(s) for s in sorted(by_sysid))}"
        out = []
        for s in who if isinstance(who, list | tuple) else [who]:
            if not _is_int(s) or int(s) not in by_sysid:
                raise UnknownVehicle("sysid", s, known)
            out.append(by_sysid[int(s)])
        return out
    who = ev.pop("vehicle", "all")
    if who == "all":
        return list(vehicles)
    known = f"indices 0..{len(vehicles) - 1}"
    out = []
    for k in who if isinstance(who, list | tuple) else [who]:
        if not _is_int(k) or not 0 <= int(k) < len(vehicles):
            raise UnknownVehicle("vehicle", k, known)
        out.append(vehicles[int(k)])
    return out


def apply_schedule(vehicles: Sequence[Any], events: Iterable[Mapping[str, Any]]) -> None:
    """Schedule events given as data (e.g. from JSON or YAML) on ``vehicles``.

    Each event is ``{"t": sim seconds, "sysid": N | [N, ...] | "all", field: value,
    ...}``, optionally with ``"reset": true``; e.g. ``{"t": 30, "sysid": [1, 4],
    "failure": "falls"}``. ``sysid`` names vehicles by system id, as everything else
    does; the older ``"vehicle": index | [indices] | "all"`` names them by their index
    into ``sitl.vehicles`` (0-based), which ``swarmctl fly``'s own schedules use. Neither:
    every vehicle. A sysid or index the stand-in does not have raises
    :class:`UnknownVehicle` (a ValueError naming the field and the value); the whole
    schedule is checked before any of it is applied.
    """
    planned = []
    for ev in events:
        if not isinstance(ev, Mapping):
            raise ValueError(f"a fault event is a mapping {{t, sysid, field: value}}, not {ev!r}")
        ev = dict(ev)
        try:
            t = float(ev.pop("t"))
        except KeyError:
            raise ValueError(f"fault event without a time 't': {ev}") from None
        targets = _targets(vehicles, ev)
        reset = bool(ev.pop("reset", False))
        planned.append((t, targets, reset, ev))
    for t, targets, reset, ev in planned:
        for v in targets:
            v.faults.at(t, reset=reset, **ev)


async def drive(sitl: Any, period: float | None = None) -> None:
    """Apply every vehicle's scheduled faults on time (run as a task; cancel to stop).

    ``period`` (wall seconds) defaults to one physics step, so changes land within a
    step of their time. Without this task they still apply, at the next message.
    """
    cfg = sitl.cfg
    if period is None:
        period = max(0.002, 1.0 / (cfg.physics_rate * cfg.speedup))
    while True:
        t = sitl.sim_time
        for v in sitl.vehicles:
            if v.faults.schedule:
                v.faults.advance(t)
        await asyncio.sleep(period)
