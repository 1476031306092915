"""Connection strings, as pymavlink and MAVProxy users write them."""

from __future__ import annotations

from dataclasses import dataclass

from swarmctl.link.errors import EndpointError

#: Each kind and the form of its string.
FORMS = {
    "udpin": "udpin:HOST:PORT",
    "udpout": "udpout:HOST:PORT",
    "tcp": "tcp:HOST:PORT",
    "serial": "serial:DEVICE:BAUD",
}
KINDS = tuple(FORMS)
#: Kinds that carry a byte stream (frames may be split across reads) rather than datagrams.
STREAM_KINDS = ("tcp", "serial")


@dataclass(frozen=True)
class Endpoint:
    """Where the vehicles are.

    - ``udpin:HOST:PORT`` listens (vehicles send to us, as PX4's 14540 + i);
    - ``udpout:HOST:PORT`` sends to a vehicle that listens there;
    - ``tcp:HOST:PORT`` connects as a TCP client (ArduPilot SITL's ``tcp:127.0.0.1:5760``);
    - ``serial:DEVICE:BAUD`` opens a serial port (``serial:/dev/ttyUSB0:57600``).

    For ``serial``, ``host`` is the device and ``port`` the baud rate (also named
    :attr:`device` and :attr:`baud`).
    """

    kind: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> Endpoint:
        if not isinstance(text, str):
            raise EndpointError(f"{text!r}: a connection string is text like udpin:HOST:PORT")
        kind, _, rest = text.partition(":")
        if kind not in FORMS:
            raise EndpointError(f"{text!r}: expected one of {', '.join(FORMS.values())}")
        parts = rest.split(":")
        if len(parts) != 2:
            if kind == "serial" and len(parts) > 2:
                raise EndpointError(
                    f"{text!r}: expected {FORMS[kind]}; the device name may not contain ':' "
                    "(use a link without one, e.g. under /dev/serial/by-id/)"
                )
            raise EndpointError(f"{text!r}: expected {FORMS[kind]}")
        where, number_text = parts
        if kind == "serial":
            if not where:
                raise EndpointError(f"{text!r}: expected {FORMS[kind]}; the device is empty")
            try:
                baud = int(number_text)
            except ValueError:
                raise EndpointError(
                    f"{text!r}: baud rate {number_text!r} is not a number"
                ) from None
            if baud <= 0:
                raise EndpointError(f"{text!r}: baud rate {baud} must be positive")
            return cls(kind, where, baud)
        try:
            number = int(number_text)
        except ValueError:
            raise EndpointError(f"{text!r}: port {number_text!r} is not a number") from None
        low = 1 if kind == "tcp" else 0  # udpin:HOST:0 binds an ephemeral port
        if not low <= number <= 65535:
            raise EndpointError(f"{text!r}: port {number} is out of range ({low}..65535)")
        return cls(kind, where or "127.0.0.1", number)

    @property
    def is_stream(self) -> bool:
        """TCP and serial carry a byte stream; UDP carries datagrams."""
        return self.kind in STREAM_KINDS

    @property
    def device(self) -> str:
        """The serial device (``serial`` only)."""
        return self.host

    @property
    def baud(self) -> int:
        """The serial baud rate (``serial`` only)."""
        return self.port

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"
