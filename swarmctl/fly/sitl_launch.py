"""The bundled SITL, spawned in-process for a mission with a ``sitl:`` section.

Its vehicles stand where the mission's ``start`` puts them (explicit positions, or
random in the box with the mission's seed) about ``sitl.home``, which is then the
shared frame's origin, so the mission's coordinates are the SITL's.

``sitl.faults`` (:mod:`swarmctl.mission.faults`) become the stand-in's fault schedule
(:func:`fault_schedule`): loss (in bursts, with ``burst``), latency, jitter and GPS noise on every vehicle from its
start, the cut on its one vehicle ``at`` seconds after formation control starts, the refused arming
(``arm_refused``) on its one vehicle from its first arm command; the wind goes into the stand-in's
dynamics. The vehicles that differ (``sitl.power_on``, ``home_altitudes``, ``climb_spread``,
``px4_takeoff_race``) are passed on as ``SitlSpec.standin_options`` gives them. The stand-in itself knows nothing of missions.
"""

from __future__ import annotations

import math

import numpy as np

from swarmctl.mission.faults import SitlFaultsSpec
from swarmctl.mission.schema import Mission
from swarmctl.sim.scenario import StartBox
from swarmctl.sim.starts import random_starts
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.fleet import Dynamics


def sitl_config(
    mission: Mission,
    port: int,
    first: int = 0,
    count: int | None = None,
    sysids: list[int] | None = None,
) -> SitlConfig:
    """A SITL whose vehicles all send to 127.0.0.1:``port`` from one socket.

    With several MAVLink networks each has its own SITL: the one of slots ``first`` ..
    ``first + count - 1``, its vehicles numbered ``sysids`` (default 1 ..), standing at
    those slots' starts.
    """
    s = mission.sitl
    assert s is not None
    total = mission.formation.build().n
    n = total - first if count is None else count
    offsets = None
    st = mission.start
    if st is not None and st.positions:
        offsets = [(float(p[0]), float(p[1])) for p in st.positions]
    elif st is not None and st.box is not None:
        box = StartBox(np.array(st.box.lower), np.array(st.box.upper), st.min_separation)
        starts = random_starts(box, 1, total, np.random.default_rng(mission.sim.seed))[0]
        offsets = [(float(p[0]), float(p[1])) for p in starts]
    if offsets is None and n != total:
        # Several networks share one grid of homes (each its own part), as one would
        # lay out a swarm whose radios differ.
        side = math.ceil(math.sqrt(total))
        offsets = [((k // side) * s.spacing, (k % side) * s.spacing) for k in range(total)]
    if offsets is not None:
        offsets = offsets[first : first + n]
    pl = mission.plant
    # The stand-in's plant is horizontal (its vertical is the autopilot's own loop): a 3D
    # mission's plant gives it its [north, east] part.
    dynamics = Dynamics(
        F=np.array(pl.F, dtype=float)[:2],
        G=np.array(pl.G, dtype=float)[:2, :2],
        F_estimate=None if pl.F_estimate is None else np.array(pl.F_estimate, dtype=float)[:2],
        multicopter=s.multicopter,
        wind=np.array(s.faults.wind, dtype=float),
    )
    return SitlConfig(
        count=n,
        autopilot=s.autopilot,
        home=tuple(s.home),
        spacing=s.spacing,
        home_offsets=offsets,
        sysids=None if sysids is None else list(sysids),
        speedup=s.speedup,
        boot=s.boot,
        ready_after=s.ready_after if s.boot == "fast" else None,
        layout="shared",
        shared_port=port,
        seed=s.seed,
        dynamics=dynamics,
        dynamics_model=s.dynamics,
        faults=fault_schedule(s.faults, first, n),
        **s.standin_options(first, n),
    )


def fault_schedule(faults: SitlFaultsSpec, first: int = 0, count: int = 1) -> list[dict]:
    """``sitl.faults`` as the stand-in's schedule events for the SITL of vehicles
    ``first`` .. ``first + count - 1`` (0-based, mission order): its indices are local.

    Empty for a healthy stand-in, so it takes its fast path (no per-message draws)."""
    events: list[dict] = []
    link = {
        "loss": faults.loss,
        "latency": faults.latency,
        "jitter": faults.jitter,
        "gps_noise": faults.gps_noise,
    }
    link = {k: v for k, v in link.items() if v}
    if faults.gps_noise:
        link["gps_noise_tau"] = faults.gps_noise_tau
    if faults.loss and faults.burst:
        link["burst"] = faults.burst
    if link:
        events.append({"t": 0.0, "vehicle": "all", **link})
    cut = faults.cut
    if cut is not None and first <= cut.vehicle - 1 < first + count:
        # On the vehicle's own clock from its first setpoint: formation control's start.
        window = [cut.at, cut.at + cut.duration]
        k = cut.vehicle - 1 - first
        events.append({"t": 0.0, "vehicle": k, "cuts_after_target": [window]})
    refused = faults.arm_refused
    if refused is not None and first <= refused.vehicle - 1 < first + count:
        k = refused.vehicle - 1 - first
        events.append({"t": 0.0, "vehicle": k, "arm_refused_for": refused.duration})
    return events
