"""The flight's link budget (issue 25): each connection's rates planned before take-off,
then backed off in flight when its radio fills or loses frames.

Before any command (right after connect) every connection with a budget gets a plan
(:func:`~swarmctl.link.budget.plan_rates`) for the vehicles heard on it: the setpoint rate
wanted is ``flight.rate``, the position rate ``flight.telemetry_rate``, the other
streams its dialects read and the interfaces' extras. A connection whose budget cannot
carry the floors is refused (:class:`~swarmctl.fly.errors.LinkBudgetTooSmall`). The
telemetry is then asked for at the planned rates (every other stream off) and the
control ticks, and so the setpoints, run at the slowest connection's planned rate: one
control loop serves the whole swarm.

A budget is per connection (each entry of a network's ``links``), given per network
(``vehicles.link_budget`` or a network's own); without one, a stand-in with a
``sitl.radio`` gives its radio's (:func:`~swarmctl.link.budget.sik_budget`; one radio per
vehicle multiplies it). In flight each network has one
:class:`~swarmctl.link.backoff.RateBackoff`, fed by the ground radio's RADIO_STATUS and
the sequence gaps of the frames received (both seen through the links' frame taps): on a
network with a budget, or once a radio has reported on it. Each change is a
``link-rate`` event; the link's use is in ``status.interfaces["link"]``, which the live
view, MQTT and the dashboard show.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.fly.clock import VehicleClock
from swarmctl.fly.errors import LinkBudgetTooSmall
from swarmctl.link import codec
from swarmctl.link.backoff import LinkRates, RateBackoff, RateChange, SequenceLoss
from swarmctl.link.budget import (
    HEARTBEAT_ID,
    POSITION_ID,
    Budget,
    LinkTooSlow,
    RatePlan,
    Wants,
    plan_rates,
    sik_budget,
    uplink_bps,
)
from swarmctl.link.vehicle import Vehicle
from swarmctl.mission.flight import NetworkSpec
from swarmctl.mission.schema import Mission

RADIO_STATUS_ID = M.MAVLINK_MSG_ID_RADIO_STATUS
#: SiK's RADIO_STATUS source system ('3').
RADIO_SYSID = 51
#: Vehicle seconds between two looks at the loss counters and the recovery.
WATCH_PERIOD = 0.5
#: Seconds over which the measured downlink use is averaged for the views.
USE_WINDOW = 2.0
#: A COMMAND_LONG frame (MAVLink 2, full length; unsigned).
COMMAND_BYTES = 45
#: Vehicle seconds for a radio's downlink buffer to drain once the streams are off
#: (2048 B at a few kB/s, in half the windows).
DRAIN = 1.5


def network_budget(
    net: NetworkSpec, mission: Mission, standin: bool, n: int
) -> tuple[Budget | None, str]:
    """One connection's budget on ``net`` (``n`` vehicles behind it), and where it is from."""
    if net.link_budget is not None:
        b = net.link_budget
        up, down = (b, b) if isinstance(b, int | float) else b
        return Budget.kbps(up, down), "vehicles.link_budget"
    radio = mission.sitl.radio if standin and mission.sitl is not None else None
    if radio is not None:
        radios = 1 if radio.shared else n
        return sik_budget(radio.air_kbps, radio.ecc, radios), "sitl.radio"
    return None, "unlimited"


def wants_of(mission: Mission, vehicles: Sequence[Vehicle], extra: Mapping[int, float]) -> Wants:
    """What the bridge would like of a connection with ``vehicles`` behind it."""
    fl = mission.flight
    housekeeping: dict[int, float] = {}
    for v in vehicles:
        for msg_id, hz in v.dialect.streams.items():
            if hz > 0 and msg_id not in (POSITION_ID, HEARTBEAT_ID):
                housekeeping[msg_id] = max(hz, housekeeping.get(msg_id, 0.0))
    return Wants(fl.rate, fl.telemetry_rate or fl.rate, housekeeping, dict(extra))


@dataclass
class ConnectionRates:
    """One connection's vehicles and plan (None: no budget, rates as wanted)."""

    network: str
    link: str
    vehicles: list[Vehicle]
    plan: RatePlan | None
    source: str

    def row(self) -> dict[str, Any]:
        """The flight log's record of it."""
        row: dict[str, Any] = {
            "network": self.network, "link": self.link,
            "vehicles": [v.id for v in self.vehicles], "budget_from": self.source,
        }  # fmt: skip
        p = self.plan
        if p is not None:
            row |= {
                "budget_kbps": [p.budget.up_bps / 1000, p.budget.down_bps / 1000],
                "share": p.budget.share,
                "setpoint_hz": p.setpoint_hz,
                "streams": {str(k): hz for k, hz in sorted(p.streams.items())},
                "planned_kbps": [round(p.up_bps / 1000, 2), round(p.down_bps / 1000, 2)],
            }
        return row


def plan_connections(
    mission: Mission,
    networks: Sequence[NetworkSpec],
    per_network: Sequence[Sequence[Any]],
    vehicles: Sequence[Vehicle],
    extra: Mapping[int, float],
    standin: bool,
) -> list[ConnectionRates]:
    """Every connection's plan; :class:`LinkBudgetTooSmall` names the first that cannot
    carry the floors (nothing has been commanded yet)."""
    out = []
    for net, conns in zip(networks, per_network, strict=True):
        for conn in conns:
            behind = [v for v in vehicles if v.ch.connection is conn]
            if not behind:
                continue
            budget, source = network_budget(net, mission, standin, len(behind))
            plan = None
            if budget is not None:
                try:
                    plan = plan_rates(len(behind), wants_of(mission, behind, extra), budget)
                except LinkTooSlow as exc:
                    where = f"network {net.name}, " if len(networks) > 1 else ""
                    raise LinkBudgetTooSmall(
                        f"{where}link {conn.endpoint} ({source}): {exc}; nothing was commanded"
                    ) from exc
            out.append(ConnectionRates(net.name, str(conn.endpoint), behind, plan, source))
    return out


@dataclass
class _NetworkWatch:
    """One network's radio reports, frame counters and backoff."""

    name: str
    vehicles: list[Vehicle]
    planned: LinkRates
    #: Backs off only with a budget or once a radio reported (None: not yet).
    backoff: RateBackoff | None
    loss: SequenceLoss = field(default_factory=SequenceLoss)
    txbuf: int | None = None
    down_bytes: int = 0
    #: (time, down_bytes) samples for the measured use.
    samples: list[tuple[float, int]] = field(default_factory=list)
    #: Planned uplink use at the current rates (bit/s) and the budget (bit/s, or None).
    budget: Budget | None = None


class LinkGovernor:
    """Plans the links before take-off and keeps them within budget in flight.

    ``emit(kind, message, level=..., **data)`` reports; ``clock`` gives vehicle seconds
    (the backoff's times) and their wall length; ``on_rates()`` is called whenever
    :attr:`setpoint_hz` or :attr:`position_hz` may have changed (the flight applies them)."""

    def __init__(
        self,
        emit: Callable[..., Any],
        clock: VehicleClock,
        on_rates: Callable[[], None],
    ) -> None:
        self.emit, self.clock, self._on_rates = emit, clock, on_rates
        self.now = clock.now
        self.connections: list[ConnectionRates] = []
        self.watches: dict[str, _NetworkWatch] = {}
        self.wanted = LinkRates(0.0, 0.0)
        self.changes: list[RateChange] = []
        self._task: asyncio.Task | None = None
        self._commands: dict[int, asyncio.Task] = {}

    # --- before take-off ----------------------------------------------------------------
    def plan(
        self,
        mission: Mission,
        links: Any,
        vehicles: Sequence[Vehicle],
        extra: Mapping[int, float],
        standin: bool,
    ) -> None:
        """Plan every connection (or raise :class:`LinkBudgetTooSmall`)."""
        fl = mission.flight
        self.wanted = LinkRates(fl.rate, fl.telemetry_rate or fl.rate)
        self.connections = plan_connections(
            mission, links.networks, links.per_network, vehicles, extra, standin
        )
        for net in links.networks:
            rows = [c for c in self.connections if c.network == net.name]
            plans = [c.plan for c in rows if c.plan is not None]
            planned = self.wanted
            if plans:
                planned = LinkRates(
                    min(p.setpoint_hz for p in plans), min(p.position_hz for p in plans)
                )
            self.watches[net.name] = _NetworkWatch(
                net.name,
                [v for c in rows for v in c.vehicles],
                planned,
                RateBackoff(planned) if plans else None,
                budget=plans[0].budget if plans else None,
            )
        self._on_rates()

    @property
    def setpoint_hz(self) -> float:
        """The control and setpoint rate: the slowest network's current rate."""
        rates = [self._rates(w).setpoint_hz for w in self.watches.values()]
        return min(rates) if rates else self.wanted.setpoint_hz

    @property
    def position_hz(self) -> float:
        """The slowest network's position rate now."""
        rates = [self._rates(w).position_hz for w in self.watches.values()]
        return min(rates) if rates else self.wanted.position_hz

    @property
    def limited(self) -> bool:
        """Whether any connection has a budget (else rates are as the mission says)."""
        return any(c.plan is not None for c in self.connections)

    def streams_for(self, vehicles: Sequence[Vehicle]) -> list[dict[int, float] | None]:
        """Each vehicle's planned streams (None: as wanted, no budget on its link)."""
        plan_of = {id(v): c.plan for c in self.connections for v in c.vehicles}
        return [None if plan_of.get(id(v)) is None else plan_of[id(v)].streams for v in vehicles]

    async def quiet(self) -> int:
        """Turn off, without waiting for answers, every stream the planned links' vehicles
        send that the plan does not want; how many commands went out.

        An autopilot that streams unasked (PX4's ~260 messages a second on its API link)
        fills a radio's downlink many times over, and its buffer drops at the tail: a
        COMMAND_ACK then rarely gets into it, and the acknowledged stream requests
        (:meth:`Vehicle.request_streams`) time out. So first every stream is turned off
        once, unacknowledged, paced within each link's planned uplink share (the radio's
        buffer would drop a burst), vehicles interleaved; then the flood drains and the
        acknowledged requests that follow (preflight) get their answers."""
        sent = 0
        for c in self.connections:
            if c.plan is None:
                continue
            per_vehicle = [
                [k for k, hz in v.dialect.streams.items() if hz <= 0 and not c.plan.streams.get(k)]
                for v in c.vehicles
            ]
            rate = c.plan.budget.share * c.plan.budget.up_bps / 8  # bytes/s
            for j in range(max(map(len, per_vehicle), default=0)):
                batch = [
                    (v, ids[j])
                    for v, ids in zip(c.vehicles, per_vehicle, strict=True)
                    if j < len(ids)
                ]
                for v, msg_id in batch:
                    v.ch.send(
                        M.MAVLink_command_long_message(
                            v.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0
                        )
                    )
                sent += len(batch)
                await asyncio.sleep(self.clock.wall_seconds(len(batch) * COMMAND_BYTES / rate))
        if sent:
            await asyncio.sleep(self.clock.wall_seconds(DRAIN))
        return sent

    def log_rows(self) -> list[dict[str, Any]]:
        return [c.row() for c in self.connections]

    def log_header(self, setpoint_hz: float) -> dict[str, Any]:
        """The flight log header's ``link`` entry (nothing on a link without a budget)."""
        if not self.limited:
            return {}
        return {"link": {"setpoint_hz": setpoint_hz, "connections": self.log_rows()}}

    def plan_notes(self) -> list[tuple[str, dict[str, Any]]]:
        """Each planned connection's ``link-plan`` event: its message and its row."""
        notes = []
        for c in self.connections:
            p = c.plan
            if p is None:
                continue
            notes.append((
                f"{c.link}: {len(c.vehicles)} vehicle(s) within {p.budget.up_bps / 1000:g}/"
                f"{p.budget.down_bps / 1000:g} kbit/s ({c.source}): setpoints {p.setpoint_hz:g} Hz, "
                f"positions {p.position_hz:g} Hz, using {p.up_bps / 1000:.1f} up and "
                f"{p.down_bps / 1000:.1f} down",
                c.row(),
            ))  # fmt: skip
        return notes

    @staticmethod
    def budgeted(mission: Mission, networks: Sequence[Any], standin: bool) -> bool:
        """Whether any network has a budget (``link_budget``, or the stand-in's radio)."""
        radio = standin and mission.sitl is not None and mission.sitl.radio is not None
        return radio or any(n.link_budget is not None for n in networks)

    # --- the radio and the frames, through the links' taps -------------------------------
    def tap(self, network: str, frame: bytes) -> None:
        """Every frame received on ``network``: its bytes, its sequence gaps, RADIO_STATUS."""
        w = self.watches.get(network)
        if w is None or len(frame) < 10:
            return
        w.down_bytes += len(frame)
        v2 = frame[0] == codec.STX_V2
        seq, sysid, compid = (
            (frame[4], frame[5], frame[6]) if v2 else (frame[2], frame[3], frame[4])
        )
        msg_id = codec.message_id(frame, 0)
        if sysid != RADIO_SYSID:
            w.loss.frame(sysid, compid, seq)
            return
        if msg_id == RADIO_STATUS_ID:
            payload = frame[10 : 10 + frame[1]] if v2 else frame[6 : 6 + frame[1]]
            w.txbuf = payload[6] if len(payload) > 6 else 0  # MAVLink 2 trims trailing zeros
            if w.backoff is None:  # a radio on a link without a budget: watch it from now on
                w.backoff = RateBackoff(w.planned)
            if self._task is not None:
                self._apply(w, w.backoff.radio_status(self.now(), w.txbuf))

    # --- in flight ----------------------------------------------------------------------
    def start(self) -> None:
        """Start backing off (formation control has started)."""
        self._task = asyncio.create_task(self._watch(), name="link-backoff")

    async def stop(self) -> None:
        for task in [self._task, *self._commands.values()]:
            if task is not None:
                task.cancel()
                with contextlib.suppress(BaseException):
                    await task
        self._task, self._commands = None, {}

    async def _watch(self) -> None:
        while True:
            t = self.now()
            for w in self.watches.values():
                if w.backoff is not None:
                    self._apply(w, w.backoff.loss(t, w.loss.received, w.loss.lost))
                    self._apply(w, w.backoff.tick(t))
            await asyncio.sleep(self.clock.wall_seconds(WATCH_PERIOD))

    def _apply(self, w: _NetworkWatch, change: RateChange | None) -> None:
        if change is None:
            return
        self.changes.append(change)
        a, b = change.before, change.after
        down = b.setpoint_hz < a.setpoint_hz or b.position_hz < a.position_hz
        self.emit(
            "link-rate",
            f"network {w.name}: setpoints {a.setpoint_hz:g} → {b.setpoint_hz:g} Hz, positions "
            f"{a.position_hz:g} → {b.position_hz:g} Hz ({change.reason})",
            level="warning" if down else "info",
            network=w.name, setpoint_hz=b.setpoint_hz, position_hz=b.position_hz,
            scale=round(change.scale, 3), reason=change.reason,
        )  # fmt: skip
        self._on_rates()
        if b.position_hz != a.position_hz:
            for v in w.vehicles:
                self._position_rate(v, b.position_hz)

    def _position_rate(self, v: Vehicle, hz: float) -> None:
        """Ask ``v`` for its positions at ``hz`` (the last request wins)."""
        old = self._commands.pop(id(v), None)
        if old is not None:
            old.cancel()

        async def ask() -> None:
            try:
                await v.command(
                    M.MAV_CMD_SET_MESSAGE_INTERVAL, POSITION_ID, 1e6 / hz, what="position stream"
                )
            except Exception as exc:  # the old rate stays: worth a word, not the flight
                self.emit("link", f"vehicle {v.id}: position rate not changed: {exc}", v.id,
                          level="warning")  # fmt: skip

        self._commands[id(v)] = asyncio.create_task(ask(), name=f"position-rate {v.id}")

    def _rates(self, w: _NetworkWatch) -> LinkRates:
        return w.planned if w.backoff is None else w.backoff.rates

    # --- what the views show ------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """The rates now, the budget, the use (planned up, measured down), the radio's
        txbuf, the frames lost: flat, as every view shows an interface's figures (each
        key prefixed ``"<network> "`` with several networks)."""
        t = self.now()
        out: dict[str, Any] = {}
        for w in self.watches.values():
            w.samples.append((t, w.down_bytes))
            while len(w.samples) > 2 and w.samples[1][0] < t - USE_WINDOW:
                w.samples.pop(0)
            (t0, b0), (t1, b1) = w.samples[0], w.samples[-1]
            down_kbps = 8 * (b1 - b0) / (t1 - t0) / 1000 if t1 > t0 else 0.0
            r = self._rates(w)
            row: dict[str, Any] = {"setpoint_hz": r.setpoint_hz, "position_hz": r.position_hz}
            row["down_kbps"] = round(down_kbps, 1)
            if w.budget is not None:
                up = uplink_bps(len(w.vehicles), r.setpoint_hz, w.budget.signed) / 1000
                row["up_kbps_planned"] = round(up, 1)
                row["budget_kbps"] = f"{w.budget.up_bps / 1000:g}/{w.budget.down_bps / 1000:g}"
                row["down_use"] = f"{100 * down_kbps * 1000 / w.budget.down_bps:.0f} %"
            if w.txbuf is not None:
                row["txbuf"] = w.txbuf
            if w.loss.received:
                row["lost"] = w.loss.lost
            prefix = f"{w.name} " if len(self.watches) > 1 else ""
            out |= {prefix + k: v for k, v in row.items()}
        return out
