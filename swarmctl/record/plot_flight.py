"""The paper-style figures of a real flight, drawn from its flight log.

The figures are :mod:`swarmctl.plots`' (Figures 9 and 10, and the animation), fed a
``hist`` built from the log: the formation from the header's slot offsets, the
obstacles from its specs (validated by the mission schema), the switch at the first
Phase-2 tick and ε from the header. A real flight has holes the simulator never has
(a vehicle not yet reporting, a lost link), so :func:`plot_history` masks them first.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from swarmctl.control.formations import Formation
from swarmctl.control.obstacles import Obstacle
from swarmctl.mission.schema import ObstacleSpec
from swarmctl.record.flightlog import FlightRecord, read_flight_log

_OBSTACLES = TypeAdapter(list[ObstacleSpec])


def formation_from_header(header: dict[str, Any]) -> Formation:
    """The formation of the header's slot offsets, in (north, east), or (north, east,
    up) for a 3D formation (drawn as the north-east and north-up projections)."""
    off = np.asarray(header["offsets"], dtype=float)
    if off.ndim != 2 or off.shape[0] < 1 or off.shape[1] not in (2, 3):
        raise ValueError(f"header offsets must be (n, 2) or (n, 3), got shape {off.shape}")
    return Formation(off)


def obstacles_from_header(header: dict[str, Any], where: str = "flight log") -> list[Obstacle]:
    """The header's obstacle specs, validated as the mission file's, as obstacles."""
    from swarmctl.mission.setup import obstacle_from_spec

    try:
        specs = _OBSTACLES.validate_python(header.get("obstacles") or [])
    except ValidationError as exc:
        problems = "; ".join(
            f"obstacles[{e['loc'][0]}]" + "".join(f".{p}" for p in e["loc"][2:]) + f": {e['msg']}"
            if len(e["loc"]) > 0
            else e["msg"]
            for e in exc.errors()
        )
        raise ValueError(f"{where}: header obstacles are not valid: {problems}") from None
    return [obstacle_from_spec(s) for s in specs]


def switch_time(record: FlightRecord) -> float | None:
    """Time of the first tick in Phase 2, or None if the flight never switched."""
    k = np.flatnonzero((record.ctrl_phase == 2) & np.isfinite(record.t))
    return float(record.t[k[0]]) if k.size else None


def _fill(a: np.ndarray) -> np.ndarray:
    """Along axis 0: each row with a NaN takes the last earlier complete row, and the rows
    before the first complete one take that one (unchanged when no row is complete)."""
    ok = ~np.isnan(a.reshape(len(a), -1)).any(axis=1)
    if not ok.any():
        return a.copy()
    src = np.maximum.accumulate(np.where(ok, np.arange(len(a)), -1))
    src[src < 0] = np.flatnonzero(ok)[0]
    return a[src]


def _fill_vehicles(x: np.ndarray, interior: bool) -> np.ndarray:
    """Per vehicle of ``x`` (K, n, d): the rows before its first and after its last
    position take those (so its start and end markers sit where it was first and last
    seen); with ``interior`` the holes in between take the last position too."""
    out = x.copy()
    for a in range(x.shape[1]):
        col = x[:, a]
        ok = ~np.isnan(col).any(axis=-1)
        if not ok.any():
            continue
        if interior:
            out[:, a] = _fill(col)
        else:
            first, last = np.flatnonzero(ok)[[0, -1]]
            out[:first, a] = col[first]
            out[last + 1 :, a] = col[last]
    return out


def plot_history(record: FlightRecord, animation: bool = False) -> dict[str, np.ndarray]:
    """``record.hist()`` cleaned for :mod:`swarmctl.plots`.

    Ticks without a time are dropped; an inactive vehicle's position, velocity and
    error are masked (NaN: a gap in its curves), and each vehicle's path is extended
    flat before its first and after its last position, so that its start and end
    markers are where it was first and last seen. The leader and the nominal centre
    are filled over their holes (the nominal by the leader). For the ``animation``,
    which needs a position in every frame, the holes inside a path are filled with the
    last position too (a lost vehicle stays where it was last seen), and a vehicle
    never seen is left out.
    """
    h = record.hist()
    keep = np.isfinite(h["t"])
    if not keep.any():
        raise ValueError(f"{record.path}: no tick with a time to plot")
    h = {k: v[keep] for k, v in h.items()}
    active = record.active[keep]
    for key in ("x", "v"):
        h[key][~active] = np.nan
    h["errors"] = np.where(active, h["errors"], np.nan)
    leader = _fill(h["leader"])
    leader[np.isnan(leader)] = 0.0  # no leader at all: draw the slots about the origin
    nominal = np.where(np.isnan(h["nominal"]), leader, h["nominal"])
    h["leader"], h["nominal"] = leader, nominal
    h["x"] = _fill_vehicles(h["x"], interior=animation)
    if animation:
        seen = ~np.isnan(h["x"]).any(axis=(0, 2))
        h["x"], h["v"], h["errors"] = h["x"][:, seen], h["v"][:, seen], h["errors"][:, seen]
    return h


def plot_flight(
    path_or_record: str | Path | FlightRecord, outdir: Path, gif: bool = False
) -> list[Path]:
    """Write ``trajectories.png`` and ``errors.png`` (and ``flight.gif``) into ``outdir``.

    Returns the paths written. Raises ValueError (a :class:`FlightLogError` for an
    unreadable log) when the log cannot be plotted.
    """
    from swarmctl import plots

    record = (
        path_or_record
        if isinstance(path_or_record, FlightRecord)
        else read_flight_log(path_or_record)
    )
    header = record.header
    outdir = Path(outdir)
    formation = formation_from_header(header)
    obstacles = obstacles_from_header(header, str(record.path))
    tolerance = float(header["tolerance"])
    switch = switch_time(record)
    hist = plot_history(record)
    unit = "m, s" if header.get("units", "si") == "si" else "paper units"
    axes = "x north, y east, z up" if formation.dim == 3 else "x north, y east"
    title = f"{header.get('mission', 'flight')} ({header.get('method', '?')}): {axes} ({unit})"
    paths = [
        plots.plot_trajectories(
            hist, formation, obstacles, switch, outdir / "trajectories.png", title
        ),
        plots.plot_errors(hist, switch, tolerance, outdir / "errors.png", title),
    ]
    if gif:
        moving = plot_history(record, animation=True)
        if moving["x"].shape[1]:
            paths.append(plots.animate(moving, formation, obstacles, outdir / "flight.gif"))
    return paths
