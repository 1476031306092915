"""Operator commands: validated like mission files, then handed to the flight.

A command is one JSON object on ``<prefix>/cmd``::

    {"id": "c1", "command": "pause"}
    {"id": "c2", "command": "move_leader", "waypoints": [[40, 0], [40, 30]], "speed": 2}
    {"id": "c3", "command": "move_leader", "velocity": [1.0, 0.0]}
    {"id": "c4", "command": "set_formation", "formation": {"shape": "line", "count": 4, "spacing": 6}}
    {"id": "c5", "command": "retire", "sysid": 3}

Anything malformed or unknown is rejected with a reason and changes nothing.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, PositiveFloat, ValidationError, model_validator

from swarmctl.mission.load import _field_path, _message
from swarmctl.mission.schema import FormationSpec
from swarmctl.mission.schema_base import Section

if TYPE_CHECKING:
    from swarmctl.fly.port import FlightPort

NorthEast = Annotated[list[float], Field(min_length=2, max_length=2)]
COMMANDS = ("pause", "resume", "land", "rtl", "abort", "move_leader", "set_formation", "retire")


class Command(Section):
    id: Annotated[str, Field(min_length=1, max_length=128)]
    command: Literal[COMMANDS]  # type: ignore[valid-type]
    waypoints: Annotated[list[NorthEast], Field(min_length=1, max_length=1000)] | None = None
    velocity: NorthEast | None = None
    speed: PositiveFloat | None = None
    formation: FormationSpec | None = None
    #: ``retire``: the vehicle's name (its system id, or "net:sysid").
    sysid: int | Annotated[str, Field(min_length=1, max_length=32)] | None = None

    @model_validator(mode="after")
    def _arguments(self) -> Command:
        c = self.command
        if c == "move_leader":
            if (self.waypoints is None) == (self.velocity is None):
                raise ValueError("move_leader needs either 'waypoints' or 'velocity'")
        elif self.waypoints is not None or self.velocity is not None or self.speed is not None:
            raise ValueError(f"{c} takes no waypoints, velocity or speed")
        if c == "set_formation" and self.formation is None:
            raise ValueError("set_formation needs a 'formation'")
        if c != "set_formation" and self.formation is not None:
            raise ValueError(f"{c} takes no formation")
        if (c == "retire") != (self.sysid is not None):
            raise ValueError("retire needs a 'sysid'" if c == "retire" else f"{c} takes no sysid")
        return self


class Rejected(Exception):
    """A command that cannot be used; ``id`` is echoed in the acknowledgement if known."""

    def __init__(self, reason: str, command_id: str | None = None, command: str | None = None):
        self.reason = reason
        self.command_id = command_id
        self.command = command
        super().__init__(reason)


def parse_command(payload: bytes) -> Command:
    try:
        data: Any = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Rejected(f"not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise Rejected("a command is a JSON object")
    cid = data.get("id") if isinstance(data.get("id"), str) else None
    name = data.get("command") if isinstance(data.get("command"), str) else None
    try:
        return Command.model_validate(data)
    except ValidationError as exc:
        reasons = "; ".join(f"{_field_path(e['loc'])}: {_message(e)}" for e in exc.errors())
        raise Rejected(reasons, cid, name) from None


def dispatch(port: FlightPort, cmd: Command) -> tuple[bool, str]:
    """Carry out ``cmd`` through the flight's port: (accepted, reason)."""
    c = cmd.command
    if c == "pause":
        return port.pause()
    if c == "resume":
        return port.resume()
    if c == "land":
        return port.land()
    if c == "rtl":
        return port.return_to_launch()
    if c == "abort":
        return port.abort()
    if c == "move_leader":
        return port.move_leader(cmd.waypoints, cmd.velocity, cmd.speed)
    if c == "retire":
        return port.retire(cmd.sysid)
    try:
        formation = cmd.formation.build()
    except ValueError as exc:
        return False, f"formation: {exc}"
    return port.change_formation(formation)
