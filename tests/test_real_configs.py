"""The real-vehicle example missions (configs/px4-4.yaml, configs/ardupilot-4.yaml).

They must validate, fly real vehicles (no sitl section, explicit sysids and autopilot),
keep the whole formation inside their fence with room to stop, and do nothing but
report the missing vehicles when nothing answers on their links.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from udp_ports import free_udp_base

from swarmctl.fly.geofence import Geofence, inside_polygon
from swarmctl.fly.plan import flight_problems
from swarmctl.link.endpoint import Endpoint
from swarmctl.mission import load_mission
from swarmctl.mission.schema import Mission

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = {
    "px4": ROOT / "configs" / "px4-4.yaml",
    "ardupilot": ROOT / "configs" / "ardupilot-4.yaml",
}
AUTOPILOTS = sorted(CONFIGS)


def _mission(autopilot: str) -> Mission:
    return load_mission(CONFIGS[autopilot])


def _fence(m: Mission) -> Geofence:
    g = m.geofence
    return Geofence(
        np.array(g.polygon, float), g.radius, g.min_altitude, g.max_altitude, g.lookahead
    )


def _edge_distances(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance of each point ``(k, 2)`` to the nearest polygon edge."""
    a, b = vertices, np.roll(vertices, -1, axis=0)
    ab = b - a
    t = ((points[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1)
    nearest = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(points[:, None] - nearest, axis=-1).min(axis=1)


def _slot_positions(m: Mission) -> list[tuple[str, np.ndarray]]:
    """Every slot (north, east) at the leader's start and at each of its waypoints."""
    offsets = m.formation.build().offsets
    points = [("leader.start", m.leader.start)]
    points += [(f"leader.waypoints[{i}]", w) for i, w in enumerate(m.leader.waypoints)]
    return [(where, np.asarray(p, float) + offsets) for where, p in points]


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_validates_and_is_flyable(autopilot: str) -> None:
    m = _mission(autopilot)  # raises MissionError on any schema or consistency problem
    assert flight_problems(m) == []
    assert m.units == "si"
    assert m.formation.build().n == 4


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_flies_real_vehicles_not_the_bundled_sitl(autopilot: str) -> None:
    raw = yaml.safe_load(CONFIGS[autopilot].read_text())
    assert "sitl" not in raw
    m = _mission(autopilot)
    assert m.sitl is None
    assert m.vehicles.autopilot == autopilot
    assert m.vehicles.sysids == [1, 2, 3, 4]
    assert m.vehicles.signing is None  # a key would have to exist for validation


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_links_parse(autopilot: str) -> None:
    m = _mission(autopilot)
    endpoints = [Endpoint.parse(url) for url in m.vehicles.links]
    if autopilot == "px4":  # one port per vehicle, as PX4 instance i sends to 14540 + i
        assert [(e.kind, e.host, e.port) for e in endpoints] == [
            ("udpin", "0.0.0.0", 14540 + i) for i in range(4)
        ]
    else:  # one shared port that a router forwards every vehicle to
        assert [(e.kind, e.host, e.port) for e in endpoints] == [("udpin", "0.0.0.0", 14550)]


def test_commented_alternative_links_parse() -> None:
    """The tcp:/serial: alternatives shown in the ArduPilot file are valid strings too."""
    lines = CONFIGS["ardupilot"].read_text().splitlines()
    shown = [line.strip().removeprefix("# links:") for line in lines if "# links:" in line]
    assert len(shown) == 2
    for text in shown:
        urls = yaml.safe_load(text)
        assert len(urls) == 4
        kinds = {Endpoint.parse(url).kind for url in urls}
        assert kinds in ({"tcp"}, {"serial"})


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_fence_holds_the_formation_with_room_to_stop(autopilot: str) -> None:
    m = _mission(autopilot)
    fence = _fence(m)
    polygon = fence.polygon
    # A vehicle flying at s_max towards the fence must not look like a predicted breach.
    margin = fence.lookahead * m.limits.s_max
    altitudes = m.flight.altitude + m.flight.layer_step * np.arange(4)
    for where, slots in _slot_positions(m):
        assert inside_polygon(slots, polygon).all(), where
        assert fence.violations(slots, altitudes) == [[]] * 4, where
        assert _edge_distances(slots, polygon).min() > margin, where
        assert np.linalg.norm(slots, axis=1).max() < fence.radius - margin, where
    # The launch layout passes the pre-flight fence check.
    starts = np.array(m.start.positions, float)
    assert inside_polygon(starts, polygon).all()
    assert _edge_distances(starts, polygon).min() > margin


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_altitude_layers_fit_the_fence_and_keep_vehicles_apart(autopilot: str) -> None:
    m = _mission(autopilot)
    fl, g, fs = m.flight, m.geofence, m.failsafe
    altitudes = fl.altitude + fl.layer_step * np.arange(4)
    climb = g.lookahead * fl.max_climb
    assert altitudes.min() - climb > g.min_altitude
    assert altitudes.max() + climb < g.max_altitude
    # Layers alone keep every pair further apart than the separation failsafe.
    assert fl.layer_step > fs.min_separation
    assert m.limits.s_max <= 2.0  # a conservative speed for a first real flight
    assert fl.end == "land"


def _isolated_copy(autopilot: str, tmp_path: Path) -> tuple[Path, str]:
    """The mission with a short connect timeout and one local port nobody sends to."""
    data = yaml.safe_load(CONFIGS[autopilot].read_text())
    port = free_udp_base(1)
    link = f"udpin:127.0.0.1:{port}"
    data["vehicles"]["connect_timeout"] = 2
    data["vehicles"]["links"] = [link]
    path = tmp_path / CONFIGS[autopilot].name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, link


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_fly_with_no_vehicles_names_them_and_exits_4(autopilot: str, tmp_path: Path) -> None:
    path, link = _isolated_copy(autopilot, tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"]
        + ["--no-plots", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 4, proc.stderr
    assert f"vehicle(s) 1, 2, 3, 4 not heard within 2 s on {link}" in proc.stderr
    assert "(heard: none); nothing was commanded" in proc.stderr
    assert not (out / "flight.jsonl").exists()  # the log opens only after pre-flight
