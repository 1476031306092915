"""The link-budget planner (swarmctl/link/budget.py): pure, no sockets."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link.budget import (
    MIN_POSITION_HZ,
    MIN_SETPOINT_HZ,
    POSITION_ID,
    SETPOINT_ID,
    Budget,
    LinkTooSlow,
    Wants,
    downlink_bps,
    frame_bytes,
    plan_rates,
    uplink_bps,
)

HOUSEKEEPING = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
RECT4 = Wants(setpoint_hz=20.0, position_hz=20.0, housekeeping=HOUSEKEEPING)


def packed_length(msg) -> int:
    """The frame pymavlink packs, with the payload's trailing zeros kept (MAVLink 2
    truncates them: the full length is the worst case the budget counts)."""
    mav = M.MAVLink(None, 1, 1)
    mav.WIRE_PROTOCOL_VERSION = "2.0"
    frame = msg.pack(mav)
    return frame[1] + 12  # payload length as sent + header + checksum


def test_frame_sizes_are_the_full_mavlink2_frames() -> None:
    # The issue's figures: a setpoint is 65 B, a GLOBAL_POSITION_INT 40 B.
    assert frame_bytes(SETPOINT_ID) == 65
    assert frame_bytes(POSITION_ID) == 40
    assert frame_bytes(SETPOINT_ID, signed=True) == 78
    # No byte at the end of either is zero here, so pymavlink packs them whole.
    sp = M.MAVLink_set_position_target_local_ned_message(
        1, 1, 1, 1, 0xDC7, 1, 2, 3, 1, 2, 3, 1, 2, 3, 1, 1
    )
    pos = M.MAVLink_global_position_int_message(1, 1, 1, 1, 1, 1, 1, 1, 257)
    assert packed_length(sp) == frame_bytes(SETPOINT_ID)
    assert packed_length(pos) == frame_bytes(POSITION_ID)
    # A message with a char array (a ground station's parameter download): its full length.
    param = M.MAVLink_param_value_message(b"ABCDEFGHIJKLMNOP", 1.5, 9, 300, 257)
    assert packed_length(param) == frame_bytes(M.MAVLINK_MSG_ID_PARAM_VALUE) == 37


def test_the_issue_s_worked_figures() -> None:
    # One vehicle at 20 Hz setpoints and 10 Hz positions: ~10.4 kbit/s up, ~3.2 down.
    assert uplink_bps(1, 20.0) == pytest.approx(10_400 + 8 * 21, abs=1)
    assert downlink_bps(1, {POSITION_ID: 10.0}) == pytest.approx(3_200 + 8 * 21, abs=1)


def test_a_fast_link_gets_what_is_asked() -> None:
    plan = plan_rates(4, RECT4, Budget.kbps(1000))
    assert plan.setpoint_hz == 20.0 and plan.position_hz == 20.0
    assert all(plan.streams[k] == hz for k, hz in HOUSEKEEPING.items())


def test_a_sik_at_64_kbps_with_ecc_carries_rect4_at_fewer_hz_within_the_share() -> None:
    budget = Budget.kbps(16)  # 64 kbit/s air rate, ECC on: ~16 kbit/s each way
    plan = plan_rates(4, RECT4, budget)
    assert MIN_SETPOINT_HZ <= plan.setpoint_hz < 20.0
    assert MIN_POSITION_HZ <= plan.position_hz < 20.0
    assert plan.up_share <= budget.share and plan.down_share <= budget.share
    # Housekeeping got its asked rates before positions grew: they are cheap.
    assert all(plan.streams[k] == hz for k, hz in HOUSEKEEPING.items())
    # One more setpoint a second per vehicle would not have fitted.
    assert uplink_bps(4, plan.setpoint_hz + 1) > budget.share * budget.up_bps


def test_extras_come_last_and_are_off_when_nothing_is_left() -> None:
    attitude = M.MAVLINK_MSG_ID_ATTITUDE
    wants = Wants(20.0, 20.0, HOUSEKEEPING, extras={attitude: 10.0})
    # They take only what positions leave: the position rate is the one without them.
    tight = plan_rates(4, wants, Budget.kbps(16))
    assert tight.position_hz == plan_rates(4, RECT4, Budget.kbps(16)).position_hz
    assert tight.streams[attitude] < tight.position_hz
    assert tight.down_share <= tight.budget.share
    # Just above the floors there is nothing left for them: off.
    floors = plan_rates(4, Wants(4.0, 2.0, HOUSEKEEPING), Budget.kbps(1000))
    just = Budget(floors.up_bps / 0.7 + 1, floors.down_bps / 0.7 + 1)
    assert plan_rates(4, wants, just).streams[attitude] == 0.0
    roomy = plan_rates(4, wants, Budget.kbps(200))
    assert roomy.streams[M.MAVLINK_MSG_ID_ATTITUDE] == 10.0


def test_signing_costs_its_13_bytes_a_frame() -> None:
    plain = plan_rates(4, RECT4, Budget.kbps(16))
    signed = plan_rates(4, RECT4, Budget.kbps(16, signed=True))
    assert signed.setpoint_hz < plain.setpoint_hz


def test_below_the_floors_it_is_refused_naming_budget_and_need() -> None:
    with pytest.raises(LinkTooSlow) as e:
        plan_rates(4, RECT4, Budget.kbps(8))
    msg = str(e.value)
    assert "8 kbit/s up" in msg and "4 Hz setpoints" in msg and "2 Hz positions" in msg
    # The need it names is what the floors take, over the share.
    need = uplink_bps(4, MIN_SETPOINT_HZ) / 0.7 / 1000
    assert f"{need:.1f} kbit/s up" in msg
    # And that budget is indeed enough.
    plan_rates(4, RECT4, Budget.kbps(e.value.need_up / 1000 + 0.1, e.value.need_down / 1000 + 0.1))


def test_more_vehicles_on_one_link_get_fewer_hz_each() -> None:
    rates = [plan_rates(n, RECT4, Budget.kbps(64)).setpoint_hz for n in (1, 2, 4, 8)]
    assert rates == sorted(rates, reverse=True) and rates[0] > rates[-1]
