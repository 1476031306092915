"""Mission files: every problem is reported with the file, the field and what is wrong."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from swarmctl.mission import MissionError, load_mission
from swarmctl.mission.load import parse_mission
from swarmctl.sim.scenario import scenario_from_mission

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

PAPER = yaml.safe_load((CONFIGS / "paper-rect4.yaml").read_text())


def _edit(**changes) -> dict:
    """The paper mission with dotted-path edits; a value of ``...`` deletes the key."""
    data = copy.deepcopy(PAPER)
    for dotted, value in changes.items():
        *parents, last = dotted.split("__")
        node = data
        for key in parents:
            node = node.setdefault(key, {})
        if value is ...:
            del node[last]
        else:
            node[last] = value
    return data


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_bundled_missions_are_valid(path: Path) -> None:
    scenario_from_mission(load_mission(path))


@pytest.mark.parametrize(
    "changes, field, words",
    [
        ({"formation": ...}, "formation", "required"),
        ({"gains__k_a3": 1.0}, "gains.k_a3", "unknown field"),
        ({"limits__s_max": -0.1}, "limits.s_max", "greater than 0"),
        ({"limits__leader_speed_cap": 0.2}, "limits", "below s_max"),
        ({"formation__offsets": [[0, 0], [1, 1, 1, 1]]}, "formation.offsets[1]", "at most 3"),
        ({"formation__offsets": [[0, 0], [0, 0]]}, "formation", "same slot"),
        ({"formation__shape": "ring"}, "formation", "not both"),
        ({"method": "apf"}, "method", "mapf"),
        (
            {"obstacles": [{"type": "circle", "center": [0, 5], "radius": -1}]},
            "obstacles[0].radius",
            "greater than 0",
        ),
        ({"obstacles": [{"type": "blob", "center": [0, 5]}]}, "obstacles[0]", "blob"),
        (
            {
                "obstacles": [
                    {"type": "polygon", "vertices": [[0, 0], [2, 0], [1, 1], [2, 2], [0, 2]]}
                ]
            },
            "obstacles[0]",
            "convex",
        ),
        ({"start__box__lower": [-10, -10, 0]}, "start.box.lower", "formation is 2D"),
        (
            {"start__positions": [[0, 0], [1, 1]], "start__box": ...},
            "start.positions",
            "2 positions for 4 slots",
        ),
        ({"leader__waypoints": [[0, 10]]}, "leader", "need a 'speed'"),
        ({"plant__G": [[1, 0], [0, 0]]}, "plant", "singular"),
        ({"gains__K": [[1, 2], [2, 1]]}, "gains", "positive definite"),
        ({"sim__dt": "fast"}, "sim.dt", "number"),
    ],
)
def test_bad_missions_name_the_field(changes: dict, field: str, words: str) -> None:
    with pytest.raises(MissionError) as info:
        parse_mission(_edit(**changes), "bad.yaml")
    text = str(info.value)
    assert text.startswith("bad.yaml: ")
    fields = [f for f, _ in info.value.problems]
    assert field in fields, text
    assert words in text, text


def test_every_problem_is_reported_at_once() -> None:
    with pytest.raises(MissionError) as info:
        parse_mission(_edit(gains__k_a1=-1, limits__s_max=0, tolerance="x"), "m.yaml")
    fields = {f for f, _ in info.value.problems}
    assert {"gains.k_a1", "limits.s_max", "tolerance"} <= fields


def test_yaml_syntax_error_gives_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text("formation:\n  offsets: [[0, 0], [1, 1]\nmethod: mapf\n")
    with pytest.raises(MissionError) as info:
        load_mission(bad)
    assert str(info.value).startswith(f"{bad}: line ")
    assert "YAML syntax error" in str(info.value)


def test_missing_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "nope.yaml")
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(MissionError, match=r"\(top level\): expected a mapping"):
        load_mission(listy)


def test_shapes_and_3d_missions_build() -> None:
    data = _edit(formation={"shape": "cube", "per_side": 2, "spacing": 4.0})
    data["plant"] = {"F": [2, 4, 1], "G": [[2, 0, 0], [0, 2, 0], [0, 0, 2]]}
    data["start"] = {"box": {"lower": [-10, -10, -10], "upper": [10, 10, 10]}}
    data["leader"] = {"start": [0, 0, 0]}
    data["obstacles"] = [
        {"type": "prism", "vertices": [[0, 0], [2, 0], [2, 2]], "z_min": 0, "z_max": 5}
    ]
    sc = scenario_from_mission(parse_mission(data))
    assert sc.formation.n == 8 and sc.dim == 3
    with pytest.raises(MissionError, match=r"plant\.F: has 2 components"):
        parse_mission(
            _edit(
                formation={"shape": "cube", "per_side": 2, "spacing": 4.0},
                start={"box": {"lower": [-1, -1, -1], "upper": [1, 1, 1]}},
            )
        )
