"""The paper-style figures, drawn from real short simulations (no mocks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from swarmctl import plots
from swarmctl.control.formations import Formation, cube
from swarmctl.control.leader import ConstantVelocity, LeaderParams, Waypoints
from swarmctl.control.methods import ControlConfig
from swarmctl.control.obstacles import Ball, Box, Polygon
from swarmctl.control.setup import FormationSetup
from swarmctl.sim.engine import BatchResult, run
from swarmctl.sim.scenario import Plant, Scenario

SQUARE = Formation(np.array([[-2, -2], [-2, 2], [2, -2], [2, 2]], float))
PAPER_STARTS = np.array([[[-8.0, -6.0], [7.0, -3.0], [5.0, 8.0], [-6.0, 6.0]]])
OTHER_STARTS = np.array([[[9.0, 9.0], [-9.0, 8.0], [8.0, -9.0], [-7.0, -8.0]]])
CUBE_STARTS = np.array(
    [
        [
            [-8, -6, -5],
            [7, -3, 4],
            [5, 8, -6],
            [-6, 6, 7],
            [9, 9, 0],
            [-9, 2, -8],
            [0, -9, 8],
            [3, 0, -9],
        ]
    ],
    float,
)


def _scenario(plant: Plant | None = None, horizon: float = 150, **kw) -> Scenario:
    base = dict(
        formation=SQUARE,
        control=ControlConfig(),
        trajectory=ConstantVelocity(np.zeros(2), np.zeros(2)),
        leader=LeaderParams(),
    )
    base.update(kw)
    plant = plant or Plant(np.array([2.0, 4.0]), 2 * np.eye(2))
    return Scenario(FormationSetup(**base), plant=plant, horizon=horizon)


@pytest.fixture(scope="module")
def paper() -> tuple[Scenario, BatchResult]:
    sc = _scenario()
    return sc, run(sc, PAPER_STARTS, "mapf", record=True)


@pytest.fixture(scope="module")
def other() -> tuple[Scenario, BatchResult]:
    sc = _scenario()
    return sc, run(sc, OTHER_STARTS, "mapf", record=True)


@pytest.fixture(scope="module")
def with_obstacle() -> tuple[Scenario, BatchResult]:
    sc = _scenario(
        trajectory=Waypoints(np.array([[0.0, 0.0], [0.0, 25.0]]), 0.05),
        leader=LeaderParams(speed_cap=0.09),
        obstacles=[Ball(np.array([0.0, 12.0]), 2.0)],
        horizon=200,
    )
    return sc, run(sc, PAPER_STARTS, "mapf", record=True)


@pytest.fixture(scope="module")
def in_3d() -> tuple[Scenario, BatchResult]:
    sc = _scenario(
        formation=cube(2, 4.0),
        plant=Plant(np.array([2.0, 4.0, 1.0]), 2 * np.eye(3)),
        trajectory=ConstantVelocity(np.zeros(3), np.zeros(3)),
        horizon=200,
    )
    # The paper's nearest-slot Phase 2 does not settle a cube; the assigned one does.
    return sc, run(sc, CUBE_STARTS, "mapf-assigned", record=True)


def _png(path: Path, min_size: tuple[int, int] = (400, 300)) -> np.ndarray:
    assert path.is_file()
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size[0] >= min_size[0] and im.size[1] >= min_size[1]
        pixels = np.asarray(im.convert("RGB"))
    # Not a blank canvas: something dark was drawn on it.
    assert (pixels.min(axis=-1) < 80).mean() > 0.001
    return pixels


def test_simulations_are_the_ones_the_figures_expect(paper, with_obstacle, in_3d):
    for _, out in (paper, with_obstacle, in_3d):
        assert out.converged[0]
        assert np.isfinite(out.switch_time[0])
        assert out.history is not None
    hist = with_obstacle[1].history.arrays()
    assert np.abs(hist["leader"] - hist["nominal"]).max() > 0.05  # the ball pushed back


def test_trajectory_png_is_valid_and_depends_on_the_run(tmp_path, paper, other):
    sc, out = paper
    hist = out.history.arrays()
    a = plots.plot_trajectories(hist, sc.formation, [], out.switch_time[0], tmp_path / "a.png")
    assert a == tmp_path / "a.png"
    again = plots.plot_trajectories(hist, sc.formation, [], out.switch_time[0], tmp_path / "b.png")
    o = other[1]
    c = plots.plot_trajectories(
        o.history.arrays(), sc.formation, [], o.switch_time[0], tmp_path / "c.png"
    )
    pa, pb, pc = _png(a), _png(again), _png(c)
    assert np.array_equal(pa, pb)  # deterministic, so a difference below means something
    assert pa.shape != pc.shape or (pa != pc).any(axis=-1).mean() > 0.01


def test_trajectory_axes_show_switch_slots_and_leader(paper):
    sc, out = paper
    hist = out.history.arrays()
    ax = Figure().subplots()
    plots.draw_trajectories(ax, hist, sc.formation, [], out.switch_time[0])
    texts = [t.get_text() for t in ax.texts]
    assert texts == [f"switch t={out.switch_time[0]:.4g}"]
    assert ax.get_aspect() == 1.0
    # Black crosses exactly on the final slots.
    crosses = [ln for ln in ax.lines if ln.get_marker() == "x"]
    assert len(crosses) == 1
    slots = sc.formation.slots(hist["leader"][-1])
    np.testing.assert_allclose(np.column_stack(crosses[0].get_data()), slots)
    # Hollow squares at the agents' positions at the switch.
    (squares,) = [ln for ln in ax.lines if ln.get_marker() == "s"]
    k = int(np.abs(hist["t"] - out.switch_time[0]).argmin())
    np.testing.assert_allclose(np.column_stack(squares.get_data()), hist["x"][k])
    assert squares.get_markerfacecolor() == "none"
    # The leader held still, so there is a dashed leader path and no dotted nominal one.
    styles = [ln.get_linestyle() for ln in ax.lines]
    assert styles.count("--") == 1 and ":" not in styles


def test_obstacle_run_draws_the_ball_and_the_nominal_path(tmp_path, with_obstacle):
    sc, out = with_obstacle
    hist = out.history.arrays()
    ax = Figure().subplots()
    plots.draw_trajectories(ax, hist, sc.formation, sc.obstacles, out.switch_time[0])
    assert [ln.get_linestyle() for ln in ax.lines].count(":") == 1
    (ball,) = ax.patches
    xy = ball.get_xy()
    np.testing.assert_allclose(np.linalg.norm(xy - [0.0, 12.0], axis=1), 2.0, atol=1e-9)
    # The axes take the ball in, even though no agent flew near it.
    assert ax.get_ylim()[1] >= 14.0
    _png(plots.plot_trajectories(hist, sc.formation, sc.obstacles, None, tmp_path / "o.png"))


def test_moving_obstacles_are_drawn_where_they_are(tmp_path, paper):
    sc, out = paper
    hist = out.history.arrays()
    v = np.array([0.02, -0.01])
    box = Box(np.array([4.0, 4.0]), np.array([6.0, 5.0]), velocity=v)
    tri = Polygon(np.array([[-9.0, 0.0], [-7.0, 1.0], [-8.0, 3.0]]), velocity=v)
    t_end = float(hist["t"][-1])
    np.testing.assert_allclose(
        plots.obstacle_outline(box, t_end, (0, 1), 2, (-1, 1))[0], [4.0, 4.0] + v * t_end
    )
    ax = Figure().subplots()
    plots.draw_trajectories(ax, hist, sc.formation, [box, tri], out.switch_time[0])
    filled = [p for p in ax.patches if p.get_fill()]
    ghosts = [p for p in ax.patches if not p.get_fill()]
    assert len(filled) == 2 and len(ghosts) == 2  # each at its final time and faintly at t=0
    np.testing.assert_allclose(filled[0].get_xy().min(axis=0), [4.0, 4.0] + v * t_end)
    np.testing.assert_allclose(ghosts[0].get_xy().min(axis=0), [4.0, 4.0])
    path = plots.plot_trajectories(
        hist, sc.formation, [box, tri], out.switch_time[0], tmp_path / "sub" / "dir" / "m.png"
    )
    _png(path)


def test_error_plot_is_log_with_tolerance_and_switch(tmp_path, paper):
    sc, out = paper
    hist = out.history.arrays()
    ax = Figure().subplots()
    plots.draw_errors(ax, hist, out.switch_time[0], sc.tolerance)
    assert ax.get_yscale() == "log"
    n = hist["errors"].shape[1]
    curves = ax.lines[:n]
    for a, line in enumerate(curves):
        np.testing.assert_allclose(line.get_ydata(), np.maximum(hist["errors"][:, a], 1e-6))
    labels = {ln.get_label(): ln for ln in ax.lines}
    eps = labels[f"ε = {sc.tolerance:g}"]
    assert np.allclose(eps.get_ydata(), sc.tolerance)
    (switch,) = [ln for name, ln in labels.items() if name.startswith("switch t=")]
    assert np.allclose(switch.get_xdata(), out.switch_time[0], atol=sc.dt)
    # The curves span orders of magnitude, which is why the axis is logarithmic.
    assert hist["errors"].max() / hist["errors"].min() > 100
    path = plots.plot_errors(hist, out.switch_time[0], sc.tolerance, tmp_path / "e.png", "paper")
    _png(path)


def test_animation_gif_is_subsampled(tmp_path, with_obstacle):
    sc, out = with_obstacle
    hist = out.history.arrays()
    assert len(hist["t"]) > 40
    path = plots.animate(
        hist, sc.formation, sc.obstacles, tmp_path / "run.gif", fps=10, max_frames=40
    )
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert 1 < im.n_frames <= 40
        assert im.info["duration"] == 100
        im.seek(0)
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert (first != last).any(axis=-1).mean() > 0.001  # the swarm moved


def test_frame_indices_keep_both_ends():
    idx = plots.frame_indices(1000, 200)
    assert len(idx) == 200 and idx[0] == 0 and idx[-1] == 999
    assert np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(plots.frame_indices(5, 200), np.arange(5))


def test_3d_run_gets_two_projections(tmp_path, in_3d):
    sc, out = in_3d
    hist = out.history.arrays()
    path = plots.plot_trajectories(
        hist,
        sc.formation,
        [
            Ball(np.array([9.0, 0.0, 0.0]), 1.5),
            Polygon(np.array([[-10, -10], [-9, -10], [-9, -9.0]])),
        ],
        out.switch_time[0],
        tmp_path / "cube.png",
        "cube",
    )
    pixels = _png(path, (800, 300))
    assert pixels.shape[1] > 1.5 * pixels.shape[0]  # x-y and x-z side by side
    ax = Figure().subplots()
    plots.draw_trajectories(ax, hist, sc.formation, [], out.switch_time[0], plane=(0, 2))
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "z")
    (crosses,) = [ln for ln in ax.lines if ln.get_marker() == "x"]
    np.testing.assert_allclose(
        np.column_stack(crosses.get_data()), sc.formation.slots(hist["leader"][-1])[:, [0, 2]]
    )
    gif = plots.animate(hist, sc.formation, [], tmp_path / "cube.gif", max_frames=12)
    with Image.open(gif) as im:
        assert 1 < im.n_frames <= 12


def test_compare_plot(tmp_path, paper, in_3d):
    summaries = {
        "mapf": {"success_rate": 0.5, "converge_times": [float(paper[1].converge_time[0])]},
        "fpf": {"success_rate": 0.0, "converge_times": []},
        "mapf-assigned": {
            "success_rate": 1.0,
            "converge_times": np.array([in_3d[1].converge_time[0], 120.0, np.nan]),
        },
    }
    fig = Figure()
    ax_rate, ax_time = fig.subplots(1, 2)
    plots.draw_compare(ax_rate, ax_time, summaries)
    heights = [bar.get_height() for bar in ax_rate.patches]
    assert heights == [50.0, 0.0, 100.0]
    assert [t.get_text() for t in ax_rate.texts] == ["50%", "0%", "100%"]
    assert [t.get_text() for t in ax_time.texts] == ["n=1", "none\nconverged", "n=2"]
    assert [t.get_text() for t in ax_time.get_xticklabels()] == list(summaries)
    path = plots.plot_compare(summaries, tmp_path / "study.png", "Monte Carlo")
    _png(path)


def test_figures_do_not_pile_up_in_pyplot(tmp_path, paper):
    import matplotlib.pyplot as plt

    sc, out = paper
    hist = out.history.arrays()
    before = plt.get_fignums()
    for k in range(3):
        plots.plot_errors(hist, out.switch_time[0], sc.tolerance, tmp_path / f"{k}.png")
    assert plt.get_fignums() == before
