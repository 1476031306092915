"""The bundled SITL, spawned in-process for a mission with a ``sitl:`` section.

Its vehicles stand where the mission's ``start`` puts them (explicit positions, or
random in the box with the mission's seed) about ``sitl.home``, which is then the
shared frame's origin, so the mission's coordinates are the SITL's.
"""

from __future__ import annotations

import numpy as np

from swarmctl.mission.schema import Mission
from swarmctl.sim.scenario import StartBox
from swarmctl.sim.starts import random_starts
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.fleet import Dynamics


def sitl_config(mission: Mission, port: int) -> SitlConfig:
    """A SITL whose vehicles all send to 127.0.0.1:``port`` from one socket."""
    s = mission.sitl
    assert s is not None
    n = mission.formation.build().n
    offsets = None
    st = mission.start
    if st is not None and st.positions:
        offsets = [(float(p[0]), float(p[1])) for p in st.positions]
    elif st is not None and st.box is not None:
        box = StartBox(np.array(st.box.lower), np.array(st.box.upper), st.min_separation)
        starts = random_starts(box, 1, n, np.random.default_rng(mission.sim.seed))[0]
        offsets = [(float(p[0]), float(p[1])) for p in starts]
    pl = mission.plant
    # The stand-in's plant is horizontal (its vertical is the autopilot's own loop): a 3D
    # mission's plant gives it its [north, east] part.
    dynamics = Dynamics(
        F=np.array(pl.F, dtype=float)[:2],
        G=np.array(pl.G, dtype=float)[:2, :2],
        F_estimate=None if pl.F_estimate is None else np.array(pl.F_estimate, dtype=float)[:2],
        multicopter=s.multicopter,
    )
    return SitlConfig(
        count=n,
        autopilot=s.autopilot,
        home=tuple(s.home),
        spacing=s.spacing,
        home_offsets=offsets,
        speedup=s.speedup,
        boot=s.boot,
        ready_after=s.ready_after if s.boot == "fast" else None,
        layout="shared",
        shared_port=port,
        seed=s.seed,
        dynamics=dynamics,
        dynamics_model=s.dynamics,
    )
