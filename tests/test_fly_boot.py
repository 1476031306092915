"""Cold starts: the bridge waits like a pilot for vehicles that boot like the real firmware.

The stand-in's realistic boot replays what the recordings in ``shared/real-firmware``
show (ArduCopter armable in GUIDED only with the EKF's absolute position, ~41 s after
power-on; PX4 SIH after ~2 s), on simulated time: at speedup 10 the ArduCopter wait is
about 4 s of wall time. The flight is started together with the stand-in.
"""

from __future__ import annotations

import pytest
from test_fly import BASE, events, fly, kinds, mission

from swarmctl.fly.errors import PreflightFailed
from swarmctl.fly.flight import Flight, Outcome

pytestmark = pytest.mark.integration


@pytest.mark.parametrize(
    ("autopilot", "speedup"),
    # PX4 SIH is armable ~2.5 s after power-on: at speedup 4 (0.6 s of wall time) that
    # is still a wait, and the flight after it stays short.
    [("px4", 4.0), ("ardupilot", 10.0)],
)
def test_a_cold_start_waits_for_every_vehicle_then_flies_and_lands(autopilot, speedup, tmp_path):
    m = mission(
        sitl={"autopilot": autopilot, "boot": "realistic", "speedup": speedup},
        vehicles={"ready_timeout": 30.0},
        # No obstacle and a 10 m leg: what is asserted is the wait before them (the
        # obstacle slows the leader to a quarter of its speed: 40 s of the 68 at px4).
        leader={**BASE["leader"], "waypoints": [[10, 0]]},
        obstacles=[],
    )
    result, flight, truth = fly(m, tmp_path)
    assert result.outcome == Outcome.DONE and result.formed and result.landed, kinds(result)
    assert not truth["armed"].any() and not truth["in_air"].any()
    waiting = events(result, "waiting")
    assert {e.sysid for e in waiting} == {1, 2, 3, 4}
    if autopilot == "ardupilot":
        # It waited for what a GUIDED take-off needs, and said why (its own words).
        reasons = " ".join(e.data["reason"] for e in waiting)
        assert "EKF absolute horizontal position" in reasons
        texts = [e.data["text"] for e in events(result, "statustext")]
        assert any(t.startswith(("PreArm:", "Arm:")) for t in texts) or "pre-arm" in reasons
        # Nothing was armed before every vehicle was ready.
        first_arm = next(i for i, e in enumerate(result.events) if e.kind == "airborne")
        ready = next(i for i, e in enumerate(result.events) if e.kind == "preflight")
        assert ready < first_arm
    # Every vehicle's status row is clear of its waiting reason once it flew.
    assert all(v.waiting is None for v in flight.status.vehicles)


def test_a_vehicle_that_never_becomes_ready_ends_the_flight_before_take_off(tmp_path):
    """A cold start in which vehicle 3's pre-arm check never passes: ArduCopter says why
    every 30 s ("PreArm: …"); after ready_timeout (80 s of vehicle time) the flight
    ends naming it and its reason, with nothing armed."""
    m = mission(
        sitl={"autopilot": "ardupilot", "boot": "realistic", "speedup": 20.0},
        vehicles={"ready_timeout": 4.0},
    )

    async def fault(flight: Flight) -> None:
        import asyncio

        while flight.sitl is None or not flight.sitl.vehicles:
            await asyncio.sleep(0.001)
        flight.sitl.vehicles[2].faults.prearm_fail = "PreArm: Compass not calibrated"

    seen: dict = {}
    with pytest.raises(PreflightFailed) as err:
        fly(m, tmp_path, fault, truth_out=seen)
    (problem,) = err.value.problems
    assert problem[0] == 3 and "PreArm: Compass not calibrated" in problem[1]
    assert "vehicle 3" in str(err.value)
    truth = seen["truth"]
    assert not truth["armed"].any() and truth["commands"] > 0
    # The others were ready (GUIDED, EKF position) but none was armed.
    flight = truth["flight"]
    assert all(flight.vehicles[k].ready for k in (0, 1, 3))
    assert not any(e.kind == "airborne" for e in flight.bus.history)


def test_an_arm_refused_after_the_others_armed_disarms_them_on_the_ground(tmp_path):
    """No partial swarm: vehicle 3 refuses its arm (its checks fail just then)."""
    # Armed vehicles left on the ground disarm themselves after ~10 s (PX4
    # COM_DISARM_PRFLT): the refusal must be final well before, 8 s at speedup 4.
    m = mission(
        sitl={"autopilot": "px4", "boot": "fast", "speedup": 4.0},
        vehicles={"ready_timeout": 2.0},
    )
    seen: dict = {}

    async def fault_at_arming(flight: Flight) -> None:
        def on(event) -> None:
            if event.kind == "phase" and event.data.get("phase") == "arming":
                flight.sitl.vehicles[2].faults.prearm_fail = "Preflight Fail: ekf2 missing data"
                seen["armed_at_end"] = None

        flight.port.subscribe(on)

    with pytest.raises(PreflightFailed) as err:
        fly(m, tmp_path, fault_at_arming, truth_out=seen)
    assert "armed_at_end" in seen
    (problem,) = err.value.problems
    assert problem[0] == 3 and "arm refused" in problem[1] and "ekf2" in problem[1]
    truth = seen["truth"]
    assert not truth["armed"].any() and not truth["in_air"].any()
    flight = truth["flight"]
    disarmed = [e.sysid for e in flight.bus.history if e.kind == "disarm"]
    assert sorted(disarmed) == [1, 2, 4]
