"""Shared fixtures (the paper's scenario, built from the bundled mission file) and the
order of the tests: fast ones first, then those marked ``integration``."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from swarmctl.mission import load_mission
from swarmctl.sim.scenario import Scenario, scenario_from_mission
from swarmctl.simtime import SimulatedTimePolicy

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return scenario_from_mission(load_mission(CONFIGS / "paper-rect4.yaml"))


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray of 2 CPUs on 127.0.0.1 for the tests that use it, started once.

    ``ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1")`` kept
    to loopback (:func:`swarmctl.sweep.run.loopback_only`); the sweep joins it as it is
    (``swarmctl.sweep.run.connect`` joins a Ray already started in the process). Its
    tests are one ``xdist_group``, so one worker starts it and runs them in turn: two
    Rays of 2 CPUs at once would fight over the machine's two cores."""
    ray = pytest.importorskip("ray")
    from swarmctl.sweep import run as sweep_run

    sweep_run.init_local(ray, cpus=2)
    assert ray._private.worker.global_worker.node.node_ip_address == "127.0.0.1"
    yield ray
    ray.shutdown()


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Unmarked (fast) tests before ``integration`` ones, each group in collection order.

    A plain ``python -m pytest -q`` then reports a broken unit test in seconds, before
    the flights. The sort is stable: within each group the order stays the collected one
    (or the one an ordering plugin that ran before this hook chose)."""
    items[:] = sorted(items, key=lambda item: item.get_closest_marker("integration") is not None)


@pytest.fixture(autouse=True)
def _simulated_time(request: pytest.FixtureRequest):
    """Every test's event loops run on simulated time (``swarmctl.simtime``), unless the
    test is marked ``realtime``: a flight against the in-process stand-in then gives the
    same answer on a fast or a slow, quiet or busy machine. ``simulated_time(pace=k)``
    lets an idle wait take 1/k of the wall, for tests with a peer in another process
    (a broker) that must see the flight at a bounded speed."""
    if request.node.get_closest_marker("realtime") is not None:
        yield
        return
    marker = request.node.get_closest_marker("simulated_time")
    pace = None if marker is None else marker.kwargs.get("pace")
    saved = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(SimulatedTimePolicy(pace))
    try:
        yield
    finally:
        asyncio.set_event_loop_policy(saved)
