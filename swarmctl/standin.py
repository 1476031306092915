"""The bundled SITL as a plug-in of the flight: started in-process for a mission with a
``sitl:`` section by whoever builds the flight (``swarmctl fly``, the sweep, the tests'
helpers), on the flight's own links (:class:`swarmctl.fly.connect.StandIn`).

It lives outside ``swarmctl.fly`` so that the flight imports neither the simulator
(``swarmctl.sim``, for the random starts) nor the stand-in; the one mapping of a
mission to the stand-in's configuration is :func:`sitl_config`.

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
from typing import Any

import numpy as np

from swarmctl.mission.faults import SitlFaultsSpec
from swarmctl.mission.schema import Mission
from swarmctl.sim.scenario import StartBox
from swarmctl.sim.starts import random_starts
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.fleet import Dynamics
from swarmctl_sitl.server import Sitl


class BundledStandIn:
    """The bundled stand-in of a mission: one :class:`~swarmctl_sitl.server.Sitl` per
    MAVLink network, in this process, each sending to its network's listening link."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        #: Each network's server, in network order, once started.
        self.servers: list[Sitl] = []

    @classmethod
    def of(cls, mission: Mission) -> BundledStandIn | None:
        """The stand-in of ``mission`` (None: it has no ``sitl:`` section)."""
        return cls(mission) if mission.sitl is not None else None

    async def start(
        self, port: int, key: bytes | None, first: int, count: int, sysids: list[int] | None
    ) -> str:
        cfg = sitl_config(self.mission, port, first, count, sysids)
        if key is not None:
            cfg.signing_key = key
        sitl = Sitl(cfg)
        self.servers.append(sitl)
        await sitl.start()
        return f"bundled SITL: {cfg.count} {cfg.autopilot} vehicles, speedup {cfg.speedup:g}"

    def stall_reports(self) -> list[str]:
        return [s for sitl in self.servers if (s := sitl.host_stall_summary()) is not None]

    async def stop(self) -> None:
        for sitl in self.servers:
            await sitl.stop()

    @property
    def sitl(self) -> Any:
        """The first network's server (None before it started)."""
        return self.servers[0] if self.servers else None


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
    offsets = _home_offsets(mission, first, n, total, count)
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


def _home_offsets(
    mission: Mission, first: int, n: int, total: int, count: int | None
) -> list[tuple[float, float]] | None:
    """Where the stand-in's vehicles ``first`` .. ``first + n - 1`` stand (north, east
    about ``sitl.home``): the mission's starts, then the spares' (None: its own grid)."""
    s = mission.sitl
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
    if count is not None and count > total:  # one network with spares: theirs after
        offsets = _with_spares(offsets, s, total, len(mission.vehicles.spares))
    return offsets


def _with_spares(
    offsets: list[tuple[float, float]] | None, s: Any, total: int, spares: int
) -> list[tuple[float, float]]:
    """The homes of the slots' vehicles, then the spares' (``sitl.spare_positions``, or a
    row ``spacing`` apart, ``2 · spacing`` south of the southernmost vehicle)."""
    if offsets is None:  # the stand-in's own grid for the slots' vehicles
        side = math.ceil(math.sqrt(total))
        offsets = [((k // side) * s.spacing, (k % side) * s.spacing) for k in range(total)]
    if s.spare_positions is not None:
        return [*offsets, *((float(p[0]), float(p[1])) for p in s.spare_positions)]
    south = min(p[0] for p in offsets) - 2.0 * s.spacing
    west = min(p[1] for p in offsets)
    return [*offsets, *((south, west + j * s.spacing) for j in range(spares))]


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
    low = faults.battery
    if low is not None and first <= low.vehicle - 1 < first + count:
        k = low.vehicle - 1 - first
        events.append({"t": 0.0, "vehicle": k, "battery_after_target": [[low.at, low.percent]]})
    return events
