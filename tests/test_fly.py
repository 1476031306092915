"""``swarmctl fly`` end to end against the bundled SITL (in-process, real UDP), both dialects.

Each flight runs at a SITL speedup so the suite stays fast; what is asserted is what a
user sees: events, the vehicles' ground truth in the SITL, and the flight log.
"""

from __future__ import annotations

import asyncio
import copy
import json
import re
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from swarmctl.cli import freeze_gc_at_control, plug_interfaces
from swarmctl.control.obstacles import Ball
from swarmctl.fly.errors import MissingVehicles
from swarmctl.fly.flight import Flight, FlightResult, Outcome
from swarmctl.mission.load import parse_mission
from swarmctl.standin import BundledStandIn
from swarmctl_sitl.modes import Mode

ABORT, DONE, FAILSAFE_HOLD, LAND_ALL = (
    Outcome.ABORT,
    Outcome.DONE,
    Outcome.FAILSAFE_HOLD,
    Outcome.LAND_ALL,
)

pytestmark = pytest.mark.integration

SPEEDUP = 10.0

#: A small, quick rect4: 8 m × 6 m rectangle, one 24 m leg north past an obstacle.
BASE: dict[str, Any] = {
    "name": "test-fly",
    "formation": {"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0, "spacing_y": 6.0},
    "method": "mapf-assigned",
    "limits": {"s_max": 4.0},
    "tolerance": 0.5,
    "plant": {"F": [0, 0], "G": [[1, 0], [0, 1]]},
    "leader": {
        "start": [0, 0],
        "waypoints": [[24, 0]],
        "speed": 2.0,
        "k_c": 40.0,
        "rho0": 6.0,
        "s0": 1.5,
        "k_t": 0.2,
    },
    "obstacles": [{"type": "circle", "center": [8, 9], "radius": 2.5}],
    "start": {"positions": [[-3, -3], [-3, 3], [3, -3], [3, 3]]},
    "vehicles": {"sysids": [1, 2, 3, 4], "connect_timeout": 5.0, "ready_timeout": 20.0},
    # 10 Hz of vehicle time: at speedup 10 that is 100 ticks a wall second. At 20 Hz the
    # bridge and the in-process stand-in saturated one core (85 % CPU) and the stand-in
    # fell behind its inbound setpoints (vehicles following 3 s old ones, in 1 flight of
    # 10); at 10 Hz: 56 %, none in 10.
    "flight": {
        "altitude": 5.0,
        "layer_step": 1.5,
        "hold_at_end": 1.0,
        "max_time": 120,
        "rate": 10,
    },
    # Link timeouts are vehicle seconds: 5 s is 0.5 s of wall time at speedup 10, so a
    # busy machine that delays the event loop does not read as a lost link.
    "failsafe": {"min_separation": 1.0, "hold_time": 1.0, "link_timeout": 5.0},
    "log": {"plots": False},
    "sitl": {"autopilot": "px4", "speedup": SPEEDUP, "boot": "fast", "ready_after": 0.5},
}


def mission_data(**changes: Any) -> dict[str, Any]:
    """BASE with sections updated (a nested dict merges into its section), as a mission
    file's content."""
    data = copy.deepcopy(BASE)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key].update(value)
        else:
            data[key] = value
    return data


def mission(**changes: Any):
    """:func:`mission_data`, parsed."""
    return parse_mission(mission_data(**changes))


def fly(m, tmp_path: Path, during=None, truth_out: dict | None = None, plug: bool = False):
    """Fly ``m``; ``during(flight)`` runs alongside; returns the result, the flight and the
    SITL's ground truth (also in ``truth_out["truth"]``, for a flight that raises). With
    ``plug`` the interfaces of the mission's sections are plugged, as ``swarmctl fly`` does."""
    truth: dict = {}
    if truth_out is not None:
        truth_out["truth"] = truth

    async def main() -> FlightResult:
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        if plug:
            plug_interfaces(flight, m, None)
        freeze_gc_at_control(flight.port)  # as swarmctl fly does
        truth["flight"] = flight
        task = asyncio.create_task(flight.run())
        spy = asyncio.create_task(_watch(flight, truth))
        extra = asyncio.create_task(during(flight)) if during else None
        try:
            return await task
        finally:
            spy.cancel()
            if extra is not None:
                extra.cancel()
            # The spy samples every 10 ms: the last vehicle's disarm and the end of the
            # flight can fall between two samples. The SITL keeps its final state.
            _sample(flight, truth)

    result = asyncio.run(main())
    return result, truth["flight"], truth


async def _watch(flight: Flight, truth: dict) -> None:
    """Record SITL ground truth while the flight runs (and its last state)."""
    truth["path"] = []
    while True:
        _sample(flight, truth)
        await asyncio.sleep(0.01)


def _sample(flight: Flight, truth: dict) -> None:
    """One sample of the SITL's ground truth (position appended, the rest replaced)."""
    if flight.sitl is None:
        return
    truth.setdefault("path", []).append(flight.sitl.fleet.pos.copy())
    truth["armed"] = flight.sitl.fleet.armed.copy()
    truth["in_air"] = flight.sitl.fleet.in_air.copy()
    truth["commands"] = sum(v.counters["commands"] for v in flight.sitl.vehicles)


async def wait_phase(flight: Flight, *phases: str, timeout: float = 30.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while flight.status.phase not in phases:
        assert loop.time() < end, f"phase {flight.status.phase}, waiting for {phases}"
        await asyncio.sleep(0.01)


def kinds(result: FlightResult) -> list[str]:
    return [e.kind for e in result.events]


def events(result: FlightResult, kind: str):
    return [e for e in result.events if e.kind == kind]


def all_down(truth: dict) -> bool:
    return not truth["armed"].any() and not truth["in_air"].any()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_rect4_forms_flies_the_route_past_the_obstacle_and_lands(autopilot, tmp_path) -> None:
    m = mission(sitl={"autopilot": autopilot})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    assert all_down(truth)
    # Formed within tolerance, then the leader flew to the last waypoint.
    from swarmctl.record.flightlog import read_flight_log

    log = read_flight_log(tmp_path / "flight.jsonl")
    hold = [i for i, p in enumerate(log.phase) if p == "hold"]
    assert hold, "never held the formation at the end of the route"
    last = hold[-1]
    assert np.all(log.errors[last] <= m.tolerance)
    assert np.linalg.norm(log.leader[last] - [24, 0]) < 0.5
    # No vehicle ever entered the obstacle (SITL ground truth; its home is the origin).
    path = np.array(truth["path"])  # (T, n, 3) NED about the SITL home
    ball = Ball(np.array([8.0, 9.0]), 2.5)
    assert not ball.contains(path[..., :2]).any()
    # Layered: each vehicle flew at its own altitude.
    alts = -path[len(path) // 2, :, 2]
    assert np.allclose(np.sort(alts), 5.0 + 1.5 * np.arange(4), atol=0.5)
    assert (tmp_path / "flight.tlog").stat().st_size > 0


def test_missing_vehicle_times_out_with_a_clear_message_and_commands_nothing(tmp_path) -> None:
    m = mission(vehicles={"sysids": [1, 2, 3, 7], "connect_timeout": 1.5})
    with pytest.raises(MissingVehicles, match=r"vehicle\(s\) 7 not heard within 1.5 s"):
        fly(m, tmp_path)


def test_missing_vehicle_sends_no_command(tmp_path) -> None:
    m = mission(vehicles={"sysids": [1, 2, 3, 7], "connect_timeout": 1.0})
    truth: dict = {}

    async def main() -> None:
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        spy = asyncio.create_task(_watch(flight, truth))
        with pytest.raises(MissingVehicles):
            await flight.run()
        spy.cancel()

    asyncio.run(main())
    assert truth["commands"] == 0
    assert not truth["armed"].any()


#: The link-loss flights' 2 s link timeout at this speedup is 0.33 s of wall: longer
#: than any stall the bridge still judges links after (a tick over 0.25 s late judges
#: none), so no stall of this machine reads as a lost link.
LINK_LOSS_SPEEDUP = 6.0


def test_link_loss_continue_flies_on_with_three_and_does_not_reuse_the_vehicle(tmp_path) -> None:
    # No obstacle: it slows the leader and has nothing to do with a lost link (time).
    m = mission(
        failsafe={"link_timeout": 2.0, "on_link_loss": "continue"},
        sitl={"speedup": LINK_LOSS_SPEEDUP},
        obstacles=[],
    )

    async def cut(flight: Flight) -> None:
        await wait_phase(flight, "trajectory", "hold")
        sitl = flight.sitl
        t = sitl.sim_time
        sitl.vehicles[1].faults.cuts.append((t, t + 4.0))  # vehicle 2 silent for 4 s

    result, flight, truth = fly(m, tmp_path, cut)
    lost = events(result, "vehicle-lost")
    assert [e.sysid for e in lost] == [2]
    assert [e.sysid for e in events(result, "vehicle-back")] == [2]
    assert result.outcome == DONE and result.landed
    assert 1 not in flight.supervisor.commanded and len(flight.supervisor.commanded) == 3
    # Vehicle 2 was not flown in formation again, only landed with the others at the end.
    back = next(i for i, e in enumerate(result.events) if e.kind == "vehicle-back")
    assert not any(e.kind == "control" for e in result.events[back:])
    assert all_down(truth)


def test_link_loss_land_policy_lands_everyone(tmp_path) -> None:
    m = mission(
        failsafe={"link_timeout": 2.0, "on_link_loss": "land"},
        sitl={"speedup": LINK_LOSS_SPEEDUP},
        obstacles=[],  # (it only slows the leader)
    )

    async def cut(flight: Flight) -> None:
        await wait_phase(flight, "trajectory", "hold")
        flight.sitl.vehicles[3].faults.failure = "silent"

    result, _flight, truth = fly(m, tmp_path, cut)
    assert result.outcome == LAND_ALL
    assert [e.sysid for e in events(result, "vehicle-lost")] == [4]
    assert not truth["armed"][:3].any() and not truth["in_air"][:3].any()
    # Vehicle 4 is still silent: the end waited for it (two link timeouts), then does
    # not call the flight landed.
    (listen,) = events(result, "end-listen")
    assert "vehicles [4]" in listen.message and "up to 4 s" in listen.message
    assert not result.landed
    (up,) = events(result, "not-landed")
    assert up.sysid == 4 and up.data["where"] == "unknown" and up.level == "warning"


def test_a_vehicle_lost_then_heard_again_during_the_end_is_landed_too(tmp_path) -> None:
    """Lost in a short radio gap, back while the others land: ours to bring down."""
    m = mission(
        failsafe={"link_timeout": 2.0, "on_link_loss": "land"},
        sitl={"speedup": LINK_LOSS_SPEEDUP},
        obstacles=[],  # (it only slows the leader)
    )

    async def cut(flight: Flight) -> None:
        await wait_phase(flight, "trajectory", "hold")
        t = flight.sitl.sim_time
        flight.sitl.vehicles[3].faults.cuts.append((t, t + 3.0))  # lost at 2 s, back at 3 s

    result, _flight, truth = fly(m, tmp_path, cut)
    assert result.outcome == LAND_ALL
    assert [e.sysid for e in events(result, "vehicle-lost")] == [4]
    assert [e.sysid for e in events(result, "vehicle-back")] == [4]
    assert result.landed and all_down(truth), [e.message for e in result.events[-6:]]
    assert [e.sysid for e in result.vehicles if e.landed] == [1, 2, 3, 4]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_pilot_takeover_stops_commanding_that_vehicle_and_the_rest_fly_on(
    autopilot, tmp_path
) -> None:
    # Speedup 5, not 10: a mode left within 5 vehicle seconds of a setpoint gap of half
    # the autopilot's timeout (0.5 s on PX4) is judged our own stream's fault, not a
    # pilot's. At speedup 10 that is a 50 ms stall of the event loop, which a loaded
    # machine produces (an injected 60 ms stall turns the verdict into "stream-gap");
    # at 5 it takes 100 ms.
    m = mission(sitl={"autopilot": autopilot, "speedup": 5.0})

    # The pilot takes vehicle 1, at the back of the square (north -3): its hovering
    # vehicle is then behind the formation, and "the rest fly on" can be checked to the
    # route's end. (A pilot's vehicle ahead of the formation pins the leader in a local
    # minimum of its potential field: docs/fly.md, "Known limit: a pilot's vehicle
    # ahead". Before, this test took vehicle 3, ahead, and never checked the route.)
    async def take_over(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        flight.sitl.vehicles[0].set_mode(Mode.HOLD)  # the pilot's mode switch

    result, flight, truth = fly(m, tmp_path, take_over)
    (ev,) = events(result, "takeover")
    assert ev.sysid == 1 and "no longer commanded" in ev.message
    assert flight.supervisor.states[0] == "taken-over" and 0 not in flight.supervisor.commanded
    # We never landed the pilot's vehicle: it is still in the air, holding, and the
    # flight says so: not all landed, vehicle 1 named at warning level.
    assert truth["in_air"][0] and truth["armed"][0]
    assert not truth["armed"][[1, 2, 3]].any()
    assert result.outcome == DONE and not result.landed and not result.success
    (up,) = events(result, "not-landed")
    assert up.sysid == 1 and up.level == "warning" and "in the air" in up.message
    assert [e.sysid for e in result.vehicles if not e.landed] == [1]
    (end,) = events(result, "end")
    assert end.level == "error" and "NOT down: 1" in end.message
    # The rest flew the route to its end.
    from swarmctl.record.flightlog import read_flight_log

    log = read_flight_log(tmp_path / "flight.jsonl")
    hold = [i for i, p in enumerate(log.phase) if p == "hold"]
    assert hold and np.linalg.norm(log.leader[hold[-1]] - [24, 0]) < 0.5


def test_predicted_geofence_breach_holds_then_lands(tmp_path) -> None:
    fence = [[-10, -10], [-10, 10], [10, 10], [10, -10]]  # the route leaves it at north 10
    m = mission(geofence={"polygon": fence, "lookahead": 2.0})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == FAILSAFE_HOLD
    (ev,) = events(result, "geofence")
    assert "outside the fence polygon" in ev.message
    assert "failsafe-hold" in [e.data.get("phase") for e in events(result, "phase")]
    # Held before the fence: nobody crossed north 10 (plus the stopping distance).
    path = np.array(truth["path"])
    assert path[..., 0].max() < 10.5
    assert result.landed and all_down(truth)


def test_min_separation_breach_holds_then_lands(tmp_path) -> None:
    # Stacked without layers, vehicles 6 m apart; a 7 m minimum is breached at once.
    m = mission(flight={"layer_step": 0.0}, failsafe={"min_separation": 7.0})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == FAILSAFE_HOLD
    (ev,) = events(result, "separation")
    assert "apart (< 7 m)" in ev.message
    assert result.landed and all_down(truth)


def test_stale_telemetry_holds_until_fresh_then_goes_on(tmp_path) -> None:
    m = mission(failsafe={"stale_after": 0.3, "link_timeout": 5.0}, obstacles=[])  # (time)

    async def lose_gps(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        v = flight.sitl.vehicles[0]
        v.faults.gps_lost = True
        t = flight.sitl.sim_time
        while flight.sitl.sim_time < t + 1.0:
            await asyncio.sleep(0.01)
        v.faults.gps_lost = False

    result, _flight, _truth = fly(m, tmp_path, lose_gps)
    assert "stale" in kinds(result) and "fresh" in kinds(result)
    assert kinds(result).index("stale") < kinds(result).index("fresh")
    assert result.outcome == DONE and result.landed


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_operator_abort_holds_then_lands(autopilot, tmp_path) -> None:
    m = mission(sitl={"autopilot": autopilot})

    async def abort(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        flight.request_abort()

    result, _flight, truth = fly(m, tmp_path, abort)
    assert result.outcome == ABORT
    ks = kinds(result)
    assert "abort" in ks
    phases = [e.data.get("phase") for e in events(result, "phase")]
    assert phases.index("abort-hold") < phases.index("landing")
    assert result.landed and all_down(truth)


def test_a_crash_in_the_control_loop_stops_and_lands_every_vehicle(tmp_path) -> None:
    m = mission()

    async def break_controller(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")

        def broken(*args, **kwargs):
            raise RuntimeError("controller bug")

        flight.control.step = broken

    result, _flight, truth = fly(m, tmp_path, break_controller)
    (err,) = events(result, "error")
    assert "controller bug" in err.message
    assert result.landed and all_down(truth)


@pytest.mark.realtime
def test_a_stall_of_the_whole_process_is_waited_out_by_the_bundled_sitl(tmp_path) -> None:
    """0.2 s of wall with nothing running, mid-route, at speedup 10: leapt, 2 s without
    setpoints would take PX4 out of OFFBOARD (COM_OF_LOSS_T 1 s) and end the flight
    ``stream-gap``. The in-process stand-in waits out all but 50 ms of it and says so.

    Real time, as ``swarmctl fly`` flies by default (a stall needs a wall). A busy
    machine may add stalls of its own, which the stand-in waits out alike: the test
    judges the longest."""
    m = mission(leader={**BASE["leader"], "waypoints": [[12, 0]]}, obstacles=[])

    async def stall(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        time.sleep(0.2)

    result, flight, truth = fly(m, tmp_path, stall)
    assert result.outcome == DONE and result.landed and all_down(truth), kinds(result)
    assert not events(result, "stream-gap") and not events(result, "vehicle-lost")
    assert 0.13 < max(flight.sitl.host_stalls) < 0.2
    (warning,) = [e for e in events(result, "sitl") if e.level == "warning"]
    assert re.search(r"held the simulation up \d+ times? past 50 ms", warning.message)


def test_a_land_unanswered_through_all_its_tries_is_sent_again(tmp_path) -> None:
    """Vehicle 2's link is cut for 8 s as the landing begins: its LAND goes unanswered
    through all 12 tries (6 s), as in a long radio fade. It used to be left hovering in
    HOLD; the next round of tries lands it."""
    m = mission(leader={**BASE["leader"], "waypoints": [[12, 0]]}, obstacles=[])
    cut: list[float] = []

    def on_event(event) -> None:  # synchronous: before the first LAND goes out
        if event.kind == "phase" and event.message.endswith("→ landing") and not cut:
            sitl = flight_box["flight"].sitl
            cut.append(sitl.sim_time)
            sitl.vehicles[1].faults.cuts.append((sitl.sim_time, sitl.sim_time + 8.0))

    flight_box: dict = {}

    async def listen(flight: Flight) -> None:
        flight_box["flight"] = flight
        flight.port.subscribe(on_event)

    result, _flight, truth = fly(m, tmp_path, listen)
    assert cut, kinds(result)
    failed = [e for e in events(result, "command-failed") if e.sysid == 2]
    assert failed and "land failed" in failed[0].message
    assert result.landed and all_down(truth), [e.message for e in result.events[-6:]]


def test_bad_mission_file_commands_nothing(tmp_path) -> None:
    import subprocess
    import sys

    data = copy.deepcopy(BASE)
    data["flight"]["altitude"] = -5
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"{path}: flight.altitude: Input should be greater than 0" in proc.stderr
    assert proc.stdout == ""  # no event: no SITL spawned, no link opened


def test_a_signed_flight_flies_with_the_key_from_the_environment(tmp_path, monkeypatch) -> None:
    key = bytes(range(32))
    monkeypatch.setenv("SWARMCTL_TEST_KEY", key.hex())
    # No obstacle: it only slows the leader (the suite's time).
    m = mission(
        vehicles={**BASE["vehicles"], "signing": {"key_env": "SWARMCTL_TEST_KEY"}}, obstacles=[]
    )
    result, flight, _truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.landed
    assert flight.sitl.cfg.signing_key == key
    # The SITL refuses unsigned frames when keyed: none of ours was refused, and it
    # received (and so accepted) our commands.
    counters = flight.sitl.counters()
    assert counters["rejected_signature"] == 0 and counters["received"] > 0, counters
    assert key.hex() not in (tmp_path / "flight.jsonl").read_text()


def _forged_heartbeat(day_ahead: bool = True) -> bytes:
    """A HEARTBEAT claiming vehicle 1, signed with the wrong key on link 1, a day ahead."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, 1, 1)
    mav.signing.secret_key = bytes(32 * [0xAA])
    mav.signing.link_id = 1
    mav.signing.sign_outgoing = True
    ahead = 86400 if day_ahead else 0
    mav.signing.timestamp = int((time.time() + ahead - 1420070400) * 100_000)
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3
    )
    return hb.pack(mav)


def test_a_signed_flight_flies_through_forged_far_future_frames(tmp_path, monkeypatch) -> None:
    """Issue 9, bug 2: one forged frame a second at the bridge's port locked it out."""
    key = bytes(range(32))
    monkeypatch.setenv("SWARMCTL_TEST_KEY", key.hex())
    # No obstacle: it only slows the leader (the suite's time).
    m = mission(
        vehicles={**BASE["vehicles"], "signing": {"key_env": "SWARMCTL_TEST_KEY"}}, obstacles=[]
    )
    sent = {"n": 0}

    async def forge(flight: Flight) -> None:
        while not flight.links.connections:
            await asyncio.sleep(0.01)
        port = flight.links.connections[0].local_address[1]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            while True:
                sock.sendto(_forged_heartbeat(), ("127.0.0.1", port))
                sent["n"] += 1
                await asyncio.sleep(1.0 / SPEEDUP)  # one a second of vehicle time
        finally:
            sock.close()

    result, _flight, truth = fly(m, tmp_path, forge)
    assert sent["n"] >= 20
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    assert all_down(truth)
    assert not events(result, "vehicle-lost") and not events(result, "stream-gap")
    # Every forged frame was counted as a bad signature, and none was taken for a vehicle.
    assert result.link["bad_signature"] >= sent["n"] - 1, result.link
    assert result.link["replayed"] == 0 and result.link["unsigned"] == 0
    summary = [json.loads(x) for x in (tmp_path / "flight.jsonl").read_text().splitlines()][-1]
    assert summary["link"]["bad_signature"] == result.link["bad_signature"]


def test_the_paper_mission_flies_on_the_sitl(tmp_path) -> None:
    from swarmctl.mission import load_mission

    m = load_mission(Path(__file__).parent.parent / "configs" / "paper-rect4.yaml")
    result, flight, _truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    assert flight.control.ctrl.name == "mapf"
    assert 60 < result.formed_at < 250  # S_max = 0.1: the paper's ~110 time units
