"""One error type per way a flight can end before it flies."""

from __future__ import annotations


class FlightError(Exception):
    """Base of every flight failure; the message is what the operator reads."""


class MissingVehicles(FlightError):
    """Not every expected vehicle was heard within the connect timeout."""


class WrongAutopilot(FlightError):
    """A vehicle's HEARTBEAT names another autopilot than the mission expects."""


class PreflightFailed(FlightError):
    """Pre-flight checks or arming failed; ``problems`` lists ``(sysid, what)``.

    Raised before anything was armed, or by arming after the vehicles that armed were
    disarmed on the ground (a vehicle that would not disarm is one of the problems)."""

    def __init__(self, problems: list[tuple[int, str]]) -> None:
        self.problems = problems or [(0, "unknown (no check named a reason)")]
        lines = [f"vehicle {sysid}: {what}" for sysid, what in self.problems]
        super().__init__("pre-flight checks failed:\n  " + "\n  ".join(lines))


class Aborted(FlightError):
    """The operator aborted (Ctrl-C, SIGTERM)."""


class LinkBudgetTooSmall(FlightError):
    """A connection's budget cannot carry even the floors (4 Hz setpoints, 2 Hz
    positions): refused before any command, the budget and the need named
    (``swarmctl fly`` exits 2, as for a mission it cannot fly)."""
