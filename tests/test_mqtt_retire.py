"""The operator's ``retire`` over MQTT (issue 24), against a real mosquitto broker and
the bundled stand-in: the retired vehicle lands, the spare takes its slot."""

from __future__ import annotations

import asyncio

import pytest
from test_fly_heal import ticks
from test_fly_spares import with_spare
from test_mqtt import Collector, fly_with, mqtt_section, wait_phase
from test_mqtt import broker as broker  # the fixture

from swarmctl.fly.flight import Outcome
from swarmctl.mission.load import parse_mission

# A broker in its own process: paced (an idle wait of t takes t / 8 of the wall). The
# retire, its acknowledgement and the spare's join are all judged on the loop's clock.
pytestmark = [pytest.mark.integration, pytest.mark.simulated_time(pace=8.0)]


def test_retire_over_mqtt_lands_the_vehicle_and_the_spare_takes_its_slot(broker, tmp_path):
    data = with_spare()
    data["mqtt"] = mqtt_section(broker)
    m = parse_mission(data)
    c = Collector(broker.port)
    acks: dict = {}

    async def operate(flight) -> None:
        await wait_phase(flight, "trajectory")
        await asyncio.sleep(0.5)  # a few seconds into the route (speedup 4, paced)
        acks["unknown"] = await c.command({"id": "r0", "command": "retire", "sysid": 9})
        acks["spare"] = await c.command({"id": "r1", "command": "retire", "sysid": 5})
        acks["bad"] = await c.command({"id": "r2", "command": "retire"})
        acks["ok"] = await c.command({"id": "r3", "command": "retire", "sysid": 2})
        acks["twice"] = await c.command({"id": "r4", "command": "retire", "sysid": 2})

    result, flight = fly_with(m, tmp_path, c, operate)
    assert not acks["unknown"]["accepted"] and "no vehicle 9" in acks["unknown"]["reason"]
    assert not acks["spare"]["accepted"] and "(spare)" in acks["spare"]["reason"]
    assert not acks["bad"]["accepted"] and "sysid" in acks["bad"]["reason"]
    assert acks["ok"]["accepted"], acks["ok"]
    assert not acks["twice"]["accepted"]
    kinds = [e.kind for e in result.events]
    assert result.outcome == Outcome.DONE and result.landed, kinds
    assert "separation" not in kinds
    retire = [e for e in result.events if e.kind == "retire"]
    assert [e.data["step"] for e in retire] == ["asked", "leave", "land"]
    assert all(e.sysid == 2 for e in retire)
    spare = [e for e in c.events("spare")]  # as the broker carried them
    assert spare[0]["step"] == "launch" and spare[-1]["step"] == "joined"
    assert all(e["sysid"] == 5 for e in spare)
    joined_t = spare[-1]["t"]
    out = tmp_path / "out"
    near = [r["t"] for r in ticks(out) if r["t"] > joined_t and (r["errors"][4] or 9) <= 1.0]
    assert near
    # The swarm messages name the spare (an additive field of flights with spares).
    swarm = c.on("swarm")
    assert swarm and all(p.get("spares") == [5] for p in swarm[-3:])
    ends = {e.sysid: e for e in result.vehicles}
    assert all(e.landed for e in ends.values()) and len(ends) == 5
    assert ends[5].spare == "flew" and flight.supervisor.states[1] == "landed"
