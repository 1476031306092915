"""A formation of one: a lone vehicle's mission, or what a swarm that lost all but one
flies. Its covering radius λ is 0, which left the controller dividing by zero (the
truncated repulsion's range) and Phase 1 no radius to gather within."""

from __future__ import annotations

import numpy as np
from test_fly import DONE, all_down, fly, kinds, mission_data

from swarmctl.control.formations import Formation
from swarmctl.control.methods import SINGLE_SLOT_LAMBDA, ControlConfig, make_controller
from swarmctl.mission.load import parse_mission


def test_a_formation_of_one_has_a_lambda_and_a_finite_command() -> None:
    one = Formation(np.zeros((1, 2)))
    ctrl = make_controller("mapf-assigned", one, ControlConfig())
    assert ctrl.lam == SINGLE_SLOT_LAMBDA
    v = ctrl.velocity(np.array([[-3.0, -3.0]]), np.zeros(2), np.zeros(2), 0.0)
    assert np.isfinite(v).all() and np.linalg.norm(v) > 0


def test_one_vehicle_forms_flies_the_route_and_lands(tmp_path) -> None:
    d = mission_data(
        start={"positions": [[-3, -3]]},
        vehicles={"sysids": [1], "connect_timeout": 5.0, "ready_timeout": 20.0},
        obstacles=[],
    )
    d["formation"] = {"offsets": [[0.0, 0.0]]}
    result, _flight, truth = fly(parse_mission(d), tmp_path)
    assert result.outcome == DONE and result.formed and result.landed, kinds(result)
    assert "error" not in kinds(result)
    assert all_down(truth)
