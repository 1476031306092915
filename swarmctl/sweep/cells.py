"""One cell's computation: a plain function that Ray runs as a task (and a test or a
serial benchmark calls directly).

A task is a :class:`CellTask`: plain data (the cell's mission as a mapping, the seed,
the trials, the methods), so it pickles small and means the same on any node. Its
``kind`` picks the computation from :data:`KINDS`: ``"compare"``, the Monte Carlo of
``swarmctl compare`` (:func:`swarmctl.sim.study.compare`, reused, not copied), and
``"flight"``, ``trials`` flights of the cell's mission on the in-process SITL
(:mod:`swarmctl.sweep.flights`), stored as the one pseudo-method ``"flight"``; the
orchestration and the result files are the same for both.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from swarmctl.mission.load import parse_mission


@dataclass(frozen=True)
class CellTask:
    """What one task computes."""

    cell_id: str
    #: The cell's whole mission (YAML keys): validated again where the task runs.
    mission: dict
    seed: int
    trials: int
    methods: tuple[str, ...]
    kind: str = "compare"
    #: Where the mission came from, for error messages.
    source: str = "<mission>"
    options: dict = field(default_factory=dict)


def compare_cell(task: CellTask) -> dict:
    """``swarmctl compare`` on the cell's mission with the cell's seed: one summary per
    method (:func:`swarmctl.sim.study.summarise`), the same numbers that
    ``swarmctl compare --mission <cell mission> --trials N --seed <cell seed>`` gives."""
    from swarmctl.sim.scenario import scenario_from_mission
    from swarmctl.sim.study import compare

    mission = parse_mission(task.mission, task.source)
    report = compare(scenario_from_mission(mission), task.trials, task.seed, task.methods)
    return report["methods"]


def flight_cell(task: CellTask) -> dict:
    """``task.trials`` flights of the cell's mission (its speedup, its faults), each with
    a seed from the cell's; their logs under ``task.options["out"]`` (the driver's
    ``DIR/cells/<id>``, absolute, so a worker's working folder does not matter)."""
    from pathlib import Path

    from swarmctl.sweep.flights import fly_cell

    out = Path(task.options["out"])
    return {FLIGHT: fly_cell(task.mission, task.seed, task.trials, None, out, task.source)}


#: The pseudo-method under which a flight cell's figures are stored.
FLIGHT = "flight"

#: Cell kinds: name → function of a task returning ``{method: summary}``.
KINDS: dict[str, Callable[[CellTask], dict]] = {"compare": compare_cell, "flight": flight_cell}


def run_cell(task: CellTask) -> dict:
    """Compute one cell; the result carries its id and how long it took where it ran
    (wall and CPU time of the process: a shared machine shows in the difference)."""
    try:
        compute = KINDS[task.kind]
    except KeyError:
        raise ValueError(f"unknown cell kind {task.kind!r}; known: {', '.join(KINDS)}") from None
    t0, c0 = time.perf_counter(), time.process_time()
    methods = compute(task)
    return {
        "cell_id": task.cell_id,
        "kind": task.kind,
        "methods": methods,
        "task_wall_s": time.perf_counter() - t0,
        "task_cpu_s": time.process_time() - c0,
    }
