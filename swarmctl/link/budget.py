"""Fitting one link's MAVLink traffic to what its radio carries (issue 25).

A telemetry radio carries a few kbit/s per direction (a SiK at 64 kbit/s air rate with
ECC: ~16 kbit/s each way; ``docs/flying-real-vehicles.md``, "Link budget"), and
``rect4``'s 20 Hz setpoints to four vehicles need ~42 kbit/s up. This module is the pure
part of fitting in: given a link's budget, the vehicles behind it and what the bridge
would like, it chooses the setpoint rate and each telemetry stream's rate, or says the
link cannot carry even the minimum the autopilots need. No I/O; the flight applies the
plan (stream requests, its tick rate) and refuses a plan that does not fit before
take-off.

The model (bytes are MAVLink 2 frames at their full length, the worst case; a signed
frame carries 13 more):

- (B1) ``size(m) = 12 + payload(m) [+ 13 signed]`` bytes;
- (B2) uplink use, bit/s: ``U = 8 · (n · r_sp · size(SET_POSITION_TARGET_LOCAL_NED)
  + r_hb · size(HEARTBEAT))``: every vehicle's setpoints and the bridge's own heartbeat
  (one per link: it is broadcast);
- (B3) downlink use, bit/s: ``D = 8 · n · Σ_s r_s · size(s)``, over the streams each
  vehicle sends: its HEARTBEAT (1 Hz, not ours to change), the position stream and the
  streams the bridge reads, and what plugged interfaces asked for;
- (B4) the plan fits when ``U ≤ share · budget_up`` and ``D ≤ share · budget_down``
  (``share`` leaves room for command traffic, retries and the radio's own RADIO_STATUS);
- (B5) a SiK radio's budget (:func:`sik_budget`): per direction half of its usable air
  rate, the link being half duplex.

Rates are filled in order of need (:func:`plan_rates`): first every floor (setpoints
:data:`MIN_SETPOINT_HZ`, positions :data:`MIN_POSITION_HZ`, the streams the bridge reads at
:data:`MIN_HOUSEKEEPING_HZ`); when the floors do not fit the link is refused
(:class:`LinkTooSlow`, naming the budget and the need). Then the setpoints, and each telemetry
stream as high as fits, up to the rates asked (the housekeeping streams first: they cost
a few bytes a second), then the interfaces' extras; a stream that does not fit above
zero is off.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link import codec

#: PX4 leaves OFFBOARD after COM_OF_LOSS_T (1 s) without a setpoint and needs them
#: faster than 2 Hz; 4 Hz leaves a lost frame or two of margin.
MIN_SETPOINT_HZ = 4.0
#: The slowest position stream the supervisor's staleness limits are meant for.
MIN_POSITION_HZ = 2.0
#: The slowest the bridge reads SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION and the like.
MIN_HOUSEKEEPING_HZ = 0.2
#: Share of each direction's budget the plan may fill (the rest: commands, retries, the
#: radio's own frames).
DEFAULT_SHARE = 0.7
#: Header (10) and checksum (2) of a MAVLink 2 frame, and a signature.
FRAME_OVERHEAD = 12
SIGNATURE = codec.SIGNATURE_LEN
#: The autopilot's heartbeat: always sent, at 1 Hz, on every link.
HEARTBEAT_HZ = 1.0
SETPOINT_ID = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
POSITION_ID = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
HEARTBEAT_ID = M.MAVLINK_MSG_ID_HEARTBEAT


def frame_bytes(msg_id: int, signed: bool = False) -> int:
    """(B1) A MAVLink 2 frame of ``msg_id`` at its full length (extensions included:
    the codec's :data:`~swarmctl.link.codec.MAX_PAYLOAD`)."""
    return FRAME_OVERHEAD + codec.MAX_PAYLOAD[msg_id] + (SIGNATURE if signed else 0)


@dataclass(frozen=True)
class Wants:
    """What the bridge would like of one link, before the budget: rates in Hz."""

    setpoint_hz: float
    position_hz: float
    #: The streams the bridge reads besides positions (message id → Hz).
    housekeeping: Mapping[int, float] = field(default_factory=dict)
    #: What plugged interfaces asked for on top (a ground station's attitude...).
    extras: Mapping[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Budget:
    """One link's capacity, bit/s per direction (up: to the vehicles)."""

    up_bps: float
    down_bps: float
    share: float = DEFAULT_SHARE
    signed: bool = False

    @classmethod
    def kbps(cls, up: float, down: float | None = None, **kw) -> Budget:
        return cls(1000.0 * up, 1000.0 * (up if down is None else down), **kw)


@dataclass(frozen=True)
class RatePlan:
    """The rates chosen for one link of ``n`` vehicles, and what they use (bit/s)."""

    n: int
    setpoint_hz: float
    streams: dict[int, float]  # message id → Hz asked of every vehicle (0: off)
    up_bps: float
    down_bps: float
    budget: Budget

    @property
    def up_share(self) -> float:
        return self.up_bps / self.budget.up_bps

    @property
    def down_share(self) -> float:
        return self.down_bps / self.budget.down_bps

    @property
    def position_hz(self) -> float:
        return self.streams[POSITION_ID]


class LinkTooSlow(ValueError):
    """The link cannot carry even the floors: refused before take-off."""

    def __init__(self, n: int, budget: Budget, need_up: float, need_down: float) -> None:
        self.n, self.budget, self.need_up, self.need_down = n, budget, need_up, need_down
        share = f"{100 * budget.share:.0f} %"
        super().__init__(
            f"a link of {n} vehicle(s) with a budget of {budget.up_bps / 1000:g} kbit/s up "
            f"and {budget.down_bps / 1000:g} kbit/s down ({share} usable: "
            f"{budget.share * budget.up_bps / 1000:.1f} / {budget.share * budget.down_bps / 1000:.1f}) "
            f"is too slow: {MIN_SETPOINT_HZ:g} Hz setpoints and {MIN_POSITION_HZ:g} Hz positions "
            f"need a budget of at least {need_up / 1000:.1f} kbit/s up and "
            f"{need_down / 1000:.1f} kbit/s down"
        )


def uplink_bps(n: int, setpoint_hz: float, signed: bool = False) -> float:
    """(B2)"""
    return 8.0 * (
        n * setpoint_hz * frame_bytes(SETPOINT_ID, signed)
        + HEARTBEAT_HZ * frame_bytes(HEARTBEAT_ID, signed)
    )


def downlink_bps(n: int, streams: Mapping[int, float], signed: bool = False) -> float:
    """(B3) ``streams`` without the heartbeat, which is always counted."""
    per_vehicle = HEARTBEAT_HZ * frame_bytes(HEARTBEAT_ID, signed) + sum(
        hz * frame_bytes(msg_id, signed) for msg_id, hz in streams.items() if hz > 0
    )
    return 8.0 * n * per_vehicle


def plan_rates(n: int, wants: Wants, budget: Budget) -> RatePlan:
    """The rates for a link of ``n`` vehicles: the floors, then the most of what is wanted
    that fits (B4), in order of need. Raises :class:`LinkTooSlow` when the floors do not fit."""
    s = budget.signed
    up_cap, down_cap = budget.share * budget.up_bps, budget.share * budget.down_bps
    sp_floor = min(MIN_SETPOINT_HZ, wants.setpoint_hz)
    floors = {POSITION_ID: min(MIN_POSITION_HZ, wants.position_hz)}
    floors |= {k: min(MIN_HOUSEKEEPING_HZ, hz) for k, hz in wants.housekeeping.items() if hz > 0}
    need_up, need_down = uplink_bps(n, sp_floor, s), downlink_bps(n, floors, s)
    if need_up > up_cap or need_down > down_cap:
        raise LinkTooSlow(n, budget, need_up / budget.share, need_down / budget.share)

    # The setpoints: as many as fit, up to the rate asked (B2 solved for r_sp).
    hb_up = 8.0 * HEARTBEAT_HZ * frame_bytes(HEARTBEAT_ID, s)
    sp_fit = (up_cap - hb_up) / (8.0 * n * frame_bytes(SETPOINT_ID, s))
    setpoint_hz = _round_down(min(wants.setpoint_hz, sp_fit))

    streams = dict(floors)
    # Housekeeping first (a few bytes a second, and the end of a flight reads it), then
    # positions, then what interfaces asked for.
    grow = [(k, hz) for k, hz in wants.housekeeping.items() if hz > 0]
    grow += [(POSITION_ID, wants.position_hz)]
    grow += [(k, hz) for k, hz in wants.extras.items() if k not in streams and hz > 0]
    for msg_id, asked in grow:
        left = down_cap - downlink_bps(n, {k: v for k, v in streams.items() if k != msg_id}, s)
        fit = left / (8.0 * n * frame_bytes(msg_id, s))
        streams[msg_id] = max(streams.get(msg_id, 0.0), _round_down(min(asked, fit)))
    for msg_id in wants.extras:
        streams.setdefault(msg_id, 0.0)
    streams = {k: (v if v >= 0.05 else 0.0) for k, v in streams.items()}
    return RatePlan(
        n=n,
        setpoint_hz=setpoint_hz,
        streams=streams,
        up_bps=uplink_bps(n, setpoint_hz, s),
        down_bps=downlink_bps(n, streams, s),
        budget=budget,
    )


#: Payload share of a SiK radio's air rate in one direction with ECC off (ArduPilot
#: wiki, "SiK Radio - Advanced Configuration"; the stand-in's ``sitl/radio.py`` too).
SIK_USABLE_SHARE = 0.9


def sik_budget(air_kbps: float, ecc: bool = False, radios: int = 1) -> Budget:
    """(B5) A SiK radio's budget per direction: 90 % of the air rate, halved by ECC,
    halved again because the link is half duplex and both directions are busy while
    flying (64 kbit/s with ECC: 14.4 kbit/s each way; PX4 issue #1206 quotes ~16).
    ``radios``: how many radios carry the connection side by side (one per vehicle)."""
    usable = air_kbps * SIK_USABLE_SHARE / (2.0 if ecc else 1.0)
    return Budget.kbps(radios * usable / 2.0)


def round_rate(hz: float) -> float:
    """A rate as the planner gives them (:func:`_round_down`): for the backoff's steps."""
    return _round_down(hz)


def _round_down(hz: float) -> float:
    """A rate an autopilot's scheduler keeps: whole Hz above 2, tenths below."""
    if hz >= 2.0:
        return float(math.floor(hz))
    return math.floor(hz * 10.0) / 10.0
