"""3D formations fly (issue 11, item 4): a cube and a vertical column on the bundled SITL.

Both dialects. What is asserted is what a user sees, and the stand-in's ground truth
(the in-process fleet's own positions, sampled every 10 ms of wall time by
``test_fly.fly``): formed in 3D, the vertical commanded from the formation (the
vehicles sit in the formation's layers, not at the take-off altitude), all landed, and
no vehicle ever climbed or descended through another's altitude within the
separation radius.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_fly import all_down, events, fly, kinds, wait_phase

from swarmctl.fly.flight import Flight, Outcome
from swarmctl.mission.load import parse_mission
from swarmctl.record.flightlog import read_flight_log

pytestmark = pytest.mark.integration

SPEEDUP = 10.0
MIN_SEPARATION = 2.0

#: A 2 × 2 × 2 cube 6 m on a side centred at 10 m (layers 7 and 13), one 10 m leg north.
CUBE: dict[str, Any] = {
    "name": "test-fly-3d",
    "formation": {"shape": "cube", "per_side": 2, "spacing": 6.0},
    "method": "mapf-assigned",
    # Eight gather on a ring 3.2 m apart (0.5: 2.0 m); the repulsion defends 0.8 × 6 / 2
    # = 2.4 m, above the 2 m failsafe (plan.repulsion_problems).
    "assigned": {"ring_ratio": 0.8, "repulsion_range_ratio": 0.8},
    # 1.5 m/s: the calibrated ArduCopter velocity loop lags ~0.85 s. The two vehicles
    # of a column gather side by side on the Phase-1 ring and part vertically only after
    # the switch; at 2.5 m/s their inward momentum then carried them within 1.6-1.99 m
    # in about half the flights (measured), at 4 m/s always.
    "limits": {"s_max": 1.5},
    "tolerance": 0.5,
    "plant": {"F": [0, 0, 0], "G": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    "leader": {"start": [0, 0, 10], "waypoints": [[10, 0, 10]], "speed": 1.0},
    # Launch spots on a ring 7 m about the formation centre, 45° apart: Phase 1 gathers
    # the eight evenly on its ring (a 4 × 2 grid gathers them in pairs, 2 m apart).
    "start": {
        "positions": [
            [round(7 * np.cos(a), 2), round(7 * np.sin(a), 2), 0]
            for a in np.deg2rad(22.5 + 45 * np.arange(8))
        ],
    },
    "vehicles": {"sysids": list(range(1, 9)), "connect_timeout": 5.0, "ready_timeout": 20.0},
    # 10 Hz as the other flight tests (test_fly.BASE: the in-process stand-in keeps up).
    "flight": {
        "altitude": 10.0,
        "layer_step": 0.0,
        "hold_at_end": 1.0,
        "max_time": 120,
        "rate": 10,
    },
    "geofence": {"min_altitude": 3.0, "max_altitude": 30.0},
    "failsafe": {"min_separation": MIN_SEPARATION, "hold_time": 1.0, "link_timeout": 5.0},
    "log": {"plots": False},
    # Eight vehicles at speedup 10 kept the one core that the bridge and the in-process
    # stand-in share saturated: positions went stale (CI, ArduCopter). Speedup 5.
    "sitl": {"autopilot": "px4", "speedup": SPEEDUP / 2, "boot": "fast", "ready_after": 0.5},
}

#: A vertical line of three (a column) 5 m apart centred at 10 m: layers 5, 10, 15 (5 m:
#: the repulsion, 0.8 × 5 / 2 = 2 m, defends the 2 m failsafe).
COLUMN: dict[str, Any] = {
    **copy.deepcopy(CUBE),
    "formation": {"shape": "line", "count": 3, "spacing": 5.0, "plane": "vertical"},
    "start": {"positions": [[-4, 0, 0], [0, 0, 0], [4, 0, 0]]},
    "vehicles": {"sysids": [1, 2, 3], "connect_timeout": 5.0, "ready_timeout": 20.0},
    "leader": {"start": [0, 0, 10], "waypoints": [[8, 0, 10]], "speed": 1.5},
    "sitl": {"autopilot": "px4", "speedup": SPEEDUP, "boot": "fast", "ready_after": 0.5},
}


def trouble(result) -> list[str]:
    """The flight's warnings and errors, for an assertion's message."""
    return [f"{e.kind}: {e.message}" for e in result.events if e.level != "info"]


def mission(base: dict[str, Any], **changes: Any):
    data = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key].update(value)
        else:
            data[key] = value
    return parse_mission(data)


def crossings(path: np.ndarray, radius: float, ground: float = 0.3) -> list[str]:
    """Every time two airborne vehicles within ``radius`` of each other horizontally
    swapped their vertical order (one climbed or descended through the other's
    altitude), from ground-truth positions ``path`` (T, n, 3) NED."""
    up = -path[..., 2]
    found = []
    n = path.shape[1]
    for i in range(n):
        for j in range(i + 1, n):
            horiz = np.linalg.norm(path[:, i, :2] - path[:, j, :2], axis=-1)
            near = (horiz < radius) & (up[:, i] > ground) & (up[:, j] > ground)
            dz = up[:, i] - up[:, j]
            sign = 0.0
            for k in np.flatnonzero(near):
                if k == 0 or not near[k - 1]:
                    sign = 0.0  # a new stretch within the radius
                if abs(dz[k]) < 0.05:
                    continue
                s = np.sign(dz[k])
                if sign and s != sign:
                    found.append(f"vehicles {i + 1} and {j + 1} at sample {k}")
                    break
                sign = s
    return found


def min_distance(path: np.ndarray, ground: float = 0.3) -> float:
    """Smallest 3D distance between two vehicles both in the air (ground truth)."""
    up = -path[..., 2]
    dist = np.linalg.norm(path[:, :, None] - path[:, None], axis=-1)
    air = (up[:, :, None] > ground) & (up[:, None] > ground)
    n = path.shape[1]
    air[:, np.arange(n), np.arange(n)] = False
    return float(dist[air].min())


def shared_path(m, truth: dict) -> np.ndarray:
    """Ground truth (T, n, 3) NED in the shared frame: the fleet's positions are about
    each vehicle's own home, the mission's start positions about the origin."""
    homes = np.array([[p[0], p[1], 0.0] for p in m.start.positions])
    return np.array(truth["path"]) + homes


def check_safe(m, truth: dict) -> np.ndarray:
    path = shared_path(m, truth)
    assert not crossings(path, MIN_SEPARATION), crossings(path, MIN_SEPARATION)
    assert min_distance(path) > 0.9 * MIN_SEPARATION
    return path


def check_formed_in_3d(m, tmp_path: Path, layers: list[float]) -> None:
    log = read_flight_log(tmp_path / "flight.jsonl")
    assert log.dim == 3 and log.leader.shape[1] == 3
    hold = [i for i, p in enumerate(log.phase) if p == "hold"]
    assert hold, "never held the formation at the end of the route"
    last = hold[-1]
    assert np.all(log.errors[last] <= m.tolerance)
    # The vertical came from the formation: the vehicles sit in its layers (the take-off
    # layer is 10 m for all) and it commanded climbs and descents while forming.
    alts = np.sort(log.x[last, :, 2])
    assert np.allclose(alts, np.sort(layers), atol=0.6), alts
    forming = [i for i, p in enumerate(log.phase) if p in ("gather", "form")]
    v_down = log.v[forming, :, 2]
    assert np.nanmax(v_down) > 0.5 and np.nanmin(v_down) < -0.5
    assert "to-landing" in log.phase


def test_a_cube_of_eight_forms_in_3d_flies_and_lands_in_a_safe_order(tmp_path):
    # PX4 only (the suite's time): ArduCopter's 3D flight and landing order are the
    # column's, below, with both autopilots.
    m = mission(CUBE, sitl={"autopilot": "px4"})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == Outcome.DONE and result.formed and result.landed, trouble(result)
    assert all_down(truth)
    check_formed_in_3d(m, tmp_path, [7.0] * 4 + [13.0] * 4)
    path = check_safe(m, truth)
    (layout,) = events(result, "landing-layout")
    assert layout.data["clearance"] >= MIN_SEPARATION
    # Landed where it took off: every launch spot has a vehicle (the layout's places).
    spots = np.array(CUBE["start"]["positions"], float)[:, :2]
    end = path[-1, :, :2]
    assert np.linalg.norm(spots[:, None] - end[None], axis=-1).min(axis=1).max() < 1.0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_vertical_column_forms_flies_and_lands_in_a_safe_order(autopilot, tmp_path):
    m = mission(COLUMN, sitl={"autopilot": autopilot})
    result, _flight, truth = fly(m, tmp_path)
    assert result.outcome == Outcome.DONE and result.formed and result.landed, kinds(result)
    assert all_down(truth)
    check_formed_in_3d(m, tmp_path, [5.0, 10.0, 15.0])
    check_safe(m, truth)


def test_an_operators_land_of_a_column_flies_the_landing_layout_and_lands_all(tmp_path):
    """An operator's land is an orderly end: the column first spreads over the launch
    spots (no two in a column), then all land."""
    m = mission(COLUMN)
    replies = []

    async def land(flight: Flight) -> None:
        await wait_phase(flight, "trajectory")
        replies.append(flight.port.land())

    result, _flight, truth = fly(m, tmp_path, land)
    assert replies and replies[0].accepted
    assert result.outcome == Outcome.LAND_ALL and result.landed, kinds(result)
    (layout,) = events(result, "landing-layout")
    assert layout.message.startswith("operator: land")
    assert not events(result, "held")
    assert all_down(truth)
    path = check_safe(m, truth)
    spots = np.array(COLUMN["start"]["positions"], float)[:, :2]
    end = path[-1, :, :2]
    assert np.linalg.norm(spots[:, None] - end[None], axis=-1).min(axis=1).max() < 1.0


def test_an_abort_in_a_column_lands_the_lowest_and_holds_the_ones_above_it(tmp_path):
    """A failsafe end (hold, then land) of a stacked column: the lowest lands; the two
    above it would descend through its layer and then onto it, so they are held, and the
    end says so. (A normal end flies the landing layout first, where no two share a
    column: the tests above.)"""
    m = mission(COLUMN)

    async def abort(flight: Flight) -> None:
        await wait_phase(flight, "hold")
        flight.request_abort()

    result, _flight, truth = fly(m, tmp_path, abort)
    assert result.outcome == Outcome.ABORT and not result.landed, kinds(result)
    path = check_safe(m, truth)
    held = events(result, "held")
    assert len(held) == 2 and all(e.level == "warning" for e in held), held
    # The middle one waits over the lowest, which landed under it; the top one over the
    # middle one, which is holding.
    assert sorted("down below it" in e.message for e in held) == [False, True]
    ends = {e.sysid: e for e in result.vehicles}
    assert sorted(e.where for e in ends.values()) == ["in the air", "in the air", "on the ground"]
    assert {str(ends[e.sysid].state) for e in held} == {"holding"}
    # Ground truth: the one down is the column's lowest, and the two above it never came
    # below its layer (they hover where the column was).
    up = -path[..., 2]
    column = up[np.flatnonzero((up > 5.0).all(axis=1))[-1]]  # held, before landing
    lowest = int(np.argmin(column))
    assert up[-1, lowest] < 0.3 and (np.delete(up[-1], lowest) > 5.0).all(), up[-1]
    assert truth["in_air"].sum() == 2


def test_a_vehicle_above_a_pilots_vehicle_is_held_not_landed_and_the_end_says_so(tmp_path):
    """The pilot takes the column's lowest vehicle, then the operator aborts: the two
    above it would descend through its layer, so they are held, and the end tells."""
    from swarmctl_sitl.modes import Mode

    m = mission(COLUMN)

    async def take_over_then_abort(flight: Flight) -> None:
        import asyncio

        await wait_phase(flight, "hold")
        lowest = int(np.argmax(flight.sitl.fleet.pos[:, 2]))  # NED: the largest down
        flight.sitl.vehicles[lowest].set_mode(Mode.HOLD)  # the pilot's mode switch
        while not any(e.kind == "takeover" for e in flight.bus.history):
            await asyncio.sleep(0.005)
        flight.request_abort()

    result, _flight, truth = fly(m, tmp_path, take_over_then_abort)
    assert result.outcome == Outcome.ABORT and not result.landed
    (takeover,) = events(result, "takeover")
    held = events(result, "held")
    assert len(held) == 2 and all(e.level == "warning" for e in held)
    assert {e.data["below"] for e in held} <= {takeover.sysid} | {e.sysid for e in held}
    # Nobody landed onto the pilot's vehicle: all three are still in the air, and the
    # end names each one, the held ones as holding.
    assert truth["in_air"].all()
    ends = {e.sysid: e for e in result.vehicles}
    assert all(not e.landed and e.where == "in the air" for e in ends.values())
    assert {str(ends[e.sysid].state) for e in held} == {"holding"}
    assert str(ends[takeover.sysid].state) == "taken-over"
    check_safe(m, truth)
