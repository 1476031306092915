"""Paper-style figures of the offline simulator (trajectories, errors, animation, study).

Every figure is built on a bare :class:`matplotlib.figure.Figure`, which renders with
the Agg canvas and never touches pyplot: nothing needs a screen, and nothing lands in
pyplot's figure registry, so a Monte Carlo study can draw thousands of figures without
leaking them. matplotlib is imported inside the functions so that the controller and
the simulator run without it (it is the optional ``plots`` extra).

``hist`` is :meth:`swarmctl.sim.engine.History.arrays` (a ``History`` is accepted
too): ``t`` (T,), ``x`` and ``v`` (T, n, d), ``leader`` and ``nominal`` (T, d),
``phase`` (T,), ``errors`` (T, n). In 3D the figures show the x-y and x-z projections
side by side: flat projections keep the formation geometry and the distances to the
obstacles readable, which a perspective 3D axes does not.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.control.obstacles import Ball, Box, Obstacle, Polygon
from swarmctl.control.tasks import Array

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from swarmctl.control.formations import Formation

#: Projections drawn for each dimension: pairs of coordinate axes.
PLANES = {2: [(0, 1)], 3: [(0, 1), (0, 2)]}
AXIS_NAMES = "xyz"
OBSTACLE_FACE = "0.6"
#: Vertices of a ball's outline.
CIRCLE_POINTS = 72
#: Error values are clipped to this floor so a perfect zero stays on the log axis.
LOG_FLOOR = 1e-6
#: Resolution of the animation frames (a 5.5-inch panel is 440 pixels wide).
GIF_DPI = 80


def _arrays(hist: Any) -> dict[str, Array]:
    """Accept a ``History`` as well as its ``arrays()`` dict."""
    return hist.arrays() if hasattr(hist, "arrays") else hist


def _output(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _save(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Save and free the figure; an extensionless path is written as PNG under that name."""
    out = _output(path)
    fig.savefig(out, dpi=dpi, format=out.suffix[1:].lower() or "png", bbox_inches="tight")
    fig.clear()
    return out


def _new_figure(figsize: tuple[float, float]) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _colours(n: int) -> list[Any]:
    """One colour per agent: tab10 while it lasts, then evenly over a wide colormap."""
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    return [colormaps["turbo"](v) for v in np.linspace(0.05, 0.95, n)]


def _switch_index(t: Array, switch_time: float | None) -> int | None:
    """Row of the history closest to the switch (``None`` when there was none)."""
    if switch_time is None or not np.isfinite(switch_time) or len(t) == 0:
        return None
    return int(np.abs(np.asarray(t) - switch_time).argmin())


def _pad(p: Array, d: int) -> Array:
    p = np.asarray(p, dtype=float)
    return np.concatenate([p, np.zeros(d - p.size)]) if p.size < d else p[:d]


def obstacle_outline(
    obs: Obstacle, t: float, plane: tuple[int, int], d: int, z_span: tuple[float, float]
) -> Array:
    """Closed outline ``(m, 2)`` of an obstacle's projection onto ``plane`` at time ``t``.

    A ball projects to a circle and a box to a rectangle; a polygon is its outline in
    x-y and, seen from the side, the rectangle of its x extent by ``[z_min, z_max]``,
    where an infinite bound is cut to ``z_span`` so it does not swamp the axis limits.
    """
    i, j = plane
    off = _pad(obs.offset(t, d), d)
    if isinstance(obs, Ball):
        c = _pad(obs.center, d) + off
        a = np.linspace(0, 2 * np.pi, CIRCLE_POINTS, endpoint=False)
        return np.column_stack([c[i] + obs.radius * np.cos(a), c[j] + obs.radius * np.sin(a)])
    if isinstance(obs, Box):
        lo, hi = _pad(obs.lower, d) + off, _pad(obs.upper, d) + off
        return np.array([[lo[i], lo[j]], [hi[i], lo[j]], [hi[i], hi[j]], [lo[i], hi[j]]])
    if isinstance(obs, Polygon):
        v = np.asarray(obs.vertices, float) + off[:2]
        if plane == (0, 1):
            return v
        # The model moves a prism horizontally only (``Polygon._edges``).
        z0, z1 = max(obs.z_min, z_span[0]), min(obs.z_max, z_span[1])
        lo, hi = v[:, i].min(), v[:, i].max()
        return np.array([[lo, z0], [hi, z0], [hi, z1], [lo, z1]])
    raise TypeError(f"cannot draw an obstacle of type {type(obs).__name__}")


def _z_span(h: dict[str, Array]) -> tuple[float, float]:
    """Vertical range of the run, widened, to cut infinite prisms to."""
    pts = np.concatenate([h["x"].reshape(-1, h["x"].shape[-1]), h["leader"]])
    if pts.shape[-1] < 3:
        return (-1.0, 1.0)
    lo, hi = pts[:, 2].min(), pts[:, 2].max()
    margin = max(1.0, 0.2 * (hi - lo))
    return (float(lo - margin), float(hi + margin))


def _add_obstacles(
    ax: Axes,
    obstacles: Sequence[Obstacle],
    t: float,
    plane: tuple[int, int],
    d: int,
    z_span: tuple[float, float],
    initial_outline: bool = True,
) -> list[Any]:
    """Filled grey obstacles at time ``t``; a moving one also gets a faint outline at t=0."""
    from matplotlib.patches import Polygon as PolygonPatch

    patches = []
    for k, obs in enumerate(obstacles):
        face = PolygonPatch(
            obstacle_outline(obs, t, plane, d, z_span),
            closed=True,
            facecolor=OBSTACLE_FACE,
            edgecolor="0.3",
            alpha=0.8,
            zorder=1,
            label="obstacle" if k == 0 else None,
        )
        ax.add_patch(face)
        patches.append(face)
        moving = obs.velocity is not None and np.any(np.asarray(obs.velocity) != 0)
        if moving and initial_outline:
            ax.add_patch(
                PolygonPatch(
                    obstacle_outline(obs, 0.0, plane, d, z_span),
                    closed=True,
                    fill=False,
                    edgecolor="0.5",
                    linestyle="--",
                    alpha=0.5,
                    zorder=1,
                )
            )
    return patches


def _label_axes(ax: Axes, plane: tuple[int, int]) -> None:
    ax.set_xlabel(AXIS_NAMES[plane[0]])
    ax.set_ylabel(AXIS_NAMES[plane[1]])
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def draw_trajectories(
    ax: Axes,
    hist: dict[str, Array],
    formation: Formation,
    obstacles: Sequence[Obstacle],
    switch_time: float | None,
    plane: tuple[int, int] = (0, 1),
    legend: bool = True,
) -> None:
    """Draw Figure 9 onto one projection ``plane`` of ``ax`` (so it can be composed)."""
    h = _arrays(hist)
    x, t = h["x"], h["t"]
    _, n, d = x.shape
    i, j = plane
    colours = _colours(n)

    _add_obstacles(ax, obstacles, float(t[-1]), plane, d, _z_span(h))
    for a in range(n):
        c = colours[a]
        ax.plot(x[:, a, i], x[:, a, j], color=c, lw=1.4, zorder=3, label=f"agent {a + 1}")
        ax.plot(x[0, a, i], x[0, a, j], "o", color=c, ms=5, zorder=4)
        ax.plot(x[-1, a, i], x[-1, a, j], "o", color=c, ms=8, mec="k", mew=0.7, zorder=5)

    ax.plot(h["leader"][:, i], h["leader"][:, j], "--", color="k", lw=1.2, zorder=2)
    replanned = bool(np.abs(h["leader"] - h["nominal"]).max() > 1e-6)
    if replanned:
        ax.plot(h["nominal"][:, i], h["nominal"][:, j], ":", color="0.35", lw=1.4, zorder=2)
    slots = formation.slots(h["leader"][-1])
    ax.plot(slots[:, i], slots[:, j], "x", color="k", ms=9, mew=2, zorder=6)

    k = _switch_index(t, switch_time)
    if k is not None:
        _mark_switch(ax, x, t, k, plane)
    _label_axes(ax, plane)
    if legend:
        _trajectory_legend(ax, colours, replanned, k is not None, bool(obstacles))


def _mark_switch(ax: Axes, x: Array, t: Array, k: int, plane: tuple[int, int]) -> None:
    """Squares where the agents were at the switch (sample ``k``), labelled once."""
    i, j = plane
    ax.plot(x[k, :, i], x[k, :, j], "s", mfc="none", mec="k", ms=9, mew=1.2, zorder=6)
    # Label once, beside the agent farthest from the centre, where there is room.
    p = x[k][:, [i, j]]
    far = int(np.linalg.norm(p - p.mean(axis=0), axis=1).argmax())
    ax.annotate(
        f"switch t={t[k]:.4g}",
        (x[k, far, i], x[k, far, j]),
        xytext=(8, 8),
        textcoords="offset points",
        fontsize=8,
        zorder=7,
    )


def _trajectory_legend(
    ax: Axes, colours: list[Any], replanned: bool, switched: bool, obstacles: bool
) -> None:
    """Figure 9's legend: the markers, the leader (and nominal route if it differs),
    the switch, obstacles and, for up to ten agents, each agent's colour."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], ls="none", marker="o", color="0.4", ms=5, label="start"),
        Line2D([], [], ls="none", marker="o", color="0.4", mec="k", ms=8, label="end"),
        Line2D([], [], ls="none", marker="x", color="k", ms=9, mew=2, label="final slots"),
        Line2D([], [], ls="--", color="k", label="leader $x^{r*}$"),
    ]
    if replanned:
        handles.append(Line2D([], [], ls=":", color="0.35", lw=1.4, label="nominal $x^r$"))
    if switched:
        handles.append(
            Line2D([], [], ls="none", marker="s", mfc="none", mec="k", ms=9, label="at switch")
        )
    if obstacles:
        from matplotlib.patches import Patch

        handles.append(Patch(facecolor=OBSTACLE_FACE, edgecolor="0.3", label="obstacle"))
    n = len(colours)
    if n <= 10:
        handles += [Line2D([], [], color=colours[a], label=f"agent {a + 1}") for a in range(n)]
    ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.85)


def plot_trajectories(
    hist: dict[str, Array],
    formation: Formation,
    obstacles: Sequence[Obstacle],
    switch_time: float | None,
    path: str | Path,
    title: str = "",
) -> Path:
    """Figure 9: where each agent flew, the leader's path, the slots and the obstacles.

    The paths show whether agents cut corners, crowd or circle before settling, which
    the error curves alone do not; 3D runs get an x-y and an x-z panel.
    """
    h = _arrays(hist)
    d = h["x"].shape[-1]
    planes = PLANES[d]
    fig = _new_figure((7.0 * len(planes), 6.5))
    axes = fig.subplots(1, len(planes), squeeze=False)[0]
    for k, (ax, plane) in enumerate(zip(axes, planes, strict=True)):
        draw_trajectories(ax, h, formation, obstacles, switch_time, plane, legend=k == 0)
        if len(planes) > 1:
            ax.set_title(f"{AXIS_NAMES[plane[0]]}-{AXIS_NAMES[plane[1]]} projection")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def draw_errors(
    ax: Axes, hist: dict[str, Array], switch_time: float | None, tolerance: float
) -> None:
    """Draw Figure 10 onto ``ax``: per-agent error on a log axis, ε and the switch."""
    h = _arrays(hist)
    t, err = h["t"], h["errors"]
    n = err.shape[1]
    colours = _colours(n)
    for a in range(n):
        ax.plot(
            t, np.maximum(err[:, a], LOG_FLOOR), color=colours[a], lw=1.2, label=f"agent {a + 1}"
        )
    ax.set_yscale("log")
    ax.axhline(tolerance, color="k", ls="--", lw=1, label=f"ε = {tolerance:g}")
    k = _switch_index(t, switch_time)
    if k is not None:
        ax.axvline(t[k], color="0.3", ls="-.", lw=1, label=f"switch t={t[k]:.4g}")
    within = np.flatnonzero((err < tolerance).all(axis=1))
    if within.size:
        ax.axvline(
            t[within[0]], color="0.3", ls=":", lw=1, label=f"all within ε t={t[within[0]]:.5g}"
        )
    ax.set_xlabel("time")
    ax.set_ylabel("tracking error $|x_i - x^d_i|$")
    ax.set_xlim(t[0], t[-1])
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="best", ncol=2 if n > 6 else 1)


def plot_errors(
    hist: dict[str, Array],
    switch_time: float | None,
    tolerance: float,
    path: str | Path,
    title: str = "",
) -> Path:
    """Figure 10: each agent's distance to its slot against time.

    The log axis shows the exponential settling of Phase 2 and how far below ε the
    agents end, which a linear axis flattens into the floor.
    """
    fig = _new_figure((7.5, 4.5))
    ax = fig.subplots()
    draw_errors(ax, hist, switch_time, tolerance)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def frame_indices(T: int, max_frames: int) -> Array:
    """At most ``max_frames`` evenly spaced rows, always including the first and last."""
    if T <= 0:
        return np.zeros(0, dtype=int)
    count = max(1, min(T, max_frames))
    return np.unique(np.linspace(0, T - 1, count).round().astype(int))


@dataclass
class _Panel:
    """One projection of the animation and its moving artists."""

    ax: Axes
    plane: tuple[int, int]
    patches: list[Any]
    trails: list[Any]
    agents: Any
    slots: Any
    lead: Any

    @property
    def moving(self) -> list[Any]:
        return [*self.patches, *self.trails, self.agents, self.slots, self.lead]


def animate(
    hist: dict[str, Array],
    formation: Formation,
    obstacles: Sequence[Obstacle],
    path: str | Path,
    fps: int = 20,
    max_frames: int = 200,
) -> Path:
    """An animated GIF of the run: agents with trails, slots riding on the leader, obstacles.

    The still figures lose the timing (who waited for whom, when the obstacle moved in);
    the frames are subsampled to ``max_frames`` so a long run stays a small file.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    h = _arrays(hist)
    x, t = h["x"], h["t"]
    d = x.shape[2]
    planes = PLANES[d]
    z_span = _z_span(h)
    colours = _colours(x.shape[1])

    fig = _new_figure((5.5 * len(planes), 5.0))
    fig.set_dpi(GIF_DPI)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(planes), squeeze=False)[0]
    panels = [
        _animation_panel(ax, plane, h, formation, obstacles, colours, z_span)
        for ax, plane in zip(axes, planes, strict=True)
    ]
    clock = fig.suptitle("t = 0.0  phase 1")
    # Blitting: draw the static parts (axes, ticks, grid) once, lay the figure out once,
    # and per frame paint only the moving artists over a copy of that background. Tick
    # labels dominate a full redraw, so this is several times faster, and the fixed
    # layout keeps the frames from jittering.
    for panel in panels:
        for artist in panel.moving:
            artist.set_animated(True)
    clock.set_animated(True)
    canvas.draw()
    fig.set_layout_engine("none")
    background = canvas.copy_from_bbox(fig.bbox)

    images = []
    for k in frame_indices(len(t), max_frames):
        canvas.restore_region(background)
        for panel in panels:
            _draw_frame(panel, k, h, formation, obstacles, z_span)
        phase = f"  phase {int(h['phase'][k])}" if "phase" in h else ""
        clock.set_text(f"t = {t[k]:.1f}{phase}")
        fig.draw_artist(clock)
        images.append(
            Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba()).convert("RGB")
        )
    fig.clear()
    return _save_gif(images, path, fps)


def _animation_panel(
    ax: Axes,
    plane: tuple[int, int],
    h: dict[str, Array],
    formation: Formation,
    obstacles: Sequence[Obstacle],
    colours: list[Any],
    z_span: tuple[float, float],
) -> _Panel:
    """One panel's artists at the first sample, with fixed limits covering the whole run
    and every obstacle position it saw (the frames must not rescale)."""
    x, t = h["x"], h["t"]
    d = x.shape[2]
    i, j = plane
    patches = _add_obstacles(ax, obstacles, float(t[0]), plane, d, z_span, False)
    trails = [ax.plot([], [], color=c, lw=1, alpha=0.6)[0] for c in colours]
    agents = ax.scatter(x[0, :, i], x[0, :, j], c=colours, s=40, edgecolors="k", zorder=5)
    (slots,) = ax.plot([], [], "x", color="k", ms=8, mew=2, zorder=4)
    (lead,) = ax.plot([], [], "*", color="k", ms=10, zorder=4)
    pts = [x[:, :, [i, j]].reshape(-1, 2), h["leader"][:, [i, j]]]
    pts.append(formation.slots(h["leader"])[..., [i, j]].reshape(-1, 2))
    for obs in obstacles:
        for tt in (t[0], t[-1]):
            pts.append(obstacle_outline(obs, float(tt), plane, d, z_span))
    pts = np.concatenate(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    margin = 0.05 * (hi - lo).max() + 0.5
    ax.set_xlim(lo[0] - margin, hi[0] + margin)
    ax.set_ylim(lo[1] - margin, hi[1] + margin)
    _label_axes(ax, plane)
    ax.set_aspect("equal", adjustable="box")
    return _Panel(ax, plane, patches, trails, agents, slots, lead)


def _draw_frame(
    panel: _Panel,
    k: int,
    h: dict[str, Array],
    formation: Formation,
    obstacles: Sequence[Obstacle],
    z_span: tuple[float, float],
) -> None:
    """Move ``panel``'s artists to sample ``k`` and paint them over the background."""
    x, t = h["x"], h["t"]
    i, j = panel.plane
    for obs, patch in zip(obstacles, panel.patches, strict=True):
        patch.set_xy(obstacle_outline(obs, float(t[k]), (i, j), x.shape[2], z_span))
    for a, line in enumerate(panel.trails):
        line.set_data(x[: k + 1, a, i], x[: k + 1, a, j])
    panel.agents.set_offsets(x[k][:, [i, j]])
    s = formation.slots(h["leader"][k])
    panel.slots.set_data(s[:, i], s[:, j])
    panel.lead.set_data([h["leader"][k, i]], [h["leader"][k, j]])
    for artist in sorted(panel.moving, key=lambda a: a.get_zorder()):
        panel.ax.draw_artist(artist)


def _save_gif(images: list[Any], path: str | Path, fps: int) -> Path:
    """Write the frames as a looping GIF: what matplotlib's PillowWriter does with its
    frames, minus a full redraw per frame."""
    out = _output(path)
    images[0].save(
        out,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
    )
    return out


def _finite(values: Any) -> Array:
    v = np.asarray(list(values) if values is not None else [], dtype=float).ravel()
    return v[np.isfinite(v)]


def draw_compare(ax_rate: Axes, ax_time: Axes, summaries: dict[str, dict]) -> None:
    """Draw the study onto two axes: success rate per method, and convergence times."""
    from matplotlib import colormaps

    names = list(summaries)
    pos = np.arange(len(names))
    colours = [colormaps["tab10"](k % 10) for k in range(len(names))]
    rates = np.array([100.0 * float(summaries[m]["success_rate"]) for m in names])
    bars = ax_rate.bar(pos, rates, color=colours, edgecolor="k", width=0.6)
    for bar, rate in zip(bars, rates, strict=True):
        ax_rate.annotate(
            f"{rate:.0f}%" if rate == round(rate) else f"{rate:.1f}%",
            (bar.get_x() + bar.get_width() / 2, rate),
            xytext=(0, 3),
            textcoords="offset points",
            ha="center",
            fontsize=9,
        )
    ax_rate.set_xticks(pos, names)
    ax_rate.set_ylim(0, 110)
    ax_rate.set_ylabel("success rate (%)")
    ax_rate.grid(True, axis="y", alpha=0.3)

    times = [_finite(summaries[m].get("converge_times", [])) for m in names]
    filled = [k for k, v in enumerate(times) if v.size]
    if filled:
        box = ax_time.boxplot(
            [times[k] for k in filled],
            positions=pos[filled],
            widths=0.5,
            patch_artist=True,
            showfliers=False,
        )
        for k, patch in zip(filled, box["boxes"], strict=True):
            patch.set_facecolor(colours[k])
            patch.set_alpha(0.6)
        # The individual runs on top: a box hides how few runs there may be.
        rng = np.random.default_rng(0)
        for k in filled:
            jitter = rng.uniform(-0.12, 0.12, times[k].size)
            ax_time.plot(pos[k] + jitter, times[k], ".", color="k", ms=3, alpha=0.5)
    top = max((v.max() for v in times if v.size), default=1.0)
    for k, v in enumerate(times):
        label = f"n={v.size}" if v.size else "none\nconverged"
        ax_time.annotate(
            label, (pos[k], 0), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=8
        )
    ax_time.set_xticks(pos, names)
    ax_time.set_xlim(-0.6, len(names) - 0.4)
    ax_time.set_ylim(0, top * 1.1)
    ax_time.set_ylabel("convergence time")
    ax_time.grid(True, axis="y", alpha=0.3)


def plot_compare(summaries: dict[str, dict], path: str | Path, title: str = "") -> Path:
    """The Monte Carlo study: success rate and convergence-time spread per method.

    Rates alone hide a method that succeeds slowly; times alone hide one that fails
    often, so the two panels sit side by side.
    """
    fig = _new_figure((10.0, 4.5))
    ax_rate, ax_time = fig.subplots(1, 2)
    draw_compare(ax_rate, ax_time, summaries)
    ax_rate.set_title("success rate")
    ax_time.set_title("convergence time")
    if title:
        fig.suptitle(title)
    return _save(fig, path)
