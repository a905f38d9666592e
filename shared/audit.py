"""An independent audit of a plan: is every path drivable, and do any two robots ever collide?

The audit is the check on the planners, so it shares no code with them.  It imports nothing
from ``chronofleet.shared.planners``, ``chronofleet.shared.reservations``, ``chronofleet.shared.compiled`` or ``chronofleet.shared.costs``, and
not even :mod:`chronofleet.shared.plan`: it reads the plan as the plain decoded document (a dict) and
re-derives every occupancy from the map (:mod:`chronofleet.shared.graph`) and the path entries.  A
malformed document is reported as findings, never raised.

Semantics checked
-----------------
Steps are path indices: ``path[t]`` is where the robot is at step ``t`` (counted from the plan's
``start_step``, which is only validated and reported, not added to the steps).

Movement (per robot)
    Between consecutive entries a robot either waits (same node twice) or moves along an
    existing lane ``u -> v`` with ``tau = graph[u][v].steps``: it is at node ``u`` at step
    ``t`` (the departure), the entries for steps ``t+1 .. t+tau-1`` are exactly ``"u->v"``, and
    the entry at step ``t+tau`` is node ``v``.  A lane with ``tau == 1`` has no ``"u->v"``
    entries.  Findings:

    * ``empty-path``      -- the path has no entries;
    * ``unknown-node``    -- an entry (or either end of an edge entry) is not a node of the map;
    * ``not-an-edge``     -- a move between two nodes, or an edge entry, names a lane the map
      does not have (this includes a one-way lane driven backwards);
    * ``wrong-duration``  -- a move along a real lane spends the wrong number of steps on it;
    * ``misplaced-edge-entry`` -- an edge entry ``"u->v"`` that is not preceded by node ``u`` and
      followed by node ``v`` (a path starting or ending mid-lane, or jumping lane to lane);
    * ``wrong-start`` / ``wrong-goal`` -- ``path[0] != start`` / ``path[-1] != goal``.

    Unplanned robots must stand on a node of the map (``unknown-node`` otherwise); they occupy
    their start at every step.

    A document whose ``planner`` is ``"executed"`` holds what robots *did* (recorded from their
    progress), not a plan, and two rules are relaxed for it: a lane may take *more* than tau
    steps (a robot may be held up on it; it still cannot be faster), and a trajectory may start
    or end on a lane (the recording starts and stops at some moment, wherever robots are).
    Conflicts are checked exactly the same way.

Occupancy
    A robot at node ``v`` at step ``t`` occupies ``v`` at ``t``.  A robot that departs node
    ``u`` along ``u -> v`` at step ``t`` occupies the lane during steps ``t .. t+tau-1`` (it also
    occupies ``u`` at ``t`` and ``v`` at ``t+tau``).  After its last entry a robot stays parked
    there, so every robot is extended to the global horizon ``H = max(len(path))`` (at least 1)
    and steps ``0 .. H-1`` are checked: at step ``H-1`` everyone is in their final place, so a
    parked robot against a late arrival is caught.  Only real nodes and lanes of the map are
    occupied; entries that are not are reported by the movement checks instead.  Occupancy is
    derived from the entries themselves, so a path with movement findings is still checked
    for conflicts as far as it makes sense.

Conflicts (between two robots)
    * ``vertex`` -- both occupy the same node at the same step;
    * ``edge``   -- both occupy the same directed lane at the same step (following on a lane);
    * ``swap``   -- at the same step one occupies ``u -> v`` and the other ``v -> u`` (head-on,
      on unit lanes as on long ones).  As in the paper's formal definition this is checked for
      every pair of opposite lanes, whatever their ``two_way`` flag.

    A conflict that lasts several consecutive steps (two robots parked on one node, a robot
    following another down a long lane) is one finding with ``step`` its first step and
    ``until`` its last, so one fault does not drown the report.

Document
    * ``malformed``    -- the document or an entry does not have the expected shape; a
      malformed robot entry is left out of every other check;
    * ``duplicate-id`` -- two entries (planned or unplanned) share an id.

Everything is keyed by ``(step, node)`` and ``(step, lane)`` in dicts, so the audit costs
O(total occupied steps) -- robots times horizon -- not O(robots^2 * steps).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

from chronofleet.shared.graph import Graph

PLAN_FORMAT = "chronofleet-plan"
EXECUTED = "executed"
"""The ``planner`` of a document of recorded trajectories (see the module doc)."""
PLAN_VERSION = 1
EDGE_MARK = "->"

MOVEMENT_KINDS = (
    "empty-path",
    "unknown-node",
    "not-an-edge",
    "wrong-duration",
    "misplaced-edge-entry",
    "wrong-start",
    "wrong-goal",
)
CONFLICT_KINDS = ("vertex", "edge", "swap")
DOCUMENT_KINDS = ("malformed", "duplicate-id")
FINDING_KINDS = DOCUMENT_KINDS + MOVEMENT_KINDS + CONFLICT_KINDS
"""Every kind of finding, in the order :func:`format_report` lists them."""

LINES_PER_KIND = 50


# -- report ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Finding:
    """One thing wrong with a plan.

    ``robots`` holds the ids involved (one for a movement finding, two for a conflict, none for
    a document-level problem); ``step`` is the first step concerned (``None`` when no step
    applies) and ``until`` the last step of a conflict lasting several consecutive steps
    (``None`` for a single step); ``where`` is the
    node id or lane ``"u->v"`` concerned (``""`` if none).
    """

    kind: str
    robots: tuple[str, ...]
    step: int | None
    where: str
    message: str
    until: int | None = None


@dataclass
class AuditReport:
    """All findings for one plan, with what was checked."""

    findings: list[Finding] = field(default_factory=list)
    robots: int = 0
    unplanned: int = 0
    horizon: int = 0
    start_step: int = 0

    @property
    def ok(self) -> bool:
        """True if nothing at all was found."""
        return not self.findings

    @property
    def steps_checked(self) -> int:
        """Number of steps checked (``0 .. horizon-1``)."""
        return self.horizon

    def by_kind(self) -> dict[str, list[Finding]]:
        """Findings grouped by kind (only kinds that occur)."""
        groups: dict[str, list[Finding]] = defaultdict(list)
        for finding in self.findings:
            groups[finding.kind].append(finding)
        return dict(groups)

    def count(self, kind: str) -> int:
        return sum(1 for f in self.findings if f.kind == kind)


# -- parsed robots --------------------------------------------------------------------------
@dataclass
class _Robot:
    """A structurally sound robot entry.  ``index`` orders robots across both lists."""

    index: int
    id: str
    start: str
    goal: str
    path: list[str]  # an unplanned robot gets the one-entry path [start]
    planned: bool
    executed: bool = False  # from an "executed" document: see the module doc


def _is_edge_entry(entry: str) -> bool:
    return EDGE_MARK in entry


def _split_edge_entry(entry: str) -> tuple[str, str]:
    source, _, target = entry.partition(EDGE_MARK)
    return source, target


def _lane(source: str, target: str) -> str:
    return f"{source}{EDGE_MARK}{target}"


# -- document structure ---------------------------------------------------------------------
def _malformed(message: str, robots: tuple[str, ...] = ()) -> Finding:
    return Finding("malformed", robots, None, "", message)


def _robot_id(value: Any) -> str | None:
    """Ids are strings; integers are accepted (and compared) in their string form."""
    if isinstance(value, str):
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    return None


def _path_problems(raw: dict) -> list[str]:
    """What is structurally wrong with a planned robot's ``path`` and ``cost``."""
    problems = []
    path = raw.get("path")
    if "path" not in raw:
        problems.append("missing path")
    elif not isinstance(path, list):
        problems.append(f"path must be a list, got {type(path).__name__}")
    else:
        bad = [i for i, p in enumerate(path) if not isinstance(p, str)]
        if bad:
            problems.append(f"path[{bad[0]}] must be a string, got {path[bad[0]]!r}")
    cost = raw.get("cost", 0.0)
    if isinstance(cost, bool) or not isinstance(cost, (int, float)):
        problems.append(f"cost must be a number, got {cost!r}")
    return problems


def _parse_entry(raw: Any, where: str, index: int, planned: bool,
                 findings: list[Finding]) -> _Robot | None:
    """Check one ``robots[i]`` / ``unplanned[i]`` entry; None (and a finding) if unusable."""
    if not isinstance(raw, dict):
        findings.append(_malformed(f"{where}: expected an object, got {type(raw).__name__}"))
        return None
    robot_id = _robot_id(raw.get("id"))
    label = (robot_id,) if robot_id is not None else ()
    problems = []
    if robot_id is None:
        problems.append("missing id" if "id" not in raw else f"id must be a string, got {raw['id']!r}")
    text_keys = ("start", "goal") if planned else ("start", "goal", "reason")
    for key in text_keys:
        if not isinstance(raw.get(key), str):
            problems.append(f"missing {key}" if key not in raw
                            else f"{key} must be a string, got {raw[key]!r}")
    if planned:
        problems.extend(_path_problems(raw))
    if problems or robot_id is None:  # (a missing id is one of the problems)
        named = f"{where} (robot {robot_id})" if robot_id is not None else where
        findings.append(_malformed(f"{named}: " + "; ".join(problems), label))
        return None
    path = list(raw["path"]) if planned else [raw["start"]]
    return _Robot(index, robot_id, raw["start"], raw["goal"], path, planned)


def _parse_document(doc: Any, report: AuditReport) -> list[_Robot]:
    """Validate the document's shape and return its usable robot entries, in order."""
    findings = report.findings
    if not isinstance(doc, dict):
        findings.append(_malformed(f"a plan must be an object, got {type(doc).__name__}"))
        return []
    if doc.get("format") != PLAN_FORMAT:
        findings.append(_malformed(f"format is {doc.get('format')!r}, expected {PLAN_FORMAT!r}"))
    if doc.get("version") != PLAN_VERSION:
        findings.append(_malformed(f"version is {doc.get('version')!r}, expected {PLAN_VERSION}"))
    start_step = doc.get("start_step", 0)
    if isinstance(start_step, bool) or not isinstance(start_step, int) or start_step < 0:
        findings.append(_malformed(f"start_step must be a non-negative integer, got {start_step!r}"))
    else:
        report.start_step = start_step

    robots: list[_Robot] = []
    for key, planned, required in (("robots", True, True), ("unplanned", False, False)):
        entries = doc.get(key, None if required else [])
        if entries is None:
            findings.append(_malformed(f"missing {key!r} list"))
            continue
        if not isinstance(entries, list):
            findings.append(_malformed(f"{key!r} must be a list, got {type(entries).__name__}"))
            continue
        for i, raw in enumerate(entries):
            robot = _parse_entry(raw, f"{key}[{i}]", len(robots), planned, findings)
            if robot is not None:
                robots.append(robot)
    if doc.get("planner") == EXECUTED:
        for robot in robots:
            robot.executed = True
    report.robots = sum(1 for r in robots if r.planned)
    report.unplanned = sum(1 for r in robots if not r.planned)
    return robots


def _check_duplicate_ids(robots: list[_Robot]) -> Iterator[Finding]:
    """Ids must be unique across planned and unplanned robots: robots are addressed by id."""
    seen: dict[str, list[_Robot]] = defaultdict(list)
    for robot in robots:
        seen[robot.id].append(robot)
    for robot_id, same in seen.items():
        if len(same) > 1:
            yield Finding("duplicate-id", tuple(r.id for r in same), None, "",
                          f"duplicate-id: robot id {robot_id!r} is used by {len(same)} entries")


# -- movement -------------------------------------------------------------------------------
def _runs(path: list[str]) -> list[tuple[str, int, int]]:
    """Group equal consecutive entries: (entry, first step, number of steps)."""
    runs: list[tuple[str, int, int]] = []
    for t, entry in enumerate(path):
        if runs and runs[-1][0] == entry:
            value, first, count = runs[-1]
            runs[-1] = (value, first, count + 1)
        else:
            runs.append((entry, t, 1))
    return runs


def _check_entries(graph: Graph, robot: _Robot) -> Iterator[Finding]:
    """Each distinct entry must name a node or a lane of the map (reported at its first step)."""
    first_step: dict[str, int] = {}
    for t, entry in enumerate(robot.path):
        first_step.setdefault(entry, t)
    for entry, t in first_step.items():
        if _is_edge_entry(entry):
            source, target = _split_edge_entry(entry)
            missing = [n for n in (source, target) if n not in graph]
            if missing:
                yield Finding("unknown-node", (robot.id,), t, entry,
                              f"unknown-node: robot {robot.id} is on edge {entry!r} at step {t}, "
                              f"but {missing[0]!r} is not a node of the map")
            elif not graph.has_edge(source, target):
                yield Finding("not-an-edge", (robot.id,), t, entry,
                              f"not-an-edge: robot {robot.id} is on {entry!r} at step {t}, "
                              f"but the map has no such lane")
        elif entry not in graph:
            yield Finding("unknown-node", (robot.id,), t, entry,
                          f"unknown-node: robot {robot.id} is at {entry!r} at step {t}, "
                          f"which is not a node of the map")


def _check_moves(graph: Graph, robot: _Robot) -> Iterator[Finding]:
    """Every change of entry must be a wait, a departure onto a lane, or an arrival from it."""
    runs = _runs(robot.path)
    for i, (entry, first, count) in enumerate(runs):
        before = runs[i - 1][0] if i > 0 else None
        after = runs[i + 1][0] if i + 1 < len(runs) else None
        if _is_edge_entry(entry):
            yield from _check_lane_run(graph, robot, entry, first, count, before, after)
        elif after is not None and not _is_edge_entry(after):
            yield from _check_direct_move(graph, robot, entry, after, first + count - 1)


def _check_direct_move(graph: Graph, robot: _Robot, source: str, target: str,
                       departure: int) -> Iterator[Finding]:
    """Node to a different node in one step: only a lane with tau == 1 allows that."""
    if source not in graph or target not in graph:
        return  # already reported as unknown-node
    lane = _lane(source, target)
    if not graph.has_edge(source, target):
        yield Finding("not-an-edge", (robot.id,), departure, lane,
                      f"not-an-edge: robot {robot.id} moves from {source!r} at step {departure} "
                      f"to {target!r} at step {departure + 1}, but the map has no lane {lane!r}")
        return
    tau = graph[source][target].steps
    if tau != 1:
        yield _wrong_duration(robot, lane, departure, 1, tau)


def _check_lane_run(graph: Graph, robot: _Robot, entry: str, first: int, count: int,
                    before: str | None, after: str | None) -> Iterator[Finding]:
    """A run of ``"u->v"`` entries must sit between node u and node v and last tau-1 steps."""
    source, target = _split_edge_entry(entry)
    recording_began_here = robot.executed and before is None
    recording_ended_here = robot.executed and after is None
    if (before != source and not recording_began_here) or (after != target and not recording_ended_here):
        if before is None:
            problem = "the path starts on it"
        elif after is None:
            problem = "the path ends on it"
        else:
            problem = f"it comes after {before!r} and before {after!r}"
        yield Finding("misplaced-edge-entry", (robot.id,), first, entry,
                      f"misplaced-edge-entry: robot {robot.id} is on {entry!r} from step {first}, "
                      f"but {problem} (expected {source!r} before and {target!r} after)")
        return
    if not graph.has_edge(source, target):
        return  # already reported by the entry check
    tau = graph[source][target].steps
    if recording_began_here or recording_ended_here:
        return  # only part of the traversal was recorded
    if count + 1 != tau and not (robot.executed and count + 1 > tau):
        yield _wrong_duration(robot, entry, first - 1, count + 1, tau)


def _wrong_duration(robot: _Robot, lane: str, departure: int, taken: int, tau: int) -> Finding:
    return Finding("wrong-duration", (robot.id,), departure, lane,
                   f"wrong-duration: robot {robot.id} takes {taken} step(s) on {lane!r} departing "
                   f"at step {departure}, but the lane takes tau={tau}")


def _check_movement(graph: Graph, robot: _Robot) -> Iterator[Finding]:
    """All per-robot checks: endpoints, entries, moves (unplanned: the start only)."""
    if not robot.planned:
        if robot.start not in graph:
            yield Finding("unknown-node", (robot.id,), 0, robot.start,
                          f"unknown-node: unplanned robot {robot.id} stands on {robot.start!r}, "
                          f"which is not a node of the map")
        return
    path = robot.path
    if not path:
        yield Finding("empty-path", (robot.id,), None, "", f"empty-path: robot {robot.id} has no path")
        return
    if path[0] != robot.start:
        yield Finding("wrong-start", (robot.id,), 0, path[0],
                      f"wrong-start: robot {robot.id} starts at {path[0]!r}, not at its start "
                      f"{robot.start!r}")
    if path[-1] != robot.goal:
        last = len(path) - 1
        yield Finding("wrong-goal", (robot.id,), last, path[-1],
                      f"wrong-goal: robot {robot.id} ends at {path[-1]!r} at step {last}, not at "
                      f"its goal {robot.goal!r}")
    yield from _check_entries(graph, robot)
    yield from _check_moves(graph, robot)


# -- occupancy ------------------------------------------------------------------------------
class _Places:
    """What path entries occupy on the map, with the answers cached per distinct entry.

    A place is a string: a node id, or a lane ``"u->v"``.  Node ids cannot contain ``"->"``, so
    the two never collide and one flat ``(step, place)`` key serves both.  Caching matters: a
    plan repeats the same few thousand entries hundreds of thousands of times.
    """

    def __init__(self, graph: Graph) -> None:
        self.graph = graph
        self._real: dict[str, bool] = {}
        self._left: dict[tuple[str, str], str | None] = {}
        self._reverse: dict[str, str] = {}

    def real(self, entry: str) -> bool:
        """True if the entry is a node or a lane of the map (only those can be occupied)."""
        known = self._real.get(entry)
        if known is None:
            if _is_edge_entry(entry):
                known = self.graph.has_edge(*_split_edge_entry(entry))
            else:
                known = entry in self.graph
            self._real[entry] = known
        return known

    def lane_left(self, entry: str, following: str) -> str | None:
        """The lane a robot at node ``entry`` sets off on when the next entry is ``following``."""
        key = (entry, following)
        if key not in self._left:
            self._left[key] = self._find_lane_left(entry, following)
        return self._left[key]

    def _find_lane_left(self, entry: str, following: str) -> str | None:
        if entry == following or _is_edge_entry(entry) or entry not in self.graph:
            return None
        if _is_edge_entry(following):
            source, target = _split_edge_entry(following)
        else:
            source, target = entry, following
        if source == entry and self.graph.has_edge(source, target):
            return _lane(source, target)
        return None

    def reverse(self, lane: str) -> str:
        """``"v->u"`` for ``"u->v"``: the lane a head-on robot would be on."""
        back = self._reverse.get(lane)
        if back is None:
            source, target = _split_edge_entry(lane)
            back = self._reverse[lane] = _lane(target, source)
        return back


def _occupancy(places: _Places, path: list[str], horizon: int) -> Iterator[tuple[int, str]]:
    """Every (step, place) a robot occupies for steps 0 .. horizon-1, parking included."""
    last = len(path) - 1
    for t, entry in enumerate(path):
        if places.real(entry):
            yield t, entry
        if t < last:
            lane = places.lane_left(entry, path[t + 1])
            if lane is not None:
                yield t, lane
    if path and places.real(path[-1]):
        parked = path[-1]
        for t in range(len(path), horizon):
            yield t, parked


ConflictKey = tuple[str, int, int, str, str]
"""(kind, robot index a, robot index b, where a is, where b is) -> the steps it happens."""


def _collect_conflicts(graph: Graph, robots: list[_Robot], horizon: int) -> dict[ConflictKey, list[int]]:
    """One pass over all occupancies; each pair is found when its later robot is placed."""
    places = _Places(graph)
    occupants: dict[tuple[int, str], list[int]] = {}
    conflicts: dict[ConflictKey, list[int]] = defaultdict(list)
    for robot in robots:
        me = robot.index
        for step, place in _occupancy(places, robot.path, horizon):
            cell = occupants.setdefault((step, place), [])
            if cell:
                kind = "edge" if _is_edge_entry(place) else "vertex"
                for other in cell:
                    conflicts[(kind, other, me, place, place)].append(step)
            cell.append(me)
            if _is_edge_entry(place):
                back = places.reverse(place)
                for other in occupants.get((step, back), ()):
                    conflicts[("swap", other, me, back, place)].append(step)
    return conflicts


def _consecutive_runs(steps: Iterable[int]) -> Iterator[tuple[int, int]]:
    """Split steps into maximal runs of consecutive steps: (first, last)."""
    ordered = sorted(set(steps))
    if not ordered:
        return
    first = last = ordered[0]
    for step in ordered[1:]:
        if step == last + 1:
            last = step
            continue
        yield first, last
        first = last = step
    yield first, last


def _when(first: int, last: int, horizon: int) -> str:
    if first == last:
        return f"at step {first}"
    if last == horizon - 1:
        return f"from step {first} to the end of the plan (step {last})"
    return f"from step {first} to step {last}"


def _conflict_findings(graph: Graph, robots: list[_Robot], horizon: int) -> list[Finding]:
    """Turn the collected conflicts into findings, one per uninterrupted stretch of steps."""
    by_index = {r.index: r for r in robots}
    findings = []
    for (kind, a, b, where, where_b), steps in _collect_conflicts(graph, robots, horizon).items():
        ra, rb = by_index[a], by_index[b]  # a < b: robots are placed in document order
        for first, last in _consecutive_runs(steps):
            when = _when(first, last, horizon)
            if kind == "vertex":
                text = f"vertex conflict: robots {ra.id} and {rb.id} both at node {where!r} {when}"
            elif kind == "edge":
                text = f"edge conflict: robots {ra.id} and {rb.id} both on lane {where!r} {when}"
            else:
                text = (f"swap conflict: robot {ra.id} on {where!r} and robot {rb.id} on "
                        f"{where_b!r} {when}")
            findings.append(Finding(kind, (ra.id, rb.id), first, where, text,
                                    until=last if last != first else None))
    findings.sort(key=lambda f: (CONFLICT_KINDS.index(f.kind), f.step, f.where, f.robots))
    return findings


# -- entry points ---------------------------------------------------------------------------
def audit_plan(graph: Graph, plan_doc: Any) -> AuditReport:
    """Audit a decoded plan document against ``graph``; never raises on a bad document."""
    report = AuditReport()
    robots = _parse_document(plan_doc, report)
    report.findings.extend(_check_duplicate_ids(robots))
    for robot in robots:
        report.findings.extend(_check_movement(graph, robot))
    report.horizon = max([1] + [len(r.path) for r in robots])
    report.findings.extend(_conflict_findings(graph, robots, report.horizon))
    return report


def format_report(report: AuditReport, lines_per_kind: int = LINES_PER_KIND) -> str:
    """A readable multi-line report: summary first, then findings grouped by kind."""
    status = "OK" if report.ok else f"{len(report.findings)} finding(s)"
    lines = [
        f"audit: {status} -- {report.robots} planned robot(s), {report.unplanned} unplanned, "
        f"{report.steps_checked} step(s) checked (start_step {report.start_step})"
    ]
    groups = report.by_kind()
    for kind in FINDING_KINDS:
        found = groups.get(kind)
        if not found:
            continue
        lines.append(f"{kind} ({len(found)}):")
        lines.extend(f"  {f.message}" for f in found[:lines_per_kind])
        if len(found) > lines_per_kind:
            lines.append(f"  ... and {len(found) - lines_per_kind} more")
    return "\n".join(lines)
