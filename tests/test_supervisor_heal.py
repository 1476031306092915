"""Issue 24's decisions, tick by tick, on made-up snapshots (pure logic): a vehicle lost
to its link rejoins once heard again (and only then), and a low battery leaves."""

from __future__ import annotations

import numpy as np
from test_supervisor import SQUARE, FakeController, N, policy, snap

from swarmctl.fly.heal import RECLAIM_TIMEOUT, Approach, RejoinStep, approach_command, push_away
from swarmctl.fly.states import Outcome, VehicleState
from swarmctl.fly.supervisor import Policy, Supervisor


class SlotController(FakeController):
    """The fake controller with slots: slot j is SQUARE[j], the leader still."""

    def __init__(self) -> None:
        super().__init__()
        self.flown = list(range(N))  # the slot of each commanded vehicle, in order
        self.admitted: list[tuple[int, int]] = []

    def retire(self, index, x):
        super().retire(index, x)
        return self.flown.pop(index)

    def free_slots(self):
        return np.array(sorted(set(range(N)) - set(self.flown)), dtype=int)

    def slot_position(self, slot):
        return SQUARE[slot, :2].copy()

    def slot_velocity(self):
        return np.zeros(2)

    def admit(self, slot, x):
        self.flown.append(slot)
        self.admitted.append((slot, len(x)))


def healing(altitudes=(10.0, 12.0, 14.0, 16.0), **failsafe) -> tuple[Supervisor, SlotController]:
    p = policy(**{"on_link_loss": "rejoin", "min_separation": 2.0, **failsafe})
    p = Policy(**{**p.__dict__, "altitudes": np.array(altitudes), "hold_mode": ("HOLD",) * N,
                  "column_radius": 2.0, "approach_speed": 4.0})  # fmt: skip
    sv, fc = Supervisor(p), SlotController()
    sv.start_control(fc)
    return sv, fc


def layered(ned=None) -> np.ndarray:
    """SQUARE on the layers 10, 12, 14, 16 m."""
    out = SQUARE.copy() if ned is None else ned.copy()
    out[:, 2] = [-10.0, -12.0, -14.0, -16.0]
    return out


def lose_and_hear(sv: Supervisor, where=None, mode="HOLD"):
    """Vehicle 2 (index 1) silent past the link timeout, then heard again in ``mode``."""
    d = sv.decide(snap(1.0, ned=layered(), position_age={1: 4.0}, heard_age={1: 4.0}))
    assert sv.states[1] == VehicleState.LOST and d.retired == [1]
    ned = layered() if where is None else where
    return sv.decide(snap(2.0, ned=ned, in_velocity_mode={1: False}, mode={1: mode}))


def steps(d) -> list[str]:
    return [n.data.get("step") for n in d.notices if n.kind == "rejoin"]


def test_a_lost_vehicle_heard_again_is_reclaimed_flown_to_its_old_slot_and_admitted():
    sv, fc = healing()
    away = layered()
    away[1, :2] = [-10.0, 8.0]  # 10 m behind its slot, on its own layer (12 m)
    d = lose_and_hear(sv, away)
    assert d.reclaim == [1] and sv.states[1] == VehicleState.REJOINING
    assert steps(d) == ["reclaim"] and d.notices[-1].data["slot"] == 1  # its old slot
    # Not yet in OFFBOARD: streamed a zero velocity (PX4 wants the stream first).
    row = list(d.targets).index(1)
    np.testing.assert_allclose(d.velocity[row], 0.0)
    # In OFFBOARD: flown towards its slot on its own layer (12 m is 2 m from the others).
    d = sv.decide(snap(2.1, ned=away))
    v = d.velocity[list(d.targets).index(1)]
    assert v[0] > 3.0 and abs(v[1]) < 1.0 and abs(v[2]) < 0.1
    assert sv.healing.approaches[1].cross_at == 12.0 and steps(d) == ["transit"]
    # At its slot, on its layer: the controller flies it again.
    d = sv.decide(snap(8.0, ned=layered()))
    assert steps(d) == ["joined"] and sv.states[1] == VehicleState.CONTROLLED
    assert fc.admitted == [(1, 4)] and sv.commanded == [0, 2, 3, 1] and sv.healing.rejoins == {1: 1}
    assert not sv.healing.approaches


def test_without_a_free_layer_it_climbs_above_the_others_crosses_and_descends():
    sv, _ = healing(altitudes=(10.0, 10.0, 10.0, 10.0))
    ned = SQUARE.copy()
    ned[1, :2] = [-10.0, 8.0]
    lose_and_hear(sv, ned)
    ap = sv.healing.approaches[1]
    assert ap.cross_at == 14.0 and ap.layer == 10.0  # 2 x the 2 m separation above them
    d = sv.decide(snap(2.1, ned=ned))
    v = d.velocity[list(d.targets).index(1)]
    assert np.isclose(v[2], -sv.policy.max_climb) and np.hypot(*v[:2]) < 0.1  # straight up
    assert steps(d) == ["climb"]
    ned[1, 2] = -14.0
    d = sv.decide(snap(2.2, ned=ned))
    assert steps(d) == ["transit"]
    ned[1, :2] = SQUARE[1, :2] + [0.5, 0.0]
    d = sv.decide(snap(5.0, ned=ned))
    v = d.velocity[list(d.targets).index(1)]
    assert steps(d) == ["descend"] and np.isclose(v[2], sv.policy.max_climb)  # down over it
    ned[1, 2] = -10.2
    d = sv.decide(snap(9.0, ned=ned))
    assert steps(d) == ["joined"]


def test_continue_policy_never_reclaims():
    sv, _ = healing(on_link_loss="continue")
    d = lose_and_hear(sv)
    assert d.reclaim == [] and sv.states[1] == VehicleState.BACK


def test_a_pilot_s_vehicle_is_never_reclaimed():
    """A mode change on an unbroken link is a takeover: not reclaimed, even in HOLD."""
    sv, _ = healing()
    silence = np.full(N, 0.1)
    sv.decide(snap(1.0, ned=layered(), in_velocity_mode={1: False}, mode={1: "HOLD"},
                   silence=silence))  # fmt: skip
    assert sv.states[1] == VehicleState.TAKEN_OVER
    d = sv.decide(snap(2.0, ned=layered(), in_velocity_mode={1: False}, mode={1: "HOLD"}))
    assert d.reclaim == [] and sv.states[1] == VehicleState.TAKEN_OVER


def test_a_back_vehicle_in_a_pilot_s_mode_or_landing_is_not_reclaimed():
    for mode in ("POSCTL", "LAND", "RTL"):
        sv, _ = healing()
        d = lose_and_hear(sv, mode=mode)
        assert d.reclaim == [] and sv.states[1] == VehicleState.BACK, mode


def test_not_reclaimed_during_the_end_or_on_the_ground():
    sv, _ = healing()
    sv.decide(snap(1.0, ned=layered(), position_age={1: 4.0}, heard_age={1: 4.0}))
    sv.request(Outcome.LAND_ALL)  # the operator's end
    d = sv.decide(snap(2.0, ned=layered(), in_velocity_mode={1: False}, mode={1: "HOLD"}))
    assert d.reclaim == [] and VehicleState.REJOINING not in sv.states
    sv, _ = healing()
    sv.decide(snap(1.0, ned=layered(), position_age={1: 4.0}, heard_age={1: 4.0}))
    d = sv.decide(snap(2.0, ned=layered(), relative_altitude={1: 0.2}, mode={1: "HOLD"},
                       in_velocity_mode={1: False}))  # fmt: skip
    assert d.reclaim == [] and sv.states[1] == VehicleState.BACK  # down: not flown again


def test_a_rejoining_vehicle_silent_again_is_lost_and_one_that_never_switches_is_given_up():
    sv, _ = healing()
    lose_and_hear(sv)
    d = sv.decide(snap(2.5, ned=layered(), position_age={1: 4.0}))
    assert sv.states[1] == VehicleState.LOST and 1 in d.retired and steps(d) == ["lost"]
    sv, _ = healing()
    lose_and_hear(sv)
    late = 2.0 + RECLAIM_TIMEOUT + 0.1
    d = sv.decide(snap(late, ned=layered(), in_velocity_mode={1: False}, mode={1: "HOLD"}))
    assert sv.states[1] == VehicleState.BACK and steps(d) == ["failed"]


def test_a_low_battery_leaves_climbs_to_a_free_layer_and_lands_when_nothing_is_below():
    sv, fc = healing(min_battery_flight=25.0)
    battery = np.array([80.0, 80.0, 20.0, 80.0])
    d = sv.decide(snap(1.0, ned=layered(), battery=battery))
    assert sv.states[2] == VehicleState.LEAVING and 2 not in sv.commanded
    assert fc.retired == [2] and 2 not in d.retired  # still streamed
    assert [n.kind for n in d.notices] == ["battery"]
    assert sv.healing.departures[2].layer == 20.0  # 4 m above the highest layer (16 m)
    v = d.velocity[list(d.targets).index(2)]
    assert np.isclose(v[2], -sv.policy.max_climb)  # climbing at the limit
    up = layered()
    up[2, 2] = -20.0
    below = up.copy()
    below[0, :2] = up[2, :2] + [0.5, 0.0]  # vehicle 1 under it
    d = sv.decide(snap(2.0, ned=below, battery=battery))
    assert d.land == [] and sv.states[2] == VehicleState.LEAVING
    d = sv.decide(snap(3.0, ned=up, battery=battery))
    assert d.land == [2] and 2 in d.retired and sv.states[2] == VehicleState.LANDING
    assert d.notices[-1].data["step"] == "land"


def test_battery_check_off_by_default():
    sv, _ = healing()
    sv.decide(snap(1.0, ned=layered(), battery=np.array([5.0, 5.0, 5.0, 5.0])))
    assert sv.commanded == [0, 1, 2, 3]


def test_push_away_and_the_approach_step_are_pure():
    assert np.allclose(push_away(np.zeros(2), np.array([[10.0, 0.0]]), 4.0, 2.0), 0.0)
    v = push_away(np.zeros(2), np.array([[1.0, 0.0]]), 4.0, 2.0)
    np.testing.assert_allclose(v, [-1.5, 0.0])
    ap = Approach(0, 0.0, RejoinStep.TRANSIT, 12.0, 12.0)
    v, up, step = approach_command(
        ap, np.zeros(2), 12.0, np.array([20.0, 0.0]), np.array([2.0, 0.0]), np.zeros(2), 4.0, 1.5
    )
    np.testing.assert_allclose(v, [4.0, 0.0]) and abs(up) < 1e-9
    assert step == RejoinStep.TRANSIT
