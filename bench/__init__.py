"""Benchmarks of chronofleet's planners: the paper's protocol, MovingAI scenarios, planning time.

This package holds the plumbing the three benchmark entry points share, so that every number in
every table is measured the same way:

* :func:`run_planner` calls a registered planner on a prepared problem.  The map's search space
  (compiled graph, states, moves) is built once per map and cost model *before* the clock starts,
  as a running coordinator would have it; the per-goal heuristic cache is emptied before every
  call, so that no planner profits from the heuristics an earlier planner computed on the same
  instance.  Options (``time_limit=``) go only to planners whose signature accepts them.
* Peak memory is measured with :mod:`tracemalloc` in a *separate* call, because tracing every
  allocation makes the pure-Python searches about twenty times slower and would spoil the time.
* :func:`machine_description` and :func:`markdown_table` format what the reports print.

Nothing here imports matplotlib or rich; the entry points do that when they run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import inspect
import typing
import os
import platform
import subprocess
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners import PLANNERS, Problem, get_planner

REPO_ROOT = Path(__file__).resolve().parent.parent
MAPS_DIR = REPO_ROOT / "maps"
RESULTS_DIR = Path(__file__).resolve().parent / "results"

PAPER_METHOD = "reservation-dijkstra"
"""The registry name of the paper's method (the "Our Method" column)."""

REFERENCE_PLANNER = "cbs"
"""The optimal baseline that path optimality ratios divide by."""

# the paper's Table 2 protocol, shared by chronofleet.bench.paper and chronofleet.bench.planning
PAPER_MAPS = ("warehouse-small", "warehouse-large", "office-narrow", "open-grid", "crossed-corridors")
ROBOT_COUNTS = (5, 10, 25, 50)
MIN_DISTANCE = 15
"""Hops at least between a robot's start and goal."""

PREFERRED_ORDER = (PAPER_METHOD, "prioritized", "cbs", "whca")
"""Column order of the paper's tables; planners registered later follow in name order."""


def run_command(argv: list[str] | None, prog: str, doc: str,
                add_arguments: typing.Callable[[argparse.ArgumentParser], None],
                run: typing.Callable[[argparse.Namespace], int], epilog: str | None = None) -> int:
    """The ``main`` of a benchmark command: its module doc as help, its options, its run."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.replace("``", ""), epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


def registered_planners() -> list[str]:
    """Every registered planner, in the paper's column order."""
    return order_planners(PLANNERS)


def order_planners(names: Iterable[str]) -> list[str]:
    names = list(dict.fromkeys(names))
    known = [n for n in PREFERRED_ORDER if n in names]
    return known + sorted(n for n in names if n not in PREFERRED_ORDER)


def parse_planner_list(text: str | None) -> list[str]:
    """``"a,b"`` -> the named planners (all registered ones if empty), checked against the registry."""
    if not text:
        return registered_planners()
    names = [n.strip() for n in text.split(",") if n.strip()]
    for name in names:
        get_planner(name)  # raises ValueError with the list of choices
    return order_planners(names)


def parse_int_list(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what}: expected comma-separated integers, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise ValueError(f"{what}: expected positive integers, got {text!r}")
    return values


# -- running planners -----------------------------------------------------------------------

def planner_options(name: str, **candidates: Any) -> dict[str, Any]:
    """The subset of ``candidates`` the planner's signature accepts (all of them for ``**kw``).

    Values that are None are dropped: None means "the planner's own default".
    """
    parameters = inspect.signature(get_planner(name)).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        accepted = set(candidates)
    else:
        accepted = {p.name for p in parameters if p.kind in (inspect.Parameter.KEYWORD_ONLY,
                                                              inspect.Parameter.POSITIONAL_OR_KEYWORD)}
    return {k: v for k, v in candidates.items() if k in accepted and v is not None}


def prepare(problem: Problem) -> None:
    """Build the map's search space now, so that no planner's clock includes it."""
    problem.space  # noqa: B018 -- cached on the compiled graph per cost model


def forget_heuristics(problem: Problem) -> None:
    """Empty the per-goal heuristic caches, so each planner computes the heuristics it uses
    (and pays for them), whichever planner ran on the map before."""
    problem.space.forget_heuristics()


@dataclass
class PlannerRun:
    """What one planner call gave: the plan (None if it raised), its times, and any error."""

    planner: str
    plan: Plan | None
    wall_time_s: float
    error: str = ""

    @property
    def planning_time_s(self) -> float:
        """The planner's own measurement if it reports one, else the wall time of the call."""
        if self.plan is not None and "planning_time_s" in self.plan.stats:
            return float(self.plan.stats["planning_time_s"])
        return self.wall_time_s

    @property
    def timed_out(self) -> bool:
        return self.plan is not None and plan_timed_out(self.plan)


def plan_timed_out(plan: Plan) -> bool:
    """True if the planner says it stopped at its time limit (stats flag or unplanned reason)."""
    for key in ("timed_out", "timeout"):
        if plan.stats.get(key):
            return True
    return any(word in u.reason.lower() for u in plan.unplanned
               for word in ("time limit", "timed out", "timeout"))


def run_planner(name: str, problem: Problem, *, time_limit: float | None = None, **extra: Any) -> PlannerRun:
    """Plan ``problem`` with planner ``name``; an exception becomes ``error``, never a crash.

    ``extra`` options go to the planners whose signature takes them (``completion=False``: the
    paper's method without its completion by lacam).
    """
    options = planner_options(name, time_limit=time_limit, **extra)
    planner = get_planner(name)
    prepare(problem)
    forget_heuristics(problem)
    began = time.perf_counter()
    try:
        plan = planner(problem, **options)
    except Exception as exc:  # a crashing planner is a result to report, not a reason to stop
        return PlannerRun(name, None, time.perf_counter() - began, f"{type(exc).__name__}: {exc}")
    return PlannerRun(name, plan, time.perf_counter() - began)


def peak_memory_mb(name: str, problem: Problem, *, time_limit: float | None = None, **extra: Any) -> float | None:
    """Peak of traced allocations (MB) during a second, traced call of the planner.

    Returns None if that call raised.  If tracing is already on (``python -X tracemalloc``),
    it is left on and only its peak is reset.
    """
    options = planner_options(name, time_limit=time_limit, **extra)
    planner = get_planner(name)
    prepare(problem)
    forget_heuristics(problem)
    was_tracing = tracemalloc.is_tracing()
    if not was_tracing:
        tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    try:
        planner(problem, **options)
    except Exception:
        return None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        if not was_tracing:
            tracemalloc.stop()
    return round(max(0, peak - base) / 1e6, 3)


# -- reporting ------------------------------------------------------------------------------

def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (Linux), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def git_revision() -> str:
    """Short commit of the working tree, with ``+dirty`` if it has uncommitted changes."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO_ROOT, capture_output=True,
                               text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def machine_description() -> dict[str, str]:
    """Where and when the numbers were taken: results are only comparable on the same machine."""
    import numpy
    import scipy

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cores": f"{os.cpu_count()} (usable by this process: {affinity})",
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "numpy / scipy": f"{numpy.__version__} / {scipy.__version__}",
        "chronofleet revision": git_revision(),
    }


def machine_markdown() -> str:
    return "\n".join(f"- **{k}**: {v}" for k, v in machine_description().items())


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub markdown table; cells are converted with ``str``."""
    lines = ["| " + " | ".join(str(h) for h in headers) + " |",
             "|" + "|".join("---" for _ in headers) + "|"]
    lines.extend("| " + " | ".join(str(c) for c in row) + " |" for row in rows)
    return "\n".join(lines)


# -- CSV rows -------------------------------------------------------------------------------

def csv_columns(cls: type) -> list[str]:
    """The CSV header of a dataclass: its field names in order."""
    return [f.name for f in dataclasses.fields(cls)]


def csv_cells(row: Any) -> dict[str, str]:
    """A dataclass instance as CSV cells: None is empty, floats keep their full precision."""
    cells = {}
    for f in dataclasses.fields(row):
        value = getattr(row, f.name)
        cells[f.name] = "" if value is None else repr(value) if isinstance(value, float) else str(value)
    return cells


def from_csv_cells(cls: type, cells: dict[str, str]) -> Any:
    """Rebuild a dataclass of str / int / float / bool fields (optionally None) from CSV cells."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        text = cells.get(f.name, "")
        kinds = [t for t in typing.get_args(hints[f.name]) if t is not type(None)] or [hints[f.name]]
        kind = kinds[0]
        if text == "" and kind is not str:
            values[f.name] = None
        elif kind is bool:
            values[f.name] = text == "True"
        else:
            values[f.name] = kind(text)
    return cls(**values)


def write_csv(path: Path, rows: Sequence[Any], cls: type) -> Path:
    """Write dataclass rows as a CSV file with a header (the whole file at once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=csv_columns(cls), lineterminator="\n")
        writer.writeheader()
        writer.writerows(csv_cells(r) for r in rows)
    return path


def format_seconds(value: float | None) -> str:
    """Seconds with three significant figures, small values in ms; '-' for missing."""
    if value is None:
        return "-"
    if value < 0.1:
        return f"{value * 1000:.3g} ms"
    return f"{value:.3g} s"


__all__ = [
    "csv_cells", "csv_columns", "from_csv_cells", "write_csv",
    "MAPS_DIR", "PAPER_METHOD", "PlannerRun", "REFERENCE_PLANNER", "RESULTS_DIR", "format_seconds",
    "machine_description", "machine_markdown", "markdown_table", "order_planners", "parse_int_list",
    "parse_planner_list", "peak_memory_mb", "plan_timed_out", "planner_options", "prepare",
    "registered_planners", "run_planner",
]
