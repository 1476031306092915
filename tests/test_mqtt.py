"""The MQTT interface against a real mosquitto broker and the bundled SITL."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import aiomqtt
import numpy as np
import pytest
import yaml
from mqtt_broker import USERS, Broker
from test_fly import BASE, mission

from swarmctl.cli import freeze_gc_at_control, plug_interfaces
from swarmctl.fly.flight import Flight, Outcome
from swarmctl.mqtt.monitor import MonitorState
from swarmctl.mqtt.payloads import VEHICLE_FIELDS
from swarmctl.standin import BundledStandIn

DONE, LAND_ALL, RTL_ALL = Outcome.DONE, Outcome.LAND_ALL, Outcome.RTL_ALL

# A broker in its own process: simulated time paced to the wall (an idle wait takes a
# quarter of its length of wall), so the broker sees the flight at most 4 x faster than
# on the loop's clock, while a stall of this process never leaps the flight's clock.
pytestmark = [pytest.mark.integration, pytest.mark.simulated_time(pace=4.0)]

PREFIX = "swarmctl/test"
#: PX4 SIH's reported - true horizontal velocity, p95 (m/s), in the recorded formation
#: flight's ground truth (/work/shared/real-firmware/px4-sih-formation; docs/sitl.md).
PX4_ESTIMATOR_ERROR_P95 = 0.59
LONG_ROUTE = {"waypoints": [[300, 0]], "speed": 2.0}


@pytest.fixture
def broker(tmp_path: Path):
    with Broker(tmp_path / "broker") as b:
        yield b


def mqtt_section(broker: Broker, **extra) -> dict:
    return {"host": "127.0.0.1", "port": broker.port, "prefix": PREFIX, **extra}


class Collector:
    """A subscriber that keeps every message: (topic, payload dict, retained, wall)."""

    def __init__(self, port: int, username: str | None = None, password: str | None = None):
        self.port, self.username, self.password = port, username, password
        self.messages: list[tuple[str, dict, bool, float]] = []
        self.ready = asyncio.Event()
        self.client: aiomqtt.Client | None = None
        self.tls = None  # an ssl.SSLContext for a TLS broker

    async def run(self) -> None:
        async with aiomqtt.Client(
            "127.0.0.1",
            self.port,
            username=self.username,
            password=self.password,
            protocol=aiomqtt.ProtocolVersion.V5,
            tls_context=self.tls,
        ) as client:
            self.client = client
            await client.subscribe(f"{PREFIX}/#", qos=1)
            self.ready.set()
            async for m in client.messages:
                raw = bytes(m.payload)
                try:
                    payload = json.loads(raw)
                except ValueError:  # not the bridge's (a test's own garbage on cmd)
                    payload = {"_raw": raw}
                self.messages.append((str(m.topic), payload, m.retain, time.monotonic()))

    def on(self, topic: str) -> list[dict]:
        return [p for t, p, _, _ in self.messages if t == f"{PREFIX}/{topic}"]

    def events(self, kind: str) -> list[dict]:
        return [e for e in self.on("events") if e["kind"] == kind]

    async def command(self, body: dict, timeout: float = 10.0) -> dict:
        """Send a command and wait for its acknowledgement."""
        await self.client.publish(f"{PREFIX}/cmd", json.dumps(body), qos=1)
        return await self.ack(body.get("id"), timeout)

    async def ack(self, cid, timeout: float = 10.0) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for a in self.on("ack"):
                if a["id"] == cid:
                    return a
            await asyncio.sleep(0.01)
        raise AssertionError(f"no ack for {cid}")


def fly_with(m, tmp_path: Path, collector: Collector, during=None):
    async def main():
        listen = asyncio.create_task(collector.run())
        await asyncio.wait_for(collector.ready.wait(), 10)
        flight = Flight(m, out_dir=tmp_path / "out", standin=BundledStandIn.of(m))
        plug_interfaces(flight, m, None)
        freeze_gc_at_control(flight.port)  # as swarmctl fly does
        run = asyncio.create_task(flight.run())
        extra = asyncio.create_task(during(flight)) if during else None
        try:
            try:
                result = await asyncio.wait_for(asyncio.shield(run), 150)
            except TimeoutError:  # a hang fails the test (with every task's stack), not CI
                for task in asyncio.all_tasks():
                    task.print_stack(file=sys.stderr)
                raise
            if extra is not None and extra.done() and extra.exception():
                raise extra.exception()
            await asyncio.sleep(0.3)  # the last messages
            return result, flight
        finally:
            listen.cancel()
            if extra is not None:
                extra.cancel()

    return asyncio.run(main())


async def wait_phase(flight: Flight, *phases: str, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while flight.status.phase not in phases:
        assert time.monotonic() < end, f"phase {flight.status.phase}"
        await asyncio.sleep(0.01)


def test_a_flight_publishes_the_documented_topics_and_refuses_bad_and_retained_commands(
    broker, tmp_path
):
    """One flight (they are the suite's time): the documented topics at the configured
    rate; malformed and unknown commands rejected, changing nothing; a retained command
    left from before never replayed."""

    async def leave_retained() -> None:
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            body = json.dumps({"id": "old", "command": "land"})
            await client.publish(f"{PREFIX}/cmd", body, qos=1, retain=True)

    asyncio.run(leave_retained())
    rate = 8.0
    m = mission(mqtt=mqtt_section(broker, telemetry_rate=rate))
    c = Collector(broker.port)
    answers: list[dict] = []

    async def operate(flight: Flight) -> None:
        # Before formation control: a valid command is refused with the phase.
        await wait_phase(flight, "takeoff", "preflight")
        answers.append(await c.command({"id": "early", "command": "pause"}))
        await wait_phase(flight, "trajectory")
        bad = [
            {"id": "b1", "command": "fly-to-the-moon"},
            {"id": "b2", "command": "move_leader"},
            {"id": "b3", "command": "move_leader", "velocity": [1, 2, 3]},
            {"id": "b4", "command": "pause", "speed": 3},
            {"id": "b5", "command": "set_formation", "formation": {"shape": "ring"}},
            {
                "id": "b6",
                "command": "set_formation",
                "formation": {"shape": "line", "count": 3, "spacing": 4},
            },
            {"id": "b7", "command": "move_leader", "velocity": [50, 0]},
            {"command": "pause"},
        ]
        for body in bad:
            answers.append(await c.command(body))
        await c.client.publish(f"{PREFIX}/cmd", b"\xff not json", qos=1)
        answers.append(await c.ack(None))

    result, flight = fly_with(m, tmp_path, c, operate)
    # --- the retained command: ignored, never acknowledged, the flight not landed early
    assert result.outcome == DONE and result.landed  # nothing changed the flight
    assert flight.interfaces[0].counters["ignored_retained"] == 1
    assert "old" not in [a["id"] for a in c.on("ack")]
    # --- the bad commands: each refused with its reason
    assert not [a for a in answers if a["accepted"]]
    reasons = {a["id"]: a["reason"] for a in answers}
    assert "not in formation control" in reasons["early"]
    assert "command: Input should be" in reasons["b1"]
    assert "either 'waypoints' or 'velocity'" in reasons["b2"]
    assert "velocity" in reasons["b3"]
    assert "takes no waypoints, velocity or speed" in reasons["b4"]
    assert "needs count, radius" in reasons["b5"]
    assert "3 slots; this flight has 4" in reasons["b6"]
    assert "above the leader's cap" in reasons["b7"]
    assert "not JSON" in reasons[None] or "id: required" in reasons[None]
    assert "paused" not in [e["kind"] for e in c.on("events")]
    # --- the documented topics at the configured rate
    states = [p["state"] for p in c.on("status")]
    assert states[0] == "online" and states[-1] == "offline", c.on("status")
    assert c.on("status")[-1]["reason"] == "ended"
    swarm = c.on("swarm")
    assert {"schema", "phase", "t", "formation_error", "leader", "vehicles", "commanded"} <= set(
        swarm[-1]
    )
    assert swarm[-1]["vehicles"] == [1, 2, 3, 4]
    assert {"gather", "form", "trajectory", "hold"} & {s["phase"] for s in swarm}
    # The plan view's map, from the bridge itself: the route (flown: nothing ahead at the
    # end, the waypoint ahead at the start), the obstacle, no fence.
    routes = [s["route"] for s in swarm if "route" in s]
    assert routes[0] == [[24.0, 0.0]] and routes[-1] == []
    assert swarm[-1]["obstacles"] == [{"type": "circle", "radius": 2.5, "center": [8.0, 9.0]}]
    assert "geofence" not in swarm[-1]
    for sysid in (1, 2, 3, 4):
        rows = c.on(f"vehicles/{sysid}")
        assert rows and set(VEHICLE_FIELDS) <= set(rows[-1]) and rows[-1]["schema"] == 1
        flying = [r for r in rows if r["state"] == "controlled"]
        assert flying and flying[-1]["mode"] == "OFFBOARD" and flying[-1]["armed"]
        assert len(flying[-1]["geodetic"]) == 3 and len(flying[-1]["position"]) == 3
        # Its heading, and its slot (north, east; a planar formation: no up) near it.
        assert 0.0 <= flying[-1]["heading"] < 360.0
        target, where = flying[-1]["target"], flying[-1]["position"]
        assert target[2] is None and math.dist(target[:2], where[:2]) < 3.0, (target, where)
    # Rate: the median gap between one vehicle's messages (wall time, as published).
    walls = np.array([r["wall"] for r in c.on("vehicles/1")])
    gap = float(np.median(np.diff(walls)))
    assert 0.8 / rate < gap < 2.0 / rate
    kinds = [e["kind"] for e in c.on("events")]
    for k in ("connected", "airborne", "control", "formed", "end"):
        assert k in kinds
    assert flight.interfaces[0].counters["dropped"] == 0


def test_every_command_works_end_to_end_and_is_acknowledged(broker, tmp_path):
    m = mission(
        mqtt=mqtt_section(broker),
        leader={**BASE["leader"], **LONG_ROUTE},
        flight={"hold_at_end": 120},  # only the operator's land ends this flight
    )
    c = Collector(broker.port)
    seen: dict = {}

    async def operate(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        sitl = flight.sitl
        a = await c.command({"id": "p1", "command": "pause"})
        assert a["accepted"] and a["command"] == "pause"
        await asyncio.sleep(0.4)  # 4 s of vehicle time at speedup 10
        # What the autopilots' velocity loops fly (their estimate) while the bridge holds
        # the slots: PX4's truth wanders off it by the recorded estimator error, which
        # the slot hold answers with commands of that size (docs/sitl.md).
        seen["paused_speed"] = float(np.abs(sitl.fleet.reported_vel[:, :2]).max())
        seen["paused_phase"] = flight.status.phase
        a = await c.command({"id": "p2", "command": "pause"})
        assert not a["accepted"] and a["reason"] == "already paused"
        assert (await c.command({"id": "r1", "command": "resume"}))["accepted"]
        a = await c.command(
            {"id": "m1", "command": "move_leader", "waypoints": [[10, -6]], "speed": 1.5}
        )
        assert a["accepted"], a["reason"]
        await wait_phase(flight, "hold")
        seen["leader"] = flight.status.leader
        a = await c.command(
            {
                "id": "f1",
                "command": "set_formation",
                "formation": {"shape": "line", "count": 4, "spacing": 5},
            }
        )
        assert a["accepted"], a["reason"]
        # The line forms: within 40 s of vehicle time at speedup 10 (a loaded machine
        # gives fewer vehicle seconds per wall second, so wait on the errors, not a clock).
        for _ in range(80):
            await asyncio.sleep(0.05)
            seen["line_errors"] = max(v.error for v in flight.status.vehicles)
            if seen["line_errors"] < 0.5:
                break
        a = await c.command({"id": "v1", "command": "move_leader", "velocity": [0.5, 0.0]})
        assert a["accepted"], a["reason"]
        await asyncio.sleep(0.3)
        a = await c.command({"id": "l1", "command": "land"})
        assert a["accepted"], a["reason"]

    result, flight = fly_with(m, tmp_path, c, operate)
    assert result.outcome == LAND_ALL and result.landed
    # Stopped, not flying the 2 m/s route: under PX4 SIH's recorded estimator error (its
    # reported - true velocity, p95 0.59 m/s in px4-sih-formation), not a perfect 0.
    assert seen["paused_speed"] < PX4_ESTIMATOR_ERROR_P95 and seen["paused_phase"] == "paused"
    assert np.linalg.norm(np.array(seen["leader"]) - [10, -6]) < 0.5
    # The new formation: a line of 4 along x (north), 5 m apart, slots reassigned.
    offsets = flight.control.formation.offsets
    assert offsets[:, 1] == pytest.approx(0.0)
    assert np.sort(offsets[:, 0]) == pytest.approx([-7.5, -2.5, 2.5, 7.5])
    assert seen["line_errors"] < 0.5
    kinds = [e["kind"] for e in c.on("events")]
    for k in ("paused", "resumed", "route", "formation", "command"):
        assert k in kinds
    accepted = [e for e in c.events("command") if e["accepted"]]
    assert {e["id"] for e in accepted} == {"p1", "r1", "m1", "f1", "v1", "l1"}


@pytest.mark.parametrize("verb, outcome", [("rtl", RTL_ALL), ("abort", "abort")])
def test_rtl_and_abort_commands(broker, tmp_path, verb, outcome):
    m = mission(mqtt=mqtt_section(broker), leader={**BASE["leader"], **LONG_ROUTE})
    c = Collector(broker.port)

    async def operate(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        assert (await c.command({"id": "x", "command": verb}))["accepted"]

    result, _flight = fly_with(m, tmp_path, c, operate)
    assert result.outcome == outcome and result.landed
    phases = [e.get("phase") for e in c.events("phase")]
    assert ("rtl" if verb == "rtl" else "abort-hold") in phases


def test_acl_refuses_a_client_without_command_rights(tmp_path):
    with Broker(tmp_path / "broker", auth=True) as broker:
        pw = tmp_path / "bridge.pw"
        pw.write_text(USERS["bridge"])
        m = mission(
            mqtt=mqtt_section(broker, username="bridge", password_file=str(pw)),
            leader={**BASE["leader"], **LONG_ROUTE},
        )
        watcher = Collector(broker.port, "operator", USERS["operator"])
        results: dict = {}

        async def operate(flight: Flight) -> None:
            await wait_phase(flight, "trajectory")
            # Anonymous clients cannot even connect.
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", broker.port):
                    pass
            # The viewer may read but not command: the broker drops its command.
            async with aiomqtt.Client(
                "127.0.0.1",
                broker.port,
                username="viewer",
                password=USERS["viewer"],
                protocol=aiomqtt.ProtocolVersion.V5,
            ) as viewer:
                await viewer.publish(
                    f"{PREFIX}/cmd", json.dumps({"id": "v", "command": "pause"}), qos=1
                )
            await asyncio.sleep(1.0)
            results["viewer_acked"] = any(a["id"] == "v" for a in watcher.on("ack"))
            results["phase_after_viewer"] = flight.status.phase
            results["seen_telemetry"] = bool(watcher.on("vehicles/1"))
            a = await watcher.command({"id": "o", "command": "land"})
            results["operator"] = a

        result, flight = fly_with(m, tmp_path, watcher, operate)
    assert results["viewer_acked"] is False
    assert results["phase_after_viewer"] != "paused"
    assert results["seen_telemetry"]
    assert results["operator"]["accepted"]
    assert result.outcome == LAND_ALL
    assert flight.interfaces[0].counters["commands"] == 1


def test_broker_restart_mid_flight_the_flight_goes_on_and_telemetry_resumes(broker, tmp_path):
    m = mission(
        mqtt=mqtt_section(broker, reconnect_min=0.2, reconnect_max=0.5),
        leader={**BASE["leader"], "waypoints": [[40, 0]]},
    )
    late = Collector(broker.port)
    c = Collector(broker.port)
    seen: dict = {}

    async def restart(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        await asyncio.to_thread(broker.stop)  # never block the flight's event loop
        t = flight.mission_time()
        while flight.mission_time() < t + 3.0:  # 3 s of vehicle time without a broker
            await asyncio.sleep(0.01)
        seen["ticks_while_down"] = flight.recorder.ticks
        await asyncio.to_thread(broker.start)
        listen = asyncio.create_task(late.run())
        end = time.monotonic() + 20
        while not late.on("vehicles/1") and time.monotonic() < end:
            await asyncio.sleep(0.05)
        seen["resumed"] = bool(late.on("vehicles/1"))
        await wait_phase(flight, "landing", "done", timeout=60)
        listen.cancel()

    result, flight = fly_with(m, tmp_path, c, restart)
    assert result.outcome == DONE and result.landed
    assert seen["resumed"]
    cnt = flight.interfaces[0].counters
    assert cnt["disconnects"] >= 1 and cnt["connects"] >= 2
    assert cnt["dropped"] > 0  # telemetry events dropped while down, counted


def test_the_last_will_marks_the_bridge_offline_when_it_is_killed(broker, tmp_path):
    data = {**BASE, "mqtt": mqtt_section(broker), "leader": {**BASE["leader"], **LONG_ROUTE}}
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))

    async def main() -> list[dict]:
        c = Collector(broker.port)
        listen = asyncio.create_task(c.run())
        await c.ready.wait()
        proc = subprocess.Popen(
            [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"]
            + ["--out", str(tmp_path / "out")],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            end = time.monotonic() + 60
            while not c.events("control"):
                assert time.monotonic() < end and proc.poll() is None
                await asyncio.sleep(0.05)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            end = time.monotonic() + 10
            while c.on("status")[-1]["state"] != "offline" and time.monotonic() < end:
                await asyncio.sleep(0.05)
            return c.on("status")
        finally:
            proc.kill()
            listen.cancel()

    statuses = asyncio.run(main())
    assert statuses[0]["state"] == "online"
    assert statuses[-1]["state"] == "offline" and statuses[-1]["reason"] == "connection lost"


def start_monitor(port: int) -> subprocess.Popen:
    """``swarmctl monitor --json --until-offline`` on the broker at ``port``, connected
    before it returns (so that it sees the flight from its start)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "monitor", "--mqtt", "127.0.0.1"]
        + ["--port", str(port), "--prefix", PREFIX, "--json", "--until-offline"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(1.0)  # the monitor connects first (a retained status would do too)
    return proc


def test_monitor_rebuilds_the_flight_view_from_mqtt_alone(broker, tmp_path):
    m = mission(mqtt=mqtt_section(broker), obstacles=[])  # (it only slows the leader)
    c = Collector(broker.port)
    proc = start_monitor(broker.port)
    result, flight = fly_with(m, tmp_path, c)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    state = MonitorState(PREFIX)
    for line in out.splitlines():
        msg = json.loads(line)
        state.apply(msg["topic"], json.dumps(msg["payload"]).encode())
    assert state.bridge == "offline" and state.bad == 0
    assert state.status.phase == flight.status.phase == "done"
    assert [v.sysid for v in state.status.vehicles] == [1, 2, 3, 4]
    assert [v.state for v in state.status.vehicles] == ["landed"] * 4
    assert [e.kind for e in state.events][-1] == "end"
    assert result.outcome == DONE


def test_tls_broker_carries_the_telemetry(tmp_path):
    import ssl

    with Broker(tmp_path / "broker", tls=True) as broker:
        m = mission(  # no obstacle: it only slows the leader
            mqtt=mqtt_section(broker, tls={"ca_file": str(broker.ca_file)}), obstacles=[]
        )

        async def plain_is_refused() -> None:
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", broker.port, timeout=3):
                    pass

        asyncio.run(plain_is_refused())
        c = Collector(broker.port)
        c.tls = ssl.create_default_context(cafile=str(broker.ca_file))
        result, flight = fly_with(m, tmp_path, c)
    assert result.outcome == DONE
    assert c.on("vehicles/1") and c.events("formed")
    assert flight.interfaces[0].counters["connects"] == 1
