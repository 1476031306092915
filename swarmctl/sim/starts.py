"""Random initial positions for Monte Carlo studies."""

from __future__ import annotations

import numpy as np

from swarmctl.control.metrics import min_separation
from swarmctl.control.tasks import Array
from swarmctl.sim.scenario import StartBox


def random_starts(box: StartBox, trials: int, n: int, rng: np.random.Generator) -> Array:
    """``(trials, n, d)`` starts uniform in ``box``, resampling any trial that is too tight.

    Rejection is done per trial so every accepted trial is exactly uniform on the
    admissible set.
    """
    lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
    out = rng.uniform(lo, hi, size=(trials, n, lo.size))
    bad = min_separation(out) < box.min_separation if n > 1 else np.zeros(trials, bool)
    for _ in range(10_000):
        if not bad.any():
            return out
        out[bad] = rng.uniform(lo, hi, size=(int(bad.sum()), n, lo.size))
        bad[bad] = min_separation(out[bad]) < box.min_separation
    raise ValueError(
        f"cannot place {n} agents {box.min_separation} apart in the start box {lo}..{hi}"
    )
