"""Vehicles that differ (issue 20), flown end to end on the in-process stand-in: what a
swarm of non-clones exposed in the bridge, each flown with the stand-in option that
reproduces it (``sitl.power_on``, ``home_altitudes``, ``px4_takeoff_race``, the
``arm_refused`` fault)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from test_fly import ABORT, DONE, events, fly, kinds, mission, wait_phase

from swarmctl.fly.errors import PreflightFailed
from swarmctl.fly.flight import Flight
from swarmctl.link.errors import CommandTimeout
from swarmctl.link.vehicle import Vehicle
from swarmctl_sitl.modes import Mode

pytestmark = pytest.mark.integration


def _ticks(path: Path) -> list[dict]:
    return [
        rec
        for rec in (json.loads(line) for line in path.read_text().splitlines())
        if rec["type"] == "tick"
    ]


def test_a_change_of_reference_vehicle_never_leaps_mission_time(tmp_path) -> None:
    """PX4 ×4 powered on 20 s apart (vehicle 1 last), vehicle 1's link cut 20 s into
    formation control: the clock's reference passes to vehicle 2, booted 20 s earlier.
    Mission time must neither leap nor change pace, and the three fly on."""
    m = mission(
        leader={"start": [0, 0], "waypoints": [[90, 0]], "speed": 2.0},
        obstacles=[],
        vehicles={"connect_timeout": 30.0, "ready_timeout": 30.0},
        failsafe={"link_timeout": 2.0, "on_link_loss": "continue"},
        sitl={
            "speedup": 5.0,
            "power_on": [60, 40, 20, 0],
            "faults": {"cut": {"vehicle": 1, "at": 20.0, "for": 100.0}},
        },
    )
    paced: list[tuple[float, float]] = []

    async def pace_spy(flight: Flight) -> None:
        """The bridge's vehicle clock beside the stand-in's own, every 0.2 s of the
        loop's clock from the first control tick on."""
        await wait_phase(flight, "gather", "form", "trajectory", timeout=120.0)
        while True:
            paced.append((flight.clock.now(), flight.sitl.sim_time))
            await asyncio.sleep(0.2)

    result, _flight, truth = fly(m, tmp_path, pace_spy)
    assert result.outcome == DONE, kinds(result)
    assert [e.sysid for e in events(result, "vehicle-lost")] == [1]
    assert not truth["armed"][1:].any() and not truth["in_air"][1:].any()
    ticks = _ticks(tmp_path / "flight.jsonl")
    t = np.array([r["t"] for r in ticks])
    dt = np.diff(t)
    median = float(np.median(dt))
    assert dt.max() <= 2 * median, f"mission time step {dt.max():.3f} s, median {median:.3f}"
    # Nor does it change pace: over every 2 s, the bridge's vehicle seconds per second of
    # the stand-in's own clock stay 1. The old clock read a rate of ~10 (the speedup
    # is 5) for the 4 s its window held both vehicles' samples, and the leader leapt
    # ahead. (The stand-in's clock, not the log's wall stamps: on simulated time the
    # wall says only how fast this machine is.)
    bridge, standin = np.array(paced).T
    pace = (bridge[10:] - bridge[:-10]) / (standin[10:] - standin[:-10])
    assert pace.min() >= 0.8 and pace.max() <= 1.2, (pace.min(), pace.max())
    lost_at = events(result, "vehicle-lost")[0].t
    errors = [
        e
        for r in ticks
        if r["t"] > lost_at and r["phase"] == "trajectory"
        for e in r["errors"][1:]
        if e is not None
    ]
    assert len(errors) > 3 * 10 * 5  # three vehicles, at least 5 s of route after the loss
    p95 = float(np.percentile(errors, 95))
    assert p95 <= 1.0, f"trajectory p95 after the loss {p95:.2f} m"


def _arming_mission(autopilot: str = "px4"):
    """rect4, one vehicle (3) refusing to arm for 60 vehicle seconds though ready."""
    return mission(
        vehicles={"ready_timeout": 20.0},
        sitl={
            "autopilot": autopilot,
            "speedup": 5.0,
            "faults": {"arm_refused": {"vehicle": 3, "for": 60.0}},
        },
    )


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_an_abort_while_one_vehicle_refuses_to_arm_disarms_the_armed_ones(
    autopilot, tmp_path
) -> None:
    """The others arm, vehicle 3 is refused, the operator aborts in that window: every
    vehicle ends disarmed (read from the stand-in) and the end says what was armed."""
    m = _arming_mission(autopilot)

    async def abort(flight: Flight) -> None:
        await wait_phase(flight, "arming", timeout=60.0)
        loop = asyncio.get_running_loop()
        end = loop.time() + 10.0
        # The window as the operator sees it: three armed, vehicle 3 refused.
        while sum(v.armed for v in flight.vehicles) < 3:
            assert loop.time() < end, "the three others never armed"
            await asyncio.sleep(0.01)
        assert not flight.sitl.fleet.armed[2] and flight.sitl.fleet.armed.sum() == 3
        flight.request_abort()

    result, _flight, truth = fly(m, tmp_path, abort)
    assert result.outcome == ABORT
    assert not truth["armed"].any() and not truth["in_air"].any()
    texts = [e.message for e in result.events]
    assert not any("nothing was armed" in t for t in texts), texts
    end = events(result, "end")[-1]
    assert "3 of 3 armed vehicles down and disarmed" in end.message, end.message
    assert result.landed
    assert not [e for e in result.events if "traceback" in e.data]
    assert sorted(e.sysid for e in events(result, "disarm")) == [1, 2, 4]


def test_an_arm_that_times_out_disarms_the_armed_ones_and_names_it(tmp_path, monkeypatch):
    """A CommandTimeout from one vehicle's arm (its ACKs lost) is a named pre-flight
    failure, not a traceback, and the vehicles that armed meanwhile are disarmed."""
    m = mission(sitl={"speedup": 5.0})
    real_arm = Vehicle.arm

    async def arm(self, *args, **kwargs):
        if self.sysid == 3:
            await asyncio.sleep(0.5)  # the others arm meanwhile
            raise CommandTimeout(f"arm: no COMMAND_ACK from vehicle {self.id} after 12 tries")
        return await real_arm(self, *args, **kwargs)

    monkeypatch.setattr(Vehicle, "arm", arm)
    out: dict = {}
    with pytest.raises(PreflightFailed, match=r"vehicle 3: arm failed: arm: no COMMAND_ACK"):
        fly(m, tmp_path, truth_out=out)
    truth = out["truth"]
    assert not truth["armed"].any()
    history = truth["flight"].bus.history
    assert sorted(e.sysid for e in history if e.kind == "disarm") == [1, 2, 4]
    end = [e for e in history if e.kind == "end"][-1]
    assert "nothing was armed" not in end.message
    assert "3 of 3 armed vehicles down and disarmed" in end.message, end.message
    assert not [e for e in history if "traceback" in e.data]


def test_px4_offboard_asked_for_as_the_take_off_ends_is_not_lost(tmp_path) -> None:
    """PX4 acknowledges a mode change in AUTO_TAKEOFF and loses it to AUTO_LOITER when
    the take-off completes first (``px4_takeoff_race``: 1 s makes the race certain for a
    vehicle still finishing its climb). The flight must fly on and end done."""
    m = mission(
        flight={"altitude": 8.0, "layer_step": 3.0},
        failsafe={"min_separation": 1.0},
        sitl={"speedup": 5.0, "px4_takeoff_race": 1.0, "climb_spread": 0.2},
    )
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    assert not [e for e in result.events if e.kind == "error"]
    assert not truth["armed"].any() and not truth["in_air"].any()


def test_layers_hold_their_order_over_uneven_ground(tmp_path) -> None:
    """ArduCopter ×4 with homes 0, +3, −3 and +1.5 m off the origin: take-off climbs each
    to its layer above the origin (not above its own home), so from the first control
    tick to the landing the heights above the origin keep the layers' order, neighbours
    at least 1 m apart."""
    m = mission(
        flight={"altitude": 10.0, "layer_step": 2.0},  # rect4's layers
        geofence={"max_altitude": 40},
        sitl={"autopilot": "ardupilot", "home_altitudes": [0, 3, -3, 1.5]},
    )
    result, _flight, _truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    ticks = [r for r in _ticks(tmp_path / "flight.jsonl") if r["phase"] != "landing"]
    assert len(ticks) > 100
    up = np.array([[x[2] for x in r["x"]] for r in ticks])  # (T, 4), above the origin
    gaps = np.diff(up, axis=1)  # layer k+1 above layer k
    worst = float(gaps.min())
    assert worst >= 1.0, f"neighbouring layers {worst:.2f} m apart at tick {gaps.min(1).argmin()}"


def test_a_second_abort_never_interrupts_a_landing_under_way(tmp_path) -> None:
    """Ctrl-C mid-route (hold, then landing), Ctrl-C again once every vehicle shows LAND:
    no vehicle is sent a hold, every one lands (issue 20: all four were left hovering
    in HOLD)."""
    m = mission(sitl={"speedup": 5.0})
    seen: dict = {}

    async def abort_twice(flight: Flight) -> None:
        await wait_phase(flight, "trajectory", timeout=60.0)
        flight.request_abort()
        await wait_phase(flight, "landing")
        loop = asyncio.get_running_loop()
        end = loop.time() + 10.0
        while not all(v.mode == Mode.LAND for v in flight.sitl.vehicles):
            assert loop.time() < end
            await asyncio.sleep(0.01)
        flight.request_abort()
        seen["modes"] = set()
        while True:  # what the stand-in's vehicles do from then on
            seen["modes"] |= {v.mode for v in flight.sitl.vehicles if v.armed}
            await asyncio.sleep(0.01)

    result, _flight, truth = fly(m, tmp_path, abort_twice)
    second = events(result, "abort")[-1]
    assert second.data["landing"] == [1, 2, 3, 4] and not second.data["hold"], second.message
    assert seen["modes"] <= {Mode.LAND}, seen["modes"]
    assert not truth["armed"].any() and not truth["in_air"].any()


def test_a_second_abort_while_hovering_lands_each_vehicle_where_it_is(tmp_path) -> None:
    """Ctrl-C, and Ctrl-C again while the swarm holds: side by side, nothing below any
    of them, so each is sent LAND where it is (none left hovering for want of a bridge)."""
    m = mission(sitl={"speedup": 5.0})

    async def abort_twice(flight: Flight) -> None:
        await wait_phase(flight, "trajectory", timeout=60.0)
        flight.request_abort()
        await wait_phase(flight, "abort-hold")
        flight.request_abort()

    result, _flight, truth = fly(m, tmp_path, abort_twice)
    second = events(result, "abort")[-1]
    assert sorted(second.data["land"] + second.data["landing"]) == [1, 2, 3, 4], second.message
    assert not second.data["hold"]
    assert not truth["armed"].any() and not truth["in_air"].any()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_an_rtl_end_comes_down_in_order_and_is_waited_for_until_down(autopilot, tmp_path):
    """``flight.end: rtl``: every vehicle sent home in the landing's safe order (here
    side by side: one wave), the end waiting as long as they come nearer the ground or
    home (a real RTL climbs to its return altitude first), done when each is down."""
    m = mission(flight={"end": "rtl"}, sitl={"autopilot": autopilot, "speedup": 10.0})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == DONE and result.landed, kinds(result)
    phases = [e.data.get("phase") for e in events(result, "phase")]
    assert "rtl" in phases and "landing" not in phases
    assert not events(result, "command-failed")
    assert not truth["armed"].any() and not truth["in_air"].any()


def test_a_launch_spot_near_the_fence_does_not_end_the_flight_in_a_failsafe(tmp_path):
    """Issue 20 (cube8-fly on real ArduCopter): on the way to the landing layout the
    look-ahead (position + command × 2 s) of the vehicle flying to a launch spot 1.5 m
    inside the fence's south edge left the polygon, and a perfect flight ended in a
    failsafe hold. It brakes onto its spot: judged there, the flight ends done."""
    from test_fly_3d import COLUMN
    from test_fly_3d import mission as mission_3d

    m = mission_3d(
        COLUMN,
        geofence={
            "polygon": [[-5.5, -20], [-5.5, 20], [30, 20], [30, -20]],
            "min_altitude": 3.0,
            "max_altitude": 30.0,
        },
    )
    result, _flight, truth = fly(m, tmp_path)
    assert not events(result, "geofence"), [e.message for e in events(result, "geofence")]
    assert result.outcome == DONE and result.landed, kinds(result)
    assert not truth["armed"].any() and not truth["in_air"].any()
