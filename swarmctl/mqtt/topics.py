"""The topic tree under one prefix (default ``swarmctl/<mission name>``).

<prefix>/status             online / offline, retained; the last will says offline
<prefix>/swarm              swarm state, retained
<prefix>/vehicles/<sysid>   per-vehicle telemetry
<prefix>/events             every flight event
<prefix>/cmd                commands in (the only topic the bridge subscribes to)
<prefix>/ack                one acknowledgement per command
"""

from __future__ import annotations

from dataclasses import dataclass

#: Version of every payload's schema (the ``schema`` field).
SCHEMA = 1


@dataclass(frozen=True)
class Topics:
    prefix: str

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def swarm(self) -> str:
        return f"{self.prefix}/swarm"

    def vehicle(self, sysid: int) -> str:
        return f"{self.prefix}/vehicles/{sysid}"

    @property
    def vehicles(self) -> str:
        return f"{self.prefix}/vehicles/+"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @property
    def command(self) -> str:
        return f"{self.prefix}/cmd"

    @property
    def ack(self) -> str:
        return f"{self.prefix}/ack"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/#"
