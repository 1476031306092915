"""Connection strings, as pymavlink and MAVProxy users write them."""

from __future__ import annotations

from dataclasses import dataclass

from swarmctl.link.errors import EndpointError

KINDS = ("udpin", "udpout")


@dataclass(frozen=True)
class Endpoint:
    """``udpin:HOST:PORT`` listens (vehicles send to us, as PX4's 14540 + i);
    ``udpout:HOST:PORT`` sends to a vehicle that listens there."""

    kind: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> Endpoint:
        parts = text.split(":")
        if len(parts) != 3 or parts[0] not in KINDS:
            raise EndpointError(
                f"{text!r}: expected one of {', '.join(k + ':HOST:PORT' for k in KINDS)}"
            )
        kind, host, port = parts
        try:
            number = int(port)
        except ValueError:
            raise EndpointError(f"{text!r}: port {port!r} is not a number") from None
        if not 0 <= number <= 65535:
            raise EndpointError(f"{text!r}: port {number} is out of range")
        return cls(kind, host or "127.0.0.1", number)

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"
