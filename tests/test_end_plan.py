"""The end's pure plan (``swarmctl.fly.end_plan``), driven step by step by a scripted
world: every end the flight tests fly (the mission's end, LAND and RTL, a stacked
column landed in order, a vehicle held over one that is down or not ours, a silent
vehicle listened for, unanswered commands asked again, a lost vehicle heard again, the
failsafe and abort holds, the second abort), in milliseconds."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.fly.end_plan import (
    END_NO_PROGRESS,
    Command,
    DownWatch,
    Emit,
    EndRules,
    EndView,
    Listen,
    Observe,
    Reclaim,
    SetPhase,
    SetState,
    StopStreams,
    Verb,
    WaitHold,
    ZeroVelocity,
    leave_now,
    plan_end,
)
from swarmctl.fly.states import Outcome, Phase, VehicleState

S = VehicleState
RULES = EndRules("land", "land", 10.0, 1.5, 1.0)


class World:
    """Vehicles that do what they are told (unless scripted not to)."""

    def __init__(self, ned, states=None, *, armed=None, heard_age=None, fails=None, back=None):
        n = len(ned)
        self.ned = np.array(ned, dtype=float)
        self.states = list(states or [S.CONTROLLED] * n)
        self.armed = np.ones(n, bool) if armed is None else np.array(armed, bool)
        self.ever_armed = self.armed.copy()
        self.heard_age = np.zeros(n) if heard_age is None else np.array(heard_age, float)
        #: vehicle -> how many LAND/RTL rounds go unanswered
        self.fails = dict(fails or {})
        #: what each Reclaim answers, in turn
        self.back = list(back or [])
        self.steps: list = []

    def view(self) -> EndView:
        alt = -self.ned[:, 2]
        return EndView(
            tuple(self.states),
            self.ned.copy(),
            self.armed.copy(),
            alt,
            self.heard_age.copy(),
            tuple(k + 1 for k in range(len(self.ned))),
            self.ever_armed.copy(),
        )

    def answer(self, step):
        self.steps.append(step)
        match step:
            case Observe():
                return self.view()
            case Reclaim():
                ks = self.back.pop(0) if self.back else []
                for k in ks:
                    self.states[k] = S.BACK
                return ks
            case SetState(ks, state):
                for k in ks:
                    self.states[k] = state
            case Command(ks, Verb.WAIT_DOWN):
                for k in ks:
                    self.armed[k] = False
                    self.ned[k, 2] = 0.0
                return dict.fromkeys(ks, True)
            case Command(ks, verb) if verb in (Verb.LAND, Verb.RTL):
                out = {}
                for k in ks:
                    out[k] = self.fails.get(k, 0) == 0
                    self.fails[k] = max(self.fails.get(k, 0) - 1, 0)
                return out
            case Command(ks, _):
                return dict.fromkeys(ks, True)
            case Listen():
                self.heard_age[:] = 0.0
        return None

    def run(self, outcome: Outcome, rules: EndRules = RULES) -> list:
        plan = plan_end(outcome, rules)
        answer = None
        while True:
            try:
                step = plan.send(answer)
            except StopIteration:
                return self.steps
            answer = self.answer(step)


def of(steps, kind):
    return [s for s in steps if isinstance(s, kind)]


def commands(steps, verb=None):
    return [s.vehicles for s in of(steps, Command) if verb is None or s.verb == verb]


def flat(n: int, up: float = 5.0, spacing: float = 3.0):
    return [[spacing * k, 0.0, -up] for k in range(n)]


def test_mission_done_lands_every_vehicle_together_and_ends_done() -> None:
    w = World(flat(4))
    steps = w.run(Outcome.DONE)
    assert of(steps, ZeroVelocity) == [ZeroVelocity((0, 1, 2, 3))]
    assert [s.phase for s in of(steps, SetPhase)] == [Phase.LANDING, Phase.DONE]
    assert commands(steps) == [(0, 1, 2, 3), (0, 1, 2, 3)]  # LAND, then wait-disarmed
    assert of(steps, StopStreams) == [StopStreams((0, 1, 2, 3))]
    assert w.states == [S.LANDED] * 4
    assert not of(steps, Emit) and not of(steps, WaitHold)


@pytest.mark.parametrize(
    ("outcome", "mission_end"),
    [(Outcome.RTL_ALL, "land"), (Outcome.DONE, "rtl"), (Outcome.MAX_TIME, "rtl")],
)
def test_rtl_returns_every_vehicle_in_the_same_order(outcome, mission_end) -> None:
    w = World(flat(3))
    steps = w.run(outcome, EndRules(mission_end, "land", 10.0, 1.5, 1.0))
    assert Phase.RTL in [s.phase for s in of(steps, SetPhase)]
    assert commands(steps, Verb.RTL) == [(0, 1, 2)] and not commands(steps, Verb.LAND)
    assert SetState((0, 1, 2), S.RETURNING) in steps
    assert w.states == [S.LANDED] * 3


def test_a_failsafe_after_a_mission_end_lands_not_rtl() -> None:
    steps = World(flat(2)).run(Outcome.LAND_ALL, EndRules("rtl", "land", 10.0, 1.5, 1.0))
    assert commands(steps, Verb.LAND) == [(0, 1)] and not commands(steps, Verb.RTL)


def test_a_stacked_column_lands_its_lowest_and_holds_the_one_above() -> None:
    # 1 stands 3 m above 0 in one column; 2 is beside them. 0 lands with 2; 1 would
    # then land on top of 0: it is held, and says so.
    w = World([[0, 0, -3], [0, 0, -6], [5, 0, -6]])
    steps = w.run(Outcome.DONE)
    assert commands(steps, Verb.LAND) == [(0, 2)]
    order = [s for s in of(steps, Emit) if s.kind == "landing-order"]
    assert [(s.sysid, s.data["below"]) for s in order] == [(2, 1)]
    held = [s for s in of(steps, Emit) if s.kind == "held"]
    assert [(s.sysid, s.data["below"]) for s in held] == [(2, 1)]
    assert "is down below it" in held[0].message
    assert w.states == [S.LANDED, S.HOLDING, S.LANDED]


def test_layers_side_by_side_land_in_waves_without_a_hold() -> None:
    # Different layers, but 2 m apart horizontally (radius 1 m): one wave.
    w = World([[0, 0, -3], [2, 0, -6]])
    assert commands(w.run(Outcome.DONE), Verb.LAND) == [(0, 1)]


def test_a_vehicle_above_one_not_ours_is_held_and_says_why() -> None:
    # 0 was taken over by its pilot and hovers below 1; 1 may not descend onto it.
    w = World([[0, 0, -3], [0, 0, -6]], [S.TAKEN_OVER, S.CONTROLLED])
    steps = w.run(Outcome.DONE)
    held = [s for s in of(steps, Emit) if s.kind == "held"]
    assert len(held) == 1 and held[0].sysid == 2 and held[0].level == "warning"
    assert "(taken-over) is below it and is not landing" in held[0].message
    assert commands(steps, Verb.HOLD) == [(1,)] and not commands(steps, Verb.LAND)
    assert w.states[1] == S.HOLDING


def test_a_vehicle_above_one_down_is_held_not_landed_on_top() -> None:
    w = World([[0, 0, 0], [0, 0, -6]], [S.TAKEN_OVER, S.CONTROLLED])
    held = [s for s in of(w.run(Outcome.DONE), Emit) if s.kind == "held"]
    assert "is down below it: landing would put it on top" in held[0].message


def test_a_silent_vehicle_is_listened_for_two_link_timeouts() -> None:
    w = World(flat(2), heard_age=[0.0, 0.0])
    # 1 goes silent as it lands: the end waits to hear it before judging.
    original = w.answer

    def answer(step):
        out = original(step)
        if isinstance(step, Command) and step.verb == Verb.WAIT_DOWN:
            w.heard_age[1] = 3.0
        return out

    w.answer = answer
    steps = w.run(Outcome.DONE)
    listen = of(steps, Listen)
    assert len(listen) == 1 and listen[0].seconds == 2 * RULES.link_timeout
    assert listen[0].judged.tolist() == [True, True]
    told = [s for s in of(steps, Emit) if s.kind == "end-listen"]
    assert told[0].message == "waiting up to 3 s to hear vehicles [2] before the end"


def test_nobody_silent_no_listening() -> None:
    assert not of(World(flat(2)).run(Outcome.DONE), Listen)


@pytest.mark.parametrize(("fails", "rounds"), [(1, 2), (2, 3), (5, 3)])
def test_an_unanswered_land_is_asked_again_in_whole_rounds(fails, rounds) -> None:
    w = World(flat(2), fails={1: fails})
    lands = commands(w.run(Outcome.DONE), Verb.LAND)
    assert lands == [(0, 1)] + [(1,)] * (rounds - 1)


def test_an_unanswered_land_of_a_disarmed_vehicle_is_not_asked_again() -> None:
    w = World(flat(2), fails={1: 3})
    w.armed[1] = False  # it landed on its own failsafe
    assert commands(w.run(Outcome.DONE), Verb.LAND) == [(0, 1)]


@pytest.mark.parametrize(
    ("outcome", "after_hold", "phase", "wait"),
    [
        (Outcome.FAILSAFE_HOLD, "land", Phase.FAILSAFE_HOLD, [WaitHold(10.0)]),
        (Outcome.STREAM_GAP, "hold", Phase.FAILSAFE_HOLD, [WaitHold(None)]),
        (Outcome.ABORT, "land", Phase.ABORT_HOLD, []),
    ],
)
def test_hold_first_outcomes_hold_then_land(outcome, after_hold, phase, wait) -> None:
    w = World(flat(2))
    steps = w.run(outcome, EndRules("land", after_hold, 10.0, 1.5, 1.0))
    assert [s.phase for s in of(steps, SetPhase)] == [phase, Phase.LANDING, Phase.DONE]
    assert commands(steps)[:2] == [(0, 1), (0, 1)]  # hold, then LAND
    assert of(steps, Command)[0].verb == Verb.HOLD
    assert of(steps, WaitHold) == wait
    assert not of(steps, ZeroVelocity)
    holds = [s for s in of(steps, Emit) if s.kind == "hold"]
    assert len(holds) == (0 if outcome == Outcome.ABORT else 1)


def test_only_ours_and_armed_waiting_ones_are_brought_down() -> None:
    states = [S.CONTROLLED, S.TAKEN_OVER, S.LOST, S.READY, S.READY]
    w = World(flat(5), states, armed=[True, True, True, True, False])
    assert commands(w.run(Outcome.DONE), Verb.LAND) == [(0, 3)]


def test_a_lost_vehicle_heard_again_at_the_end_is_held_then_landed() -> None:
    # 2 is lost during the flight, heard again while the others land.
    w = World(flat(3), [S.CONTROLLED, S.CONTROLLED, S.LOST], back=[[], [2]])
    steps = w.run(Outcome.DONE)
    assert commands(steps, Verb.LAND) == [(0, 1), (2,)]
    assert commands(steps, Verb.HOLD) == [(2,)]
    assert w.states == [S.LANDED] * 3


def test_a_lost_vehicle_back_before_the_end_lands_with_the_others() -> None:
    w = World(flat(3), [S.CONTROLLED, S.CONTROLLED, S.LOST], back=[[2]])
    assert commands(w.run(Outcome.DONE), Verb.LAND) == [(0, 1, 2)]


def test_second_abort_leaves_landing_ones_lands_the_rest_holds_those_above() -> None:
    ned = np.array([[0, 0, -3], [0, 0, -6], [5, 0, -6], [9, 0, -6], [20, 0, 0]], float)
    modes = ["OFFBOARD", "OFFBOARD", "LAND", "OFFBOARD", "OFFBOARD"]
    states = [S.CONTROLLED, S.CONTROLLED, S.CONTROLLED, S.LANDING, S.LANDED]
    armed = [True, True, True, True, False]
    got = leave_now(modes, states, armed, ned, 1.0)
    assert (got.landing, got.land, got.hold) == ([2, 3], [0], [1])
    got = leave_now(modes, states, armed, None, 1.0)  # no plan yet: LAND where they are
    assert (got.landing, got.land, got.hold) == ([2, 3], [0, 1], [])
    got = leave_now(modes, states, armed, ned, 1.0, unjudged=True)
    assert (got.landing, got.land, got.hold) == ([2, 3], [], [0, 1])


def test_the_wait_for_a_vehicle_down_follows_it_until_it_stops_moving() -> None:
    watch = DownWatch(10.0, (47.0, 8.0, 500.0), 0.0)
    t = 0.0
    for _ in range(40):  # an RTL's long way home: a metre every 30 s
        t += 30.0
        assert not watch.stalled(10.0, (47.0 + t / 30.0 / 111_320.0, 8.0, 500.0), t)
    assert not watch.stalled(10.0, watch.ref_at, t + END_NO_PROGRESS)
    assert watch.stalled(10.2, watch.ref_at, t + END_NO_PROGRESS + 0.1)


def test_a_vehicle_holding_in_the_air_is_given_up_on_though_it_wanders() -> None:
    """PX4 holding after its OFFBOARD was lost wanders by more than END_PROGRESS (its
    estimate against its truth): that is no way down. A bursty-link sweep found one
    waited on for 27 000 vehicle seconds while "moved by half a metre" kept resetting
    the wait; progress is a new extreme now (lower, higher, farther)."""
    rng = np.random.default_rng(4)
    home = (47.0, 8.0, 500.0)
    watch = DownWatch(10.0, home, 0.0)
    t, given_up = 0.0, None
    for _ in range(600):  # ten minutes at 1 Hz, a wander of up to 0.8 m each way
        t += 1.0
        alt = 10.0 + rng.uniform(-0.8, 0.8)
        north, east = rng.uniform(-0.8, 0.8, 2) / 111_320.0
        if watch.stalled(alt, (home[0] + north, home[1] + east, 500.0), t):
            given_up = t
            break
    assert given_up is not None and given_up <= 3 * END_NO_PROGRESS, given_up


def test_a_descent_and_an_rtl_climb_are_progress() -> None:
    watch = DownWatch(10.0, (47.0, 8.0, 500.0), 0.0)
    for k in range(1, 30):  # a slow descent: 0.6 m every 50 s
        assert not watch.stalled(10.0 - 0.6 * k, watch.ref_at, 50.0 * k)
    climb = DownWatch(5.0, (47.0, 8.0, 500.0), 0.0)
    for k in range(1, 10):  # an RTL's climb to its altitude: 1 m every 40 s
        assert not climb.stalled(5.0 + k, climb.ref_at, 40.0 * k)
