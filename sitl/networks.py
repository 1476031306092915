"""Several MAVLink networks: K stand-ins, each with its own ports and system-id space.

A MAVLink system id is one byte, so one network holds at most 254 vehicles (255 is
kept for ground stations); larger shows fly several networks. Network ``j`` (0-based)
is one :class:`~swarmctl_sitl.server.Sitl` built from the common configuration by
:func:`network_config`:

- every port of network 0's configuration (``api_port``, ``gcs_port``, ``api_bind``,
  ``gcs_bind``, ``ardupilot_port``, ``shared_port``, ``shared_bind``, ``tcp_port``) is
  shifted by ``j × stride``; a port 0 (none, or ephemeral) stays 0;
- the default stride (:func:`default_stride`) is 1 for the ``shared`` layout (network
  ``j`` sends to ``shared_port + j``), 1000 for PX4's per-vehicle ports (network ``j``'s
  vehicle ``i`` sends its API link to ``api_port + 1000 j + i`` and its GCS link to
  ``gcs_port + 1000 j``) and ``ardupilot_step × count`` for ArduPilot (the networks'
  vehicles continue one another's ports: vehicle ``i`` of network ``j`` sends to
  ``ardupilot_port + ardupilot_step (j · count + i)``);
- the system ids are the same in every network (``sysids``, default 1..N);
- network ``j``'s grid of homes lies north of network ``j - 1``'s (the next block of
  rows, ``ceil(sqrt(count)) × spacing`` metres further north), so that the vehicles of
  all networks stand on one grid and no two share a home;
- its random seed is ``seed + j``.

In one event loop::

    async with SitlNetworks(SitlConfig(count=250, layout="shared"), networks=4) as nets:
        nets[0].by_sysid[1]  # network 0's vehicle with system id 1 (sends to 14550)
        nets[3].by_sysid[1]  # network 3's (sends to 14553)
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from dataclasses import replace

import pymap3d

from swarmctl_sitl.autopilots import AUTOPILOTS
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

#: The ports of a configuration that move with the network (0 stays 0).
PORT_FIELDS = (
    "api_port",
    "gcs_port",
    "api_bind",
    "gcs_bind",
    "ardupilot_port",
    "shared_port",
    "shared_bind",
    "tcp_port",
)


def default_stride(cfg: SitlConfig) -> int:
    """Ports between network j and j + 1 (see the module docstring)."""
    if cfg.layout == "shared":
        return 1
    return AUTOPILOTS[cfg.autopilot]().network_stride(cfg)


def network_config(cfg: SitlConfig, j: int, stride: int | None = None) -> SitlConfig:
    """The configuration of network ``j``: ``cfg`` with its ports, homes and seed moved."""
    if j == 0:
        return cfg
    step = j * (default_stride(cfg) if stride is None else stride)
    ports = {}
    for name in PORT_FIELDS:
        port = getattr(cfg, name)
        if port:  # None (no TCP) and 0 (none / ephemeral) stay as they are
            if not 0 < port + step < 65536:
                raise ValueError(f"network {j}: {name} {port} + {step} is not a port")
            ports[name] = port + step
    side = math.ceil(math.sqrt(cfg.count))
    north = j * side * cfg.spacing
    lat, lon, alt = pymap3d.ned2geodetic(north, 0.0, 0.0, *cfg.home)
    return replace(cfg, **ports, home=(float(lat), float(lon), float(alt)), seed=cfg.seed + j)


def ports(cfg: SitlConfig) -> set[int]:
    """Every fixed port one network binds or sends to (ephemeral ones left out)."""
    n = range(cfg.count)
    out: set[int] = set()
    if cfg.layout == "shared":
        out |= {cfg.shared_port} | ({cfg.shared_bind} if cfg.shared_bind else set())
    else:
        ap = AUTOPILOTS[cfg.autopilot]()
        for i in n:
            for _name, bind, remote in ap.udp_links(cfg, i):
                out |= {remote} | ({bind} if bind else set())
    if cfg.tcp_port:
        out.add(cfg.tcp_port)
    return out


def network_configs(cfg: SitlConfig, networks: int, stride: int | None = None) -> list[SitlConfig]:
    """The configurations of networks 0 .. ``networks`` - 1; refuses ports two share."""
    if networks < 1:
        raise ValueError("at least one network")
    configs = [network_config(cfg, j, stride) for j in range(networks)]
    used = [ports(c) for c in configs]
    for j in range(networks):
        for k in range(j):
            common = used[j] & used[k]
            if common:
                raise ValueError(
                    f"networks {k} and {j} would share ports ({min(common)}, ...):"
                    " choose a larger stride (--network-stride)"
                )
    return configs


class SitlNetworks:
    """K networks of ``cfg.count`` vehicles each, in this process's event loop.

    ``async with SitlNetworks(cfg, networks=K) as nets:`` starts every network (or
    ``await start()`` / ``await stop()``); ``nets[j]`` (or ``nets.sitls[j]``) is network
    ``j``'s :class:`Sitl`, ``nets.configs[j]`` its configuration (its ports).
    ``configs`` may also be given directly (one per network) instead of ``networks``.
    """

    def __init__(
        self,
        cfg: SitlConfig | None = None,
        networks: int = 1,
        stride: int | None = None,
        *,
        configs: list[SitlConfig] | None = None,
    ) -> None:
        if configs is None:
            if cfg is None:
                raise ValueError("a SitlConfig or the configs of every network")
            configs = network_configs(cfg, networks, stride)
        self.configs = list(configs)
        self.sitls = [Sitl(c) for c in self.configs]

    def __getitem__(self, j: int) -> Sitl:
        return self.sitls[j]

    def __len__(self) -> int:
        return len(self.sitls)

    def __iter__(self) -> Iterator[Sitl]:
        return iter(self.sitls)

    async def __aenter__(self) -> SitlNetworks:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        started: list[Sitl] = []
        try:
            for sitl in self.sitls:
                await sitl.start()
                started.append(sitl)
        except BaseException:
            await asyncio.gather(*(s.stop() for s in started), return_exceptions=True)
            raise

    async def stop(self) -> None:
        for sitl in self.sitls:
            await sitl.stop()

    @property
    def vehicles(self) -> list:
        """Every vehicle of every network (network 0's first)."""
        return [v for s in self.sitls for v in s.vehicles]

    def counters(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for s in self.sitls:
            for k, val in s.counters().items():
                total[k] = total.get(k, 0) + val
        return total
