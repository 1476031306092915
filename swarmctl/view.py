"""The operator's views: a live terminal table (rich) and a JSON-lines event printer."""

from __future__ import annotations

import json
import sys
from typing import TextIO

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from swarmctl.fly.events import Event, FlightStatus

LEVEL_STYLE = {"info": "", "warning": "yellow", "error": "bold red"}


def _f(value: float | None, digits: int = 1) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


#: Rows the table shows at most; a larger swarm gets a count per state and these rows,
#: the vehicles that need the operator first (lost, taken over, waiting, farthest from
#: their slots).
MAX_ROWS = 30
#: States shown first, most urgent first.
URGENT = ("lost", "taken-over", "stale", "connecting")


def _priority(v) -> tuple:
    urgent = URGENT.index(v.state) if v.state in URGENT else len(URGENT)
    return (urgent, v.waiting is None, -(v.error or 0.0), v.slot)


def shown_rows(vehicles: list, most: int = MAX_ROWS) -> tuple[list, str | None]:
    """The vehicles to draw (all, in slot order, when they fit) and, for a larger swarm,
    a line counting every vehicle by state."""
    if len(vehicles) <= most:
        return vehicles, None
    counts: dict[str, int] = {}
    for v in vehicles:
        counts[v.state] = counts.get(v.state, 0) + 1
    by_state = ", ".join(f"{k} {counts[k]}" for k in sorted(counts, key=lambda k: (-counts[k], k)))
    rows = sorted(vehicles, key=_priority)[:most]
    return rows, f"{len(vehicles)} vehicles: {by_state}; the {most} that need you first:"


def state_text(v) -> str:
    """A vehicle's state cell: why it waits, or its state; "(spare)" for a spare that
    took a slot, and its rejoins so far (issue 24)."""
    if v.waiting is not None:
        return f"waiting: {v.waiting}"
    text = v.state
    if getattr(v, "spare", False) and v.state != "spare":
        text += " (spare)"
    if getattr(v, "rejoins", 0):
        text += f" · rejoined {v.rejoins}×"
    return text


def render(status: FlightStatus, events: list[Event]) -> Group:
    """The whole screen: a header line, a row per vehicle (at most :data:`MAX_ROWS`) and
    the latest events."""
    head = Text.assemble(
        (f"{status.mission}  ", "bold"),
        ("phase ", "dim"),
        (f"{status.phase}  ", "bold cyan"),
        ("t ", "dim"),
        f"{_f(status.t)} s  ",
        ("formation error ", "dim"),
        f"{_f(status.formation_error, 2)} m  ",
        ("min separation ", "dim"),
        f"{_f(status.min_separation, 2)} m",
    )
    table = Table(expand=False, box=None, pad_edge=False)
    left = ("ap", "state", "mode")
    for col in ("sys", "ap", "state", "mode", "arm", "link", "batt", "north", "east", "up", "err"):
        table.add_column(col, justify="left" if col in left else "right", no_wrap=True)
    rows, counted = shown_rows(status.vehicles)
    for v in rows:
        p = v.position or (None, None, None)
        style = "red" if v.state in ("lost", "taken-over") else ""
        table.add_row(
            str(v.id),
            v.autopilot,
            state_text(v),
            v.mode or "—",
            "yes" if v.armed else "no",
            f"{100 * v.link_quality:.0f} %",
            "—" if v.battery is None else f"{v.battery:.0f} %",
            _f(p[0]),
            _f(p[1]),
            _f(p[2]),
            _f(v.error, 2),
            style=style,
        )
    lines = [
        Text(
            f"{'' if e.t is None else f'{e.t:7.1f} '}{e.kind:<14} {e.message}",
            style=LEVEL_STYLE[e.level],
        )
        for e in events[-8:]
    ]
    parts = [head] if counted is None else [head, Text(counted, style="dim")]
    parts += [Text(line, style="dim") for line in interface_lines(status.interfaces)]
    return Group(*parts, table, Text(""), *lines)


def interface_lines(interfaces: dict[str, dict]) -> list[str]:
    """One line per plugged interface's report: its figures that say something (zero
    counters and empty values left out), numbers shortened."""
    out = []
    for name, figures in interfaces.items():
        shown = []
        for key, value in figures.items():
            if value is None or value == 0 or value == [] or value is False or value != value:
                continue  # (value != value: NaN)
            label = key.replace("_", " ")
            if value is True:
                shown.append(label)
                continue
            if isinstance(value, float):
                value = f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"
            elif isinstance(value, list):
                value = ", ".join(map(str, value))
            shown.append(f"{label} {value}")
        out.append(f"{name}: " + " · ".join(shown) if shown else f"{name}: —")
    return out


class TerminalView:
    """``with TerminalView(flight.status, bus):`` redraws four times a second."""

    def __init__(
        self, status: FlightStatus, events: list[Event], console: Console | None = None
    ) -> None:
        self.status = status
        self.events = events
        self.console = console or Console(stderr=False)
        self.live = Live(console=self.console, refresh_per_second=4, get_renderable=self._render)

    def _render(self) -> Group:
        return render(self.status, self.events)

    def __enter__(self) -> TerminalView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.live.__exit__(None, None, None)
        if not self.console.is_terminal:  # the last frame ends without a newline there
            self.console.line()


class JsonEvents:
    """One JSON object per event on ``stream`` (stdout), flushed at once, for scripts."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdout

    def __call__(self, event: Event) -> None:
        self.stream.write(json.dumps(event.to_dict(), default=_plain) + "\n")
        self.stream.flush()


def _plain(obj):
    try:
        return obj.tolist()
    except AttributeError:
        return str(obj)


def progress_bar(label_width: int, quiet: bool = False):
    """The bar of a long command (``compare``'s methods, ``sweep``'s cells): a label,
    the bar, done of total, elapsed; kept on screen at the end; nothing when ``quiet``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn(f"{{task.description:>{label_width}}}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        transient=False,
        disable=quiet,
    )
