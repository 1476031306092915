"""Shared fixtures (the paper's scenario, built from the bundled mission file) and the
order of the tests: fast ones first, then those marked ``integration``."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmctl.mission import load_mission
from swarmctl.sim.scenario import Scenario, scenario_from_mission

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return scenario_from_mission(load_mission(CONFIGS / "paper-rect4.yaml"))


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Unmarked (fast) tests before ``integration`` ones, each group in collection order.

    A plain ``python -m pytest -q`` then reports a broken unit test in seconds, before
    the flights. The sort is stable: within each group the order stays the collected one
    (or the one an ordering plugin that ran before this hook chose)."""
    items[:] = sorted(items, key=lambda item: item.get_closest_marker("integration") is not None)
