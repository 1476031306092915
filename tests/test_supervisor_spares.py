"""Issue 24's spares, retire and the link's silence, tick by tick on made-up snapshots
(pure logic): four slots, vehicle index 4 the spare standing on the ground."""

from __future__ import annotations

import numpy as np
from test_supervisor import SQUARE, policy
from test_supervisor_heal import SlotController

from swarmctl.fly.heal import (
    SPARE_AFTER_LOSS,
    SPARE_LAUNCH_TIMEOUT,
    column_clear,
    nearest_spare,
)
from swarmctl.fly.states import Outcome, VehicleState
from swarmctl.fly.supervisor import TOGETHER, Policy, Snapshot, Supervisor, end_report

N5 = 5
SPARE = 4
#: The square on the layers 10, 12, 14, 16 m, and the spare on the ground 20 m south.
WHERE = np.vstack([SQUARE, [[-20.0, 0.0, 0.0]]])
WHERE[:4, 2] = [-10.0, -12.0, -14.0, -16.0]


def sparing(**failsafe) -> tuple[Supervisor, SlotController]:
    p = policy(**{"min_separation": 2.0, **failsafe})
    p = Policy(**{**p.__dict__, "sysids": (1, 2, 3, 4, 5),
                  "velocity_mode": ("OFFBOARD",) * N5, "setpoint_timeout": np.full(N5, 1.0),
                  "altitudes": np.array([10.0, 12.0, 14.0, 16.0, np.nan]),
                  "hold_mode": ("HOLD",) * N5, "column_radius": 2.0, "approach_speed": 4.0,
                  "spares": (SPARE,)})  # fmt: skip
    sv, fc = Supervisor(p), SlotController()
    sv.start_control(fc)
    return sv, fc


def snap5(t: float, ned=None, **changes) -> Snapshot:
    """Four vehicles flying in OFFBOARD, the spare disarmed on the ground in HOLD."""
    base = dict(
        t=t, since_last_tick=0.1, rate=1.0,
        ned=(WHERE if ned is None else ned).copy(), has_fix=np.ones(N5, dtype=bool),
        position_age=np.full(N5, 0.1), heard_age=np.full(N5, 0.3),
        armed=np.array([True] * 4 + [False]),
        in_velocity_mode=np.array([True] * 4 + [False]),
        mode=("OFFBOARD",) * 4 + ("HOLD",),
        relative_altitude=np.array([10.0, 12.0, 14.0, 16.0, 0.0]),
        stream_gap=np.full(N5, 0.05), silence=np.full(N5, 0.1),
        battery=np.full(N5, 80.0),
    )  # fmt: skip
    for key, value in changes.items():
        if isinstance(value, dict):
            arr = list(base[key]) if key == "mode" else np.array(base[key], copy=True)
            for k, x in value.items():
                arr[k] = x
            value = tuple(arr) if key == "mode" else arr
        base[key] = value
    return Snapshot(**base)


def spare_steps(d) -> list[str]:
    return [n.data.get("step") for n in d.notices if n.kind == "spare"]


def test_the_spare_is_not_flown_until_a_slot_is_vacated():
    sv, _ = sparing()
    assert sv.commanded == [0, 1, 2, 3] and sv.states[SPARE] == VehicleState.SPARE
    d = sv.decide(snap5(1.0))
    assert SPARE not in d.targets and d.launch == [] and not sv.healing.vacancies


def test_a_low_battery_brings_in_the_spare_to_its_layer_and_slot():
    sv, fc = sparing(min_battery_flight=25.0)
    d = sv.decide(snap5(1.0, battery={2: 20.0}))
    assert sv.states[2] == VehicleState.LEAVING
    # The same tick: the spare launches vertically to the vacated layer (14 m is free:
    # 2 m from 12 and 16), for the vacated slot.
    assert d.launch == [(SPARE, 14.0)] and sv.states[SPARE] == VehicleState.JOINING
    assert spare_steps(d) == ["launch"] and d.notices[-1].data["slot"] == 2
    assert SPARE not in d.targets  # not streamed while its take-off flies it
    # Taking off (AUTO_TAKEOFF): still not streamed.
    up = WHERE.copy()
    up[SPARE, 2] = -7.0
    d = sv.decide(snap5(5.0, up, battery={2: 20.0}, armed={SPARE: True},
                        mode={SPARE: "AUTO_TAKEOFF"}, relative_altitude={SPARE: 7.0}))  # fmt: skip
    assert SPARE not in d.targets
    # At 14 m in OFFBOARD: flown towards its slot (8, 0), north at the speed cap.
    up[SPARE, 2] = -14.0
    flying = dict(armed={SPARE: True}, in_velocity_mode={SPARE: True},
                  mode={SPARE: "OFFBOARD"}, relative_altitude={SPARE: 14.0})  # fmt: skip
    d = sv.decide(snap5(10.0, up, battery={2: 20.0}, **flying))
    v = d.velocity[list(d.targets).index(SPARE)]
    assert v[0] > 3.0 and abs(v[2]) < 0.5 and spare_steps(d) == ["transit"]
    # At its slot (vehicle 3 landed below by then): the controller flies it, on the
    # vacated layer; no rejoin counted.
    up[SPARE] = [8.0, 0.0, -14.0]
    up[2, 2] = 0.0
    flying["armed"][2] = False
    flying["relative_altitude"][2] = 0.0
    d = sv.decide(snap5(20.0, up, battery={2: 20.0}, **flying))
    assert spare_steps(d) == ["joined"] and sv.healing.joined == {SPARE: 2}
    assert sv.commanded == [0, 1, 3, SPARE] and fc.admitted[-1] == (2, 4)
    assert sv.altitudes[SPARE] == 14.0 and sv.healing.rejoins == {}
    assert sv.states[SPARE] == VehicleState.CONTROLLED


def test_a_takeover_calls_the_spare_only_after_together():
    sv, _ = sparing()
    d = sv.decide(snap5(1.0, in_velocity_mode={1: False}, mode={1: "POSCTL"}))
    assert sv.states[1] == VehicleState.TAKEN_OVER and d.launch == []
    left = dict(in_velocity_mode={1: False}, mode={1: "POSCTL"})
    d = sv.decide(snap5(1.0 + TOGETHER - 0.1, **left))
    assert d.launch == []
    d = sv.decide(snap5(1.0 + TOGETHER + 0.1, **left))
    # The pilot's vehicle still flies at 12 m: the spare crosses above everyone (16 m + 4).
    assert d.launch == [(SPARE, 20.0)] and sv.healing.approaches[SPARE].layer == 12.0


def test_a_lost_vehicle_s_slot_waits_under_rejoin_and_goes_at_once_under_continue():
    sv, _ = sparing(on_link_loss="rejoin")
    silent = dict(position_age={0: 4.0}, heard_age={0: 4.0})
    sv.decide(snap5(1.0, **silent))
    assert sv.states[0] == VehicleState.LOST
    assert sv.decide(snap5(1.0 + SPARE_AFTER_LOSS - 0.1, **silent)).launch == []
    # Its last altitude (10 m) counts as taken: where a silent vehicle is, is unknown; the
    # spare crosses 4 m above everyone (16 m) and descends onto 10 m over the slot.
    d = sv.decide(snap5(1.0 + SPARE_AFTER_LOSS + 0.1, **silent))
    assert d.launch == [(SPARE, 20.0)] and sv.healing.approaches[SPARE].layer == 10.0
    sv, _ = sparing(on_link_loss="continue")
    assert sv.decide(snap5(1.0, **silent)).launch == [(SPARE, 20.0)]


def test_with_no_spare_left_the_slot_stays_empty():
    sv, _ = sparing(min_battery_flight=25.0)
    sv.decide(snap5(1.0, battery={2: 20.0}))  # the spare takes slot 2
    d = sv.decide(snap5(2.0, battery={2: 20.0, 3: 20.0}))
    assert d.launch == [] and spare_steps(d) == ["none"]
    assert "slot 3 stays empty" in next(n for n in d.notices if n.kind == "spare").message
    assert not sv.healing.vacancies


def test_a_spare_with_a_vehicle_over_it_waits_until_its_column_is_clear():
    sv, _ = sparing(min_battery_flight=25.0)
    over = WHERE.copy()
    over[3, :2] = WHERE[SPARE, :2] + [0.5, 0.5]  # vehicle 4 flies over the spare
    d = sv.decide(snap5(1.0, over, battery={2: 20.0}))
    assert d.launch == [] and sv.states[SPARE] == VehicleState.SPARE and sv.healing.vacancies
    d = sv.decide(snap5(1.1, battery={2: 20.0}))
    assert d.launch == [(SPARE, 14.0)]


def test_a_spare_that_never_switches_is_given_up_and_its_slot_is_vacant_again():
    sv, _ = sparing(min_battery_flight=25.0)
    sv.decide(snap5(1.0, battery={2: 20.0}))
    d = sv.decide(snap5(1.0 + SPARE_LAUNCH_TIMEOUT + 0.1, battery={2: 20.0}))
    assert spare_steps(d) == ["failed"] and sv.states[SPARE] == VehicleState.SPARE
    assert [v.slot for v in sv.healing.vacancies] == [2] and SPARE not in sv.healing.spare_layers


def test_the_operator_s_retire_leaves_lands_and_brings_in_the_spare():
    sv, _ = sparing()
    sv.request_retire(1)
    d = sv.decide(snap5(1.0))
    assert sv.states[1] == VehicleState.LEAVING and 1 not in sv.commanded
    assert [n.kind for n in d.notices][:1] == ["retire"] and d.launch == [(SPARE, 12.0)]
    assert sv.healing.departures[1].layer == 20.0 and sv.healing.departures[1].action == "land"
    up = WHERE.copy()
    up[1, 2] = -20.0
    d = sv.decide(snap5(3.0, up))
    assert d.land == [1] and sv.states[1] == VehicleState.LANDING
    # Heard disarmed on the ground: landed, the end has nothing to send it.
    up[1, 2] = 0.0
    sv.decide(snap5(9.0, up, armed={1: False}, relative_altitude={1: 0.0}))
    assert sv.states[1] == VehicleState.LANDED
    # A vehicle no longer flown is not retired.
    sv.request_retire(1)
    d = sv.decide(snap5(10.0, up, armed={1: False}, relative_altitude={1: 0.0}))
    assert [n.data.get("step") for n in d.notices if n.kind == "retire"] == ["refused"]


def test_a_low_battery_returns_to_launch_when_the_action_is_rtl():
    sv, _ = sparing(min_battery_flight=25.0, min_battery_action="rtl")
    sv.decide(snap5(1.0, battery={2: 20.0}))
    up = WHERE.copy()
    up[2, 2] = -20.0
    d = sv.decide(snap5(2.0, up, battery={2: 20.0}))
    assert d.rtl == [2] and d.land == [] and sv.states[2] == VehicleState.RETURNING
    assert d.notices[-1].data["step"] == "rtl"


def test_no_spare_is_called_during_the_end():
    sv, _ = sparing(min_battery_flight=25.0)
    sv.request(Outcome.LAND_ALL)
    d = sv.decide(snap5(1.0, battery={2: 20.0}))
    assert d.launch == [] and d.outcome == Outcome.LAND_ALL


def test_the_end_reports_a_spare_that_never_flew_on_the_ground():
    states = [VehicleState.LANDED] * 4 + [VehicleState.SPARE]
    ever = np.array([True] * 4 + [False])
    heard = np.array([0.1] * 4 + [9.0])  # the spare silent at the end: still never armed
    landed, ends, notices = end_report((1, 2, 3, 4, 5), states, ever, np.zeros(5, bool),
                                       np.zeros(5), heard, 3.0, spares=(4,))  # fmt: skip
    assert landed and not notices and len(ends) == 5
    assert ends[4].spare == "never flew" and ends[4].where == "on the ground"
    assert ends[4].to_dict()["spare"] == "never flew" and "spare" not in ends[0].to_dict()
    ever[4] = True  # it flew, and is down
    _, ends, _ = end_report((1, 2, 3, 4, 5), states, ever, np.zeros(5, bool), np.zeros(5),
                            np.full(5, 0.1), 3.0, spares=(4,))  # fmt: skip
    assert ends[4].spare == "flew" and ends[4].landed


def test_the_spare_nearest_the_slot_with_a_clear_column():
    ned = np.array([[0.0, 0, 0], [10.0, 0, 0], [30.0, 0, -10.0]])
    assert nearest_spare([0, 1], ned, np.array([12.0, 0.0])) == 1
    assert nearest_spare([], ned, np.zeros(2)) is None
    flying = np.array([False, False, True])
    assert column_clear(ned, 0, flying, 2.0)
    ned[2, :2] = [0.5, 0.5]
    assert not column_clear(ned, 0, flying, 2.0)


# --- item 6: several vehicles leaving together on silent links -------------------------
def test_vehicles_leaving_together_on_silent_links_are_the_link_s_not_a_stream_gap():
    """Two fades just over PX4's COM_OF_LOSS_T, measured 0.6 s (under the 0.9 share a
    single vehicle needs), our stream unbroken: lost to the link, not our failsafe."""
    sv = Supervisor(policy(on_link_loss="rejoin"))
    sv.start_control(SlotController())
    from test_supervisor import snap

    silence = np.array([0.6, 0.1, 0.6, 0.1])
    d = sv.decide(snap(in_velocity_mode={0: False, 2: False}, mode={0: "HOLD", 2: "HOLD"},
                       silence=silence))  # fmt: skip
    assert d.outcome is None and "stream-gap" not in [n.kind for n in d.notices]
    # Lost to the link, heard again: under rejoin reclaimed at once (not held as ours).
    assert [n.kind for n in d.notices] == ["vehicle-lost"] * 2 + ["rejoin"] * 2
    assert sv.states[0] == sv.states[2] == VehicleState.REJOINING and sv.commanded == [1, 3]
    # Our own stream's gap as long as the silence: ours (the stall silenced them too).
    sv = Supervisor(policy(on_link_loss="rejoin"))
    sv.start_control(SlotController())
    gap = np.array([0.6, 0.05, 0.6, 0.05])
    d = sv.decide(snap(in_velocity_mode={0: False, 2: False}, mode={0: "HOLD", 2: "HOLD"},
                       silence=silence, stream_gap=gap))  # fmt: skip
    assert d.outcome == Outcome.STREAM_GAP


def test_an_earlier_takeover_on_a_silent_link_is_re_read_as_the_link_s():
    from test_supervisor import snap

    sv = Supervisor(policy(on_link_loss="rejoin"))
    sv.start_control(SlotController())
    silence = np.array([0.6, 0.1, 0.1, 0.1])
    sv.decide(snap(t=1.0, in_velocity_mode={0: False}, mode={0: "HOLD"}, silence=silence))
    assert sv.states[0] == VehicleState.TAKEN_OVER  # alone, 0.6 s explains nothing
    silence = np.array([0.6, 0.1, 0.7, 0.1])
    d = sv.decide(snap(t=2.0, in_velocity_mode={0: False, 2: False}, mode={2: "HOLD"},
                       silence=silence))  # fmt: skip
    assert d.outcome is None and "stream-gap" not in [n.kind for n in d.notices]
    # Both the link's: reclaimed (rejoin), the first no longer a pilot's.
    assert sv.states[0] == sv.states[2] == VehicleState.REJOINING


def test_the_views_and_mqtt_show_spares_and_rejoins_only_where_there_are_some():
    import json

    from swarmctl.fly.events import FlightStatus, VehicleStatus
    from swarmctl.mqtt.payloads import (
        swarm_payload_v2,
        vehicle_from,
        vehicle_payload,
        vehicles_from_v2,
    )
    from swarmctl.view import state_text

    st = FlightStatus("m", vehicles=[VehicleStatus(k + 1, k, state="controlled") for k in range(3)])
    plain = json.loads(swarm_payload_v2(st, [1, 2, 3]))
    assert "spares" not in plain and "rejoins" not in plain
    assert "spare" not in json.loads(vehicle_payload(st.vehicles[0], 1.0))
    st.vehicles[2].spare, st.vehicles[1].rejoins = True, 2
    body = json.loads(swarm_payload_v2(st, [1, 2, 3]))
    assert body["spares"] == [3] and body["rejoins"] == {"2": 2}
    back = vehicles_from_v2(body)
    assert [v.spare for v in back] == [False, False, True] and back[1].rejoins == 2
    one = vehicle_from(json.loads(vehicle_payload(st.vehicles[2], 1.0)))
    assert one.spare and one.rejoins == 0
    assert state_text(st.vehicles[2]) == "controlled (spare)"
    assert state_text(st.vehicles[1]) == "controlled · rejoined 2×"
    assert state_text(st.vehicles[0]) == "controlled"


def test_the_end_brings_down_a_joining_spare_only_once_it_armed():
    from swarmctl.fly.supervisor import to_bring_down

    states = [VehicleState.CONTROLLED] * 3 + [VehicleState.JOINING, VehicleState.SPARE]
    assert to_bring_down(states, np.array([True, True, True, False, False])) == [0, 1, 2]
    assert to_bring_down(states, np.array([True] * 5)) == [0, 1, 2, 3, 4]


def test_a_gap_from_before_a_vehicle_rejoined_is_not_our_stream_gap():
    """Found by the bursty-loss study (docs/reliability.md): a vehicle heard again with
    its last OFFBOARD still on record joined at once, and its next HEARTBEAT (HOLD)
    showed a 2.7 s setpoint gap, the time it was lost and deliberately not streamed."""
    from test_supervisor import snap
    from test_supervisor_heal import healing, layered, lose_and_hear

    from swarmctl.fly.supervisor import GAP_LOOKBACK

    sv, _ = healing()
    lose_and_hear(sv)
    d = sv.decide(snap(2.1, ned=layered()))  # at its slot, on its layer: joined
    assert sv.states[1] == VehicleState.CONTROLLED and 1 in sv.commanded
    gap, silence = np.full(4, 0.05), np.full(4, 0.1)
    gap[1], silence[1] = 2.7, 3.0
    left = dict(in_velocity_mode={1: False}, mode={1: "HOLD"}, stream_gap=gap, silence=silence)
    d = sv.decide(snap(2.2, ned=layered(), **left))
    assert d.outcome is None and "stream-gap" not in [n.kind for n in d.notices]
    assert d.notices[0].kind == "vehicle-lost"  # the link's: its silence
    # Long after it joined, the same gap is ours, as before.
    sv, _ = healing()
    lose_and_hear(sv)
    sv.decide(snap(2.1, ned=layered()))
    d = sv.decide(snap(2.2 + GAP_LOOKBACK, ned=layered(), **left))
    assert d.outcome == Outcome.STREAM_GAP
