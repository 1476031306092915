"""The JSON payloads, built from the flight's status and events (and read back).

Schema 1 (the default) publishes a swarm message and one message per vehicle per
interval; schema 2 puts the whole swarm's telemetry in the swarm message as arrays in
slot order (:func:`swarm_payload_v2`), built column-wise and encoded once, so that a
thousand vehicles cost one message, not a thousand.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from swarmctl.fly.events import Event, FlightStatus, VehicleId, VehicleStatus
from swarmctl.mqtt.topics import SCHEMA


def _clean(value: Any) -> Any:
    """JSON-safe: tuples → lists, numpy → Python, NaN/inf → null."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if hasattr(value, "tolist"):
        return _clean(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def encode(payload: dict[str, Any]) -> bytes:
    return json.dumps(_clean(payload), separators=(",", ":"), allow_nan=False).encode()


def status_payload(state: str, mission: str, schema: int = SCHEMA, **extra: Any) -> bytes:
    return encode(
        {"schema": schema, "state": state, "mission": mission, "wall": time.time(), **extra}
    )


def _swarm_fields(status: FlightStatus, commanded: list[VehicleId], schema: int) -> dict[str, Any]:
    body = {
        "schema": schema,
        "mission": status.mission,
        "phase": status.phase,
        "t": status.t,
        "formation_error": status.formation_error,
        "min_separation": status.min_separation,
        "leader": status.leader,
        "vehicles": [v.id for v in status.vehicles],
        "commanded": commanded,
        "ticks": status.ticks,
        "wall": time.time(),
    }
    # The plan view's map, once formation control has started (absent before, so a
    # flight's swarm message reads as it always did until then).
    if status.route is not None:
        body["route"] = status.route
    if status.obstacles:
        body["obstacles"] = status.obstacles
    if status.geofence is not None:
        body["geofence"] = _clean(status.geofence)
    if status.interfaces:
        # What the plugged interfaces report ("rtk": the corrections' age and rate,
        # "gcs": forwarding's counters); absent when none reports, so a flight without
        # them publishes what it always did.
        body["interfaces"] = _clean(status.interfaces)
    body.update(heal_fields(status))
    return body


def heal_fields(status: FlightStatus) -> dict[str, Any]:
    """Issue 24's swarm fields, only in a flight that has them (a flight without spares
    or rejoins publishes what it always did): ``spares``, the spares' names (their
    ``states`` say "spare" on the ground, "joining" on the way in); ``rejoins``, the
    rejoins so far by vehicle name."""
    out: dict[str, Any] = {}
    spares = [v.id for v in status.vehicles if v.spare]
    if spares:
        out["spares"] = spares
    rejoins = {str(v.id): v.rejoins for v in status.vehicles if v.rejoins}
    if rejoins:
        out["rejoins"] = rejoins
    return out


def swarm_payload(status: FlightStatus, commanded: list[VehicleId]) -> bytes:
    return encode(_swarm_fields(status, commanded, SCHEMA))


# --- schema 2: the whole swarm in one message -----------------------------------------
#: Schema 2's per-vehicle arrays: payload key → the VehicleStatus field it holds. Every
#: array has one entry per vehicle, in slot order (entry i is vehicle ``vehicles[i]``).
V2_SCALARS = {
    "slots": "slot",
    "autopilots": "autopilot",
    "states": "state",
    "modes": "mode",
    "armed": "armed",
    "waiting": "waiting",
}
#: Numbers, rounded to these decimals (None/NaN → null).
V2_NUMBERS = {
    "link_quality": ("link_quality", 3),
    "battery": ("battery", 1),
    "errors": ("error", 3),
    "headings": ("heading", 1),  # degrees clockwise from north
}
#: Triples (n × 3), rounded per component; a missing triple is null.
V2_VECTORS = {
    "positions": ("position", (3, 3, 3)),  # north, east, up: mm
    "velocities": ("velocity", (3, 3, 3)),  # NED m/s: mm/s
    "setpoints": ("setpoint", (3, 3, 3)),
    "geodetic": ("geodetic", (7, 7, 3)),  # lat, lon: 1e-7 deg (~1 cm); alt: mm
    "targets": ("target", (3, 3, 3)),  # each vehicle's slot: north, east, up (null: layers)
}
_NAN3 = (math.nan, math.nan, math.nan)


def _numbers(values: Sequence[Any], decimals: int) -> list[float | None]:
    """Numbers (None, NaN, inf → null) rounded to ``decimals``, through one numpy array."""
    a = np.array([math.nan if x is None else x for x in values], dtype=float).round(decimals)
    out = a.tolist()
    bad = ~np.isfinite(a)
    if bad.any():
        for i in np.flatnonzero(bad).tolist():
            out[i] = None
    return out


def _vectors(values: Sequence[Any], decimals: tuple[int, int, int]) -> list[list | None]:
    """Triples as an n × 3 list, each component rounded; a missing triple is null and a
    NaN component null (as ``_clean`` does in schema 1)."""
    if not values:
        return []
    try:
        a = np.array([_NAN3 if v is None else v for v in values], dtype=float)
    except ValueError:  # not all triples: as schema 1 would (unrounded)
        return [_clean(v) for v in values]
    if a.ndim != 2 or a.shape[1] != 3:
        return [_clean(v) for v in values]
    if decimals[0] == decimals[1] == decimals[2]:
        a = a.round(decimals[0])
    else:
        for j, d in enumerate(decimals):
            a[:, j] = a[:, j].round(d)
    out = a.tolist()
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        for i in np.flatnonzero(bad).tolist():
            row = values[i]
            out[i] = None if row is None else [x if math.isfinite(x) else None for x in out[i]]
    return out


def _json_default(o: Any) -> Any:
    """numpy scalars that slipped into a status (np.bool_, np.float32, ...)."""
    if hasattr(o, "item"):
        x = o.item()
        return None if isinstance(x, float) and not math.isfinite(x) else x
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def swarm_payload_v2(status: FlightStatus, commanded: list[VehicleId]) -> bytes:
    """Schema 2: schema 1's swarm fields plus every vehicle's telemetry as arrays.

    Built column-wise (no per-vehicle dict, one numpy array per numeric column) and
    encoded once.
    """
    vs = status.vehicles
    body = _swarm_fields(status, commanded, 2)
    for key in ("t", "formation_error", "min_separation", "leader"):  # NaN → null
        body[key] = _clean(body[key])
    for key, attr in V2_SCALARS.items():
        body[key] = [getattr(v, attr) for v in vs]
    for key, (attr, decimals) in V2_NUMBERS.items():
        body[key] = _numbers([getattr(v, attr) for v in vs], decimals)
    for key, (attr, decimals) in V2_VECTORS.items():
        body[key] = _vectors([getattr(v, attr) for v in vs], decimals)
    return json.dumps(body, separators=(",", ":"), allow_nan=False, default=_json_default).encode()


VEHICLE_FIELDS = (
    "sysid",
    "slot",
    "autopilot",
    "state",
    "mode",
    "armed",
    "link_quality",
    "battery",
    "position",
    "geodetic",
    "velocity",
    "setpoint",
    "error",
    "waiting",
    # Since issue 13 (added at the end: a reader of the fields above is unaffected).
    "heading",
    "target",
)


def vehicle_payload(v: VehicleStatus, t: float | None) -> bytes:
    """Schema 1's per-vehicle message; ``sysid`` carries the vehicle's id (``v.id``)."""
    body = {"schema": SCHEMA, "sysid": v.id, **{k: getattr(v, k) for k in VEHICLE_FIELDS[1:]}}
    if v.spare:  # issue 24, only where it applies: other vehicles' messages are unchanged
        body["spare"] = True
    if v.rejoins:
        body["rejoins"] = v.rejoins
    return encode({**body, "t": t, "wall": time.time()})


def event_payload(e: Event, schema: int = SCHEMA) -> bytes:
    return encode({"schema": schema, **e.to_dict()})


def ack_payload(
    command_id: str | None,
    command: str | None,
    accepted: bool,
    reason: str,
    t,
    schema: int = SCHEMA,
) -> bytes:
    return encode(
        {
            "schema": schema,
            "id": command_id,
            "command": command,
            "accepted": accepted,
            "reason": reason,
            "t": t,
            "wall": time.time(),
        }
    )


def parse_vehicle_id(value: VehicleId) -> tuple[str | None, int]:
    """A vehicle id read back: ``3`` → (None, 3); ``"b:3"`` → ("b", 3). ValueError if neither."""
    if isinstance(value, bool):
        raise ValueError(f"not a vehicle id: {value!r}")
    if isinstance(value, int):
        return None, value
    if isinstance(value, str):
        network, sep, sysid = value.rpartition(":")
        if sysid.isdigit():
            return (network if sep else None), int(sysid)
    raise ValueError(f"not a vehicle id: {value!r}")


def vehicle_from(payload: dict[str, Any]) -> VehicleStatus:
    """A VehicleStatus read back from its payload (for the monitor)."""
    network, sysid = parse_vehicle_id(payload["sysid"])
    v = VehicleStatus(sysid, payload.get("slot", 0), network=network)
    for k in VEHICLE_FIELDS[2:]:
        value = payload.get(k)
        setattr(v, k, tuple(value) if isinstance(value, list) else value)
    v.spare, v.rejoins = bool(payload.get("spare", False)), int(payload.get("rejoins", 0))
    return v


def vehicles_from_v2(payload: dict[str, Any]) -> list[VehicleStatus]:
    """Every vehicle of a schema 2 swarm message, as the VehicleStatus rows it came from
    (a column the message lacks keeps the field's default)."""
    ids = payload["vehicles"]
    keys = {**V2_SCALARS, **{k: attr for k, (attr, _) in (V2_NUMBERS | V2_VECTORS).items()}}
    columns = {attr: payload[key] for key, attr in keys.items() if key in payload}
    slots = columns.pop("slot", range(len(ids)))
    rows = []
    for i, vid in enumerate(ids):
        network, sysid = parse_vehicle_id(vid)
        v = VehicleStatus(sysid, slots[i], network=network)
        for attr, col in columns.items():
            value = col[i]
            setattr(v, attr, tuple(value) if isinstance(value, list) else value)
        rows.append(v)
    spares, rejoins = set(map(str, payload.get("spares", []))), payload.get("rejoins", {})
    for v in rows:  # issue 24's fields, in flights that have them
        v.spare, v.rejoins = str(v.id) in spares, int(rejoins.get(str(v.id), 0))
    return rows


def event_from(payload: dict[str, Any]) -> Event:
    known = {"kind", "message", "t", "sysid", "level", "wall", "schema"}
    return Event(
        payload.get("kind", "?"),
        payload.get("message", ""),
        payload.get("t"),
        payload.get("sysid"),
        payload.get("level", "info")
        if payload.get("level") in ("info", "warning", "error")
        else "info",
        payload.get("wall", 0.0),
        {k: v for k, v in payload.items() if k not in known},
    )
