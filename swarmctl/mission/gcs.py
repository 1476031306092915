"""The ``gcs:`` mission section: ground stations that see the swarm through the bridge.

Every frame of every vehicle goes to each endpoint; a ground station's frames go to the
vehicle(s) they address (``docs/operators.md``).
"""

from __future__ import annotations

from pydantic import field_validator

from swarmctl.link.endpoint import Endpoint, EndpointError
from swarmctl.mission.flight import SigningSpec
from swarmctl.mission.schema_base import Section

#: The endpoint kinds a ground station can be reached by (``tcpin``: we listen).
GCS_KINDS = ("udpout", "udpin", "tcp", "tcpin")


class GcsSpec(Section):
    """Where the ground stations are, and how their frames are signed."""

    #: ``udpout:HOST:PORT`` (a QGroundControl listening on 14550), ``udpin:HOST:PORT``
    #: (we listen; whoever sends gets the traffic), ``tcp:HOST:PORT`` (we connect),
    #: ``tcpin:HOST:PORT`` (we listen; every client gets the traffic).
    endpoints: list[str]
    #: The ground stations' own key. With one, every frame to them is re-signed with it
    #: and every frame from them must carry it; without, frames to them are passed as
    #: they are (a ground station without a key ignores a signature).
    signing: SigningSpec | None = None
    #: Let frames from a ground station that are not signed with ``signing`` (a local
    #: QGroundControl has no key) reach a signed network, re-signed with its key.
    #: False: such a frame never reaches a signed network (counted and dropped).
    allow_unsigned: bool = False

    @field_validator("endpoints")
    @classmethod
    def _endpoints(cls, urls: list[str]) -> list[str]:
        if not urls:
            raise ValueError("list at least one ground-station endpoint")
        for url in urls:
            parse_gcs_endpoint(url)
        if len(set(urls)) != len(urls):
            raise ValueError("an endpoint is listed twice")
        return urls


def parse_gcs_endpoint(url: str) -> Endpoint:
    """A ground-station endpoint; ValueError names the forms allowed."""
    kind = url.partition(":")[0]
    if kind not in GCS_KINDS:
        raise ValueError(f"{url!r}: a ground station is reached by {', '.join(GCS_KINDS)}")
    text = "tcp" + url[len(kind) :] if kind == "tcpin" else url
    try:
        ep = Endpoint.parse(text)
    except EndpointError as exc:
        msg = str(exc).replace("tcp:", "tcpin:") if kind == "tcpin" else str(exc)
        raise ValueError(msg) from None
    return Endpoint("tcpin", ep.host, ep.port) if kind == "tcpin" else ep
