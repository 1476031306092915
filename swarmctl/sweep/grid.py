"""The grid of a sweep: ``--param PATH=V1,V2,...`` options, the mission of each cell,
cell ids and per-cell seeds.

Pure functions (no Ray, no files): what a sweep computes is decided here, so that it
can be tested, and reproduced by ``swarmctl compare``, without a cluster.

* A **path** is dotted field names into the mission as written in YAML
  (``limits.s_max``, ``switch.lambda``, ``formation.rows``; a list item as
  ``obstacles[0].radius``). It must name a field of the schema: a misspelt path is a
  :class:`MissionError` naming it and the fields that do exist there.
* A **value** is a YAML scalar (``0.1``, ``3``, ``true``, ``mapf``), or a YAML flow
  list or mapping (``[0, 0]``); commas inside brackets do not split values.
* A **cell** is one value per path. It is keyed by its ``(path, value)`` pairs sorted
  by path, with the values as the validated mission holds them (``s_max=1`` and
  ``s_max=1.0`` are the same cell): its id and its seed depend on nothing else, so they
  do not change when the ``--param`` options are reordered or given more values.
* The **seed** of a cell is ``SeedSequence([seed, *sha256(cell key) as 8 words])``'s
  first 32-bit word: independent streams for different cells, and an integer small
  enough to pass to ``swarmctl compare --seed`` (and to survive a spreadsheet).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel

from swarmctl.mission.load import MissionError, parse_mission
from swarmctl.mission.schema import Mission, simulation_errors

#: Characters of the hex sha256 of a cell key used as its id (and file name).
CELL_ID_LENGTH = 16


@dataclass(frozen=True)
class Param:
    """One ``--param``: a dotted path into the mission and the values it takes."""

    path: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its values (sorted by path), its id and its seed."""

    values: tuple[tuple[str, Any], ...]
    id: str
    seed: int
    #: The cell's whole mission as a mapping (the base mission with the cell's values).
    mission: dict

    @property
    def label(self) -> str:
        return ", ".join(f"{p}={_text(v)}" for p, v in self.values)


def _text(value: Any) -> str:
    return json.dumps(value) if not isinstance(value, str) else value


def split_values(text: str) -> list[str]:
    """``"0.1,0.2"`` → ``["0.1", "0.2"]``; commas inside ``[]``/``{}``/quotes stay."""
    out, depth, quote, start = [], 0, "", 0
    for k, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(text[start:k])
            start = k + 1
    out.append(text[start:])
    return [v.strip() for v in out]


def parse_param(text: str) -> Param:
    """``"limits.s_max=0.1,0.2"`` → ``Param("limits.s_max", (0.1, 0.2))``.

    Raises ValueError (for argparse to report) on a malformed option."""
    path, sep, rest = text.partition("=")
    path = path.strip()
    if not sep or not path:
        raise ValueError(f"expected PATH=V1,V2,... (got {text!r})")
    values = []
    for raw in split_values(rest):
        if raw == "":
            raise ValueError(f"{path}: empty value in {rest!r}")
        try:
            values.append(yaml.safe_load(raw))
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: {raw!r} is not a YAML value ({exc})") from None
    return Param(path, tuple(values))


def merge_params(params: Sequence[Param]) -> list[Param]:
    """One ``Param`` per path (a path given twice gets the values of both, in order,
    without repeats); sorted by path, the order cells are keyed in."""
    merged: dict[str, list] = {}
    for p in params:
        seen = merged.setdefault(p.path, [])
        for v in p.values:
            if v not in seen:
                seen.append(v)
    return [Param(path, tuple(merged[path])) for path in sorted(merged)]


# --- paths into the mission schema ---------------------------------------------------


def _split_path(path: str) -> list[tuple[str, int | None]]:
    """``"obstacles[0].radius"`` → ``[("obstacles", 0), ("radius", None)]``."""
    parts = []
    for seg in path.split("."):
        name, _, index = seg.partition("[")
        if index:
            if not index.endswith("]") or not index[:-1].isdigit():
                raise ValueError(f"'{seg}' is not NAME or NAME[INDEX]")
            parts.append((name, int(index[:-1])))
        else:
            parts.append((name, None))
        if not name:
            raise ValueError("empty field name")
    return parts


def _unwrap(annotation: Any) -> Any:
    """Strip ``Annotated`` and ``| None`` off a field's annotation."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            annotation = typing.get_args(annotation)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation
            annotation = args[0]
        else:
            return annotation


def _models(annotation: Any) -> list[type[BaseModel]]:
    """The section models an annotation may hold (several for a tagged union)."""
    annotation = _unwrap(annotation)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return [m for a in typing.get_args(annotation) for m in _models(a)]
    return []


def _field_names(model: type[BaseModel]) -> dict[str, str]:
    """YAML key → attribute name (``"lambda"`` → ``"lam"``)."""
    return {(f.alias or name): name for name, f in model.model_fields.items()}


def check_path(mission: Mission, path: str) -> list[tuple[str, str]]:
    """Problems with ``path`` as a field of ``mission`` (empty if it names one).

    Each problem is ``(path, message)``, the form of :class:`MissionError`, and names
    the fields that exist where the path went wrong."""
    try:
        parts = _split_path(path)
    except ValueError as exc:
        return [(path, f"not a dotted field path: {exc}")]
    model: type[BaseModel] = Mission
    node: Any = mission
    where = ""
    for k, (name, index) in enumerate(parts):
        fields = _field_names(model)
        section = where or "the mission"
        if name not in fields:
            known = ", ".join(sorted(fields))
            return [(path, f"{section} has no field '{name}'; its fields: {known}")]
        attr = fields[name]
        annotation = model.model_fields[attr].annotation
        node = getattr(node, attr, None) if node is not None else None
        where = f"{where}.{name}" if where else name
        if index is not None:
            inner = _unwrap(annotation)
            if typing.get_origin(inner) is not list:
                return [(path, f"{where} is not a list; it takes no [{index}]")]
            annotation = typing.get_args(inner)[0]
            size = len(node) if isinstance(node, list) else 0
            if index >= size:
                return [(path, f"{where} has {size} items; no [{index}]")]
            node = node[index]
            where += f"[{index}]"
        if k == len(parts) - 1:
            return []
        models = _models(annotation)
        if node is not None and isinstance(node, BaseModel):
            models = [type(node)]
        if len(models) != 1:
            if not models:
                return [
                    (
                        path,
                        f"{where} is a value, not a section: it has no field '{parts[k + 1][0]}'",
                    )
                ]
            return [(path, f"{where} can be one of several sections; give an item, {where}[0]")]
        model = models[0]
    return []


def _set(data: dict, path: str, value: Any) -> None:
    """Set ``path`` in the mission mapping ``data``, making the missing sections."""
    parts = _split_path(path)
    node: Any = data
    for k, (name, index) in enumerate(parts):
        last = k == len(parts) - 1
        if index is None:
            if last:
                node[name] = value
            else:
                if not isinstance(node.get(name), dict):
                    node[name] = {}
                node = node[name]
        else:
            items = node[name]
            if last:
                items[index] = value
            else:
                node = items[index]


def _get(data: dict, path: str) -> Any:
    node: Any = data
    for name, index in _split_path(path):
        node = node.get(name) if isinstance(node, dict) else None
        if index is not None:
            node = node[index] if isinstance(node, list) and index < len(node) else None
    return node


def mission_data(mission: Mission) -> dict:
    """The mission as the mapping it was read from (YAML keys, only the fields set)."""
    return mission.model_dump(mode="json", by_alias=True, exclude_unset=True)


def check_params(mission: Mission, params: Sequence[Param], path: str | Path) -> None:
    """Raise :class:`MissionError` for every ``--param`` path the mission lacks."""
    problems = [p for param in params for p in check_path(mission, param.path)]
    empty = [(param.path, "no values given") for param in params if not param.values]
    if problems or empty:
        raise MissionError(path, problems + empty)


# --- cells ----------------------------------------------------------------------------


def cell_key(values: Sequence[tuple[str, Any]]) -> str:
    """The canonical text of a cell: its ``[path, value]`` pairs sorted by path, as
    compact JSON with sorted keys."""
    pairs = sorted([p, v] for p, v in values)
    return json.dumps(pairs, sort_keys=True, separators=(",", ":"), allow_nan=False)


def cell_id(values: Sequence[tuple[str, Any]]) -> str:
    """A short stable name of the cell (the first hex digits of its key's sha256)."""
    return hashlib.sha256(cell_key(values).encode()).hexdigest()[:CELL_ID_LENGTH]


def cell_seed(seed: int, values: Sequence[tuple[str, Any]]) -> int:
    """The cell's seed: from ``seed`` and the cell's key only (see the module doc)."""
    if seed < 0:
        raise ValueError(f"the seed must be non-negative (got {seed})")
    digest = hashlib.sha256(cell_key(values).encode()).digest()
    words = np.frombuffer(digest, dtype="<u4").tolist()
    return int(np.random.SeedSequence([seed, *words]).generate_state(1, np.uint32)[0])


#: What a cell's mission must satisfy beyond the schema: ``(field, problem)`` pairs.
Check = Callable[[Mission], list[tuple[str, str]]]


def cell_mission(
    base: dict,
    values: Sequence[tuple[str, Any]],
    path: str | Path,
    check: Check = simulation_errors,
) -> tuple[Mission, dict]:
    """The validated mission of a cell, and its mapping with the values as validated.

    A value the schema refuses is a :class:`MissionError` from the usual validation
    (file, field, problem), the message saying which cell it was."""
    data = json.loads(json.dumps(base))  # a deep copy of plain data
    for p, v in values:
        _set(data, p, v)
    label = ", ".join(f"{p}={_text(v)}" for p, v in values)
    try:
        mission = parse_mission(data, path)
        problems = check(mission)
    except MissionError as exc:
        problems = exc.problems
    if problems:
        raise MissionError(path, [(f, f"{m} (in the sweep cell {label})") for f, m in problems])
    return mission, mission_data(mission)


def build_grid(
    mission: Mission,
    params: Sequence[Param],
    seed: int,
    path: str | Path,
    check: Check = simulation_errors,
) -> list[Cell]:
    """Every cell of the Cartesian grid of ``params`` over ``mission``, validated (the
    schema, then ``check``: the simulator's needs by default; a flight sweep's are the
    flight's, ``prepare_flight``).

    Cells come in the order of the grid (the last path varying fastest); problems of
    every cell are reported together, before anything runs."""
    params = merge_params(params)
    check_params(mission, params, path)
    base = mission_data(mission)
    cells, problems = [], []
    for combo in itertools.product(*(p.values for p in params)):
        raw = list(zip((p.path for p in params), combo, strict=True))
        try:
            _, data = cell_mission(base, raw, path, check)
        except MissionError as exc:
            problems += exc.problems
            continue
        # The values as the mission holds them: 1 and 1.0 for a float field are one cell.
        values = tuple((p, _get(data, p)) for p, _ in raw)
        cells.append(Cell(values, cell_id(values), cell_seed(seed, values), data))
    if problems:
        raise MissionError(path, problems)
    ids = {}
    for c in cells:
        if c.id in ids:  # two spellings of one value (0.1 and 1e-1): one cell
            raise MissionError(
                path, [(c.values[0][0], f"cells {ids[c.id]} and {c.label} are the same")]
            )
        ids[c.id] = c.label
    return cells


def mission_digest(data: dict) -> str:
    """sha256 of a mission mapping (canonical JSON): what a cell's results belong to."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
