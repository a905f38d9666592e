"""The packages' dependencies point one way (docs/architecture.md, "Packages").

A robot that embeds :class:`chronofleet.robot_client.RobotClient` must not drag in the coordinator
daemon's package, nor the daemon the robot's; what both need lives in :mod:`chronofleet.connection`
(sessions), :mod:`chronofleet.files` (map and plan files, the event log) and :mod:`chronofleet.shared`
(the pure core).  And all of it is one package, ``chronofleet``: no generic top-level names.  These tests
read every module's syntax tree, so an import anywhere in a module counts: at the top, inside a
function, under ``TYPE_CHECKING``, or a literal ``importlib.import_module("...")``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def imported_modules(path: Path, package: str | None = None) -> set[str]:
    """Every module ``path`` imports, as absolute dotted names (relative imports resolved
    against ``package``, by default the one the file is in)."""
    if package is None:
        package = ".".join(("chronofleet",) + path.relative_to(REPO).with_suffix("").parts[:-1])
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
            names.update(f"{module}.{alias.name}" for alias in node.names)  # "from chronofleet.shared import protocol"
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
    """``file: module`` for every import in folder ``package`` of a module under one of ``forbidden``
    (``chronofleet.``-names, e.g. ``chronofleet.coordinator``, or outside ones such as ``zenoh``)."""
    found = []
    for path in modules_of(package):
        for name in sorted(imported_modules(path)):
            if any(name == top or name.startswith(top + ".") for top in forbidden):
                found.append(f"{path.relative_to(REPO)}: {name}")
    return found


OURS = ("shared", "connection", "files", "coordinator", "robot_client", "bench")
"""The folders that are chronofleet's subpackages."""


def ours(*folders: str) -> tuple[str, ...]:
    return tuple(f"chronofleet.{folder}" for folder in folders)


RULES = [
    # (folder, the modules it must not import, why)
    ("robot_client", ours("coordinator"), "a robot embedding RobotClient must not need the daemon's package"),
    ("coordinator", ours("robot_client"), "the daemon must not need the robots' package"),
    ("connection", ours("coordinator", "robot_client", "files", "bench"), "both sides import it; it imports neither"),
    ("files", ours("coordinator", "robot_client", "connection", "bench") + ("zenoh",),
     "both sides import it; it imports neither, and has no network"),
    ("shared", ours("coordinator", "robot_client", "connection", "files", "bench") + ("zenoh",),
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
        "from chronofleet.shared import protocol\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from chronofleet.coordinator.daemon import Daemon\n"
        "def later():\n"
        "    from chronofleet.robot_client.follower import PlanFollower\n"
        "    import importlib\n"
        "    from .driver import Driver\n"
        "    return importlib.import_module('chronofleet.files.maps')\n")
    names = imported_modules(source, package="chronofleet.robot_client")
    assert {"zenoh", "chronofleet.shared.protocol", "chronofleet.coordinator.daemon",
            "chronofleet.robot_client.follower", "chronofleet.robot_client.driver", "chronofleet.files.maps"} <= names
    # and on the real tree: robot_client's client imports its follower, the daemon its store
    assert "chronofleet.robot_client.follower" in imported_modules(REPO / "robot_client" / "client.py")
    assert "chronofleet.coordinator.store" in imported_modules(REPO / "coordinator" / "daemon.py")


@pytest.mark.parametrize("side, modules, other", [
    ("robot_client", ["chronofleet.robot_client", "chronofleet.robot_client.swarm",
                      "chronofleet.robot_client.swarm_state"], "chronofleet.coordinator"),
    ("coordinator", ["chronofleet.coordinator.daemon", "chronofleet.coordinator.dispatcher",
                     "chronofleet.coordinator.live_audit", "chronofleet.coordinator.watch",
                     "chronofleet.coordinator.store", "chronofleet.coordinator.local_fleet"], "chronofleet.robot_client"),
])
def test_importing_one_side_loads_nothing_of_the_other(side: str, modules: list[str], other: str) -> None:
    """The same rule as loaded in a fresh interpreter: nothing pulls the other side in on the way
    (through ``files``, ``connection`` or ``shared``)."""
    script = "import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules) + \
        f"print(sorted(m for m in sys.modules if m == {other!r} or m.startswith({other + '.'!r})))"
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", f"importing {side} loaded {result.stdout.strip()}"


def test_every_import_of_our_code_names_the_chronofleet_package() -> None:
    """``import shared`` works from the checkout's root by accident (the folder is on the path) and
    would load a second copy of every module beside ``chronofleet.shared``, with classes that are
    not the same classes.  Nothing may import our folders by their bare names."""
    found = []
    for folder in OURS + ("tests",):
        for path in sorted((REPO / folder).rglob("*.py")):
            for name in sorted(imported_modules(path)):
                if name.split(".")[0] in OURS:
                    found.append(f"{path.relative_to(REPO)}: {name}")
    assert found == []


def test_the_distribution_lists_every_package_folder_and_ships_the_maps() -> None:
    """pyproject.toml lists the packages by hand (the root is mapped to ``chronofleet``); a new
    package folder missing from the list would be absent from an installed wheel."""
    settings = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert settings["package-dir"] == {"chronofleet": "."}
    folders = {"chronofleet"} | {
        "chronofleet." + ".".join(init.parent.relative_to(REPO).parts)
        for folder in OURS for init in (REPO / folder).rglob("__init__.py")}
    maps = {"chronofleet.maps"} | {
        "chronofleet." + ".".join(d.relative_to(REPO).parts) for d in (REPO / "maps").rglob("*") if d.is_dir()}
    assert set(settings["packages"]) == folders | maps
    assert "*.yaml" in settings["package-data"]["chronofleet.maps"]


def test_the_command_line_is_the_installed_chronofleet_of_this_checkout() -> None:
    """The tests run the code of this checkout: the ``chronofleet`` the interpreter imports is the
    checkout's root (``make`` installs it editable into ``.venv``), and the maps are beside it."""
    import chronofleet

    assert Path(chronofleet.__file__).resolve().parent == REPO
    script = "import chronofleet.coordinator.demo as d; print(d.REPO_MAPS)"
    result = subprocess.run([sys.executable, "-c", script], cwd="/", capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert (Path(result.stdout.strip()) / "warehouse-small.yaml").exists()


def test_planners_are_imported_when_first_looked_up_and_each_is_registered_under_its_own_name() -> None:
    """The daemon needs no multi-robot planner and the command line one: importing the registry
    loads none, looking one up loads that one, and each module's NAME is the name it is listed by."""
    script = ("import sys\n"
              "from chronofleet.shared.planners import PLANNERS, PLANNER_MODULES\n"
              "before = sorted(m for m in sys.modules if m.rsplit('.', 1)[-1] in PLANNER_MODULES.values())\n"
              "PLANNERS['cbs']\n"
              "after = sorted(m for m in sys.modules if m.rsplit('.', 1)[-1] in PLANNER_MODULES.values())\n"
              "print(before, after)")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[] ['chronofleet.shared.planners.cbs']"
    import importlib

    from chronofleet.shared.planners import PLANNER_MODULES

    for name, module in PLANNER_MODULES.items():
        assert importlib.import_module(f"chronofleet.shared.planners.{module}").NAME == name


def test_a_command_imports_only_its_own_module() -> None:
    """Building the parser for one command imports that command's module and no other's (each
    costs start-up: the daemon's search, the deployment's cryptography, render's matplotlib)."""
    script = ("import sys\n"
              "from chronofleet.coordinator.cli import SHELL_COMMANDS, build_parser\n"
              "build_parser('swarm')\n"
              "print(sorted(m for _, m, _, _ in SHELL_COMMANDS if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "['chronofleet.robot_client.swarm']"
