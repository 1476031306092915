"""3D formations in ``swarmctl fly``, the pure parts (milliseconds each): the vertical
plane of a formation spec, the plan's altitude checks and 3D route, the supervisor's 3D
command, the take-off and landing order, the landing layout and the 3D flight log."""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.fly.geofence import Geofence
from swarmctl.fly.plan import build_plan, flight_problems
from swarmctl.fly.states import Outcome, Phase
from swarmctl.fly.supervisor import (
    Policy,
    Snapshot,
    Supervisor,
    clear_to_land,
    climb_limited,
    landing_layout,
    takeoff_waves,
)
from swarmctl.link.frames import SharedFrame
from swarmctl.mission.flight import FailsafeSpec
from swarmctl.mission.load import MissionError, parse_mission

ROOT = Path(__file__).resolve().parent.parent

CUBE: dict[str, Any] = {
    "formation": {"shape": "cube", "per_side": 2, "spacing": 6.0},
    "method": "mapf-assigned",
    "assigned": {"ring_ratio": 0.8, "repulsion_range_ratio": 0.8},
    "limits": {"s_max": 3.0},
    "tolerance": 0.5,
    "plant": {"F": [0, 0, 0], "G": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    "leader": {"start": [0, 0, 10], "waypoints": [[20, 0, 12]], "speed": 2.0},
    "flight": {"altitude": 10.0},
    "geofence": {"min_altitude": 3.0, "max_altitude": 30.0},
    "failsafe": {"min_separation": 2.0},
}


def mission(**changes: Any):
    data = copy.deepcopy(CUBE)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key].update(value)
        elif value is None:
            data.pop(key, None)
        else:
            data[key] = value
    return parse_mission(data)


# --- the formation spec ------------------------------------------------------------------


def test_a_vertical_line_is_a_column_and_a_vertical_wedge_a_chevron() -> None:
    col = mission(formation={"shape": "line", "count": 3, "spacing": 4.0, "plane": "vertical"})
    off = col.formation.build().offsets
    assert off.shape == (3, 3)
    assert np.allclose(off[:, :2], 0.0) and np.allclose(np.sort(off[:, 2]), [-4, 0, 4])
    wedge = mission(formation={"shape": "wedge", "count": 3, "spacing": 4.0, "plane": "vertical"})
    w = wedge.formation.build().offsets
    assert np.allclose(w[:, 0], 0.0)  # the east–up plane
    apex = int(np.argmax(w[:, 2]))
    assert abs(w[apex, 1]) < 1e-9  # the apex on top, the arms down to either side
    others = np.delete(w, apex, axis=0)
    assert np.allclose(sorted(others[:, 1]), [-4 * np.sin(np.pi / 4), 4 * np.sin(np.pi / 4)])


def test_a_vertical_plane_for_a_solid_shape_is_refused() -> None:
    with pytest.raises(MissionError, match=r"formation: .*plane 'vertical'"):
        mission(formation={"shape": "cube", "per_side": 2, "spacing": 6.0, "plane": "vertical"})


# --- the plan ----------------------------------------------------------------------------


def test_the_bundled_cube_flight_has_no_problems() -> None:
    from swarmctl.fly.plan import prepare_flight
    from swarmctl.mission import load_mission

    path = ROOT / "configs" / "cube8-fly.yaml"
    m = load_mission(path)
    assert m.formation.build().dim == 3
    assert prepare_flight(m, path) == []


def test_a_3d_repulsion_that_cannot_defend_the_separation_failsafe_is_refused() -> None:
    problems = dict(flight_problems(mission(assigned={"repulsion_range_ratio": 0.5})))
    why = problems["assigned.repulsion_range_ratio"]
    assert "1.50 m apart" in why and "at least 0.67" in why


def test_a_3d_formation_flies_when_its_slots_are_within_the_altitude_limits() -> None:
    assert flight_problems(mission()) == []


def test_a_slot_below_the_ground_clearance_names_the_leader_point() -> None:
    problems = dict(flight_problems(mission(leader={"start": [0, 0, 4]}, geofence=None)))
    assert set(problems) == {"leader.start"}
    assert "lowest" in problems["leader.start"] and "ground clearance" in problems["leader.start"]


def test_the_geofence_min_altitude_and_max_altitude_at_every_waypoint() -> None:
    m = mission(
        leader={"waypoints": [[20, 0, 12], [20, 0, 28]]},
        geofence={"min_altitude": 9.5, "max_altitude": 30.0},
    )
    problems = flight_problems(m)
    where = [f for f, _ in problems]
    assert "leader.start" in where and "leader.waypoints[0]" in where  # 7 m, 9 m < 9.5 m
    assert any(f == "leader.waypoints[1]" and "max_altitude" in p for f, p in problems)
    assert all("geofence.min_altitude (9.5 m)" in p for f, p in problems if "lowest" in p)


def test_the_leader_start_defaults_to_flight_altitude_for_the_check() -> None:
    m = mission(leader={"start": None, "waypoints": [[20, 0, 10]]}, flight={"altitude": 4.0})
    assert "flight.altitude" in dict(flight_problems(m))


def test_a_tight_phase1_ring_is_a_problem_naming_its_ratio() -> None:
    problems = dict(flight_problems(mission(assigned={"ring_ratio": 0.5})))
    assert "assigned.ring_ratio" in problems and "gathering ring" in problems["assigned.ring_ratio"]


def test_a_leg_steeper_than_max_climb_is_a_problem() -> None:
    m = mission(leader={"waypoints": [[2, 0, 14]]})  # 2 m/s along a 2:4 slope: 1.8 m/s up
    problems = dict(flight_problems(m))
    assert "max_climb" in problems["leader.waypoints[0]"]


def test_rtl_is_refused_for_a_3d_formation() -> None:
    assert "flight.end" in dict(flight_problems(mission(flight={"end": "rtl"})))


def test_2d_missions_keep_their_checks() -> None:
    from swarmctl.mission import load_mission

    assert flight_problems(load_mission(ROOT / "configs" / "rect4.yaml")) == []


def test_build_plan_makes_the_leader_route_3d() -> None:
    frame = SharedFrame(47.397742, 8.545594, 488.0)
    plan = build_plan(mission(), frame, np.array([1.0, 2.0]))
    assert plan.dim == 3
    tr = plan.setup.trajectory
    assert np.allclose(tr.position(0.0), [0, 0, 10])
    assert np.allclose(tr.points[-1], [20, 0, 12])
    # No leader.start: the vehicles' centroid at flight.altitude.
    plan = build_plan(mission(leader={"start": None}), frame, np.array([1.0, 2.0]))
    assert np.allclose(plan.setup.trajectory.position(0.0), [1, 2, 10])
    # Geodetic waypoints (2D) ride at flight.altitude.
    lat, lon = 47.397742 + 1e-4, 8.545594
    m = mission(
        leader={"start": None, "waypoints": None}, flight={"geodetic_waypoints": [[lat, lon]]}
    )
    pts = build_plan(m, frame, np.zeros(2)).setup.trajectory.points
    assert pts.shape == (2, 3) and np.allclose(pts[:, 2], 10.0) and pts[1, 0] > 10.0


# --- the supervisor ----------------------------------------------------------------------

N = 4
SYSIDS = (1, 2, 3, 4)
#: A square 8 m apart, two at 7 m and two at 13 m (NED: down is -alt).
NED = np.array([[0, 0, -7], [0, 8, -13], [8, 0, -7], [8, 8, -13]], dtype=float)


@dataclass
class Step3:
    v: np.ndarray
    errors: np.ndarray
    formation_error: float = 0.0
    reached: bool = True
    phase: str = "trajectory"
    ctrl_phase: int = 2
    leader: np.ndarray = None
    nominal: np.ndarray = None
    done: bool = False


class Controller3:
    """Commands ``v`` to everyone; records what it was given."""

    def __init__(self, v, done_at: float = np.inf) -> None:
        self.v = np.asarray(v, float)
        self.done_at = done_at
        self.formed_at: float | None = 0.0
        self.t_prev: float | None = None
        self.calls: list[tuple] = []

    def step(self, t, x, foreign=None, velocity=None, age=None):
        self.calls.append((x.copy(), None if velocity is None else velocity.copy()))
        self.t_prev = t
        m = len(x)
        return Step3(
            np.tile(self.v, (m, 1)),
            np.zeros(m),
            leader=np.zeros(len(self.v)),
            nominal=np.zeros(len(self.v)),
            done=t >= self.done_at,
        )

    def retire(self, index, x):
        pass


def policy(dim: int = 3, **extra) -> Policy:
    base = dict(
        failsafe=FailsafeSpec(min_separation=2.0),
        sysids=SYSIDS,
        velocity_mode=("OFFBOARD",) * N,
        setpoint_timeout=np.ones(N),
        altitudes=np.full(N, 10.0),
        max_climb=1.5,
        dim=dim,
        launch=np.array([[-5, -5], [-5, 5], [5, -5], [5, 5]], dtype=float),
        layout_speed=2.0,
        tolerance=0.5,
    )
    base.update(extra)
    return Policy(**base)


def snap(t: float = 1.0, ned: np.ndarray = NED, velocity=None) -> Snapshot:
    return Snapshot(
        t=t,
        since_last_tick=0.05,
        rate=1.0,
        ned=ned.copy(),
        has_fix=np.ones(N, dtype=bool),
        position_age=np.full(N, 0.1),
        heard_age=np.full(N, 0.1),
        armed=np.ones(N, dtype=bool),
        in_velocity_mode=np.ones(N, dtype=bool),
        mode=("OFFBOARD",) * N,
        relative_altitude=-ned[:, 2],
        stream_gap=np.full(N, 0.05),
        velocity=velocity,
    )


def test_3d_control_gets_north_east_up_and_commands_the_vertical_from_the_formation() -> None:
    ctrl = Controller3([1.0, 0.0, 0.5])
    s = Supervisor(policy())
    s.start_control(ctrl)
    vel = np.array([[1.0, 0.0, -0.5]] * N)  # NED: climbing at 0.5 m/s
    d = s.decide(snap(velocity=vel))
    x, v = ctrl.calls[0]
    assert np.allclose(x, NED * [1, 1, -1])  # [north, east, up]
    assert np.allclose(v, [[1.0, 0.0, 0.5]] * N)  # measured velocity, up positive
    assert np.allclose(d.velocity, [[1.0, 0.0, -0.5]] * N)  # NED setpoint: v_down = -v_up
    assert d.outcome is None and d.phase == Phase.TRAJECTORY


def test_3d_vertical_is_limited_to_max_climb_in_step() -> None:
    v = climb_limited(np.array([[2.0, 0.0, 3.0], [1.0, 1.0, -0.5]]), 1.5)
    assert np.allclose(v, [[1.0, 0.0, 1.5], [0.5, 0.5, -0.25]])  # one factor for all
    ctrl = Controller3([0.0, 0.0, -3.0])
    s = Supervisor(policy())
    s.start_control(ctrl)
    d = s.decide(snap())
    assert np.allclose(d.velocity[:, 2], 1.5)  # descending at max_climb


def test_2d_keeps_the_layer_hold_and_gets_its_velocity_in_north_east() -> None:
    ctrl = Controller3([1.0, 0.0])
    s = Supervisor(policy(dim=2))
    s.start_control(ctrl)
    d = s.decide(snap())  # no measured velocity: NaN
    x, v = ctrl.calls[0]
    assert x.shape == (N, 2) and v.shape == (N, 2) and np.isnan(v).all()
    # Layer hold to 10 m: the two at 7 m climb, the two at 13 m descend (gain 1, cap 1.5).
    assert np.allclose(d.velocity[:, 2], [-1.5, 1.5, -1.5, 1.5])


def test_3d_geofence_uses_the_formation_vertical() -> None:
    ctrl = Controller3([0.0, 0.0, -1.5])  # down at 1.5 m/s for 2 s: 7 m → 4 m
    s = Supervisor(policy(geofence=Geofence(min_altitude=5.0)))
    s.start_control(ctrl)
    d = s.decide(snap())
    assert d.outcome == Outcome.FAILSAFE_HOLD
    assert [n.kind for n in d.notices] == ["geofence"] and "below 5 m" in d.notices[0].message


def test_3d_separation_is_checked_in_3d() -> None:
    ned = NED.copy()
    ned[1] = [0.0, 0.5, -8.0]  # 1.1 m from vehicle 1 (0.5 east, 1 m up)
    s = Supervisor(policy())
    s.start_control(Controller3([0.0, 0.0, 0.0]))
    d = s.decide(snap(ned=ned))
    assert d.outcome == Outcome.FAILSAFE_HOLD and d.notices[0].kind == "separation"


def test_a_3d_mission_done_flies_to_the_landing_layout_then_is_done() -> None:
    s = Supervisor(policy())
    s.start_control(Controller3([0.0, 0.0, 0.0], done_at=1.0))
    d = s.decide(snap(t=1.0))
    assert d.outcome is None and d.phase == Phase.TO_LANDING
    (note,) = [n for n in d.notices if n.kind == "landing-layout"]
    goals = np.array(note.data["goals"])
    # Each vehicle to the nearest launch spot (optimal), at its layer altitude.
    assert np.allclose(goals, [[-5, -5, 10], [-5, 5, 10], [5, -5, 10], [5, 5, 10]])
    lay = s.layout
    d = s.decide(snap(t=1.0 + lay.duration / 2))
    assert d.phase == Phase.TO_LANDING and d.log_phase == Phase.TO_LANDING and d.step is None
    assert np.all(np.abs(d.velocity[:, 2]) <= 1.5)
    # Halfway the command points from each vehicle to its place.
    assert np.all(np.sign(d.velocity[:, 0]) == np.sign(goals[:, 0] - NED[:, 0]))
    there = np.column_stack([goals[:, :2], -goals[:, 2]])
    d = s.decide(snap(t=1.0 + lay.duration + 0.1, ned=there))
    assert d.outcome == Outcome.DONE
    assert "landing-layout-reached" in [n.kind for n in d.notices]


def test_a_landing_layout_not_reached_is_a_failsafe() -> None:
    s = Supervisor(policy())
    s.start_control(Controller3([0.0, 0.0, 0.0], done_at=1.0))
    s.decide(snap(t=1.0))
    d = s.decide(snap(t=s.layout.deadline + 0.1))  # never moved
    assert d.outcome == Outcome.FAILSAFE_HOLD
    assert any(n.kind == "landing-layout" and n.level == "error" for n in d.notices)


def test_a_3d_mission_out_of_time_also_lands_from_the_landing_layout() -> None:
    s = Supervisor(replace(policy(), max_time=5.0))
    s.start_control(Controller3([0.0, 0.0, 0.0], done_at=100.0))
    d = s.decide(snap(t=5.5))
    assert d.outcome is None and d.phase == Phase.TO_LANDING
    assert {"max-time", "landing-layout"} <= {n.kind for n in d.notices}
    goals = s.layout.goal
    there = np.column_stack([goals[:, :2], -goals[:, 2]])
    d = s.decide(snap(t=5.5 + s.layout.duration + 0.1, ned=there))
    assert d.outcome == Outcome.MAX_TIME


def test_an_operators_land_of_a_3d_formation_flies_the_landing_layout_first() -> None:
    s = Supervisor(policy())
    s.start_control(Controller3([0.0, 0.0, 0.0], done_at=100.0))
    s.decide(snap(t=1.0))
    s.request(Outcome.LAND_ALL)
    d = s.decide(snap(t=1.1))
    assert d.outcome is None and d.phase == Phase.TO_LANDING
    (note,) = [n for n in d.notices if n.kind == "landing-layout"]
    assert note.message.startswith("operator: land")
    goals = s.layout.goal
    there = np.column_stack([goals[:, :2], -goals[:, 2]])
    d = s.decide(snap(t=1.1 + s.layout.duration + 0.1, ned=there))
    assert d.outcome == Outcome.LAND_ALL


def test_an_operators_land_of_a_2d_formation_lands_at_once() -> None:
    s = Supervisor(policy(dim=2))
    s.start_control(Controller3([0.0, 0.0], done_at=100.0))
    s.request(Outcome.LAND_ALL)
    assert s.decide(snap(t=1.0)).outcome == Outcome.LAND_ALL


def test_2d_done_is_done_at_once() -> None:
    s = Supervisor(policy(dim=2))
    s.start_control(Controller3([0.0, 0.0], done_at=1.0))
    assert s.decide(snap(t=1.0)).outcome == Outcome.DONE


def test_landing_layout_lines_keep_clear_and_time_the_slowest_leg() -> None:
    x = np.array([[0, 0, 7], [0, 0, 13], [6, 0, 7], [6, 0, 13]], dtype=float)  # stacked pairs
    launch = np.array([[-3, 0], [0, 4], [6, -4], [9, 0]], dtype=float)
    lay = landing_layout(0.0, np.arange(4), x, launch, np.full(4, 10.0), 2.0, 1.5, 0.5)
    assert sorted(map(tuple, lay.goal[:, :2])) == sorted(map(tuple, launch))
    assert lay.clearance >= 2.0
    legs = lay.goal - x
    assert lay.duration >= np.linalg.norm(legs[:, :2], axis=1).max() / 2.0 - 1e-9
    assert lay.duration >= np.abs(legs[:, 2]).max() / (0.8 * 1.5) - 1e-9
    assert np.allclose(lay.nominal(lay.duration), lay.goal)


# --- the take-off and landing order ------------------------------------------------------


def test_launch_spots_apart_take_off_together() -> None:
    spots = np.array([[0, 0], [5, 0], [0, 5]], dtype=float)
    assert takeoff_waves(spots, np.array([10.0, 12.0, 14.0]), 2.0) == [[0, 1, 2]]


def test_stacked_launch_spots_climb_the_highest_layer_first() -> None:
    spots = np.array([[0, 0], [0.5, 0], [10, 0], [0, 1.0]], dtype=float)
    waves = takeoff_waves(spots, np.array([10.0, 12.0, 10.0, 14.0]), 2.0)
    # 3 (14 m) first, then 1 (12 m, under 3), then 0 (10 m, under both); 2 is far away.
    assert waves == [[2, 3], [1], [0]]


def test_a_column_lands_from_the_bottom_and_never_onto_a_vehicle_down() -> None:
    ned = np.array([[0, 0, -6], [0.3, 0, -10], [0, 0.3, -14], [10, 0, -10]], dtype=float)
    clear, blocked = clear_to_land(ned, [0, 1, 2, 3], 2.0)
    assert clear == [0, 3] and blocked == {1: 0, 2: 1}
    ned[0, 2] = 0.0  # the lowest is down, right under the others
    clear, blocked = clear_to_land(ned, [1, 2], 2.0)
    assert clear == [] and blocked == {1: 0, 2: 1}


def test_side_by_side_and_same_layer_vehicles_land_together() -> None:
    ned = np.array([[0, 0, -10], [3, 0, -6], [0, 0.5, -10.2]], dtype=float)
    clear, blocked = clear_to_land(ned, [0, 1, 2], 2.0)
    assert clear == [0, 1, 2] and blocked == {}


def test_a_vehicle_above_one_that_is_not_ours_is_held() -> None:
    """The shell lands only ours; the one below (a pilot's) blocks the column."""
    ned = np.array([[0, 0, -6], [0, 0, -12]], dtype=float)
    clear, blocked = clear_to_land(ned, [1], 2.0)
    assert clear == [] and blocked == {1: 0}


def test_a_vehicle_with_no_position_blocks_nobody() -> None:
    ned = np.array([[np.nan, np.nan, np.nan], [0, 0, -12]], dtype=float)
    assert clear_to_land(ned, [1], 2.0) == ([1], {})


# --- the flight log ----------------------------------------------------------------------


def test_a_3d_flight_log_reads_back_in_3d(tmp_path: Path) -> None:
    from swarmctl.record import FlightLog, read_flight_log
    from swarmctl.record.plot_flight import formation_from_header, plot_history

    header = {
        "mission": "cube",
        "method": "mapf-assigned",
        "units": "si",
        "sysids": [1, 2],
        "offsets": [[0.0, 0.0, -3.0], [0.0, 0.0, 3.0]],
        "tolerance": 0.5,
        "origin": [47.4, 8.5, 488.0],
        "obstacles": [],
    }
    with FlightLog(tmp_path / "flight.jsonl", header) as log:
        for k in range(3):
            log.tick(
                t=0.1 * k,
                phase="form",
                ctrl_phase=2,
                active=[True, True],
                x=[[0.0, 0.0, 7.0 + k], [0.0, 0.0, 13.0]],
                v=[[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]],
                leader=[0.0, 0.0, 10.0],
                nominal=[0.0, 0.0, 10.0],
                errors=[0.1, 0.1],
            )
    rec = read_flight_log(tmp_path / "flight.jsonl")
    assert rec.dim == 3 and rec.leader.shape == (3, 3)
    h = plot_history(rec)
    assert h["x"].shape == (3, 2, 3) and np.allclose(h["v"][0, 0], [0, 0, 1])  # up positive
    assert formation_from_header(header).dim == 3
