"""The packages' dependencies point one way (docs/architecture.md, "Packages").

A robot that embeds :class:`robot_client.RobotClient` must not drag in the coordinator daemon's
package, nor the daemon the robot's; what both need lives in :mod:`connection` (sessions),
:mod:`files` (map and plan files, the event log) and :mod:`shared` (the pure core).  These tests
read every module's syntax tree, so an import anywhere in a module counts: at the top, inside a
function, under ``TYPE_CHECKING``, or a literal ``importlib.import_module("...")``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def imported_modules(path: Path, package: str | None = None) -> set[str]:
    """Every module ``path`` imports, as absolute dotted names (relative imports resolved
    against ``package``, by default the one the file is in)."""
    if package is None:
        package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)  # "from shared import protocol"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str) and _is_dynamic_import(node.func):
            names.add(node.args[0].value)
    return names


def _is_dynamic_import(func: ast.expr) -> bool:
    return (isinstance(func, ast.Name) and func.id in ("__import__", "import_module")) or \
        (isinstance(func, ast.Attribute) and func.attr == "import_module")


def modules_of(package: str) -> list[Path]:
    paths = sorted((REPO / package).rglob("*.py"))
    assert paths, f"no modules found in {package}/"
    return paths


def offending_imports(package: str, forbidden: tuple[str, ...]) -> list[str]:
    """``file: module`` for every import in ``package`` of a module under one of ``forbidden``."""
    found = []
    for path in modules_of(package):
        for name in sorted(imported_modules(path)):
            if any(name == top or name.startswith(top + ".") for top in forbidden):
                found.append(f"{path.relative_to(REPO)}: {name}")
    return found


RULES = [
    # (package, the top-level packages it must not import, why)
    ("robot_client", ("coordinator",), "a robot embedding RobotClient must not need the daemon's package"),
    ("coordinator", ("robot_client",), "the daemon must not need the robots' package"),
    ("connection", ("coordinator", "robot_client", "files", "bench"), "both sides import it; it imports neither"),
    ("files", ("coordinator", "robot_client", "connection", "bench", "zenoh"),
     "both sides import it; it imports neither, and has no network"),
    ("shared", ("coordinator", "robot_client", "connection", "files", "bench", "zenoh"),
     "the core is pure: no I/O, no Zenoh"),
]


@pytest.mark.parametrize("package, forbidden, why", RULES, ids=[rule[0] for rule in RULES])
def test_package_imports_point_one_way(package: str, forbidden: tuple[str, ...], why: str) -> None:
    assert offending_imports(package, forbidden) == [], why


def test_the_import_reader_sees_every_kind_of_import(tmp_path: Path) -> None:
    """The rules above would pass vacuously if the reader missed imports; here it must find each kind."""
    source = tmp_path / "sample.py"
    source.write_text(
        "import zenoh\n"
        "from shared import protocol\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from coordinator.daemon import Daemon\n"
        "def later():\n"
        "    from robot_client.follower import PlanFollower\n"
        "    import importlib\n"
        "    from .driver import Driver\n"
        "    return importlib.import_module('files.maps')\n")
    names = imported_modules(source, package="robot_client")
    assert {"zenoh", "shared.protocol", "coordinator.daemon", "robot_client.follower", "robot_client.driver",
            "files.maps"} <= names
    # and on the real tree: robot_client's client imports its follower, the daemon its store
    assert "robot_client.follower" in imported_modules(REPO / "robot_client" / "client.py")
    assert "coordinator.store" in imported_modules(REPO / "coordinator" / "daemon.py")


@pytest.mark.parametrize("side, modules, other", [
    ("robot_client", ["robot_client", "robot_client.swarm", "robot_client.swarm_state"], "coordinator"),
    ("coordinator", ["coordinator.daemon", "coordinator.dispatcher", "coordinator.live_audit", "coordinator.watch",
                     "coordinator.store", "coordinator.local_fleet"], "robot_client"),
])
def test_importing_one_side_loads_nothing_of_the_other(side: str, modules: list[str], other: str) -> None:
    """The same rule as loaded in a fresh interpreter: nothing pulls the other side in on the way
    (through ``files``, ``connection`` or ``shared``)."""
    script = "import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules) + \
        f"print(sorted(m for m in sys.modules if m == {other!r} or m.startswith({other + '.'!r})))"
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", f"importing {side} loaded {result.stdout.strip()}"
