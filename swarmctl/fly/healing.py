"""The healing decisions (issue 24): who rejoins, who takes a vacated slot, who leaves,
and their bookkeeping (pure, no I/O, no clock).

:mod:`swarmctl.fly.heal` says *how* a vehicle coming back or leaving flies, tick by tick;
this module decides *who* and *when*, over the supervisor's
:class:`~swarmctl.fly.snapshot.Roster` (who is flown, in what state). The supervisor
(:mod:`~swarmctl.fly.supervisor`) calls :meth:`Healing.judge` after the link judgement
and before the controller's step, which judges in this order:

1. vehicles on their **way back** (a rejoin, a spare's launch): silent again, out of
   the velocity mode, or not in it in time: they do not join (a spare's slot is vacant
   again);
2. vehicles **leaving** that left the velocity mode on their own; vehicles sent down
   mid-flight heard disarmed: **landed**;
3. a flown vehicle's **low battery** (``min_battery_flight``), then the operator's
   **retire**: it leaves the controller, climbs to a free layer, lands (or returns);
4. **rejoin** (``on_link_loss: rejoin``): a vehicle lost and heard again that can be is
   reclaimed, to its old slot or the free one nearest it;
5. **spares**: each vacancy that is due gets the ready spare nearest it.

After the controller's step, :meth:`Healing.fly` adds the velocities of the vehicles on
their way back (each joins the controller at its slot) and of those leaving (each lands
once nothing is below it). Rejoin and spares are never started during the end.

Its bookkeeping: each vehicle's slot when it left (:attr:`Healing.left_slot`), the
rejoins so far, the slots waiting for a spare and the layer each spare flies.
"""

from __future__ import annotations

import numpy as np

from swarmctl.fly.heal import (
    RECLAIM_TIMEOUT,
    SPARE_AFTER_LOSS,
    SPARE_LAUNCH_TIMEOUT,
    Approach,
    Departure,
    RejoinStep,
    Vacancy,
    approach_command,
    column_clear,
    departure_command,
    free_layer,
    layer_is_free,
    nearest_spare,
    push_away,
)
from swarmctl.fly.landing_order import clear_to_land
from swarmctl.fly.links import TOGETHER, left_mode_state
from swarmctl.fly.snapshot import AIRBORNE_ABOVE, Decision, Roster, Snapshot
from swarmctl.fly.states import VehicleState


class Healing:
    """The healing state of one flight and its decisions (the module's order)."""

    def __init__(self, roster: Roster) -> None:
        self.roster = roster
        #: Vehicles on their way back into the formation, and leaving it (issue 24).
        self.approaches: dict[int, Approach] = {}
        self.departures: dict[int, Departure] = {}
        #: Each vehicle's slot when it left the formation, and its rejoins so far.
        self.left_slot: dict[int, int] = {}
        self.rejoins: dict[int, int] = {}
        self._given_up: dict[int, float] = {}  # when a reclaim last failed, per vehicle
        #: Slots left for good, waiting for a spare; the layer each launched spare
        #: flies (the vacated one); the slot each spare took; the operator's retires.
        self.vacancies: list[Vacancy] = []
        self.spare_layers: dict[int, float] = {}
        self.joined: dict[int, int] = {}
        self.retiring: list[int] = []
        self.joined_at: dict[int, float] = {}  # when each vehicle last (re)joined

    @property
    def altitudes(self) -> np.ndarray:
        """Each vehicle's altitude layer: the plan's, a launched spare the vacated one's."""
        alt = np.asarray(self.roster.policy.altitudes, dtype=float)
        if not self.spare_layers:
            return alt
        alt = alt.copy()
        for k, layer in self.spare_layers.items():
            alt[k] = layer
        return alt

    def vacated(self, k: int, slot: int, s: Snapshot, state: VehicleState) -> None:
        """Vehicle ``k`` left ``slot`` (now ``state``): kept as its slot to come back
        to; with spares, a vacancy. For good at once after a low battery or a retire; a
        pilot's takeover after :data:`TOGETHER` (a second vehicle leaving may yet make
        it our own failsafe); a vehicle lost to its link under ``rejoin`` after
        :data:`SPARE_AFTER_LOSS` (it may come back to it)."""
        self.left_slot[k] = slot
        p = self.roster.policy
        if not p.spares:
            return
        wait = 0.0
        if state == VehicleState.TAKEN_OVER:
            wait = TOGETHER
        elif state in (VehicleState.LOST, VehicleState.BACK):
            wait = SPARE_AFTER_LOSS if p.failsafe.on_link_loss == "rejoin" else 0.0
        layer = float(self.altitudes[k])
        self.vacancies.append(Vacancy(slot, layer, s.t + wait, str(state)))

    def request_retire(self, k: int) -> None:
        """The operator's ``retire`` of vehicle ``k`` (a commanded one; the port checks),
        judged on the next tick (:meth:`_judge_retirements`)."""
        if k not in self.retiring:
            self.retiring.append(k)

    # --- judged before the controller's step ---------------------------------------------
    def judge(self, s: Snapshot, d: Decision) -> None:
        """Vehicles on their way back or out judged again (silent, out of the velocity
        mode), batteries below ``min_battery_flight``, retires, vehicles to reclaim and
        vacancies to fill, in that order."""
        r = self.roster
        for k in list(self.approaches):
            self._judge_approach(k, s, d)
        for k in list(self.departures):
            if not (s.in_velocity_mode[k] and s.armed[k]):
                del self.departures[k]
                r.states[k] = left_mode_state(r.policy, s, k)
                d.retired.append(k)
        self._judge_landed(s)
        self._judge_batteries(s, d)
        self._judge_retirements(s, d)
        self._reclaim(s, d)
        self._call_spares(s, d)

    def _judge_landed(self, s: Snapshot) -> None:
        """A vehicle that left the formation and was sent down mid-flight (a low battery,
        a retire) is landed once heard disarmed: the end has nothing left to send it."""
        r = self.roster
        fs = r.policy.failsafe
        for k, st in enumerate(r.states):
            down = st in (VehicleState.LANDING, VehicleState.RETURNING) and not s.armed[k]
            if down and s.heard_age[k] < fs.link_timeout:
                r.states[k] = VehicleState.LANDED

    def _judge_approach(self, k: int, s: Snapshot, d: Decision) -> None:
        p, ap = self.roster.policy, self.approaches[k]
        if s.position_age[k] > p.failsafe.link_timeout:
            self._end_approach(k, d, VehicleState.LOST, RejoinStep.LOST, "its link is silent")
        elif s.in_velocity_mode[k] and s.armed[k]:
            ap.in_mode = True
        elif ap.in_mode:
            state = left_mode_state(p, s, k)
            why = f"it left {p.velocity_mode[k]} (now {s.mode[k] or 'unknown'}): {state}"
            self._end_approach(k, d, state, RejoinStep.LOST, why)
        elif s.t - ap.since > ap.timeout:
            what = "launched" if ap.spare else "reclaimed"
            why = f"not in {p.velocity_mode[k]} {ap.timeout:g} s after it was {what}"
            on_ground = ap.spare and not s.armed[k]
            state = VehicleState.SPARE if on_ground else VehicleState.BACK
            self._end_approach(k, d, state, RejoinStep.FAILED, why)
            self._given_up[k] = s.t  # tried again only a reclaim's wait later

    def _end_approach(
        self, k: int, d: Decision, state: VehicleState, step: RejoinStep, why: str
    ) -> None:
        """``k`` does not come (back) into the formation; a spare's slot is vacant again."""
        ap = self.approaches.pop(k)
        self.roster.states[k] = state
        d.retired.append(k)
        sid = self.roster.policy.sysids[k]
        kind = "spare" if ap.spare else "rejoin"
        d.notice(kind, f"vehicle {sid} does not join: {why}", "warning", sysid=sid, step=str(step))
        if ap.spare:
            self.spare_layers.pop(k, None)
            self.vacancies.append(Vacancy(ap.slot, ap.layer, 0.0, f"spare {sid}: {step}"))

    # --- leaving: a low battery, the operator's retire -----------------------------------
    def _judge_batteries(self, s: Snapshot, d: Decision) -> None:
        """A flown vehicle below ``min_battery_flight`` leaves: off the controller (its
        slot is dropped), up to a free layer, then it lands in the landing's order."""
        p, fs = self.roster.policy, self.roster.policy.failsafe
        if fs.min_battery_flight <= 0 or s.battery is None:
            return
        with np.errstate(invalid="ignore"):
            low = [k for k in self.roster.commanded if s.battery[k] < fs.min_battery_flight]
        for k in low:
            action = fs.min_battery_action
            layer = self._leave(k, s, d, action, "battery")
            sid, verb = p.sysids[k], "lands" if action == "land" else "returns to launch"
            d.notice(
                "battery",
                f"vehicle {sid}: battery {s.battery[k]:.0f} % < {fs.min_battery_flight:g} %: "
                f"leaves the formation, climbs to {layer:.1f} m, {verb} when nothing is "
                "below it",
                "warning",
                sysid=sid,
                step="leave",
                battery=float(s.battery[k]),
            )

    def _leave(self, k: int, s: Snapshot, d: Decision, action: str, kind: str) -> float:
        """Vehicle ``k`` leaves the formation: off the controller (a vacancy), still
        streamed to climb over where it is to a free layer; returns that layer."""
        self.roster.retire(k, s, d, VehicleState.LEAVING)
        d.retired.remove(k)  # still streamed: it climbs before it lands
        layer = free_layer(self._flown_altitudes(s, k), self._layer_gap())
        self.departures[k] = Departure(s.ned[k, :2].copy(), layer, action, kind)
        return layer

    def _judge_retirements(self, s: Snapshot, d: Decision) -> None:
        """Each vehicle the operator retired leaves as a low battery does, and lands (a
        spare takes its slot); one no longer flown by then is left as it is."""
        retiring, self.retiring = self.retiring, []
        for k in retiring:
            sid = self.roster.policy.sysids[k]
            if k not in self.roster.commanded:
                d.notice("retire", f"vehicle {sid} is no longer flown: not retired", "warning",
                         sysid=sid, step="refused")  # fmt: skip
                continue
            layer = self._leave(k, s, d, "land", "retire")
            d.notice(
                "retire",
                f"operator: vehicle {sid} retires: leaves the formation, climbs to "
                f"{layer:.1f} m, lands when nothing is below it",
                "warning",
                sysid=sid,
                step="leave",
            )

    def _layer_gap(self) -> float:
        """How far above the others a free layer is: twice the separation (at least 2 m)."""
        return max(2.0 * self.roster.policy.failsafe.min_separation, 2.0)

    def _flown_altitudes(self, s: Snapshot, exclude: int) -> np.ndarray:
        """The altitudes others fly at: the layers of the flown vehicles, the layers the
        ones coming back or leaving cross at, and where any other airborne one is."""
        commanded = self.roster.commanded
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        ours = set(commanded) | set(self.approaches) | set(self.departures)
        seen = [j for j in range(s.n) if j != exclude and flying[j] and j not in ours]
        alt = self.altitudes
        layers = [float(alt[j]) for j in commanded if j != exclude]
        layers += [a.cross_at for j, a in self.approaches.items() if j != exclude]
        layers += [dep.layer for j, dep in self.departures.items() if j != exclude]
        return np.concatenate([-s.ned[seen, 2], np.asarray(layers, dtype=float)])

    def _crossing(self, s: Snapshot, k: int, layer: float) -> float:
        """The altitude ``k`` crosses at to a slot on ``layer``: that layer when it is
        free of the others (:func:`layer_is_free`), else a free layer above them all."""
        others = self._flown_altitudes(s, k)
        if layer_is_free(layer, others, self.roster.policy.failsafe.min_separation):
            return layer
        return free_layer(others, self._layer_gap())

    # --- rejoin (on_link_loss: rejoin) ----------------------------------------------------
    def _reclaimable(self, s: Snapshot, k: int) -> bool:
        """Heard again, fresh, armed in the air, in the velocity or the hold mode (not a
        pilot's mode, not landing or returning by its own failsafe), battery enough."""
        p, fs = self.roster.policy, self.roster.policy.failsafe
        fresh = s.position_age[k] < fs.stale_after and bool(s.has_fix[k])
        airborne = bool(s.armed[k]) and s.relative_altitude[k] > AIRBORNE_ABOVE
        modes = (p.velocity_mode[k], p.hold_mode[k]) if p.hold_mode else None
        mode_ok = modes is None or s.mode[k] in modes
        battery_ok = not (
            fs.min_battery_flight > 0
            and s.battery is not None
            and s.battery[k] < fs.min_battery_flight
        )
        rested = s.t - self._given_up.get(k, -np.inf) >= RECLAIM_TIMEOUT
        return fresh and airborne and mode_ok and battery_ok and rested

    def _reclaim(self, s: Snapshot, d: Decision) -> None:
        """``on_link_loss: rejoin``: each vehicle lost to its link and heard again that
        can be (:meth:`_reclaimable`) is put back into the velocity mode and given its
        old slot, or the free slot nearest it; never during the end."""
        r = self.roster
        p = r.policy
        if p.failsafe.on_link_loss != "rejoin" or p.dim != 2 or r.control is None:
            return
        if r.ending:
            return
        for k in [k for k, st in enumerate(r.states) if st == VehicleState.BACK]:
            if not self._reclaimable(s, k):
                continue
            slot = self._free_slot_for(k, s)
            if slot is None:
                return
            layer = float(self.altitudes[k])
            cross = self._crossing(s, k, layer)
            hold = s.ned[k, :2].copy()
            self.approaches[k] = Approach(slot, s.t, RejoinStep.RECLAIM, cross, layer, hold=hold)
            r.states[k] = VehicleState.REJOINING
            d.reclaim.append(k)
            d.notice(
                "rejoin",
                f"vehicle {p.sysids[k]} is heard again: back into {p.velocity_mode[k]}, to "
                f"slot {slot}, crossing at {cross:.1f} m",
                sysid=p.sysids[k],
                step=str(RejoinStep.RECLAIM),
                slot=slot,
            )

    def _free_slot_for(self, k: int, s: Snapshot) -> int | None:
        """The slot ``k`` left if still free, else the free slot nearest it (none taken
        by another vehicle on its way back)."""
        control = self.roster.control
        taken = {a.slot for a in self.approaches.values()}
        free = [int(f) for f in control.free_slots() if int(f) not in taken]
        if not free:
            return None
        if self.left_slot.get(k) in free:
            return self.left_slot[k]
        where = np.array([control.slot_position(f)[:2] for f in free])
        return free[int(np.argmin(np.linalg.norm(where - s.ned[k, :2], axis=1)))]

    # --- spares (vehicles.spares) ---------------------------------------------------------
    def _call_spares(self, s: Snapshot, d: Decision) -> None:
        """Each vacancy that is due and still empty gets the ready spare nearest it
        (:meth:`_spare_ready`; none ready now: next tick); with no spare left, the slot
        stays empty and the formation flies without it. Never during the end."""
        r = self.roster
        if not self.vacancies or r.policy.dim != 2 or r.control is None:
            return
        if r.ending:
            return
        coming = {a.slot for a in self.approaches.values()}
        free = {int(f) for f in r.control.free_slots()}
        # A slot flown again (its vehicle rejoined) is no longer vacant.
        self.vacancies = [v for v in self.vacancies if v.slot in free]
        ready = [k for k in r.policy.spares if self._spare_ready(s, k)]
        for vac in list(self.vacancies):
            if vac.due > s.t or vac.slot in coming:
                continue
            if VehicleState.SPARE not in r.states:
                self.vacancies.remove(vac)
                d.notice("spare", f"no spare left: slot {vac.slot} stays empty", "warning",
                         step="none", slot=vac.slot)  # fmt: skip
                continue
            goal = r.control.slot_position(vac.slot)
            k = nearest_spare(ready, s.ned, goal)
            if k is None:
                continue
            ready.remove(k)
            self.vacancies.remove(vac)
            coming.add(vac.slot)
            self._launch(k, vac, s, d)

    def _spare_ready(self, s: Snapshot, k: int) -> bool:
        """A spare that can launch now: ready on the ground (heard, a fresh fix,
        disarmed), not given up on recently, its battery enough, nothing flying over it."""
        p, fs = self.roster.policy, self.roster.policy.failsafe
        if self.roster.states[k] != VehicleState.SPARE or bool(s.armed[k]):
            return False
        fresh = s.position_age[k] < fs.stale_after and bool(s.has_fix[k])
        rested = s.t - self._given_up.get(k, -np.inf) >= RECLAIM_TIMEOUT
        floor = max(fs.min_battery, fs.min_battery_flight)
        battery_ok = s.battery is None or not (s.battery[k] < floor)
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        clear = column_clear(s.ned, k, flying, p.column_radius)
        return bool(fresh and rested and battery_ok and clear)

    def _launch(self, k: int, vac: Vacancy, s: Snapshot, d: Decision) -> None:
        """Spare ``k`` takes off for ``vac``: vertically to the vacated layer (or a free
        layer above the others when that one is not free), then, once in the velocity
        mode, flown to the slot as a rejoining vehicle is."""
        p = self.roster.policy
        cross = self._crossing(s, k, vac.layer)
        self.approaches[k] = Approach(
            vac.slot, s.t, RejoinStep.RECLAIM, cross, vac.layer,
            hold=s.ned[k, :2].copy(), spare=True, timeout=SPARE_LAUNCH_TIMEOUT,
        )  # fmt: skip
        self.roster.states[k] = VehicleState.JOINING
        self.spare_layers[k] = vac.layer
        d.launch.append((k, cross))
        d.notice(
            "spare",
            f"spare {p.sysids[k]} takes off to {cross:.1f} m for slot {vac.slot} (its "
            f"vehicle: {vac.why}), to fly it at {vac.layer:.1f} m",
            sysid=p.sysids[k],
            step="launch",
            slot=vac.slot,
            layer=vac.layer,
            cross_at=cross,
        )

    # --- flown after the controller's step -----------------------------------------------
    def fly(self, s: Snapshot, d: Decision) -> None:
        """The velocities of the vehicles coming back or leaving, after the controller's."""
        if not self.approaches and not self.departures:
            return
        rows: list[tuple[int, np.ndarray]] = []
        for k in list(self.approaches):
            v = self._approach(k, s, d)
            if v is not None:
                rows.append((k, v))
        for k in list(self.departures):
            v = self._depart(k, s, d)
            if v is not None:
                rows.append((k, v))
        if rows:
            d.targets = np.concatenate([d.targets, [k for k, _ in rows]]).astype(int)
            d.velocity = np.vstack([d.velocity.reshape(-1, 3), [v for _, v in rows]])

    def _others_ne(self, s: Snapshot, k: int) -> np.ndarray:
        """[north, east] of every other vehicle we fly or see flying."""
        commanded = self.roster.commanded
        with np.errstate(invalid="ignore"):
            flying = s.relative_altitude > AIRBORNE_ABOVE
        near = [j for j in range(s.n) if j != k and (flying[j] or j in commanded)]
        return s.ned[near, :2]

    def _approach(self, k: int, s: Snapshot, d: Decision) -> np.ndarray | None:
        """One tick of vehicle ``k`` on its way back (NED velocity); it joins on arrival.
        A spare is not streamed (None) before it shows the velocity mode: its take-off
        flies it, and the shell streams it as it switches."""
        p, control, ap = self.roster.policy, self.roster.control, self.approaches[k]
        if not ap.in_mode:
            return None if ap.spare else np.zeros(3)  # streaming zero while the mode change goes
        radius = 2.0 * max(p.failsafe.min_separation, 1.0)
        ne, up = s.ned[k, :2], -float(s.ned[k, 2])
        push = push_away(ne, self._others_ne(s, k), radius, p.approach_speed)
        goal = control.slot_position(ap.slot)[:2]
        v, v_up, step = approach_command(
            ap, ne, up, goal, control.slot_velocity()[:2], push,
            p.approach_speed, p.max_climb,
        )  # fmt: skip
        if step == RejoinStep.JOINED:
            self._admit(k, s, d)
        elif step != ap.step:
            ap.step = step
            d.notice(
                "spare" if ap.spare else "rejoin",
                f"vehicle {p.sysids[k]}: {step} (to slot {ap.slot})",
                sysid=p.sysids[k],
                step=str(step),
                slot=ap.slot,
            )
        return np.array([v[0], v[1], -v_up])

    def _admit(self, k: int, s: Snapshot, d: Decision) -> None:
        """Vehicle ``k`` is at its slot: the controller flies it again."""
        r = self.roster
        ap = self.approaches.pop(k)
        r.commanded.append(k)
        r.control.admit(ap.slot, r.frame(s)[0][r.commanded])
        r.states[k] = VehicleState.CONTROLLED
        self.left_slot.pop(k, None)
        self.joined_at[k] = s.t
        sid = r.policy.sysids[k]
        if ap.spare:  # a spare took a vacated slot: not a rejoin
            self.joined[k] = ap.slot
            kind, what, since = "spare", f"spare {sid} joined", "its launch"
        else:
            self.rejoins[k] = self.rejoins.get(k, 0) + 1
            kind, what, since = "rejoin", f"vehicle {sid} rejoined", "it was heard again"
        d.notice(
            kind,
            f"{what} the formation in slot {ap.slot}, {s.t - ap.since:.1f} s after {since}",
            sysid=sid,
            step=str(RejoinStep.JOINED),
            slot=ap.slot,
            took=round(s.t - ap.since, 3),
        )

    def _depart(self, k: int, s: Snapshot, d: Decision) -> np.ndarray | None:
        """One tick of vehicle ``k`` leaving: its NED velocity, or None once it lands."""
        p, dep = self.roster.policy, self.departures[k]
        ne, up = s.ned[k, :2], -float(s.ned[k, 2])
        v, v_up, up_there = departure_command(dep, ne, up, p.approach_speed, p.max_climb)
        if up_there and not clear_to_land(s.ned, [k], p.column_radius)[1]:
            del self.departures[k]
            land = dep.action == "land"
            self.roster.states[k] = VehicleState.LANDING if land else VehicleState.RETURNING
            (d.land if land else d.rtl).append(k)
            d.retired.append(k)
            d.notice(
                dep.kind,
                f"vehicle {p.sysids[k]} {'lands' if land else 'returns to launch'} from "
                f"{dep.layer:.1f} m (nothing below it)",
                sysid=p.sysids[k],
                step="land" if land else "rtl",
            )
            return None
        return np.array([v[0], v[1], -v_up])
