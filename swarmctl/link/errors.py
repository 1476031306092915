"""One error type per way a vehicle link can fail."""

from __future__ import annotations

import errno
import re
import socket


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


class TakeoffFailed(LinkError, TimeoutError):
    """A take-off that did not reach its altitude (a TimeoutError, as it always was)."""


class UnknownAutopilot(LinkError):
    """The HEARTBEAT names an autopilot we have no dialect for."""


class LinkOpenError(LinkError):
    """A link that cannot be opened: one line naming the link and the reason.

    ``udpin:127.0.0.1:14550: port 14550 is in use by another program``. ``endpoint`` is
    the connection string, ``reason`` the part after it.
    """

    def __init__(self, endpoint: object, reason: str) -> None:
        self.endpoint = str(endpoint)
        self.reason = reason
        super().__init__(f"{self.endpoint}: {reason}")

    @classmethod
    def because(cls, endpoint: object, exc: BaseException) -> LinkOpenError:
        """The error for ``endpoint`` (an Endpoint) failing to open with ``exc``."""
        return cls(endpoint, open_failure_reason(endpoint, exc))


def open_failure_reason(endpoint: object, exc: BaseException) -> str:
    """A short reason, in words, why opening ``endpoint`` (an Endpoint) raised ``exc``."""
    kind = getattr(endpoint, "kind", "")
    host = getattr(endpoint, "host", "")
    port = getattr(endpoint, "port", 0)
    if isinstance(exc, socket.gaierror):
        return f"host {host} does not resolve"
    if isinstance(exc, ImportError):
        name = "pyserial" if exc.name == "serial" else exc.name or "a module it needs"
        return f"{name} is not installed"
    code = getattr(exc, "errno", None)
    if code is None:  # asyncio's "Multiple exceptions: [Errno 111] ..., [Errno 111] ..."
        codes = {int(c) for c in re.findall(r"\[Errno (\d+)\]", str(exc))}
        code = codes.pop() if len(codes) == 1 else None
    if kind == "serial":
        words = {
            errno.ENOENT: "no such device",
            errno.ENODEV: "no such device",
            errno.ENXIO: "no such device",
            errno.EACCES: "permission denied (is the user in the dialout group?)",
            errno.EPERM: "permission denied (is the user in the dialout group?)",
            errno.EBUSY: "the device is in use by another program",
            errno.EAGAIN: "the device is in use by another program",
        }
    else:
        words = {
            errno.EADDRINUSE: f"port {port} is in use by another program",
            errno.EACCES: f"permission denied for port {port}",
            errno.EPERM: f"permission denied for port {port}",
            errno.EADDRNOTAVAIL: f"{host} is not an address of this machine",
            errno.ECONNREFUSED: "connection refused",
            errno.EHOSTUNREACH: f"host {host} is unreachable",
            errno.ENETUNREACH: f"host {host} is unreachable",
            errno.ETIMEDOUT: "connection timed out",
        }
    if code in words:
        return words[code]
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return " ".join(str(text).split())  # one line
