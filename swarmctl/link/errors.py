"""One error type per way a vehicle link can fail."""

from __future__ import annotations


class LinkError(Exception):
    """Base of every vehicle-link failure."""


class EndpointError(LinkError, ValueError):
    """A connection string that cannot be used (``udpin:HOST:PORT`` …)."""


class DuplicateSystemId(LinkError):
    """Two vehicles answer with one system id on one link: their telemetry would mix."""


class CommandTimeout(LinkError):
    """No COMMAND_ACK after all retries."""


class CommandRejected(LinkError):
    """The vehicle answered a command with something other than ACCEPTED."""

    def __init__(self, command: int, result: int, what: str) -> None:
        self.command = command
        self.result = result
        super().__init__(f"{what}: command {command} answered with result {result}")


class ModeTimeout(LinkError):
    """A mode change was accepted but the HEARTBEAT never showed the mode."""


class UnknownAutopilot(LinkError):
    """The HEARTBEAT names an autopilot we have no dialect for."""
