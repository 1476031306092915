"""The topic tree under one prefix (default ``swarmctl/<mission name>``).

<prefix>/status             online / offline, retained; the last will says offline
<prefix>/swarm              swarm state, retained (schema 2: with every vehicle's telemetry)
<prefix>/vehicles/<id>      per-vehicle telemetry (schema 1 only)
<prefix>/events             every flight event
<prefix>/cmd                commands in (the only topic the bridge subscribes to)
<prefix>/ack                one acknowledgement per command
"""

from __future__ import annotations

from dataclasses import dataclass

#: Version of every payload's schema (the ``schema`` field) unless the mission's
#: ``mqtt.schema`` asks for another.
SCHEMA = 1
#: The versions the bridge can publish and the monitor can read.
SCHEMAS = (1, 2)


@dataclass(frozen=True)
class Topics:
    prefix: str

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def swarm(self) -> str:
        return f"{self.prefix}/swarm"

    def vehicle(self, vehicle: int | str) -> str:
        """A vehicle's topic (schema 1 only), named by its id: ``7`` or ``"b:7"``."""
        return f"{self.prefix}/vehicles/{vehicle}"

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
