"""The ``rtk:`` mission section: RTCM 3 corrections for every vehicle of every network.

::

    rtk:
      source: ntrip://caster.example.net:2101/MOUNT1   # or tcp:HOST:PORT, serial:DEVICE[:BAUD]
      username: pilot
      password_env: NTRIP_PASSWORD
      rate_limit: 2000      # bytes/s of corrections on each link
      stale_after: 5        # s without a good frame: the source is lost

``swarmctl fly --rtk SOURCE`` gives the same section from the command line
(:func:`rtk_from_cli`). The operators' guide: ``docs/operators-rtk.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, field_validator, model_validator

from swarmctl.mission.schema_base import Section, read_secret

#: The forms ``rtk.source`` takes (the error message lists them).
SOURCE_FORMS = "tcp:HOST:PORT, serial:DEVICE[:BAUD] or ntrip://[USER@]HOST[:PORT]/MOUNTPOINT"
#: A base station's serial line when the source names no baud rate: u-blox, Septentrio
#: and Emlid bases are set up for it in most RTK guides (the u-blox factory 38400 is
#: too slow for four constellations of MSM at 1 Hz).
DEFAULT_BAUD = 115200
#: The registered NTRIP port.
NTRIP_PORT = 2101
#: Where ``--rtk ntrip://USER@...`` reads the caster password from.
CLI_PASSWORD_ENV = "SWARMCTL_NTRIP_PASSWORD"

_TCP = re.compile(r"^tcp:(?P<host>\[[^\]]+\]|[^:/\s]+):(?P<port>\d{1,5})$")
_NTRIP = re.compile(
    r"^ntrip://(?:(?P<user>[^@:/\s]+)@)?(?P<host>\[[^\]]+\]|[^:/@\s]+)"
    r"(?::(?P<port>\d{1,5}))?/(?P<mount>[^/\s?#]+)$"
)


@dataclass(frozen=True)
class Source:
    """A parsed ``rtk.source``."""

    kind: Literal["tcp", "serial", "ntrip"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD
    mountpoint: str = ""
    user: str | None = None

    def __str__(self) -> str:
        """As the operator wrote it, without secrets (for the live view and the log)."""
        if self.kind == "tcp":
            return f"tcp:{self.host}:{self.port}"
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        user = f"{self.user}@" if self.user else ""
        return f"ntrip://{user}{self.host}:{self.port}/{self.mountpoint}"


def parse_source(text: str) -> Source:
    """``rtk.source`` → :class:`Source`; ValueError says which forms are allowed."""
    text = text.strip()
    if m := _TCP.match(text):
        return Source("tcp", host=m["host"].strip("[]"), port=_port(m["port"], text))
    if text.startswith("ntrip://"):
        if re.match(r"^ntrip://[^@/]*:[^@/]*@", text):
            raise ValueError(
                "no password in the NTRIP address: give 'password_file' or 'password_env' "
                f"(--rtk reads ${CLI_PASSWORD_ENV})"
            )
        if m := _NTRIP.match(text):
            port = _port(m["port"], text) if m["port"] else NTRIP_PORT
            return Source(
                "ntrip",
                host=m["host"].strip("[]"),
                port=port,
                mountpoint=m["mount"],
                user=m["user"],
            )
        raise ValueError(f"{text!r}: an NTRIP source is ntrip://[USER@]HOST[:PORT]/MOUNTPOINT")
    if text.startswith("serial:"):
        device, _, baud = text[len("serial:") :].rpartition(":")
        if not device or not baud.isdigit():  # no baud rate given (COM3, /dev/ttyACM0)
            device, baud = text[len("serial:") :], str(DEFAULT_BAUD)
        if not device or any(c.isspace() for c in device):
            raise ValueError(f"{text!r}: a serial source is serial:DEVICE[:BAUD]")
        rate = int(baud)
        if not 300 <= rate <= 4_000_000:
            raise ValueError(f"{text!r}: baud rate {rate} is not a serial line's")
        return Source("serial", device=device, baud=rate)
    raise ValueError(f"{text!r} is not an RTCM source: use {SOURCE_FORMS}")


def _port(digits: str, text: str) -> int:
    port = int(digits)
    if not 1 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} is not 1..65535")
    return port


class GgaSpec(Section):
    """Where the swarm is, for a VRS caster that builds its corrections for a position
    (it asks for an NMEA GGA sentence); one fixed position for the whole swarm."""

    lat: Annotated[float, Field(ge=-90, le=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]
    #: Metres above mean sea level.
    alt: float = 0.0
    #: Seconds between GGA sentences (casters want one every 10-60 s).
    interval: Annotated[int, Field(ge=1, le=600)] = 10


class RtkSpec(Section):
    #: An NTRIP address may carry a password by mistake: errors never echo the input.
    model_config = ConfigDict(hide_input_in_errors=True)

    #: ``tcp:HOST:PORT``, ``serial:DEVICE[:BAUD]`` or ``ntrip://[USER@]HOST[:PORT]/MOUNTPOINT``.
    source: str
    #: The NTRIP caster's user (also ``ntrip://USER@...``); the password from a file or
    #: an environment variable, never in the mission (as ``mqtt:``).
    username: str | None = None
    password_file: str | None = None
    password_env: str | None = None
    #: Bytes/s of corrections at most on each link. 2000 leaves a 57.6 kbit/s SiK
    #: telemetry radio (about 5 kB/s of payload) more than half for control traffic, and
    #: carries a three-constellation MSM4 base at 1 Hz (about 1.2 kB/s with the MAVLink
    #: framing). Frames over it are dropped, observations last (docs/operators-rtk.md).
    rate_limit: Annotated[float, Field(gt=0)] = 2000.0
    #: Seconds without a good frame after which the source is lost (an event; the
    #: vehicles' receivers hold their RTK fix some seconds longer on their own).
    stale_after: Annotated[float, Field(gt=0)] = 5.0
    #: First wait (s) before reconnecting a lost source; doubles up to ``reconnect_max``.
    reconnect_min: Annotated[float, Field(gt=0)] = 1.0
    reconnect_max: Annotated[float, Field(gt=0)] = 30.0
    #: Hz of GPS_RAW_INT asked of each vehicle, so the views show how many have their RTK
    #: fix (the bridge otherwise turns it off); 0: not asked (a large swarm on a thin
    #: radio: about 50 bytes per vehicle each time).
    fix_rate: Annotated[float, Field(ge=0, le=10)] = 1.0
    #: The swarm's position for a VRS caster (NTRIP only).
    gga: GgaSpec | None = None

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        parse_source(value)  # ValueError: which forms are allowed
        return value.strip()

    @model_validator(mode="after")
    def _credentials(self) -> RtkSpec:
        if self.password_file is not None and self.password_env is not None:
            raise ValueError("give either 'password_file' or 'password_env', not both")
        src = parse_source(self.source)
        if src.kind != "ntrip" and (
            self.username or self.password_file or self.password_env or self.gga
        ):
            raise ValueError("username, password and gga are for an ntrip:// source only")
        if src.user and self.username and src.user != self.username:
            raise ValueError(
                f"two users: {src.user!r} in the source, {self.username!r} in username"
            )
        if (self.password_file or self.password_env) and self.user is None:
            raise ValueError("a password needs a 'username' (or ntrip://USER@...)")
        if self.reconnect_max < self.reconnect_min:
            raise ValueError("reconnect_max must not be below reconnect_min")
        return self

    @property
    def parsed(self) -> Source:
        return parse_source(self.source)

    @property
    def user(self) -> str | None:
        return self.username or parse_source(self.source).user

    def password(self, base: Path | None = None) -> str | None:
        """The caster password; ValueError names where it should have come from."""
        return read_secret(self.password_file, self.password_env, base)


def rtk_from_cli(text: str) -> RtkSpec:
    """``swarmctl fly --rtk SOURCE``: the section with its defaults; an NTRIP user in the
    address (``ntrip://USER@HOST/MOUNT``) takes the password from
    ``$SWARMCTL_NTRIP_PASSWORD``. ValueError (pydantic's) for a malformed source."""
    src = parse_source(text)
    env = CLI_PASSWORD_ENV if src.kind == "ntrip" and src.user else None
    return RtkSpec(source=text, password_env=env)
