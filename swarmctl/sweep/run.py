"""Running a sweep's cells as Ray tasks, resumably.

* **Where**: without an address, a Ray started here for the sweep (``ray.init`` with
  ``num_cpus`` = this machine's cores, or ``--cpus``; bound to 127.0.0.1, no
  dashboard) and stopped after it; with ``--address`` (``auto``, ``HOST:PORT`` of a
  head, ``ray://HOST:10001``) a running cluster, left running. A Ray already started
  in this process (a test's) is used as it is.
* **What**: only the missing work. A cell whose file in ``DIR/cells`` holds every
  asked method is skipped; one that lacks some methods gets a task for those only (the
  starts depend on the seed and trials only, so a method's numbers do not depend on
  which others ran with it). A file of another mission, trial count or seed stops the
  sweep before anything runs (:class:`~swarmctl.sweep.results.StaleCell`).
* **As it goes**: each result is written to its cell file as it arrives (the driver is
  the only writer), so a sweep killed at any point resumes from the cells it finished.
  One task is one cell (a whole batched Monte Carlo, seconds to minutes), so Ray's
  per-task overhead (milliseconds, ``benchmarks/bench_sweep.py``) does not matter.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from swarmctl.sweep.cells import CellTask, run_cell
from swarmctl.sweep.grid import Cell
from swarmctl.sweep.results import Stamp, read_cell, stamp_of, write_cell

INSTALL_HINT = (
    "swarmctl sweep runs its cells on Ray, which is not installed: "
    "pip install -e '.[cluster]' (or pip install 'ray>=2.9')"
)


class RayMissing(RuntimeError):
    pass


def import_ray():
    try:
        import ray
    except ImportError:
        raise RayMissing(INSTALL_HINT) from None
    return ray


@dataclass
class Plan:
    """The work a sweep still has to do."""

    tasks: list[tuple[Cell, CellTask]]
    stored: dict[str, dict]
    stamps: dict[str, Stamp]

    @property
    def skipped(self) -> int:
        todo = {c.id for c, _ in self.tasks}
        return sum(1 for cid in self.stored if cid not in todo)


def plan(
    out: Path,
    cells: Sequence[Cell],
    trials: int,
    methods: Sequence[str],
    source: str,
    kind: str = "compare",
    options: Callable[[Cell], dict] | None = None,
) -> Plan:
    """The tasks for the cells (or methods of cells) that ``out`` lacks; ``options(cell)``
    gives each task its ``options`` (a flight cell: where its flights' logs go)."""
    stored, stamps, tasks = {}, {}, []
    for cell in cells:
        stamp = stamps[cell.id] = stamp_of(cell, trials, kind)
        data = read_cell(out, cell, stamp)
        if data is not None:
            stored[cell.id] = data
        missing = tuple(m for m in methods if data is None or m not in data["methods"])
        if missing:
            extra = options(cell) if options is not None else {}
            task = CellTask(cell.id, cell.mission, cell.seed, trials, missing, kind, source, extra)
            tasks.append((cell, task))
    return Plan(tasks, stored, stamps)


@dataclass
class Execution:
    """What a call of :func:`execute` did."""

    stored: dict[str, dict]
    submitted: int
    skipped: int
    failed: dict[str, str] = field(default_factory=dict)


#: Ray's switch between "a node reachable by others" and "this machine only": with it
#: off, a node given 127.0.0.1 keeps that address (else Ray swaps in the machine's
#: outward address) and its servers (GCS, raylet, workers) listen on loopback only.
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _is_loopback(address: str | None) -> bool:
    if address is None:
        return True
    host = address.removeprefix("ray://").rpartition(":")[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def loopback_only(ray) -> None:
    """Keep a Ray node on this machine to 127.0.0.1: the environment for the processes
    Ray starts, and Ray's own reading of it if Ray was imported before."""
    os.environ[LOOPBACK_ENV] = "0"
    ray._private.ray_constants.ENABLE_RAY_CLUSTER = False


#: Ray starts its workers at niceness 15 (``RAY_worker_niceness``) to keep the driver
#: responsive. A sweep's driver only waits; the workers are the work, and at 15 any
#: other busy process on the machine starves them: a two-cell flight sweep that takes
#: 6 s took 347 s beside two busy processes. Set the variable to keep Ray's default.
WORKER_NICENESS_ENV = "RAY_worker_niceness"


def init_local(ray, cpus: int | None = None) -> None:
    """Start a Ray for this process only: ``cpus`` CPUs (default: every core), bound
    to 127.0.0.1, no dashboard, the workers' output not echoed, the workers at the
    driver's own priority (:data:`WORKER_NICENESS_ENV`)."""
    loopback_only(ray)
    os.environ.setdefault(WORKER_NICENESS_ENV, "0")
    ray.init(
        num_cpus=cpus or os.cpu_count() or 1,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        _node_ip_address="127.0.0.1",
    )


def connect(address: str | None, cpus: int | None):
    """Ray, started here (address None) or joined; returns (ray, whether we started it).

    A head at 127.0.0.1/localhost is one started on this machine with
    ``--node-ip-address 127.0.0.1`` (docs/sweep.md): it is joined as a loopback node too."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    if address is None:
        init_local(ray, cpus)
    else:
        if _is_loopback(address):
            loopback_only(ray)
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    return ray, True


def execute(
    work: Plan,
    out: Path,
    address: str | None = None,
    cpus: int | None = None,
    on_done: Callable[[Cell, dict | None], None] | None = None,
    num_cpus: float = 1,
) -> Execution:
    """Run ``work``'s tasks on Ray, storing each result as it arrives.

    ``on_done(cell, data)`` is called per finished task (``data`` None for a failure);
    ``num_cpus`` is what Ray reserves for each task (how many run at once per node)."""
    stored = dict(work.stored)
    if not work.tasks:  # nothing to do: Ray is not even started
        return Execution(stored, 0, work.skipped)
    ray, started = connect(address, cpus)
    failed: dict[str, str] = {}
    try:
        remote = ray.remote(num_cpus=num_cpus, max_retries=1)(run_cell)
        pending = {remote.remote(task): cell for cell, task in work.tasks}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # one cell failing does not lose the others
                    failed[cell.id] = f"{cell.label}: {type(exc).__name__}: {exc}"
                    if on_done is not None:
                        on_done(cell, None)
                    continue
                data = write_cell(out, cell, work.stamps[cell.id], result, stored.get(cell.id))
                stored[cell.id] = data
                if on_done is not None:
                    on_done(cell, data)
    finally:
        if started:
            ray.shutdown()
    return Execution(stored, len(work.tasks), work.skipped, failed)


def execute_serial(work: Plan, out: Path) -> Execution:
    """The same cells one after the other in this process (benchmarks, no Ray)."""
    stored = dict(work.stored)
    for cell, task in work.tasks:
        result = run_cell(task)
        stored[cell.id] = write_cell(out, cell, work.stamps[cell.id], result, stored.get(cell.id))
    return Execution(stored, len(work.tasks), work.skipped)
