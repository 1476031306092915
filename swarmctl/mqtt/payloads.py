"""The JSON payloads, built from the flight's status and events (and read back)."""

from __future__ import annotations

import json
import math
import time
from typing import Any

from swarmctl.fly.events import Event, FlightStatus, VehicleStatus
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


def status_payload(state: str, mission: str, **extra: Any) -> bytes:
    return encode(
        {"schema": SCHEMA, "state": state, "mission": mission, "wall": time.time(), **extra}
    )


def swarm_payload(status: FlightStatus, commanded: list[int]) -> bytes:
    return encode(
        {
            "schema": SCHEMA,
            "mission": status.mission,
            "phase": status.phase,
            "t": status.t,
            "formation_error": status.formation_error,
            "min_separation": status.min_separation,
            "leader": status.leader,
            "vehicles": [v.sysid for v in status.vehicles],
            "commanded": commanded,
            "ticks": status.ticks,
            "wall": time.time(),
        }
    )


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
)


def vehicle_payload(v: VehicleStatus, t: float | None) -> bytes:
    body = {"schema": SCHEMA, **{k: getattr(v, k) for k in VEHICLE_FIELDS}}
    return encode({**body, "t": t, "wall": time.time()})


def event_payload(e: Event) -> bytes:
    return encode({"schema": SCHEMA, **e.to_dict()})


def ack_payload(
    command_id: str | None, command: str | None, accepted: bool, reason: str, t
) -> bytes:
    return encode(
        {
            "schema": SCHEMA,
            "id": command_id,
            "command": command,
            "accepted": accepted,
            "reason": reason,
            "t": t,
            "wall": time.time(),
        }
    )


def vehicle_from(payload: dict[str, Any]) -> VehicleStatus:
    """A VehicleStatus read back from its payload (for the monitor)."""
    v = VehicleStatus(payload["sysid"], payload.get("slot", 0))
    for k in VEHICLE_FIELDS[2:]:
        value = payload.get(k)
        setattr(v, k, tuple(value) if isinstance(value, list) else value)
    return v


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
