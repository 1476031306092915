"""The mission's progress, formed → released → trajectory over (control/progress.py),
shared by the simulator and the flight: pure logic, tick by tick."""

from __future__ import annotations

import numpy as np

from swarmctl.control.progress import MissionProgress

ALL = np.arange(3)


def test_a_route_that_waits_starts_when_its_swarm_is_first_formed() -> None:
    p = MissionProgress.start(3, release_at_start=False)
    assert not p.released(1e9, ALL).any()
    newly = p.formed(np.array([True, False, True]), 4.0, ALL)
    assert newly.tolist() == [True, False, True]
    assert p.released(4.0, ALL).tolist() == [True, False, True]
    # Formed again later (or lost and regained): the first time counts.
    assert not p.formed(np.array([True, True, False]), 6.0, ALL)[0]
    assert p.formed_at.tolist()[0] == 4.0 and p.formed_at[1] == 6.0
    assert p.released_at.tolist() == [4.0, 6.0, 4.0]


def test_a_route_released_at_the_start_keeps_its_start_when_formed() -> None:
    p = MissionProgress.start(2, release_at_start=True)
    assert p.released(0.0, np.arange(2)).all()
    p.formed(np.array([True, True]), 3.0, np.arange(2))
    assert p.released_at.tolist() == [0.0, 0.0] and p.formed_at.tolist() == [3.0, 3.0]


def test_the_trajectory_is_over_once_run_for_its_duration_and_the_leader_stopped() -> None:
    p = MissionProgress.start(3, release_at_start=True)
    idx = np.array([0, 2])  # the active part of a batch
    stopped, moving = 0.0009, 0.5  # S_max 1: below a thousandth of it is stopped
    assert not p.trajectory_over(9.9, idx, 10.0, np.array([stopped, stopped]), 1.0).any()
    over = p.trajectory_over(10.0, idx, 10.0, np.array([stopped, moving]), 1.0)
    assert over.tolist() == [True, False]
    # Not yet released: never over, even for a route of no duration.
    q = MissionProgress.start(1, release_at_start=False)
    assert not q.trajectory_over(1e9, np.zeros(1, int), 0.0, np.zeros(1), 1.0).any()


def test_indices_address_only_the_swarms_named() -> None:
    p = MissionProgress.start(4, release_at_start=False)
    idx = np.array([1, 3])
    p.formed(np.array([False, True]), 2.5, idx)
    assert np.isnan(p.formed_at[[0, 1, 2]]).all() and p.formed_at[3] == 2.5
    assert p.released_at.tolist() == [np.inf, np.inf, np.inf, 2.5]
