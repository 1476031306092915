"""``mqtt.schema: 2``: the whole swarm's telemetry in one message, and schema 1 unchanged.

Payload units first (no broker), then the interface against a real mosquitto: driven by
a synthetic status of many vehicles on several networks, and one real flight on the
bundled stand-in watched by ``swarmctl monitor``.
"""

from __future__ import annotations

import asyncio
import io
import json
import math

import pytest
from mqtt_broker import Broker
from rich.console import Console
from test_fly import mission
from test_mqtt import PREFIX, Collector, fly_with, mqtt_section, start_monitor

from swarmctl import timebase
from swarmctl.fly.events import FlightStatus, VehicleStatus
from swarmctl.fly.flight import Outcome
from swarmctl.mission.load import MissionError
from swarmctl.mission.mqtt import MqttSpec
from swarmctl.mqtt import payloads
from swarmctl.mqtt.interface import MqttInterface
from swarmctl.mqtt.monitor import MonitorState, run_monitor
from swarmctl.mqtt.synthetic import SyntheticPort, advance, synthetic_status
from swarmctl.mqtt.topics import Topics
from swarmctl.view import render

SWARM_V1_FIELDS = [
    "schema",
    "mission",
    "phase",
    "t",
    "formation_error",
    "min_separation",
    "leader",
    "vehicles",
    "commanded",
    "ticks",
    "wall",
]
ARRAYS = [
    "slots",
    "autopilots",
    "states",
    "modes",
    "armed",
    "waiting",
    "link_quality",
    "battery",
    "errors",
    "positions",
    "velocities",
    "setpoints",
    "geodetic",
]


def table(status: FlightStatus) -> str:
    """What the terminal view (the fly view and ``swarmctl monitor``) shows, as text."""
    console = Console(width=200, record=True, file=io.StringIO())
    console.print(render(status, []))
    return console.export_text()


def odd_status() -> FlightStatus:
    """Seven vehicles on two networks, with the gaps a real flight has (no position yet,
    a NaN component, no battery, waiting)."""
    st = synthetic_status(7, networks=2, mission="odd")
    st.vehicles[2].position = None
    st.vehicles[2].geodetic = None
    st.vehicles[3].velocity = (math.nan, 0.25, 0.0)
    st.vehicles[4].battery = None
    st.vehicles[4].error = math.nan
    st.vehicles[5].state, st.vehicles[5].waiting = "connected", "GPS not ready"
    st.vehicles[6].autopilot, st.vehicles[6].mode, st.vehicles[6].armed = "ardupilot", "", False
    st.formation_error = math.nan
    return st


# --- payloads -------------------------------------------------------------------------
def test_schema2_swarm_payload_holds_every_vehicle_as_arrays_in_slot_order():
    st = odd_status()
    d = json.loads(payloads.swarm_payload_v2(st, [1, 2]))
    assert d["schema"] == 2
    assert list(d)[: len(SWARM_V1_FIELDS)] == SWARM_V1_FIELDS  # schema 1's swarm fields first
    assert d["vehicles"] == ["a:1", "b:1", "a:2", "b:2", "a:3", "b:3", "a:4"]
    assert d["vehicles"] == [v.id for v in st.vehicles]
    for key in ARRAYS:
        assert len(d[key]) == 7, key
    assert d["slots"] == list(range(7))
    for k, v in enumerate(st.vehicles):
        if v.position is not None:
            assert d["positions"][k] == pytest.approx(v.position, abs=5e-4)
            assert d["geodetic"][k] == pytest.approx(v.geodetic, abs=1e-6)
        assert d["setpoints"][k] == pytest.approx(v.setpoint, abs=5e-4)
        assert d["states"][k] == v.state and d["modes"][k] == v.mode
    assert d["positions"][2] is None and d["geodetic"][2] is None  # missing: null
    assert d["velocities"][3] == [None, 0.25, 0.0]  # NaN component: null (as schema 1)
    assert d["battery"][4] is None and d["errors"][4] is None
    assert d["formation_error"] is None
    assert d["waiting"][5] == "GPS not ready" and d["waiting"][0] is None
    assert d["armed"] == [True] * 6 + [False]
    assert d["autopilots"][6] == "ardupilot"
    st.vehicles[1].setpoint = (0.5, 0.25)  # not a triple: encoded as it is, never an error
    assert json.loads(payloads.swarm_payload_v2(st, []))["setpoints"][1] == [0.5, 0.25]


def test_schema1_payloads_keep_their_fields_and_carry_the_vehicle_id():
    v = VehicleStatus(3, 2, "px4", "controlled", "OFFBOARD", True, 1.0, 99.0)
    v.position, v.velocity, v.setpoint = (1.0, 2.0, 3.0), (0.5, 0.0, math.nan), (0.5, 0.0, 0.0)
    v.geodetic, v.error = (47.1, 8.5, 500.25), 0.07
    d = json.loads(payloads.vehicle_payload(v, 21.4))
    d.pop("wall")
    assert d == {
        "schema": 1,
        "sysid": 3,
        "slot": 2,
        "autopilot": "px4",
        "state": "controlled",
        "mode": "OFFBOARD",
        "armed": True,
        "link_quality": 1.0,
        "battery": 99.0,
        "position": [1.0, 2.0, 3.0],
        "geodetic": [47.1, 8.5, 500.25],
        "velocity": [0.5, 0.0, None],
        "setpoint": [0.5, 0.0, 0.0],
        "error": 0.07,
        "waiting": None,
        # Issue 13 added these two after the others (the dashboard's heading and slot).
        "heading": None,
        "target": None,
        "t": 21.4,
    }
    assert list(d) == ["schema", *payloads.VEHICLE_FIELDS, "t"]  # the same order as before
    st = FlightStatus("m", "hold", 1.0, 0.1, 5.0, (1.0, 2.0), [v], 9)
    s1 = json.loads(payloads.swarm_payload(st, [3]))
    assert list(s1) == SWARM_V1_FIELDS and s1["schema"] == 1 and s1["vehicles"] == [3]
    # Several networks: the topic and `sysid` carry "net:sysid", read back by the monitor.
    v.network = "b"
    assert json.loads(payloads.vehicle_payload(v, 1.0))["sysid"] == "b:3"
    assert Topics("p").vehicle(v.id) == "p/vehicles/b:3"
    back = payloads.vehicle_from(json.loads(payloads.vehicle_payload(v, 1.0)))
    assert (back.sysid, back.network, back.id, back.position) == (3, "b", "b:3", (1.0, 2.0, 3.0))
    assert payloads.vehicle_from({"sysid": 7}).network is None
    with pytest.raises(ValueError, match="not a vehicle id"):
        payloads.parse_vehicle_id("b:x")


def test_every_payload_says_its_schema():
    assert json.loads(payloads.status_payload("online", "m", 2))["schema"] == 2
    assert json.loads(payloads.status_payload("online", "m"))["schema"] == 1
    assert json.loads(payloads.ack_payload("c", "pause", True, "ok", None, 2))["schema"] == 2
    assert json.loads(payloads.ack_payload("c", "pause", True, "ok", None))["schema"] == 1


def test_a_mission_with_schema_3_is_refused_naming_the_field():
    assert mission().mqtt is None
    assert mission(mqtt={"schema": 2}).mqtt.payload_schema == 2
    assert mission(mqtt={}).mqtt.payload_schema == 1  # the default
    with pytest.raises(MissionError) as err:
        mission(mqtt={"schema": 3})
    assert err.value.problems == [("mqtt.schema", "Input should be 1 or 2 (got 3)")]
    assert "mqtt.schema: Input should be 1 or 2" in str(err.value)


def test_the_monitor_shows_the_same_table_from_either_schema():
    st = odd_status()
    one, two = MonitorState("p"), MonitorState("p")
    one.apply("p/swarm", payloads.swarm_payload(st, []))
    for v in st.vehicles:
        one.apply(f"p/vehicles/{v.id}", payloads.vehicle_payload(v, st.t))
    two.apply("p/swarm", payloads.swarm_payload_v2(st, []))
    assert one.bad == two.bad == 0
    assert [v.id for v in two.status.vehicles] == [v.id for v in st.vehicles]
    assert table(two.status) == table(one.status)
    assert "nan" in table(st) and "nan" not in table(two.status)  # NaN: "—" through MQTT
    assert "waiting: GPS not ready" in table(two.status)
    # A later schema 2 message replaces every row (a vehicle lost, then another state).
    st.vehicles[0].state = "lost"
    two.apply("p/swarm", payloads.swarm_payload_v2(st, []))
    assert two.status.vehicles[0].state == "lost" and len(two.status.vehicles) == 7


# --- the interface against a real broker ------------------------------------------------
async def _publish_synthetic(port: int, status: FlightStatus, schema: int, seconds: float):
    """Run the real MqttInterface on a synthetic flight; returns the collector, the
    monitor's state (run_monitor, as ``swarmctl monitor``) and the interface."""
    c = Collector(port)
    listen = asyncio.create_task(c.run())
    await asyncio.wait_for(c.ready.wait(), 10)
    state = MonitorState(PREFIX)
    monitor = asyncio.create_task(
        run_monitor({"hostname": "127.0.0.1", "port": port}, PREFIX, state=state)
    )
    spec = MqttSpec(port=port, prefix=PREFIX, telemetry_rate=10.0, schema=schema)
    mi = MqttInterface(SyntheticPort(status), spec)
    mi.start()
    t0 = timebase.now()  # the loop's clock, the one the interface paces its rate by
    try:
        while timebase.now() < t0 + seconds:
            advance(status, timebase.now() - t0)
            await asyncio.sleep(0.05)
        await mi.stop()
        await asyncio.sleep(0.3)  # the last messages reach the subscribers
    finally:
        listen.cancel()
        monitor.cancel()
    return c, state, mi


@pytest.mark.integration
@pytest.mark.simulated_time(pace=4.0)  # a broker in its own process
def test_schema2_publishes_one_swarm_message_per_interval_and_no_vehicle_topics(tmp_path):
    status = synthetic_status(300, networks=3, mission="many")
    with Broker(tmp_path / "broker") as broker:
        c, state, mi = asyncio.run(_publish_synthetic(broker.port, status, 2, 1.5))
    topics = {t for t, *_ in c.messages}
    assert not [t for t in topics if "/vehicles/" in t]
    assert topics <= {f"{PREFIX}/{t}" for t in ("status", "swarm", "events")}
    swarm = c.on("swarm")
    assert 10 <= len(swarm) <= 20  # 10 Hz for 1.5 s, plus the final state
    assert mi.counters["published"] == len(swarm) + len(c.on("events"))
    assert mi.counters["dropped"] == 0
    last = swarm[-1]
    assert last["schema"] == 2 and last["vehicles"] == [v.id for v in status.vehicles]
    assert all(len(last[k]) == 300 for k in ARRAYS)
    for k in (0, 150, 299):
        assert last["positions"][k] == pytest.approx(status.vehicles[k].position, abs=5e-4)
    assert last["t"] == pytest.approx(status.t)
    assert {p["schema"] for _, p, *_ in c.messages} == {2}  # status and events too
    assert [p["state"] for p in c.on("status")] == ["online", "offline"]
    # The monitor followed it: the same table as the flight's own.
    assert state.bad == 0 and state.bridge == "offline"
    assert table(state.status) == table(status)


@pytest.mark.integration
@pytest.mark.simulated_time(pace=4.0)  # a broker in its own process
def test_schema1_is_the_default_with_a_topic_per_vehicle_named_by_its_id(tmp_path):
    status = synthetic_status(6, networks=2, mission="two-nets")
    with Broker(tmp_path / "broker") as broker:
        c, state, _mi = asyncio.run(_publish_synthetic(broker.port, status, 1, 0.6))
    names = sorted({t.rsplit("/", 1)[-1] for t, *_ in c.messages if "/vehicles/" in t})
    assert (
        names
        == sorted(str(v.id) for v in status.vehicles)
        == ["a:1", "a:2", "a:3"]
        + [
            "b:1",
            "b:2",
            "b:3",
        ]
    )
    assert c.on("vehicles/b:2")[-1]["sysid"] == "b:2"
    assert {p["schema"] for _, p, *_ in c.messages} == {1}
    assert "positions" not in c.on("swarm")[-1]
    assert table(state.status) == table(status)


@pytest.mark.integration
@pytest.mark.simulated_time(pace=4.0)  # a broker in its own process
def test_a_real_flight_under_schema2_and_the_monitor_reading_it(tmp_path):
    with Broker(tmp_path / "broker") as broker:
        # No obstacle: it only slows the leader (the suite's time).
        m = mission(mqtt=mqtt_section(broker, schema=2, telemetry_rate=8.0), obstacles=[])
        c = Collector(broker.port)
        proc = start_monitor(broker.port)
        result, flight = fly_with(m, tmp_path, c)
        out, err = proc.communicate(timeout=30)
    assert result.outcome == Outcome.DONE
    assert not [t for t, *_ in c.messages if "/vehicles/" in t]
    swarm = c.on("swarm")
    assert {"gather", "form", "trajectory", "hold"} & {s["phase"] for s in swarm}
    flying = [s for s in swarm if s["phase"] == "trajectory"]
    assert flying and all(len(s[k]) == 4 for s in flying for k in ARRAYS)
    assert flying[-1]["modes"] == ["OFFBOARD"] * 4 and flying[-1]["armed"] == [True] * 4
    assert all(len(g) == 3 for g in flying[-1]["geodetic"])
    last = swarm[-1]  # the final state, published after the flight ended
    assert last["vehicles"] == [1, 2, 3, 4] and last["phase"] == "done"
    for k, v in enumerate(flight.status.vehicles):
        assert last["positions"][k] == pytest.approx(v.position, abs=5e-4)
        assert last["states"][k] == v.state == "landed"
    assert {e["schema"] for e in c.on("events")} == {2}
    # `swarmctl monitor` rebuilt the same rows from schema 2 alone.
    assert proc.returncode == 0, err
    state = MonitorState(PREFIX)
    for line in out.splitlines():
        msg = json.loads(line)
        state.apply(msg["topic"], json.dumps(msg["payload"]).encode())
    assert state.bridge == "offline" and state.bad == 0
    assert state.status.phase == "done"
    assert [v.id for v in state.status.vehicles] == [1, 2, 3, 4]
    assert [v.state for v in state.status.vehicles] == ["landed"] * 4
    for mine, theirs in zip(state.status.vehicles, flight.status.vehicles, strict=True):
        assert mine.position == pytest.approx(theirs.position, abs=5e-4)
        assert (mine.mode, mine.armed, mine.autopilot) == (
            theirs.mode,
            theirs.armed,
            theirs.autopilot,
        )


def test_what_interfaces_report_is_published_in_both_schemas_and_shown_by_the_view() -> None:
    from swarmctl.view import interface_lines

    st = FlightStatus("m", "trajectory", 1.0)
    assert "interfaces" not in json.loads(payloads.swarm_payload(st, []))
    st.interfaces["rtk"] = {"age": 0.25, "rate": float("nan"), "connected": True}
    for body in (payloads.swarm_payload(st, []), payloads.swarm_payload_v2(st, [])):
        assert json.loads(body)["interfaces"] == {
            "rtk": {"age": 0.25, "rate": None, "connected": True}
        }
    assert interface_lines(st.interfaces) == ["rtk: age 0.25 · connected"]


def test_the_plan_views_map_heading_and_slots_are_published_once_control_has_started() -> None:
    v = VehicleStatus(1, 0, "px4", "controlled", "OFFBOARD", True, 1.0, 99.0)
    st = FlightStatus("m", "trajectory", 1.0, vehicles=[v])
    for body in (payloads.swarm_payload(st, [1]), payloads.swarm_payload_v2(st, [1])):
        assert not {"route", "obstacles", "geofence"} & set(json.loads(body))
    v.heading, v.target = 91.25, (4.0, -3.0, None)
    st.route = [[0.0, 0.0], [24.0, 0.0]]
    st.obstacles = [{"type": "circle", "center": [8.0, 9.0], "radius": 2.5}]
    st.geofence = {"polygon": None, "radius": 50.0, "min_altitude": None, "max_altitude": None}
    d1 = json.loads(payloads.vehicle_payload(v, 1.0))
    assert d1["heading"] == 91.25 and d1["target"] == [4.0, -3.0, None]
    d2 = json.loads(payloads.swarm_payload_v2(st, [1]))
    assert d2["headings"] == [91.2] and d2["targets"] == [[4.0, -3.0, None]]
    for d in (json.loads(payloads.swarm_payload(st, [1])), d2):
        assert d["route"] == st.route and d["obstacles"] == st.obstacles
        assert d["geofence"]["radius"] == 50.0
    # The monitor reads both back.
    (back,) = payloads.vehicles_from_v2(d2)
    assert back.heading == 91.2 and back.target == (4.0, -3.0, None)
