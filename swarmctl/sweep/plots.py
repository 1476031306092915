"""Figures of a sweep (matplotlib, imported only when drawing).

* Two swept paths: a heatmap of the success rate per method (first path down, second
  across), each cell annotated with its success rate and median convergence time.
* One path, or more than two: one line plot per path, success rate and median
  convergence time against the value, a line per method; with several paths each
  point is the mean over the other paths' values (a marginal), as the title says.

Values that are not all numbers (method names, lists) are placed at equal steps in
the order given.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl.sweep.grid import Param


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)


def _label(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _key(value: Any) -> str:
    return json.dumps(value, sort_keys=True)


def _mean(values: list[float | None]) -> float:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else float("nan")


def plot_sweep(
    rows: list[dict], params: Sequence[Param], methods: Sequence[str], out: Path, title: str
) -> list[Path]:
    """Draw the sweep's figures into ``out``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    if len(params) == 2:
        return [_heatmap(rows, params, methods, out / "sweep_heatmap.png", title)]
    return [
        _lines(rows, p, methods, out / f"sweep_{p.path.replace('.', '_')}.png", title, len(params))
        for p in params
    ]


def _heatmap(
    rows: list[dict], params: Sequence[Param], methods: Sequence[str], path: Path, title: str
) -> Path:
    import matplotlib.pyplot as plt

    py, px = params
    fig, axes = plt.subplots(
        1,
        len(methods),
        figsize=(2.0 + 1.1 * len(px.values) * len(methods), 1.6 + 0.6 * len(py.values)),
        squeeze=False,
        constrained_layout=True,
    )
    image = None
    for ax, m in zip(axes[0], methods, strict=True):
        rate = np.full((len(py.values), len(px.values)), np.nan)
        text = [["" for _ in px.values] for _ in py.values]
        iy = {_key(v): k for k, v in enumerate(py.values)}
        ix = {_key(v): k for k, v in enumerate(px.values)}
        for r in rows:
            if r["method"] != m:
                continue
            a, b = iy[_key(r[py.path])], ix[_key(r[px.path])]
            rate[a, b] = r["success_rate"]
            t50 = r["converge_time_p50"]
            text[a][b] = f"{100 * r['success_rate']:.0f}%" + (
                f"\n{t50:.0f}" if t50 is not None else ""
            )
        image = ax.imshow(rate, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
        for a, line in enumerate(text):
            for b, t in enumerate(line):
                if t:
                    dark = np.isfinite(rate[a, b]) and rate[a, b] > 0.6
                    ax.text(
                        b,
                        a,
                        t,
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="black" if dark else "white",
                    )
        ax.set_xticks(range(len(px.values)), [_label(v) for v in px.values])
        ax.set_yticks(range(len(py.values)), [_label(v) for v in py.values])
        ax.set_xlabel(px.path)
        ax.set_ylabel(py.path)
        ax.set_title(m)
    fig.colorbar(image, ax=axes[0].tolist(), label="success rate")
    fig.suptitle(f"{title} (in each cell: success rate, median convergence time)")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _lines(
    rows: list[dict], param: Param, methods: Sequence[str], path: Path, title: str, n_params: int
) -> Path:
    import matplotlib.pyplot as plt

    numeric = _numeric(param.values)
    xs = list(param.values) if numeric else list(range(len(param.values)))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for m in methods:
        rate, t50 = [], []
        for v in param.values:
            sel = [r for r in rows if r["method"] == m and _key(r[param.path]) == _key(v)]
            rate.append(_mean([r["success_rate"] for r in sel]))
            t50.append(_mean([r["converge_time_p50"] for r in sel]))
        ax1.plot(xs, rate, marker="o", label=m)
        ax2.plot(xs, t50, marker="o", label=m)
    for ax in (ax1, ax2):
        ax.set_xlabel(param.path)
        if not numeric:
            ax.set_xticks(xs, [_label(v) for v in param.values])
        ax.grid(alpha=0.3)
    ax1.set_ylabel("success rate")
    ax1.set_ylim(-0.05, 1.05)
    ax2.set_ylabel("median convergence time")
    ax1.legend()
    note = " (mean over the other swept fields)" if n_params > 1 else ""
    fig.suptitle(f"{title}: {param.path}{note}")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
