"""Who may import whom: the layer map of ``docs/architecture.md``, checked from the code.

Every ``import`` and ``from ... import`` of every module, including those inside
functions (a lazy import is still a dependency), is read with ``ast``; a module of a
layer may import only the layers its row allows. A new arrow means the map changes
first, in the doc and here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Layer (a package or module of swarmctl, or the stand-in) → what it may import.
ALLOWED: dict[str, set[str]] = {
    "swarmctl.timebase": set(),
    "swarmctl.simtime": set(),
    "swarmctl.control": {"swarmctl.control"},
    "swarmctl.mission": {"swarmctl.mission", "swarmctl.control", "swarmctl.link"},
    "swarmctl.link": {"swarmctl.link", "swarmctl.control.loop", "swarmctl.timebase"},
    "swarmctl.record": {"swarmctl.record", "swarmctl.control", "swarmctl.mission", "swarmctl.plots"},
    "swarmctl.fly": {
        "swarmctl.fly", "swarmctl.control", "swarmctl.link", "swarmctl.mission",
        "swarmctl.record", "swarmctl.timebase",
    },
    "swarmctl.sim": {"swarmctl.sim", "swarmctl.control", "swarmctl.mission"},
    "swarmctl.standin": {"swarmctl.mission", "swarmctl.sim", "swarmctl_sitl"},
    "swarmctl.plots": {"swarmctl.control"},
    "swarmctl_sitl": {"swarmctl_sitl", "swarmctl.link.codec"},
}  # fmt: skip
INTERFACE_BASE = {
    "swarmctl.fly", "swarmctl.link", "swarmctl.mission", "swarmctl.control",
    "swarmctl.record", "swarmctl.timebase",
}  # fmt: skip
for _name in ("view", "mqtt", "dashboard", "gcs", "rtk"):
    ALLOWED[f"swarmctl.{_name}"] = INTERFACE_BASE | {f"swarmctl.{_name}"}
#: Above every other layer: they may import anything.
TOP = {"swarmctl.sweep", "swarmctl.cli", "swarmctl.__main__", "swarmctl"}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "sitl":
        parts[0] = "swarmctl_sitl"
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """Every swarmctl module ``path`` imports, as absolute dotted names."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # ``from swarmctl.link import codec`` is swarmctl.link.codec (a name that is
            # an attribute, not a module, only makes the name longer: the same layer).
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return {m for m in out if m.split(".")[0] in ("swarmctl", "swarmctl_sitl")}


def layer_of(module: str) -> str | None:
    """The longest key of ALLOWED (or TOP) that ``module`` is, or is inside."""
    best = None
    for layer in [*ALLOWED, *TOP]:
        inside = module == layer or module.startswith(layer + ".")
        if inside and (best is None or len(layer) > len(best)):
            best = layer
    return best


def within(module: str, allowed: set[str]) -> bool:
    return module in ("swarmctl", "swarmctl_sitl") or any(
        module == a or module.startswith(a + ".") for a in allowed
    )


SOURCES = sorted([*(ROOT / "swarmctl").rglob("*.py"), *(ROOT / "sitl").rglob("*.py")])


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_each_module_imports_only_the_layers_below_it(path: Path) -> None:
    me = module_name(path)
    layer = layer_of(me)
    assert layer is not None, f"{me} is in no layer of docs/architecture.md"
    if layer in TOP:
        return
    bad = sorted(m for m in imports(path) if not within(m, ALLOWED[layer]))
    assert not bad, f"{me} ({layer}) imports {bad}: docs/architecture.md does not allow it"


def test_the_flight_imports_no_interface_simulator_or_stand_in() -> None:
    """Issue 22's rule, said plainly (the table above implies it)."""
    banned = ("swarmctl.sim", "swarmctl.standin", "swarmctl_sitl", "swarmctl.view",
              "swarmctl.mqtt", "swarmctl.dashboard", "swarmctl.gcs", "swarmctl.rtk",
              "swarmctl.sweep", "swarmctl.cli")  # fmt: skip
    for path in sorted((ROOT / "swarmctl" / "fly").glob("*.py")):
        bad = [m for m in imports(path) if m.startswith(banned)]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_map_names_a_layer_that_exists() -> None:
    for layer in ALLOWED:
        top, _, rest = layer.partition(".")
        base = ROOT / ("sitl" if top == "swarmctl_sitl" else "swarmctl")
        target = base / rest.replace(".", "/") if rest else base
        assert target.is_dir() or target.with_suffix(".py").exists(), layer
