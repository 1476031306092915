"""The link judgement: which commanded vehicle is lost, back, or left the velocity mode,
and why (pure, no I/O, no clock).

Every tick the supervisor (:mod:`~swarmctl.fly.supervisor`) asks it, before anything is
flown, in this order:

1. **back**: a vehicle lost to its link and heard again (fresh) is "back": ours to land
   at the end; under ``on_link_loss: rejoin`` the healing may reclaim it;
2. **lost**: a commanded vehicle whose position is silent for ``failsafe.link_timeout``
   (policy ``on_link_loss``: hold or land ends the tick);
3. **leaving the velocity mode**, the one judgement with three readings, because who is
   to blame decides what the swarm does:

   * our own **stream gap** (a setpoint gap as long as :data:`GAP_SHARE` of its
     autopilot's setpoint timeout, or several vehicles leaving within
     :data:`TOGETHER`): our failsafe, every airborne vehicle held then landed;
   * a **cut link** (positions silent for :data:`SILENCE_SHARE` of the timeout, or
     several leaving on silent links): lost to the link, like a silent one;
   * one vehicle alone on an unbroken stream: a pilot's **takeover**, no longer
     commanded and avoided as an obstacle (re-read as ours if another leaves soon).

The judge keeps only the recent takeovers; who is flown is the supervisor's
(:class:`~swarmctl.fly.snapshot.Roster`).
"""

from __future__ import annotations

import numpy as np

from swarmctl.fly.snapshot import Decision, Policy, Roster, Snapshot
from swarmctl.fly.states import Outcome, Phase, VehicleState

#: A setpoint gap of at least this share of the autopilot's setpoint timeout explains a
#: vehicle leaving the velocity mode (measured gaps are a tick or two short of the
#: vehicle's own view of them).
GAP_SHARE = 0.5
#: A silence of the vehicle's link (no position) of at least this share of its
#: setpoint timeout explains it leaving the velocity mode: our setpoints did not reach
#: it either (a cut link), so the autopilot's own failsafe took it, not a pilot.
SILENCE_SHARE = 0.9
#: What the swarm does when a vehicle is lost to its link (``failsafe.on_link_loss``);
#: "continue" and "rejoin" are absent: the others fly on.
LINK_LOSS_OUTCOME = {"hold": Outcome.FAILSAFE_HOLD, "land": Outcome.LAND_ALL}
#: Vehicle seconds within which two vehicles leaving the velocity mode count as together.
TOGETHER = 3.0
#: Vehicle seconds of setpoint history the snapshot's ``stream_gap`` covers (a vehicle's
#: HEARTBEAT showing it left the velocity mode arrives up to a second or two after the
#: gap; :mod:`~swarmctl.fly.sensing`). So for this long after a vehicle (re)joined the
#: formation a gap in its setpoints is not ours: it may be time it was deliberately not
#: streamed (lost, or a spare on the ground); a stall of ours shows on the others too.
GAP_LOOKBACK = 5.0


def left_mode_state(policy: Policy, s: Snapshot, k: int) -> VehicleState:
    """A vehicle out of the velocity mode we did not command it out of: lost to its
    link (silent for long enough, :data:`SILENCE_SHARE`) or a pilot's."""
    limit = SILENCE_SHARE * policy.setpoint_timeout[k]
    if s.silence is not None and s.silence[k] >= limit:
        return VehicleState.BACK
    return VehicleState.TAKEN_OVER


class LinkJudge:
    """The link judgement of one flight, over the supervisor's :class:`Roster`; its own
    state is the recent single takeovers (a second vehicle leaving within
    :data:`TOGETHER` re-reads them)."""

    def __init__(self, roster: Roster) -> None:
        self.roster = roster
        #: (vehicle, mission time) of recent single takeovers, and whether each one's
        #: link was silent as it left (:meth:`_link_explains`).
        self._takeovers: list[tuple[int, float]] = []
        self._silent_takeovers: dict[int, bool] = {}

    def back(self, s: Snapshot, d: Decision) -> list[int]:
        """Lost vehicles heard again (fresh) become "back"; returns them."""
        r = self.roster
        p, fs = r.policy, r.policy.failsafe
        back = []
        if VehicleState.LOST not in r.states:
            return back
        lost = [k for k, st in enumerate(r.states[: s.n]) if st == VehicleState.LOST]
        fresh = (np.asarray(s.position_age) < fs.stale_after) & (
            np.asarray(s.heard_age) < min(fs.link_timeout, 2.0)
        )
        for k in lost:
            if fresh[k]:
                r.states[k] = VehicleState.BACK
                back.append(k)
                d.notice(
                    "vehicle-back",
                    f"vehicle {p.sysids[k]} is heard again"
                    + ("" if fs.on_link_loss == "rejoin" else "; it is not re-used"),
                    "warning",
                    sysid=p.sysids[k],
                )
        return back

    def judge(self, s: Snapshot, d: Decision, joined_at: dict[int, float]) -> Outcome | None:
        """The tick's link judgement (the module's order); ``joined_at``: when each
        vehicle last (re)joined (a gap before it is not ours, :data:`GAP_LOOKBACK`)."""
        r = self.roster
        p, fs = r.policy, r.policy.failsafe
        self.back(s, d)
        # Lost: no position for the link timeout (nothing heard at all, or only its
        # HEARTBEATs: a vehicle whose position does not arrive cannot be flown). Its
        # HEARTBEAT alone is no sign of life or death: at 1 Hz, a link that loses 20 %
        # of the frames loses three in a row every 20 s of four vehicles' flight.
        silent = np.asarray(s.position_age) > fs.link_timeout
        # Judged on the snapshot, each silent vehicle in commanded order (as it is met).
        lost = [k for k in r.commanded if silent[k]] if silent.any() else []
        for k in lost:
            what = "nothing heard" if s.heard_age[k] > fs.link_timeout else "no position"
            r.retire(k, s, d, VehicleState.LOST)
            d.notice(
                "vehicle-lost",
                f"vehicle {p.sysids[k]}: {what} for {fs.link_timeout:g} s "
                f"(policy: {fs.on_link_loss})",
                "error",
                sysid=p.sysids[k],
            )
            if fs.on_link_loss in LINK_LOSS_OUTCOME:
                return LINK_LOSS_OUTCOME[fs.on_link_loss]
        return self._judge_modes(s, d, joined_at)

    def _judge_modes(self, s: Snapshot, d: Decision, joined_at: dict[int, float]) -> Outcome | None:
        """Vehicles that left the velocity mode: our own failure, or a pilot's takeover."""
        r = self.roster
        p = r.policy
        flying = np.asarray(s.in_velocity_mode, dtype=bool) & np.asarray(s.armed, dtype=bool)
        left = [k for k in r.commanded if not flying[k]] if not flying.all() else []
        if not left:
            return None
        self._takeovers = [(k, t) for k, t in self._takeovers if s.t - t <= TOGETHER]
        ours = [
            k
            for k in left
            if s.stream_gap[k] >= GAP_SHARE * p.setpoint_timeout[k]
            and s.t - joined_at.get(k, -np.inf) > GAP_LOOKBACK
        ]
        if s.silence is not None and not ours:
            cut = [k for k in left if s.silence[k] >= SILENCE_SHARE * p.setpoint_timeout[k]]
            if cut:
                return self._cut_off(cut, s, d)
        together = len(left) + len(self._takeovers) >= 2
        if together and not ours:
            silent = [k for k in left if self._link_explains(s, k)]
            if silent:  # several left together, but their links fell silent: the link's
                self._reread_silent_takeovers(s, d)
                return self._cut_off(silent, s, d)
        if ours or together:
            return self._stream_gap(left, bool(ours), s, d)
        (k,) = left
        r.retire(k, s, d, VehicleState.TAKEN_OVER)
        self._takeovers.append((k, s.t))
        self._silent_takeovers[k] = self._link_explains(s, k)
        d.notice(
            "takeover",
            f"vehicle {p.sysids[k]} left {p.velocity_mode[k]} "
            f"(now {s.mode[k] or 'unknown'}, {'armed' if s.armed[k] else 'disarmed'}): "
            "no longer commanded, avoided as an obstacle",
            "warning",
            sysid=p.sysids[k],
        )
        return None

    def _stream_gap(self, left: list[int], ours: bool, s: Snapshot, d: Decision) -> Outcome:
        """Our own failsafe: the vehicles that ``left`` now, and the recent takeovers
        re-read as ours (brought down with the others at the end)."""
        r = self.roster
        p = r.policy
        earlier = [k for k, _ in self._takeovers]
        who = sorted(left + earlier)
        for k in earlier:
            r.states[k] = VehicleState.CONTROLLED
        gap = float(s.stream_gap[who].max())
        why = (
            f"our setpoint stream stalled for {gap:.2f} s"
            if ours
            else f"{len(who)} vehicles left at once (stream gap {gap:.2f} s)"
        )
        sysids = [p.sysids[k] for k in who]
        modes = ", ".join(f"{p.sysids[k]}: {s.mode[k] or 'unknown'}" for k in who)
        d.notice(
            "stream-gap",
            f"vehicles {sysids} left {p.velocity_mode[who[0]]} ({modes}): {why}; "
            "our own failsafe: holding every airborne vehicle, then landing",
            "error",
            sysids=sysids,
            gap=gap,
        )
        d.log_phase = Phase.FAILSAFE_HOLD
        return Outcome.STREAM_GAP

    def _link_explains(self, s: Snapshot, k: int) -> bool:
        """Whether vehicle ``k``'s link fell silent long enough to explain it leaving the
        velocity mode alongside others: as long as a stream gap that would
        (:data:`GAP_SHARE` of its setpoint timeout) and longer than our own stream's gap.
        Under bursty loss several vehicles leave within :data:`TOGETHER` of each other
        from fades of their own, positions silent too; a stall of ours leaves a gap in
        our stream (measured where we send), not only silent links."""
        if s.silence is None:
            return False
        limit = GAP_SHARE * self.roster.policy.setpoint_timeout[k]
        return bool(s.silence[k] >= limit and s.silence[k] > s.stream_gap[k])

    def _reread_silent_takeovers(self, s: Snapshot, d: Decision) -> None:
        """Recent single takeovers whose links were silent as they left: with others now
        leaving on silent links too, the link's (ours to land, "back"), not a pilot's."""
        r = self.roster
        for k, _ in [(k, t) for k, t in self._takeovers if self._silent_takeovers.get(k)]:
            self._takeovers = [(j, t) for j, t in self._takeovers if j != k]
            r.states[k] = VehicleState.BACK
            d.notice(
                "vehicle-lost",
                f"vehicle {r.policy.sysids[k]}: re-read as lost to its link (others left on "
                "silent links too), not a pilot's; landed with the others",
                "error",
                sysid=r.policy.sysids[k],
            )

    def _cut_off(self, cut: list[int], s: Snapshot, d: Decision) -> Outcome | None:
        """Vehicles that left the velocity mode after their link fell silent: lost to
        the link, as a silent one is (policy ``on_link_loss``), and heard again, so
        ours to land at the end ("back"), never a pilot's to leave in the air."""
        r = self.roster
        p, fs = r.policy, r.policy.failsafe
        for k in cut:
            r.retire(k, s, d, VehicleState.BACK)
            d.notice(
                "vehicle-lost",
                f"vehicle {p.sysids[k]} left {p.velocity_mode[k]} (now {s.mode[k] or 'unknown'}) "
                f"after {s.silence[k]:.1f} s without a position: its link, not a pilot; not "
                f"re-used, landed with the others (policy: {fs.on_link_loss})",
                "error",
                sysid=p.sysids[k],
            )
        return LINK_LOSS_OUTCOME.get(fs.on_link_loss)
