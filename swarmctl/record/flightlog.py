"""The flight log: JSON Lines written as the flight goes, one object a line.

Every line is one JSON object whose first key is ``"type"``: a ``header`` first, then
``tick`` (one per control tick) and ``event`` lines in the order they happened, and a
``summary`` last when the flight ended cleanly. Each line is written and flushed at
once (``file.flush()``, no fsync), so a crash of the bridge loses at most the line it
was writing; :func:`read_flight_log` drops such a truncated last line and keeps every
complete one before it. The format is documented in ``docs/flight-log.md``.

The output is strict JSON: numpy arrays and scalars become lists and numbers, and NaN
or ±inf become ``null``, so ``jq``, pandas or any JSON parser can read it.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from swarmctl.control.frames import controller_frame

#: Version of the line format; a reader refuses a log of another version.
VERSION = 1

#: Keys every header carries (besides ``type``, ``version`` and ``started``).
HEADER_KEYS = (
    "mission",
    "method",
    "units",
    "sysids",
    "offsets",
    "tolerance",
    "origin",
    "obstacles",
)

_NAN3 = [math.nan] * 3


class FlightLogError(ValueError):
    """A flight log that cannot be read; names the file and (when known) the line."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")


def _default(o: Any) -> Any:
    """``json.dumps`` hook for what JSON does not know: numpy arrays and scalars, paths."""
    if isinstance(o, np.ndarray):
        if o.dtype.kind == "f":
            finite = np.isfinite(o)
            if finite.all():
                return o.tolist()
            out = np.where(finite, o, None).tolist()
            if o.ndim == 2:  # a vector with no value at all (a lost vehicle's) is null
                for i in np.flatnonzero(~finite.any(axis=1)):
                    out[i] = None
            return out
        if o.dtype.kind == "O":
            return [_clean(v) for v in o.tolist()]
        return o.tolist()
    if isinstance(o, np.generic):
        return _clean(o.item())
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, datetime):
        return o.isoformat()
    if isinstance(o, set | frozenset):
        return [_clean(v) for v in sorted(o)]
    raise TypeError(f"cannot write a {type(o).__name__} to the flight log")


def _clean(o: Any) -> Any:
    """``o`` with every non-finite float replaced by None, recursively (the slow path)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if o is None or isinstance(o, str | int | bool):
        return o
    return _clean(_default(o))


def dumps(record: dict[str, Any]) -> str:
    """One strict-JSON line (no newline) for ``record``; NaN and ±inf become null."""
    try:
        # Fast path: numpy arrays are cleaned in _default; a NaN that is a plain Python
        # float inside a list (rare) makes the encoder raise, and the slow path runs.
        return json.dumps(record, default=_default, allow_nan=False, separators=(",", ":"))
    except (ValueError, TypeError):
        return json.dumps(_clean(record), allow_nan=False, separators=(",", ":"))


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


class FlightLog:
    """Writes one flight's log to ``path`` (parent folders are created).

    The header line is written at once: ``header`` must hold the :data:`HEADER_KEYS`;
    ``started`` (ISO-8601 UTC) is added when missing and any other keys are kept. The
    file is opened for writing, so an existing log at ``path`` is replaced. Safe to use
    from several threads (each line is written under a lock).
    """

    def __init__(self, path: str | Path, header: dict[str, Any]) -> None:
        missing = [k for k in HEADER_KEYS if k not in header]
        if missing:
            raise ValueError(f"flight log header lacks {', '.join(missing)}")
        if "type" in header or "version" in header:
            raise ValueError("the header's 'type' and 'version' are set by FlightLog")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file = open(self.path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        started = header.get("started") or datetime.now(UTC).isoformat(timespec="milliseconds")
        self._write({"type": "header", "version": VERSION, **header, "started": started})

    @property
    def closed(self) -> bool:
        return self._file.closed

    def _write(self, record: dict[str, Any]) -> None:
        line = dumps(record) + "\n"
        with self._lock:
            if self._file.closed:
                raise ValueError(f"flight log {self.path} is closed")
            self._file.write(line)
            self._file.flush()

    def tick(self, **fields: Any) -> None:
        """One control tick (see docs/flight-log.md for the fields); ``wall`` defaults to now."""
        if "t" not in fields:
            raise TypeError("tick() needs t (vehicle seconds since control start)")
        record: dict[str, Any] = {"type": "tick"}
        for k, v in fields.items():
            record[k] = _finite_or_none(v)
        if "wall" not in record:
            record["wall"] = time.time()
        self._write(record)

    def event(
        self,
        kind: str,
        message: str,
        t: float | None = None,
        sysid: int | None = None,
        **extra: Any,
    ) -> None:
        """Something that happened: a phase change, a failsafe, a lost link, an error..."""
        record = {
            "type": "event",
            "t": _finite_or_none(t),
            "wall": extra.pop("wall", None) or time.time(),
            "kind": kind,
            "sysid": sysid,
            "message": message,
        }
        record.update(extra)
        self._write(record)

    def interfaces(self, t: float | None, figures: dict[str, dict[str, Any]]) -> None:
        """What the plugged interfaces report (``status.interfaces``), about once a second:
        the RTK corrections' age and rate, the ground-station forwarding counters."""
        self._write({"type": "interfaces", "t": _finite_or_none(t), "wall": time.time(), **figures})

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """End the log; ``summary`` (a clean end only) becomes its last line. Idempotent."""
        if self.closed:
            return
        if summary is not None:
            self._write({"type": "summary", **summary})
        with self._lock:
            self._file.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # An exception is not a clean end: it is logged as an event, and no summary.
        if exc is not None and not self.closed:
            self.event("exception", f"{exc_type.__name__}: {exc}")
        self.close()


@dataclass
class FlightRecord:
    """A flight log read back: the header, the events, the summary and the ticks as arrays.

    ``K`` ticks of ``n`` vehicles (``n`` = the header's sysids). Null becomes NaN (and
    ``ctrl_phase`` 0, ``phase`` "", ``active`` False for a vehicle without a position).
    """

    path: Path
    header: dict[str, Any]
    events: list[dict[str, Any]]
    summary: dict[str, Any] | None
    #: True when the last line was cut short (a crash mid-write) and was dropped.
    truncated: bool
    t: np.ndarray
    wall: np.ndarray
    x: np.ndarray
    v: np.ndarray
    leader: np.ndarray
    nominal: np.ndarray
    errors: np.ndarray
    formation_error: np.ndarray
    min_separation: np.ndarray
    ctrl_phase: np.ndarray
    phase: list[str]
    active: np.ndarray
    latency_ms: np.ndarray

    @property
    def n(self) -> int:
        return self.x.shape[1]

    @property
    def sysids(self) -> list[int]:
        return list(self.header.get("sysids", []))

    @property
    def dim(self) -> int:
        """The formation's frame: 2, [north, east]; 3, [north, east, up] (3D offsets)."""
        return header_dim(self.header)

    def __len__(self) -> int:
        return len(self.t)

    def hist(self) -> dict[str, np.ndarray]:
        """The ``hist`` dict of :mod:`swarmctl.plots` (as ``History.arrays()``), in the
        formation's frame.

        ``x`` and ``v`` are (north, east), or (north, east, up) for a 3D formation (``v``
        then climbs positive), ``phase`` is the control phase (1 or 2). NaN samples are
        left in: :func:`swarmctl.record.plot_flight.plot_history` cleans them for the
        figures.
        """
        d = self.dim
        v = controller_frame(self.v, d)
        return {
            "t": self.t.copy(),
            "x": self.x[..., :d].copy(),
            "v": v.copy(),
            "leader": self.leader.copy(),
            "nominal": self.nominal.copy(),
            "phase": self.ctrl_phase.copy(),
            "errors": self.errors.copy(),
        }


def header_dim(header: dict[str, Any]) -> int:
    """3 when the header's slot offsets are [north, east, up], else 2."""
    off = header.get("offsets") or [[0.0, 0.0]]
    return 3 if len(off[0]) == 3 else 2


def _parse(raw: bytes) -> dict[str, Any] | None:
    """The object on one line, or None when it is not one (corrupt or cut short)."""
    try:
        obj = json.loads(raw)
    except ValueError:  # JSONDecodeError and UnicodeDecodeError
        return None
    return obj if isinstance(obj, dict) and isinstance(obj.get("type"), str) else None


def _float(v: Any) -> float:
    return math.nan if v is None else float(v)


def read_flight_log(path: str | Path) -> FlightRecord:
    """Read a flight log written by :class:`FlightLog` (or cut short by a crash).

    A last line that is cut short or corrupt (a crash mid-write) is dropped and
    ``truncated`` is set; a corrupt line before it raises :class:`FlightLogError`
    naming the file and the line number, as does a missing header or a tick whose
    vehicle count differs from the header's.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FlightLogError(path, f"cannot read: {exc.strerror}") from None
    lines = [(k + 1, raw) for k, raw in enumerate(data.split(b"\n")) if raw.strip()]
    truncated = False
    records: list[tuple[int, dict[str, Any]]] = []
    for pos, (lineno, raw) in enumerate(lines):
        obj = _parse(raw)
        if obj is None:
            if pos == len(lines) - 1:
                truncated = True
                break
            raise FlightLogError(path, "corrupt line (not a JSON object with a 'type')", lineno)
        records.append((lineno, obj))

    if not records or records[0][1]["type"] != "header":
        if not records:
            raise FlightLogError(path, "no header: empty, or cut short before the header")
        raise FlightLogError(path, "the first line is not a header", records[0][0])
    header = records[0][1]
    if header.get("version") != VERSION:
        raise FlightLogError(
            path, f"version {header.get('version')!r}; this reader reads {VERSION}", 1
        )

    ticks: list[tuple[int, dict[str, Any]]] = []
    events: list[dict[str, Any]] = []
    summary = None
    for lineno, obj in records[1:]:
        kind = obj["type"]
        if kind == "tick":
            ticks.append((lineno, obj))
        elif kind == "event":
            events.append(obj)
        elif kind == "summary":
            summary = obj
        # Unknown types are skipped: a newer writer may add some.

    if "sysids" in header:
        n = len(header["sysids"])
    else:
        n = next((len(o["x"]) for _, o in ticks if o.get("x") is not None), 0)
    return _arrays(path, header, events, summary, truncated, ticks, n, header_dim(header))


def _vectors(
    path: Path, lineno: int, values: Any, n: int, width: int, key: str
) -> list[list[float]]:
    if values is None:
        return [[math.nan] * width] * n
    if len(values) != n:
        raise FlightLogError(path, f"'{key}' has {len(values)} entries for {n} vehicles", lineno)
    nan = _NAN3[:width]
    return [nan if p is None else p for p in values]


def _array(path: Path, ticks: list, rows: list, shape: tuple[int, ...], key: str) -> np.ndarray:
    try:
        return np.array(rows, dtype=float).reshape(shape)
    except (ValueError, TypeError):
        pass
    # Find the line that does not fit, to name it.
    for (lineno, _), row in zip(ticks, rows, strict=True):
        try:
            np.array(row, dtype=float).reshape(shape[1:])
        except (ValueError, TypeError):
            raise FlightLogError(path, f"'{key}' is not shaped {shape[1:]}", lineno) from None
    raise FlightLogError(path, f"'{key}' cannot be read as numbers")


_SCALARS = ("t", "wall", "formation_error", "min_separation", "latency_ms")


def _tick_row(path: Path, lineno: int, o: dict[str, Any], n: int, d: int = 2) -> tuple:
    """One tick's values, nulls filled, sizes checked against ``n`` vehicles."""
    scalars = [_float(o.get(k)) for k in _SCALARS]
    x = o.get("x")
    err = o.get("errors")
    if err is not None and len(err) != n:
        raise FlightLogError(path, f"'errors' has {len(err)} entries for {n} vehicles", lineno)
    act = o.get("active")
    if act is None:  # not written: a vehicle with a position is active
        act = [p is not None for p in x] if x is not None else [False] * n
    elif len(act) != n:
        raise FlightLogError(path, f"'active' has {len(act)} entries for {n} vehicles", lineno)
    cp = o.get("ctrl_phase")
    return (
        scalars,
        _vectors(path, lineno, x, n, 3, "x"),
        _vectors(path, lineno, o.get("v"), n, 3, "v"),
        _NAN3[:d] if o.get("leader") is None else o["leader"],
        _NAN3[:d] if o.get("nominal") is None else o["nominal"],
        [math.nan] * n if err is None else err,
        [bool(a) for a in act],
        0 if cp is None else int(cp),
        str(o.get("phase") or ""),
    )


def _arrays(
    path: Path,
    header: dict[str, Any],
    events: list[dict[str, Any]],
    summary: dict[str, Any] | None,
    truncated: bool,
    ticks: list[tuple[int, dict[str, Any]]],
    n: int,
    d: int = 2,
) -> FlightRecord:
    rows = []
    for lineno, o in ticks:
        try:
            rows.append(_tick_row(path, lineno, o, n, d))
        except FlightLogError:
            raise
        except (TypeError, ValueError) as exc:
            raise FlightLogError(path, f"tick not readable: {exc}", lineno) from None
    K = len(rows)
    cols = list(zip(*rows, strict=True)) if rows else [[] for _ in range(9)]
    scalars, xs, vs, leaders, nominals, errors, actives, ctrl_phase, phase = cols
    sc = np.array(scalars, dtype=float).reshape(K, len(_SCALARS))
    return FlightRecord(
        path=path,
        header=header,
        events=events,
        summary=summary,
        truncated=truncated,
        t=sc[:, 0].copy(),
        wall=sc[:, 1].copy(),
        x=_array(path, ticks, xs, (K, n, 3), "x"),
        v=_array(path, ticks, vs, (K, n, 3), "v"),
        leader=_array(path, ticks, leaders, (K, d), "leader"),
        nominal=_array(path, ticks, nominals, (K, d), "nominal"),
        errors=_array(path, ticks, errors, (K, n), "errors"),
        formation_error=sc[:, 2].copy(),
        min_separation=sc[:, 3].copy(),
        ctrl_phase=np.array(ctrl_phase, dtype=int).reshape(K),
        phase=list(phase),
        active=np.array(actives, dtype=bool).reshape(K, n),
        latency_ms=sc[:, 4].copy(),
    )
