"""prepare_flight: every problem beyond the schema that stops a flight, all at once."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from swarmctl.fly.plan import prepare_flight
from swarmctl.mission.load import parse_mission

ROOT = Path(__file__).resolve().parent.parent
RECT4: dict[str, Any] = yaml.safe_load((ROOT / "configs" / "rect4.yaml").read_text())
KEY = "ab" * 32


def _mission(tmp_path: Path, **changes: Any):
    """rect4 with sections updated (``formation`` replaced), and the path of its file in
    ``tmp_path`` (not written: only its folder matters)."""
    data = copy.deepcopy(RECT4)
    for key, value in changes.items():
        if key != "formation" and isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key].update(value)
        else:
            data[key] = value
    return parse_mission(data), tmp_path / "mission.yaml"


def test_a_flyable_mission_has_no_problems(tmp_path: Path) -> None:
    (tmp_path / "key.hex").write_text(KEY + "\n")
    (tmp_path / "mqtt.pw").write_text("secret\n")
    m, path = _mission(
        tmp_path,
        vehicles={"signing": {"key_file": "key.hex"}},
        mqtt={"username": "bridge", "password_file": "mqtt.pw"},
    )
    assert prepare_flight(m, path) == []
    assert prepare_flight(m, str(path)) == []


def test_the_bundled_flight_mission_has_no_problems() -> None:
    from swarmctl.mission import load_mission

    path = ROOT / "configs" / "rect4.yaml"
    assert prepare_flight(load_mission(path), path) == []


def test_a_mission_with_two_problems_reports_both(tmp_path: Path) -> None:
    m, path = _mission(
        tmp_path,
        vehicles={"signing": {"key_file": "missing.hex"}},
        mqtt={"username": "bridge", "password_file": "missing.pw"},
    )
    problems = prepare_flight(m, path)
    assert [f for f, _ in problems] == ["vehicles.signing", "mqtt.password_file"]
    assert str(tmp_path / "missing.hex") in problems[0][1]  # relative to the mission
    assert str(tmp_path / "missing.pw") in problems[1][1]


def test_every_kind_of_problem_is_collected(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SWARMCTL_TEST_NO_SUCH_PW", raising=False)
    (tmp_path / "short.hex").write_text("abcd")
    m, path = _mission(
        tmp_path,
        formation={"shape": "cube", "per_side": 2, "spacing": 4.0},
        plant={"F": [0, 0, 0], "G": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
        leader={"start": [0, 0, 0], "waypoints": [[60, 0, 0]]},
        obstacles=[],
        start=None,
        geofence=None,
        vehicles={"sysids": list(range(1, 9)), "signing": {"key_file": "short.hex"}},
        mqtt={"username": "bridge", "password_env": "SWARMCTL_TEST_NO_SUCH_PW"},
    )
    problems = dict(prepare_flight(m, path))
    # A 3D formation flies, but a cube centred at 0 m has its lower slots underground,
    # rect4's ring ratio (0.5) gathers eight 1.3 m apart (< 2 m), and its repulsion (0.5 of
    # the 4 m spacing, halved) defends only 1 m.
    assert set(problems) == {
        "leader.start",
        "leader.waypoints[0]",
        "assigned.ring_ratio",
        "assigned.repulsion_range_ratio",
        "vehicles.signing",
        "mqtt.password_env",
    }
    assert "below the ground clearance" in problems["leader.waypoints[0]"]
    assert "holds 2 bytes" in problems["vehicles.signing"]
    assert "SWARMCTL_TEST_NO_SUCH_PW is not set" in problems["mqtt.password_env"]


def test_secrets_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SWARMCTL_TEST_KEY", KEY)
    monkeypatch.setenv("SWARMCTL_TEST_PW", "secret")
    m, path = _mission(
        tmp_path,
        vehicles={"signing": {"key_env": "SWARMCTL_TEST_KEY"}},
        mqtt={"username": "bridge", "password_env": "SWARMCTL_TEST_PW"},
    )
    assert prepare_flight(m, path) == []
    monkeypatch.setenv("SWARMCTL_TEST_KEY", "not hex")
    assert [f for f, _ in prepare_flight(m, path)] == ["vehicles.signing"]
