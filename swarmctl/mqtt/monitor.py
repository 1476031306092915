"""``swarmctl monitor``: a second operator's live view, built only from MQTT.

It subscribes to the bridge's whole topic tree and rebuilds the same
:class:`~swarmctl.fly.events.FlightStatus` and event list the bridge's own terminal
view shows, so both operators see one picture. It reads both payload schemas (told
apart by each message's ``schema`` field): schema 1's per-vehicle topics and schema 2's
whole swarm in the swarm message give the same table.
"""

from __future__ import annotations

import json
from typing import Any

from swarmctl.fly.events import Event, FlightStatus
from swarmctl.mqtt import payloads
from swarmctl.mqtt.topics import Topics


class MonitorState:
    def __init__(self, prefix: str) -> None:
        self.topics = Topics(prefix)
        self.status = FlightStatus(prefix.rsplit("/", 1)[-1])
        self.events: list[Event] = []
        self.acks: list[dict[str, Any]] = []
        self.bridge: str = "unknown"  # online / offline / unknown
        self.bad = 0  # payloads that could not be read

    def apply(self, topic: str, payload: bytes) -> None:
        """Fold one message into the view; unreadable payloads are counted, not fatal."""
        try:
            data = json.loads(payload)
            self._apply(topic, data)
        except (ValueError, KeyError, TypeError, AttributeError):
            self.bad += 1

    def _apply(self, topic: str, data: dict[str, Any]) -> None:
        t = self.topics
        if topic == t.status:
            self.bridge = data["state"]
        elif topic == t.swarm:
            st = self.status
            st.mission = data.get("mission", st.mission)
            st.phase = data["phase"]
            st.t = data.get("t")
            st.formation_error = data.get("formation_error")
            st.min_separation = data.get("min_separation")
            st.leader = tuple(data["leader"]) if data.get("leader") else None
            st.ticks = data.get("ticks", st.ticks)
            if data.get("schema", 1) >= 2:  # every vehicle's telemetry is in this message
                st.vehicles = payloads.vehicles_from_v2(data)
        elif topic.startswith(f"{t.prefix}/vehicles/"):
            v = payloads.vehicle_from(data)
            rows = {r.id: r for r in self.status.vehicles}
            rows[v.id] = v
            self.status.vehicles = sorted(
                rows.values(), key=lambda r: (r.slot, r.network or "", r.sysid)
            )
        elif topic == t.events:
            self.events.append(payloads.event_from(data))
        elif topic == t.ack:
            self.acks.append(data)


async def run_monitor(
    client_args: dict[str, Any],
    prefix: str,
    on_message=None,
    until_offline: bool = False,
    state: MonitorState | None = None,
) -> MonitorState:
    """Follow ``prefix`` until cancelled (or until the bridge goes offline after online)."""
    import aiomqtt

    state = state or MonitorState(prefix)
    seen_online = False
    async with aiomqtt.Client(**client_args) as client:
        await client.subscribe(state.topics.everything, qos=1)
        async for message in client.messages:
            topic = str(message.topic)
            payload = bytes(message.payload or b"")
            state.apply(topic, payload)
            if on_message is not None:
                on_message(topic, payload)
            seen_online |= state.bridge == "online"
            if until_offline and seen_online and state.bridge == "offline":
                return state
    return state
