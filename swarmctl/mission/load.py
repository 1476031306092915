"""Reading a mission file, with errors that name the file, the field and the problem."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from swarmctl.mission.schema import Mission, consistency_errors


class MissionError(ValueError):
    """A mission file that cannot be used. ``problems`` lists ``(field, message)`` pairs."""

    def __init__(self, path: str | Path, problems: list[tuple[str, str]]) -> None:
        self.path = str(path)
        self.problems = problems
        lines = [f"{self.path}: {field}: {message}" for field, message in problems]
        super().__init__("\n".join(lines))


def _field_path(loc: tuple) -> str:
    """``('obstacles', 0, 'circle', 'radius')`` → ``obstacles[0].radius``.

    Pydantic puts the chosen variant of a tagged union (the obstacle ``type``) in the
    location; the user never wrote it, so it is left out.
    """
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("circle", "sphere", "ball", "box", "polygon", "prism"):
            continue
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _message(err: dict) -> str:
    msg = err["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        msg = msg.removeprefix(prefix)
    if err["type"] == "extra_forbidden":
        msg = "unknown field (misspelt?)"
    elif err["type"] == "missing":
        msg = "required field is missing"
    if "input" in err and err["type"] not in ("missing", "extra_forbidden", "value_error"):
        shown = repr(err["input"])
        msg += f" (got {shown[:60]})"
    return msg


def parse_mission(data: object, path: str | Path = "<mission>") -> Mission:
    """Validate already-parsed YAML data."""
    if not isinstance(data, dict):
        raise MissionError(path, [("(top level)", "expected a mapping of sections")])
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        problems = [(_field_path(e["loc"]), _message(e)) for e in exc.errors()]
        raise MissionError(path, problems) from None
    problems = consistency_errors(mission)
    if problems:
        raise MissionError(path, problems)
    return mission


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; raises :class:`MissionError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionError(p, [("(file)", f"cannot read: {exc.strerror}")]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        problem = getattr(exc, "problem", None) or str(exc)
        raise MissionError(p, [(where, f"YAML syntax error: {problem}")]) from None
    return parse_mission(data, p)
