"""The flight's decisions, tick by tick, on made-up snapshots (pure logic, milliseconds).

Each failsafe of ``swarmctl fly`` and both bugs of the safety review are here as a row
or a short sequence of snapshots; the SITL flight tests check the same end to end.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from swarmctl.fly.geofence import Geofence
from swarmctl.fly.states import Outcome, Phase, VehicleState
from swarmctl.fly.supervisor import (
    TOGETHER,
    Policy,
    Snapshot,
    Supervisor,
    end_report,
    to_bring_down,
)
from swarmctl.mission.flight import FailsafeSpec

N = 4
SYSIDS = (1, 2, 3, 4)
#: A 2 × 2 square 8 m apart at 10 m (NED: down is -10).
SQUARE = np.array([[0, 0, -10], [0, 8, -10], [8, 0, -10], [8, 8, -10]], dtype=float)


@dataclass
class FakeStep:
    v: np.ndarray
    errors: np.ndarray
    formation_error: float = 0.0
    reached: bool = False
    phase: str = "trajectory"
    ctrl_phase: int = 2
    leader: np.ndarray = None
    nominal: np.ndarray = None
    done: bool = False


class FakeController:
    """Commands (1, 0) m/s to everyone; records what it was asked."""

    def __init__(self, done_at: float = np.inf) -> None:
        self.formed_at: float | None = None
        self.t_prev: float | None = None
        self.done_at = done_at
        self.steps: list[tuple[float, np.ndarray, np.ndarray | None]] = []
        self.velocities: list[np.ndarray | None] = []
        self.ages: list[np.ndarray | None] = []
        self.retired: list[int] = []

    def hold(self, t):  # the Controller protocol: a pause up to t is not integrated
        self.t_prev = t

    def step(self, t, x, foreign=None, velocity=None, age=None):
        self.steps.append((t, x.copy(), None if foreign is None else foreign.copy()))
        self.velocities.append(None if velocity is None else np.array(velocity))
        self.ages.append(None if age is None else np.array(age))
        self.t_prev = t
        m = len(x)
        return FakeStep(
            v=np.tile([1.0, 0.0], (m, 1)),
            errors=np.zeros(m),
            leader=np.zeros(2),
            nominal=np.zeros(2),
            done=t >= self.done_at,
        )

    def retire(self, index, x):
        self.retired.append(index)


def policy(autopilot: str = "px4", **failsafe) -> Policy:
    fs = FailsafeSpec(**{"link_timeout": 3.0, "stale_after": 0.5, **failsafe})
    timeout = 1.0 if autopilot == "px4" else 3.0
    mode = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    return Policy(
        failsafe=fs,
        sysids=SYSIDS,
        velocity_mode=(mode,) * N,
        setpoint_timeout=np.full(N, timeout),
        altitudes=np.full(N, 10.0),
        rate=10.0,
        max_time=100.0,
    )


def snap(t: float = 1.0, **changes) -> Snapshot:
    """A healthy swarm in OFFBOARD at 10 m, with ``changes`` (arrays or per-vehicle dicts)."""
    base = dict(
        t=t,
        since_last_tick=0.1,
        rate=1.0,
        ned=SQUARE.copy(),
        has_fix=np.ones(N, dtype=bool),
        position_age=np.full(N, 0.1),
        heard_age=np.full(N, 0.3),
        armed=np.ones(N, dtype=bool),
        in_velocity_mode=np.ones(N, dtype=bool),
        mode=("OFFBOARD",) * N,
        relative_altitude=np.full(N, 10.0),
        stream_gap=np.full(N, 0.05),
    )
    for key, value in changes.items():
        if isinstance(value, dict):  # {vehicle index: value}
            arr = np.array(base[key], copy=True) if key != "mode" else list(base[key])
            for k, x in value.items():
                arr[k] = x
            value = tuple(arr) if key == "mode" else arr
        base[key] = value
    return Snapshot(**base)


def controlling(p: Policy | None = None, control: FakeController | None = None) -> Supervisor:
    s = Supervisor(p or policy())
    s.start_control(control or FakeController())
    return s


def kinds(d) -> list[str]:
    return [n.kind for n in d.notices]


# --- a healthy tick ------------------------------------------------------------------
def test_a_healthy_tick_commands_every_vehicle_with_altitude_hold():
    s = controlling()
    d = s.decide(snap(ned=SQUARE + [0, 0, 2.0]))  # 2 m low: climb
    assert d.outcome is None and d.phase == Phase.TRAJECTORY == d.log_phase
    assert list(d.targets) == [0, 1, 2, 3]
    np.testing.assert_allclose(d.velocity[:, :2], np.tile([1.0, 0.0], (N, 1)))
    assert (d.velocity[:, 2] < 0).all()  # up is negative down


def test_the_controller_gets_each_commanded_position_s_age():
    fc = FakeController()
    s = controlling(control=fc)
    s.decide(snap(position_age={2: 0.3}))
    np.testing.assert_allclose(fc.ages[-1], [0.1, 0.1, 0.3, 0.1])


# --- bug 1: a stall is our failure, not four takeovers ---------------------------------
def test_bug1_a_stall_then_every_vehicle_in_hold_is_our_own_failsafe():
    s = controlling()
    # The stalled tick itself: late, nothing judged, every vehicle told to stop.
    late = s.decide(
        snap(since_last_tick=4.0, heard_age=np.full(N, 9.0), position_age=np.full(N, 9.0))
    )
    assert late.late and late.outcome is None and s.late_ticks == 1
    np.testing.assert_allclose(late.velocity, 0.0)
    assert list(late.targets) == [0, 1, 2, 3] and not late.notices
    # Next tick: PX4 fell back to HOLD after COM_OF_LOSS_T without our setpoints.
    d = s.decide(
        snap(
            t=1.1,
            in_velocity_mode=np.zeros(N, dtype=bool),
            mode=("HOLD",) * N,
            stream_gap=np.full(N, 4.0),
        )
    )
    assert d.outcome == Outcome.STREAM_GAP
    (n,) = d.notices
    assert n.kind == "stream-gap" and n.level == "error" and n.data["sysids"] == [1, 2, 3, 4]
    assert "stalled for 4.00 s" in n.message
    # Nobody was retired: all four are still ours to hold and land.
    assert s.commanded == [0, 1, 2, 3] and not d.retired
    assert to_bring_down(s.states, np.ones(N, dtype=bool)) == [0, 1, 2, 3]


@pytest.mark.parametrize(
    ("autopilot", "gap", "outcome"),
    [
        ("px4", 0.6, Outcome.STREAM_GAP),  # ≥ half of COM_OF_LOSS_T (1 s): ours
        ("px4", 0.3, None),  # an unbroken stream: the pilot's
        ("ardupilot", 2.0, Outcome.STREAM_GAP),  # GUIDED's 3 s
        ("ardupilot", 1.0, None),
    ],
)
def test_one_vehicle_leaving_is_ours_only_after_a_long_enough_stream_gap(autopilot, gap, outcome):
    s = controlling(policy(autopilot))
    d = s.decide(snap(in_velocity_mode={2: False}, mode={2: "HOLD"}, stream_gap={2: gap}))
    assert d.outcome == outcome
    if outcome is None:
        assert kinds(d) == ["takeover"] and d.retired == [2]
        assert s.states[2] == VehicleState.TAKEN_OVER and s.commanded == [0, 1, 3]


def test_a_genuine_single_takeover_keeps_the_others_flying_and_avoids_it():
    control = FakeController()
    s = controlling(control=control)
    d = s.decide(snap(in_velocity_mode={1: False}, mode={1: "POSCTL"}))
    (n,) = d.notices
    assert n.kind == "takeover" and n.sysid == 2 and n.level == "warning"
    assert "POSCTL" in n.message and control.retired == [1]
    # The three left fly on; the fourth, still in the air, is an obstacle to them.
    d = s.decide(snap(t=1.1, in_velocity_mode={1: False}, mode={1: "POSCTL"}))
    assert d.outcome is None and list(d.targets) == [0, 2, 3]
    _, x, foreign = control.steps[-1]
    assert len(x) == 3 and foreign.tolist() == [[0.0, 8.0]]


def test_two_vehicles_leaving_in_one_tick_is_our_failsafe():
    s = controlling()
    d = s.decide(snap(in_velocity_mode={0: False, 3: False}, mode={0: "HOLD", 3: "HOLD"}))
    assert d.outcome == Outcome.STREAM_GAP and "2 vehicles left at once" in d.notices[0].message


def test_a_second_vehicle_leaving_soon_after_the_first_makes_both_ours():
    s = controlling()
    s.decide(snap(t=1.0, in_velocity_mode={0: False}, mode={0: "HOLD"}))
    assert s.states[0] == VehicleState.TAKEN_OVER
    d = s.decide(
        snap(t=1.0 + TOGETHER / 2, in_velocity_mode={0: False, 2: False}, mode={2: "HOLD"})
    )
    assert d.outcome == Outcome.STREAM_GAP and d.notices[0].data["sysids"] == [1, 3]
    # The first is re-read as ours: brought down with the others.
    assert s.states[0] == VehicleState.CONTROLLED
    assert 0 in to_bring_down(s.states, np.ones(N, dtype=bool))


@pytest.mark.parametrize(
    ("policy_name", "outcome"),
    [("continue", None), ("hold", Outcome.FAILSAFE_HOLD), ("land", Outcome.LAND_ALL)],
)
def test_a_vehicle_that_left_after_its_link_fell_silent_is_lost_not_taken_over(
    policy_name, outcome
):
    # Its positions stopped for 8 s (a cut link): PX4 left OFFBOARD on its own failsafe.
    s = controlling(policy(on_link_loss=policy_name))
    silence = np.full(N, 0.1)
    silence[1] = 8.0
    d = s.decide(snap(in_velocity_mode={1: False}, mode={1: "HOLD"}, silence=silence))
    (n,) = d.notices
    assert n.kind == "vehicle-lost" and n.sysid == 2 and "its link, not a pilot" in n.message
    assert d.outcome == outcome and d.retired == [1] and 1 not in s.commanded
    # Ours to land at the end, unlike a pilot's vehicle.
    assert s.states[1] == VehicleState.BACK
    assert 1 in to_bring_down(s.states, np.ones(N, dtype=bool))


def test_a_silence_shorter_than_the_setpoint_timeout_explains_no_mode_change():
    s = controlling()
    silence = np.full(N, 0.1)
    silence[1] = 0.8  # PX4's COM_OF_LOSS_T is 1 s: it did not time out on us
    d = s.decide(snap(in_velocity_mode={1: False}, mode={1: "POSCTL"}, silence=silence))
    assert kinds(d) == ["takeover"] and s.states[1] == VehicleState.TAKEN_OVER
    assert 1 not in to_bring_down(s.states, np.ones(N, dtype=bool))


def test_a_second_takeover_long_after_the_first_is_a_takeover_too():
    s = controlling()
    s.decide(snap(t=1.0, in_velocity_mode={0: False}))
    d = s.decide(snap(t=2.0 + TOGETHER, in_velocity_mode={0: False, 2: False}))
    assert kinds(d) == ["takeover"] and s.commanded == [1, 3]


def test_a_disarmed_vehicle_has_left_control():
    s = controlling()
    d = s.decide(snap(armed={3: False}))
    assert kinds(d) == ["takeover"] and "disarmed" in d.notices[0].message


# --- links -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("policy_name", "outcome"),
    [("continue", None), ("hold", Outcome.FAILSAFE_HOLD), ("land", Outcome.LAND_ALL)],
)
def test_a_silent_vehicle_is_lost_per_the_link_loss_policy(policy_name, outcome):
    s = controlling(policy(on_link_loss=policy_name))
    d = s.decide(snap(heard_age={1: 3.5}, position_age={1: 3.5}))
    assert d.outcome == outcome and d.retired == [1]
    (n,) = d.notices
    assert n.kind == "vehicle-lost" and n.level == "error" and "nothing heard" in n.message
    assert s.states[1] == VehicleState.LOST and 1 not in s.commanded
    if outcome is None:
        assert list(d.targets) == [0, 2, 3]


def test_heartbeats_alone_keep_no_vehicle_flown():
    # HEARTBEATs arriving, positions not: lost once the position is link_timeout old.
    s = controlling()
    d = s.decide(snap(heard_age={1: 0.3}, position_age={1: 3.5}))
    (n,) = d.notices
    assert n.kind == "vehicle-lost" and "no position for 3 s" in n.message
    assert s.states[1] == VehicleState.LOST


def test_a_lost_vehicle_heard_again_is_back_and_not_reused_but_landed_at_the_end():
    s = controlling()
    s.decide(snap(position_age={1: 4.0}))
    d = s.decide(snap(t=1.1))
    assert kinds(d) == ["vehicle-back"] and s.states[1] == VehicleState.BACK
    assert 1 not in s.commanded
    assert 1 in to_bring_down(s.states, np.ones(N, dtype=bool))


def test_a_late_tick_judges_no_link():
    s = controlling()
    d = s.decide(
        snap(since_last_tick=1.0, heard_age=np.full(N, 10.0), position_age=np.full(N, 10.0))
    )
    assert d.late and not d.retired and s.commanded == [0, 1, 2, 3]
    # Under a speedup, "late" is in wall seconds scaled to the control rate.
    assert s.policy.late_after(10.0) == pytest.approx(0.25)
    assert s.policy.late_after(0.5) == pytest.approx(1.0)


# --- stale, pause, geofence, separation, the end of control ---------------------------
def test_stale_positions_hold_until_fresh_once_each():
    s = controlling()
    d1 = s.decide(snap(position_age={2: 0.8}))
    d2 = s.decide(snap(t=1.1, has_fix={2: False}))
    d3 = s.decide(snap(t=1.2))
    assert kinds(d1) == ["stale"] and d1.phase == Phase.STALE_HOLD
    np.testing.assert_allclose(d1.velocity, 0.0)
    assert kinds(d2) == [] and d2.phase == Phase.STALE_HOLD
    assert kinds(d3) == ["fresh"] and d3.phase == Phase.TRAJECTORY


def test_pause_holds_position_and_altitude_and_the_controller_skips_it():
    control = FakeController()
    s = controlling(control=control)
    s.pause(1.0)
    d = s.decide(snap(t=2.0, ned=SQUARE + [0, 0, 1.0]))
    assert d.phase == Phase.PAUSED and not control.steps and control.t_prev == 2.0
    np.testing.assert_allclose(d.velocity[:, :2], 0.0)
    assert (d.velocity[:, 2] < 0).all()
    assert s.resume() == 1.0 and s.paused_at is None


def test_a_pause_holds_each_vehicle_at_a_point_not_with_a_zero_velocity_alone():
    """PX4's velocity integrator would carry a vehicle on for metres on a zero setpoint:
    the pause fixes a point (half a second of its velocity ahead) and pulls it there."""
    from swarmctl.fly.supervisor import PAUSE_GAIN, PAUSE_LEAD, PAUSE_SPEED

    s = controlling()
    s.pause(1.0)
    moving = np.tile([2.0, 0.0, 0.0], (N, 1))  # 2 m/s north (NED) when paused
    d1 = s.decide(snap(t=1.1, velocity=moving))
    # The point is ahead: the first command still goes north, slower (a brake).
    expect = min(PAUSE_GAIN * 2.0 * PAUSE_LEAD, PAUSE_SPEED)
    np.testing.assert_allclose(d1.velocity[:, 0], expect)
    # Carried 1.5 m on: pulled back (south), capped; the point does not move with it.
    d2 = s.decide(snap(t=2.0, ned=SQUARE + [1.5, 0, 0], velocity=moving * 0.2))
    np.testing.assert_allclose(d2.velocity[:, 0], -PAUSE_GAIN * 0.5)
    np.testing.assert_allclose(d2.velocity[:, 1], 0.0)
    far = s.decide(snap(t=3.0, ned=SQUARE + [6.0, 0, 0]))
    np.testing.assert_allclose(np.linalg.norm(far.velocity[:, :2], axis=1), PAUSE_SPEED)
    # A new pause fixes new points.
    s.resume()
    s.pause(4.0)
    d3 = s.decide(snap(t=4.1, ned=SQUARE + [6.0, 0, 0]))
    np.testing.assert_allclose(d3.velocity[:, :2], 0.0)


def test_a_predicted_geofence_breach_holds_before_sending():
    p = replace(policy(), geofence=Geofence(radius=9.0, lookahead=2.0))
    s = controlling(p)
    d = s.decide(snap())  # (8, 8) is 11.3 m out already; (8, 0) + 2 s × 1 m/s = 10 m
    assert d.outcome == Outcome.FAILSAFE_HOLD and len(d.targets) == 0
    (n,) = d.notices
    assert n.kind == "geofence" and n.data["sysids"] == [3, 4] and "9 m from" in n.message


def test_separation_below_the_minimum_holds():
    ned = SQUARE.copy()
    ned[1] = ned[0] + [0.0, 0.6, 0.0]
    s = controlling(policy(min_separation=1.0))
    d = s.decide(snap(ned=ned))
    assert d.outcome == Outcome.FAILSAFE_HOLD and d.separation == pytest.approx(0.6)
    assert d.notices[0].data["sysids"] == [1, 2] and len(d.targets) == 0


@pytest.mark.parametrize(
    ("t", "done_at", "outcome", "kind"),
    [(5.0, 5.0, Outcome.DONE, None), (101.0, np.inf, Outcome.MAX_TIME, "max-time")],
)
def test_the_mission_ends_when_done_or_at_max_time(t, done_at, outcome, kind):
    s = controlling(control=FakeController(done_at))
    d = s.decide(snap(t=t))
    assert d.outcome == outcome and len(d.targets) == N  # the last velocities still go
    assert kinds(d) == ([] if kind is None else [kind])


def test_an_operator_request_and_an_empty_swarm_end_control():
    s = controlling()
    s.request(Outcome.RTL_ALL)
    assert s.decide(snap()).outcome == Outcome.RTL_ALL
    s = controlling(policy(on_link_loss="continue"))
    d = s.decide(snap(position_age=np.full(N, 9.0)))
    assert d.outcome == Outcome.NO_VEHICLES and kinds(d) == ["vehicle-lost"] * N


# --- the end of the flight tells the truth ---------------------------------------------
def _end(states, armed, alt, hb_age=None, ever=None):
    return end_report(
        SYSIDS,
        states,
        np.ones(N, dtype=bool) if ever is None else np.array(ever),
        np.array(armed, dtype=bool),
        np.array(alt, dtype=float),
        np.full(N, 0.5) if hb_age is None else np.array(hb_age, dtype=float),
        3.0,
    )


def test_bug1_end_four_vehicles_in_the_air_are_not_landed():
    taken = [VehicleState.TAKEN_OVER] * N
    assert to_bring_down(taken, np.ones(N, dtype=bool)) == []
    landed, ends, notices = _end(taken, [1, 1, 1, 1], [10, 11, 12, 13])
    assert not landed and [e.where for e in ends] == ["in the air"] * N
    assert [n.sysid for n in notices] == [1, 2, 3, 4]
    assert all(n.level == "warning" and n.kind == "not-landed" for n in notices)


def test_end_every_kind_of_vehicle_is_judged_by_its_telemetry():
    states = [
        VehicleState.LANDED,
        VehicleState.TAKEN_OVER,  # the pilot landed it: counts as down
        VehicleState.LOST,  # not heard: unknown
        VehicleState.LANDING,  # ours, still armed on the ground
    ]
    landed, ends, notices = _end(states, [0, 0, 1, 1], [0, 0, 8, 0.1], [0.5, 0.5, 9, 0.5])
    assert not landed
    assert [(e.sysid, e.landed, e.where) for e in ends] == [
        (1, True, "on the ground"),
        (2, True, "on the ground"),
        (3, False, "unknown"),
        (4, False, "armed on the ground"),
    ]
    assert [n.sysid for n in notices] == [3, 4]


def test_end_a_vehicle_never_armed_is_not_counted_and_all_down_is_landed():
    states = [VehicleState.LANDED] * 3 + [VehicleState.READY]
    landed, ends, notices = _end(states, [0] * N, [0] * N, ever=[1, 1, 1, 0])
    assert landed and [e.sysid for e in ends] == [1, 2, 3] and not notices


def test_end_a_lost_vehicle_heard_again_becomes_ours_to_land():
    s = controlling()
    s.decide(snap(heard_age={2: 4.0}, position_age={2: 4.0}))
    assert s.states[2] == VehicleState.LOST
    assert 2 not in to_bring_down(s.states, np.ones(N, dtype=bool))
    back, notes = s.heard_again(snap(t=9.0))
    assert back == [2] and [n.kind for n in notes] == ["vehicle-back"]
    assert s.states[2] == VehicleState.BACK
    assert 2 in to_bring_down(s.states, np.ones(N, dtype=bool))
    assert s.heard_again(snap(t=9.1)) == ([], [])  # once


FIX = (0, 473977420, 85455940, 488000, 10000, 0, 0, 0, 0)  # a GLOBAL_POSITION_INT's fields


def positions_at(gaps: list[float], wall: float = 100.0):
    """A Telemetry that got a position at ``wall`` and then after each of ``gaps`` (wall
    s); with the wall time of the last."""
    from swarmctl.link.telemetry import Telemetry

    t = Telemetry()
    t.position_fields(FIX, wall)
    for gap in gaps:
        wall += gap
        t.position_fields(FIX, wall)
    return t, wall


def test_the_telemetry_keeps_the_long_silences_of_a_link() -> None:
    t, wall = positions_at([0.1] * 49)  # 10 Hz
    fix = FIX
    wall += 0.1
    assert t.silence_since(0.0, wall) == pytest.approx(0.1)  # none kept, 0.1 s open
    wall += 2.0  # a cut link
    t.position_fields(fix, wall)
    assert list(t.silences) == [(wall, pytest.approx(2.1))]
    assert t.silence_since(wall - 1.0, wall + 0.1) == pytest.approx(2.1)
    assert t.silence_since(wall + 0.05, wall + 0.3) == pytest.approx(0.3)  # the open gap


def test_two_silences_a_blip_apart_are_one_for_the_setpoint_timeout() -> None:
    """The bursty-loss study's misread takeover: two fades of 0.6 s and 0.5 s with one
    position between them. No setpoint need have passed in that blip, so the vehicle's
    1 s timeout saw 1.2 s of silence; the longest single gap (0.6 s) said a pilot."""
    t, wall = positions_at([0.1] * 49)  # 10 Hz
    fix = FIX
    wall += 0.6  # a fade: the next position 0.6 s after the last
    t.position_fields(fix, wall)
    blip = wall
    wall += 0.6  # and another, right after the one position of a blip
    t.position_fields(fix, wall)
    for _ in range(3):
        wall += 0.1
        t.position_fields(fix, wall)
    assert t.silence_since(blip - 1.0, wall) == pytest.approx(0.6)  # one at a time
    assert t.silence_since(blip - 1.0, wall, merge=0.1) == pytest.approx(1.2)
    # Clear for 0.3 s between two fades: longer than the merge, so two silences.
    u, w = positions_at([0.1] * 20 + [0.6] + [0.1] * 3 + [0.5, 0.1])
    assert u.silence_since(0.0, w, merge=0.1) == pytest.approx(0.6)
    # Still open: the open gap joins the last silence when it follows it closely.
    wall += 0.1
    t.position_fields(fix, wall)  # the clear spell ends ...
    assert t.silence_since(blip - 1.0, wall + 0.5, merge=0.1) == pytest.approx(1.2)
    assert t.silence_since(blip - 1.0, wall + 0.5, merge=0.5) == pytest.approx(
        wall + 0.5 - (blip - 0.6)
    )
