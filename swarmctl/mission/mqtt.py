"""The ``mqtt:`` mission section: where the bridge publishes telemetry and takes commands."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, PositiveFloat, model_validator

from swarmctl.mission.schema_base import Section, read_secret


class TlsSpec(Section):
    #: CA certificate that signed the broker's certificate (PEM).
    ca_file: str | None = None
    #: Client certificate and key for brokers that require them.
    cert_file: str | None = None
    key_file: str | None = None
    #: Accept a broker certificate whose name does not match (testing only).
    insecure: bool = False


class MqttSpec(Section):
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 1883
    username: str | None = None
    #: The password, from a file or an environment variable (never in the mission).
    password_file: str | None = None
    password_env: str | None = None
    tls: TlsSpec | None = None
    #: Topic prefix; default ``swarmctl/<mission name>``.
    prefix: str | None = None
    client_id: str | None = None
    #: Per-vehicle telemetry and swarm state rate (Hz of wall time: what a dashboard sees).
    telemetry_rate: Annotated[float, Field(gt=0, le=50)] = 5.0
    qos: Literal[0, 1] = 0
    #: Messages kept for the broker while it is slow; beyond that telemetry is dropped.
    queue: Annotated[int, Field(ge=10)] = 2000
    keepalive: Annotated[int, Field(ge=5)] = 30
    reconnect_min: PositiveFloat = 0.5
    reconnect_max: PositiveFloat = 10.0
    #: ``schema`` in the mission: the payload schema. 1, a swarm message and one message
    #: per vehicle per interval; 2, the whole swarm's telemetry as one message of
    #: per-vehicle arrays (``docs/mqtt.md``). (Named apart from pydantic's ``schema``.)
    payload_schema: Literal[1, 2] = Field(1, alias="schema")

    @model_validator(mode="after")
    def _password(self) -> MqttSpec:
        if self.password_file is not None and self.password_env is not None:
            raise ValueError("give either 'password_file' or 'password_env', not both")
        if (self.password_file or self.password_env) and self.username is None:
            raise ValueError("a password needs a 'username'")
        if self.prefix is not None and (
            not self.prefix or "#" in self.prefix or "+" in self.prefix or self.prefix.endswith("/")
        ):
            raise ValueError("prefix must be a topic without wildcards or a trailing '/'")
        return self

    def password(self, base: Path | None = None) -> str | None:
        """The password; ValueError names where it should have come from."""
        return read_secret(self.password_file, self.password_env, base)

    def topic_prefix(self, mission_name: str) -> str:
        return self.prefix or f"swarmctl/{mission_name}"
