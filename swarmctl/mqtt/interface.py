"""The bridge's MQTT client, run beside a flight.

The control loop never waits on MQTT. Events go into a bounded queue without
blocking (when it is full they are dropped and counted) and wait there through a
reconnect; telemetry is a snapshot of the flight's status taken by this task at its
own rate, and the snapshots missed while disconnected are dropped and counted; and the client reconnects with
exponential backoff on its own. Commands are taken only from a fresh session
(clean start, retained command messages ignored), so a command is never replayed.

Telemetry follows ``mqtt.schema``: 1 publishes the swarm message and one message per
vehicle each interval, 2 the whole swarm in the one swarm message (and no per-vehicle
topic), which is what makes a thousand vehicles affordable.
"""

from __future__ import annotations

import asyncio
import contextlib
import ssl
from pathlib import Path

import aiomqtt

from swarmctl.fly.events import Event
from swarmctl.fly.port import FlightPort
from swarmctl.mission.mqtt import MqttSpec
from swarmctl.mqtt import payloads
from swarmctl.mqtt.commands import Rejected, dispatch, parse_command
from swarmctl.mqtt.topics import Topics

#: A publish not completed in this long means a half-dead connection: reconnect.
PUBLISH_TIMEOUT = 5.0


class MqttInterface:
    """Plugged into a flight's port: ``flight.plug(MqttInterface(flight.port, spec))``."""

    def __init__(self, port: FlightPort, spec: MqttSpec, base: Path | None = None) -> None:
        self.port = port
        self.spec = spec
        #: The payload schema (``mqtt.schema``): 2 publishes no per-vehicle topics.
        self.schema = spec.payload_schema
        self.topics = Topics(spec.topic_prefix(port.mission_name))
        self.password = spec.password(base)
        self.base = base
        self.events: asyncio.Queue[Event] = asyncio.Queue(spec.queue)
        self.connected = False
        self.counters = {
            "published": 0,
            "dropped": 0,
            "connects": 0,
            "disconnects": 0,
            "commands": 0,
            "rejected": 0,
            "ignored_retained": 0,
        }
        self._task: asyncio.Task | None = None
        self._event_ready = asyncio.Event()
        self._closing = asyncio.Event()
        self._closed = asyncio.Event()
        port.subscribe(self._on_event)

    # --- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name="mqtt")

    async def stop(self) -> None:
        """Publish the last events, the final state and 'offline' (if connected), then go.

        The publishing task does it, so nothing it already took from the queue can
        overtake the 'offline' that tells subscribers the flight is over.
        """
        if self.connected:
            self._closing.set()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._closed.wait(), 3.0)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    # --- events from the flight (never blocks) ------------------------------------------
    def _on_event(self, event: Event) -> None:
        # Events wait in the bounded queue through a reconnect (a subscriber learns what
        # happened meanwhile); telemetry snapshots missed while disconnected are counted.
        try:
            self.events.put_nowait(event)
            self._event_ready.set()
        except asyncio.QueueFull:
            self.counters["dropped"] += 1

    # --- the client ---------------------------------------------------------------------
    def _client_args(self) -> dict:
        s = self.spec
        args: dict = {
            "hostname": s.host,
            "port": s.port,
            "username": s.username,
            "password": self.password,
            "identifier": s.client_id,
            "protocol": aiomqtt.ProtocolVersion.V5,
            "clean_start": True,
            "keepalive": s.keepalive,
            "will": aiomqtt.Will(
                self.topics.status,
                payloads.status_payload(
                    "offline", self.port.mission_name, self.schema, reason="connection lost"
                ),
                qos=1,
                retain=True,
            ),
        }
        if s.tls is not None:
            args["tls_context"] = self._tls_context()
            args["tls_insecure"] = s.tls.insecure
        return args

    def _path(self, name: str | None) -> str | None:
        if name is None:
            return None
        p = Path(name)
        return str(p if p.is_absolute() or self.base is None else self.base / p)

    def _tls_context(self) -> ssl.SSLContext:
        t = self.spec.tls
        ctx = ssl.create_default_context(cafile=self._path(t.ca_file))
        if t.cert_file is not None:
            ctx.load_cert_chain(self._path(t.cert_file), self._path(t.key_file))
        if t.insecure:
            ctx.check_hostname = False
        return ctx

    async def _run(self) -> None:
        backoff = self.spec.reconnect_min
        while True:
            try:
                async with aiomqtt.Client(**self._client_args()) as client:
                    await client.subscribe(self.topics.command, qos=1)
                    await client.publish(
                        self.topics.status,
                        payloads.status_payload("online", self.port.mission_name, self.schema),
                        qos=1,
                        retain=True,
                        timeout=PUBLISH_TIMEOUT,
                    )
                    self.connected = True
                    self.counters["connects"] += 1
                    backoff = self.spec.reconnect_min
                    self.port.note("mqtt", f"MQTT connected to {self.spec.host}:{self.spec.port}")
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._publish_loop(client))
                        tg.create_task(self._command_loop(client))
            except* aiomqtt.MqttError as group:
                exc = group.exceptions[0]
                if self.connected:
                    self.counters["disconnects"] += 1
                    self.connected = False
                    self.port.note(
                        "mqtt", f"MQTT connection lost ({exc}); reconnecting", level="warning"
                    )
            finally:
                self.connected = False
            down_since = asyncio.get_running_loop().time()
            await asyncio.sleep(backoff)
            if self.counters["connects"]:
                missed = (asyncio.get_running_loop().time() - down_since) * self.spec.telemetry_rate
                self.counters["dropped"] += round(missed) * self._messages_per_snapshot()
            backoff = min(2 * backoff, self.spec.reconnect_max)

    async def _publish_event(self, client: aiomqtt.Client, e: Event) -> None:
        await client.publish(
            self.topics.events,
            payloads.event_payload(e, self.schema),
            qos=self.spec.qos,
            timeout=PUBLISH_TIMEOUT,
        )
        self.counters["published"] += 1

    async def _drain(self, client: aiomqtt.Client) -> None:
        while not self.events.empty():
            await self._publish_event(client, self.events.get_nowait())

    async def _publish_offline(self, client: aiomqtt.Client) -> None:
        await self._drain(client)
        await self._publish_state(client)
        offline = payloads.status_payload(
            "offline", self.port.mission_name, self.schema, reason="ended"
        )
        await client.publish(
            self.topics.status, offline, qos=1, retain=True, timeout=PUBLISH_TIMEOUT
        )
        self._closed.set()

    def _messages_per_snapshot(self) -> int:
        """Schema 1: the swarm and one per vehicle; schema 2: the swarm message alone."""
        return 1 if self.schema == 2 else 1 + len(self.port.status.vehicles)

    async def _publish_state(self, client: aiomqtt.Client) -> None:
        """The swarm message; under schema 1 also one message per vehicle (schema 2 carries
        the vehicles in the swarm message, as arrays)."""
        status = self.port.status
        swarm = payloads.swarm_payload_v2 if self.schema == 2 else payloads.swarm_payload
        await client.publish(
            self.topics.swarm,
            swarm(status, self.port.commanded),
            qos=self.spec.qos,
            retain=True,
            timeout=PUBLISH_TIMEOUT,
        )
        self.counters["published"] += 1
        if self.schema == 2:
            return
        for v in status.vehicles:
            await client.publish(
                self.topics.vehicle(v.id),
                payloads.vehicle_payload(v, status.t),
                qos=self.spec.qos,
                timeout=PUBLISH_TIMEOUT,
            )
        self.counters["published"] += len(status.vehicles)

    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        period = 1.0 / self.spec.telemetry_rate
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        closing = asyncio.ensure_future(self._closing.wait())
        event = asyncio.ensure_future(self._event_ready.wait())
        try:
            while not self._closing.is_set():
                await self._drain(client)
                if loop.time() >= next_at:
                    await self._publish_state(client)
                    next_at += period
                    if next_at < loop.time():
                        next_at = loop.time() + period
                # Wake for the next snapshot, an event, or the end.
                await asyncio.wait(
                    {closing, event},
                    timeout=max(next_at - loop.time(), 0.0),
                    return_when=asyncio.FIRST_COMPLETED,
                )
                if event.done():
                    self._event_ready.clear()
                    event = asyncio.ensure_future(self._event_ready.wait())
            await self._publish_offline(client)
        finally:
            closing.cancel()
            event.cancel()

    async def _command_loop(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            if not message.topic.matches(self.topics.command):
                continue
            if message.retain:  # a command from before this session: never replayed
                self.counters["ignored_retained"] += 1
                continue
            await self._handle(client, bytes(message.payload or b""))

    async def _handle(self, client: aiomqtt.Client, payload: bytes) -> None:
        self.counters["commands"] += 1
        try:
            cmd = parse_command(payload)
        except Rejected as r:
            accepted, reason, cid, name = False, r.reason, r.command_id, r.command
        else:
            cid, name = cmd.id, cmd.command
            try:
                accepted, reason = dispatch(self.port, cmd)
            except Exception as exc:  # a command must never take the flight down
                accepted, reason = False, f"failed: {exc}"
        if not accepted:
            self.counters["rejected"] += 1
        level = "info" if accepted else "warning"
        self.port.note(
            "command",
            f"command {name or '?'} ({cid or 'no id'}): {'accepted' if accepted else 'rejected'}: {reason}",
            level=level,
            id=cid,
            command=name,
            accepted=accepted,
            reason=reason,
        )
        t = self.port.status.t
        await client.publish(
            self.topics.ack,
            payloads.ack_payload(cid, name, accepted, reason, t, self.schema),
            qos=1,
            timeout=PUBLISH_TIMEOUT,
        )
