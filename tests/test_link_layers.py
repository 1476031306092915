"""Who may import whom, for the link, the simulator and the control core (issue 22,
items 3 and 5): the link names the velocity loop's figures without the tracking law,
and the simulator imports nothing of the flight."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _imports(path: Path) -> set[str]:
    """Every module a file imports (absolute names, as written)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_the_link_loads_without_the_tracking_law() -> None:
    """link/dialects.py fills VelocityLoop from control/loop.py, a standard-library leaf;
    control/tracking.py (and the control core's numpy code) stays out of the link."""
    code = (
        "import sys, swarmctl.link.dialects, swarmctl.link.connection;"
        "print(sorted(m for m in sys.modules if m.startswith('swarmctl.control')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.split() == ["['swarmctl.control',", "'swarmctl.control.loop']"]


def test_the_velocity_loop_is_one_type() -> None:
    from swarmctl.control import loop, tracking
    from swarmctl.link.dialects import Px4

    assert tracking.VelocityLoop is loop.VelocityLoop
    assert isinstance(Px4.velocity_loop, loop.VelocityLoop)


def test_control_and_sim_import_nothing_of_the_flight_or_the_link() -> None:
    for package, banned in (
        ("control", ("swarmctl.fly", "swarmctl.link", "swarmctl.sim")),
        ("sim", ("swarmctl.fly", "swarmctl.link")),
    ):
        for path in sorted((ROOT / "swarmctl" / package).glob("*.py")):
            bad = [m for m in _imports(path) if m.startswith(banned)]
            assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
