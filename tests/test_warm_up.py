"""`chronofleet compile` (chronofleet.shared.warm_up) reaches every compiled function of the package.

A compiled function the warm-up misses is compiled by the first process that needs it: a plan,
a coordinator's first planning round or a test then waits seconds for numba, which is what the
warm-up is there to prevent.  numba compiles a function together with every compiled function
it calls, so "reached" is: called while the warm-up runs, or called from the body of one that
is.  The run is traced with the compiler off (``NUMBA_DISABLE_JIT=1``: the functions run as
plain Python), so the test takes seconds and compiles nothing.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import chronofleet

PACKAGE = Path(chronofleet.__file__).parent

TRACE = """
import json, sys
called = set()
def note(frame, event, arg):
    if event == "call":
        called.add((frame.f_code.co_filename, frame.f_code.co_name))
sys.setprofile(note)
from chronofleet.shared.warm_up import warm_up
warm_up()
sys.setprofile(None)
print(json.dumps(sorted(called)))
"""


def compiled_functions() -> dict[tuple[str, str], set[str]]:
    """(file, name) -> the names it calls, of every ``@njit`` function in the package's core."""
    found: dict[tuple[str, str], set[str]] = {}
    for path in sorted((PACKAGE / "shared").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and any(_is_njit(d) for d in node.decorator_list):
                calls = {c.func.id for c in ast.walk(node) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
                found[(str(path), node.name)] = calls
    return found


def _is_njit(decorator: ast.expr) -> bool:
    target = decorator.func if isinstance(decorator, ast.Call) else decorator
    return isinstance(target, ast.Name) and target.id == "njit" or \
        isinstance(target, ast.Attribute) and target.attr == "njit"


def reached(called: set[tuple[str, str]], functions: dict[tuple[str, str], set[str]]) -> set[tuple[str, str]]:
    """The compiled functions called, and those their bodies call (same module), transitively."""
    todo = [f for f in functions if f in called]
    seen = set(todo)
    while todo:
        file, name = todo.pop()
        for callee in functions[(file, name)]:
            key = (file, callee)
            if key in functions and key not in seen:
                seen.add(key)
                todo.append(key)
    return seen


def test_the_warm_up_reaches_every_compiled_function():
    functions = compiled_functions()
    assert len(functions) >= 20, "the scan of @njit functions found too few: has the decorator changed?"
    run = subprocess.run([sys.executable, "-c", TRACE], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NUMBA_DISABLE_JIT": "1"})
    assert run.returncode == 0, run.stderr
    called = {tuple(pair) for pair in json.loads(run.stdout.splitlines()[-1])}
    missed = sorted(f"{Path(file).relative_to(PACKAGE)}:{name}" for file, name in set(functions) - reached(called, functions))
    assert not missed, f"chronofleet compile does not reach these compiled functions: {missed}"


def test_the_reach_rule_follows_calls_inside_compiled_bodies():
    functions = {("m.py", "entry"): {"helper", "len"}, ("m.py", "helper"): {"leaf"}, ("m.py", "leaf"): set(),
                 ("m.py", "unused"): set()}
    assert reached({("m.py", "entry")}, functions) == {("m.py", "entry"), ("m.py", "helper"), ("m.py", "leaf")}
