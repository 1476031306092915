"""The CSV record of a simulated run: one row per step, written as it is produced."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from swarmctl.sim.engine import History

AXES = "xyz"


def write_csv(history: History, path: str | Path) -> Path:
    """Time, phase, leader and per-agent position, velocity command and tracking error."""
    h = history.arrays()
    n, d = h["x"].shape[1:]
    axes = AXES[:d]
    header = ["t", "phase"]
    header += [f"leader_{a}" for a in axes] + [f"nominal_{a}" for a in axes]
    for i in range(n):
        header += [f"agent{i}_{a}" for a in axes]
        header += [f"agent{i}_v{a}" for a in axes]
        header.append(f"agent{i}_error")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for k in range(len(h["t"])):
            row = [f"{h['t'][k]:.4f}", int(h["phase"][k])]
            row += [f"{v:.6g}" for v in np.concatenate([h["leader"][k], h["nominal"][k]])]
            for i in range(n):
                row += [f"{v:.6g}" for v in np.concatenate([h["x"][k, i], h["v"][k, i]])]
                row.append(f"{h['errors'][k, i]:.6g}")
            w.writerow(row)
    return path
