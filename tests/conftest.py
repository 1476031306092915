"""Shared fixtures: the paper's scenario, built from the bundled mission file."""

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
