"""Which vehicle a ground station's frame goes to, and how each frame is signed on the way.

Pure: no sockets, no asyncio. :class:`Router` takes a checked frame and what is known of
the networks (the system ids heard on each, each one's signing key, the vehicles the
bridge commands) and answers what to send where, counting every frame it refuses.

Routing is mavlink-router's: a frame whose message has a ``target_system`` goes to the
vehicles with that system id (on every network that has one: ids are unique only within
a network); 0, or a message without a target (a HEARTBEAT), goes to every vehicle.

Signing (``docs/operators.md``):

- to a ground station: re-signed with the ground stations' key when the ``gcs:`` section
  has one, else passed as the vehicle sent it (a ground station without a key ignores a
  signature);
- from a ground station: with a key, a frame must carry a valid, fresh signature of it
  (else counted and dropped); without one every frame is unverified. A verified frame,
  or an unverified one where ``allow_unsigned`` says so, goes to a signed network
  re-signed with that network's key (a link id of its own, so the vehicle keeps its
  replay state apart from the bridge's), and to an unsigned network without a
  signature. An unverified frame never reaches a signed network otherwise.

Two things are never forwarded to the vehicles: frames from a ground station that carry
the system id of a vehicle (a loop: a router on the ground-station side echoing the
vehicles' own traffic back), and setpoints to a vehicle the bridge is flying (a second
source of setpoints would fight the formation controller; a ground station that wants
the vehicle takes it over by changing its mode, and the bridge lets it go).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link import codec

#: The link id of the frames we re-sign for a signed network (the bridge's own are 2).
FORWARD_LINK_ID = 3
#: The link id of the frames we re-sign for the ground stations.
GCS_LINK_ID = 4
#: Setpoint streams: only one source may fly a vehicle at a time.
SETPOINT_IDS = frozenset(
    {
        M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
        M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
    }
)


@dataclass
class ForwardCounters:
    """What forwarding did, frame by frame (reported as ``status.interfaces["gcs"]``)."""

    #: Vehicle frames sent to the ground stations (each frame once, whatever the count
    #: of endpoints).
    to_gcs: int = 0
    #: Well-formed frames received from the ground stations.
    from_gcs: int = 0
    #: Of those, sent on to at least one vehicle.
    routed: int = 0
    #: Addressed to a vehicle nobody has heard.
    no_route: int = 0
    #: Not signed with the ground stations' key (a key is set): none, another key,
    #: forged, or a replay; dropped.
    rejected_signature: int = 0
    #: Unverified frames kept from a signed network (``allow_unsigned`` is off).
    refused_unsigned: int = 0
    #: Carrying a vehicle's own system id (a loop), dropped.
    looped: int = 0
    #: Setpoints to a vehicle the bridge flies, dropped (``docs/operators.md``).
    contested: int = 0
    #: Stretches of bytes from a ground station that were no frame.
    garbage: int = 0
    #: Frames that could not be re-signed (MAVLink 1, an id this dialect does not know).
    unsignable: int = 0


@dataclass
class NetworkLinks:
    """What the router needs of one network, refreshed by the caller."""

    name: str
    #: Its signing key (None: unsigned).
    key: bytes | None
    #: The system ids heard on it.
    sysids: frozenset[int] = frozenset()
    #: The system ids the bridge flies now (setpoints from a ground station are dropped).
    commanded: frozenset[int] = frozenset()


@dataclass
class Send:
    """One frame for one network: to vehicle ``target``, or to all (None)."""

    network: str
    frame: bytes
    target: int | None


def target_of(m: M.MAVLink_message) -> int:
    """The system a message addresses; 0 for every system (or a message with no target)."""
    return int(getattr(m, "target_system", 0) or 0)


@dataclass
class Router:
    """Decisions for one ``gcs:`` section; see the module docstring."""

    #: The ground stations' key (None: they sign nothing we can check).
    gcs_key: bytes | None = None
    allow_unsigned: bool = False
    counters: ForwardCounters = field(default_factory=ForwardCounters)
    #: Replay state of the ground stations' signed streams.
    _gcs_state: codec.SigningState = field(default_factory=codec.SigningState)
    _to_gcs: codec.Signer | None = None
    _signers: dict[str, codec.Signer] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.gcs_key is not None:
            self._to_gcs = codec.Signer(self.gcs_key, GCS_LINK_ID)

    # --- vehicles -> ground stations ----------------------------------------------------
    def to_gcs(self, frame: bytes) -> bytes | None:
        """A vehicle's (already checked) frame as the ground stations get it."""
        if self._to_gcs is not None:
            out = codec.resigned(frame, self._to_gcs)
            if out is None:
                self.counters.unsignable += 1
                return None
        else:
            out = frame
        self.counters.to_gcs += 1
        return out

    # --- ground stations -> vehicles ----------------------------------------------------
    def from_gcs(
        self, frame: bytes, m: M.MAVLink_message, networks: Iterable[NetworkLinks]
    ) -> list[Send]:
        """Where one well-formed frame from a ground station goes (often nowhere)."""
        c = self.counters
        c.from_gcs += 1
        networks = list(networks)
        verified = False
        if self.gcs_key is not None:
            if codec.verify(frame, self.gcs_key, self._gcs_state) is not None:
                c.rejected_signature += 1
                return []
            verified = True
        src = m.get_srcSystem()
        if any(src in net.sysids for net in networks):
            c.looped += 1
            return []
        target = target_of(m)
        setpoint = m.get_msgId() in SETPOINT_IDS
        out: list[Send] = []
        heard = refused = contested = False
        for net in networks:
            if target and target not in net.sysids:
                continue
            heard = True
            if setpoint and (net.commanded if not target else target in net.commanded):
                contested = True
                continue
            if net.key is not None and not (verified or self.allow_unsigned):
                refused = True
                continue
            signed = self._for_network(frame, net)
            if signed is None:
                c.unsignable += 1
                continue
            out.append(Send(net.name, signed, target or None))
        if out:
            c.routed += 1
        elif not heard:
            c.no_route += 1
        elif contested:
            c.contested += 1
        elif refused:
            c.refused_unsigned += 1
        return out

    def _for_network(self, frame: bytes, net: NetworkLinks) -> bytes | None:
        if net.key is None:
            return codec.unsigned(frame)
        signer = self._signers.get(net.name)
        if signer is None or signer.secret_key != net.key:
            signer = self._signers[net.name] = codec.Signer(net.key, FORWARD_LINK_ID)
        return codec.resigned(frame, signer)
