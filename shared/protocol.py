"""The wire protocol between coordinator, robots and dispatchers: keys, messages and codecs.

Both sides import this one module, so a key or a field cannot drift apart.  It is pure (no Zenoh
import): the shells hand it bytes and get dataclasses back.  docs/protocol.md documents every key
and message; the field names follow VDA 5050 where it has one (header id, timestamp, version,
order id and order update id, nodes with sequence ids and a released flag).

Encoding: msgpack maps.  Task requests are also accepted as JSON (a payload whose first
non-blank byte is ``{``), for people typing ``z_put`` by hand.  Every message carries ``version``
(:data:`SCHEMA_VERSION`); a decoder refuses other versions with a reason.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any, ClassVar

import msgpack

from shared.graph import Graph

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest message a coordinator decodes; bigger ones are rejected as ``too-large``."""

TASK_STATES = ("accepted", "rejected", "planned", "active", "done", "failed")
ROBOT_STATES = ("idle", "driving", "waiting", "arrived", "error")


# -- keys -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Keys:
    """Every key expression of one fleet (``chronofleet/<fleet>/...``)."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        check_key_chunk(self.fleet, "fleet name")

    @property
    def prefix(self) -> str:
        return f"chronofleet/{self.fleet}"

    @property
    def tasks(self) -> str:
        return f"{self.prefix}/tasks"

    def task_status(self, task_id: str) -> str:
        return f"{self.prefix}/tasks/{task_id}/status"

    @property
    def all_task_status(self) -> str:
        return f"{self.prefix}/tasks/*/status"

    def robot(self, robot_id: str, leaf: str) -> str:
        return f"{self.prefix}/robots/{robot_id}/{leaf}"

    def all_robots(self, leaf: str) -> str:
        return f"{self.prefix}/robots/*/{leaf}"

    @property
    def timeline(self) -> str:
        return f"{self.prefix}/timeline"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def map(self) -> str:
        return f"{self.prefix}/map"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def robot_of(self, key: str) -> str | None:
        """The robot id in ``chronofleet/<fleet>/robots/<id>/<leaf>``, or None."""
        parts = key.split("/")
        if len(parts) == 5 and "/".join(parts[:2]) == self.prefix and parts[2] == "robots":
            return parts[3]
        return None


def check_key_chunk(value: str, what: str) -> str:
    """Ids become key chunks: refuse the characters Zenoh gives meaning to."""
    if not isinstance(value, str) or not value:
        raise ProtocolError("wrong-type", f"{what} must be a non-empty string")
    bad = set(value) & set("/*$?#@ ")
    if bad:
        raise ProtocolError("bad-id", f"{what} {value!r} must not contain {''.join(sorted(bad))!r}")
    if len(value) > 128:
        raise ProtocolError("bad-id", f"{what} is longer than 128 characters")
    return value


# -- errors ---------------------------------------------------------------------------------

class ProtocolError(ValueError):
    """A message that cannot be accepted.  ``code`` is a stable reason for counting."""

    def __init__(self, code: str, detail: str):
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


# -- messages -------------------------------------------------------------------------------

_header_ids = itertools.count(1)


def _now() -> float:
    return time.time()


@dataclass
class Message:
    """Fields every message has (VDA 5050's header)."""

    KIND: ClassVar[str] = "message"
    header_id: int = field(default_factory=lambda: next(_header_ids), kw_only=True)
    timestamp: float = field(default_factory=_now, kw_only=True)
    version: int = field(default=SCHEMA_VERSION, kw_only=True)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TaskRequest(Message):
    """Put on ``tasks``: send a robot (given, or the nearest idle one) to ``goal``."""

    KIND: ClassVar[str] = "task"
    id: str
    goal: str
    robot: str | None = None
    priority: int = 0


@dataclass
class TaskStatus(Message):
    """Published on ``tasks/<id>/status`` at every change of the task's state."""

    KIND: ClassVar[str] = "task-status"
    task_id: str
    state: str
    reason: str = ""
    robot: str | None = None
    goal: str | None = None
    planned_arrival_step: int | None = None


@dataclass
class PlanNode:
    """One node of a robot's order, VDA 5050 style: even sequence ids, in driving order."""

    node_id: str
    sequence_id: int
    step: int
    released: bool = True


@dataclass
class RobotPlan(Message):
    """Published on ``robots/<id>/plan``: the robot's timed path in absolute steps.

    ``path[i]`` is the robot's position at step ``start_step + i`` (a node id, or ``"u->v"`` on a
    lane that takes several steps); after the last entry it parks.  ``nodes`` lists the nodes it
    reaches in order with the step it must be there.  ``epoch`` and ``step_seconds`` map steps to
    wall time: step s starts at ``epoch + s * step_seconds``.
    """

    KIND: ClassVar[str] = "plan"
    robot: str
    order_id: str
    order_update_id: int
    start_step: int
    path: list[str]
    nodes: list[PlanNode]
    epoch: float
    step_seconds: float
    released_index: int = -1

    @classmethod
    def from_path(cls, robot: str, order_id: str, update: int, start_step: int, path: list[str],
                  epoch: float, step_seconds: float, released_index: int | None = None) -> "RobotPlan":
        released = len(path) - 1 if released_index is None else released_index
        nodes: list[PlanNode] = []
        for i, position in enumerate(path):
            if "->" in position:
                continue
            if nodes and nodes[-1].node_id == position:
                continue
            nodes.append(PlanNode(position, 2 * len(nodes), start_step + i, released=i <= released))
        return cls(robot=robot, order_id=order_id, order_update_id=update, start_step=start_step,
                   path=list(path), nodes=nodes, epoch=epoch, step_seconds=step_seconds,
                   released_index=released)


@dataclass
class Release(Message):
    """Published on ``robots/<id>/release``: the robot may now drive up to ``path[released_index]``.

    VDA 5050's released "base" of an order, extended by the coordinator as the robots that must
    pass a node or lane first have passed it (docs/planning.md, "Executing plans with delays").
    A robot never drives beyond its released index, and never earlier than the plan's step.
    """

    KIND: ClassVar[str] = "release"
    robot: str
    order_id: str
    order_update_id: int
    released_index: int


@dataclass
class Progress(Message):
    """Published by a robot on ``robots/<id>/progress`` every step."""

    KIND: ClassVar[str] = "progress"
    robot: str
    step: int
    node: str
    heading: float | None = None
    state: str = "idle"
    order_id: str | None = None
    position: str | None = None
    plan_index: int | None = None
    released_index: int | None = None  # the release it knew of when it drove this step


@dataclass
class Announce(Message):
    """A robot's hello, sent as the payload of a query on ``robots/<id>/announce``."""

    KIND: ClassVar[str] = "announce"
    robot: str
    node: str
    heading: float | None = None


@dataclass
class AnnounceReply(Message):
    """The coordinator's answer to an announce: accepted (with the clock) or refused."""

    KIND: ClassVar[str] = "announce-reply"
    robot: str
    ok: bool
    reason: str = ""
    epoch: float = 0.0
    step_seconds: float = 1.0
    step: int = 0


@dataclass
class Clock(Message):
    """The coordinator's clock: step s starts at ``epoch + s * step_seconds`` (unix seconds)."""

    KIND: ClassVar[str] = "clock"
    epoch: float
    step_seconds: float
    step: int


# -- codecs ---------------------------------------------------------------------------------

def encode(message: Message | dict[str, Any]) -> bytes:
    """msgpack bytes of a message (or of a plain document such as a timeline)."""
    doc = message.to_dict() if isinstance(message, Message) else message
    return msgpack.packb(doc, use_bin_type=True)


def decode_document(payload: bytes, *, allow_json: bool = False, limit: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Bytes to a mapping, or a :class:`ProtocolError` saying exactly what is wrong."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("wrong-type", f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    if len(payload) > limit:
        raise ProtocolError("too-large", f"payload of {len(payload)} bytes exceeds the limit of {limit}")
    if not payload:
        raise ProtocolError("undecodable", "empty payload")
    if allow_json and payload.lstrip()[:1] == b"{":
        try:
            doc = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ProtocolError("undecodable", f"not valid JSON ({exc})") from None
    else:
        try:
            doc = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except (msgpack.UnpackException, ValueError, TypeError) as exc:
            kinds = "msgpack or JSON" if allow_json else "msgpack"
            raise ProtocolError("undecodable", f"not valid {kinds} ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise ProtocolError("wrong-type", f"message must be a map, got {type(doc).__name__}")
    return doc


_TYPE_CHECKS: dict[str, tuple[type, ...]] = {
    "str": (str,), "int": (int,), "float": (int, float), "bool": (bool,),
}


def _check_field(cls_name: str, name: str, value: Any, annotation: str) -> Any:
    """Check one field against its annotation; only the simple types messages use."""
    optional = annotation.endswith("| None")
    base = annotation.replace("| None", "").strip()
    if value is None:
        if optional:
            return None
        raise ProtocolError("wrong-type", f"{cls_name}.{name} must not be null")
    if base.startswith("list"):
        if not isinstance(value, list):
            raise ProtocolError("wrong-type", f"{cls_name}.{name} must be a list, got {type(value).__name__}")
        return value
    accepted = _TYPE_CHECKS.get(base)
    if accepted is None:
        return value
    if isinstance(value, bool) and base in ("int", "float"):
        raise ProtocolError("wrong-type", f"{cls_name}.{name} must be {base}, got bool")
    if not isinstance(value, accepted):
        raise ProtocolError("wrong-type", f"{cls_name}.{name} must be {base}, got {type(value).__name__}")
    if base == "float" and not math.isfinite(float(value)):
        raise ProtocolError("wrong-type", f"{cls_name}.{name} must be a finite number")
    return float(value) if base == "float" else value


def from_document(cls: type[Message], doc: dict[str, Any]) -> Message:
    """Build message ``cls`` from a decoded mapping, checking version, fields and types."""
    version = doc.get("version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ProtocolError("bad-version", f"schema version {version!r} is not supported (this build speaks {SCHEMA_VERSION})")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(doc) - set(known))
    if unknown:
        raise ProtocolError("unknown-field", f"{cls.__name__} has no field(s) {', '.join(map(str, unknown))}")
    values: dict[str, Any] = {}
    for name, f in known.items():
        if name not in doc:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ProtocolError("missing-field", f"{cls.__name__} needs field {name!r}")
            continue
        values[name] = _check_field(cls.__name__, name, doc[name], str(f.type))
    if cls is RobotPlan:
        values["nodes"] = [PlanNode(**n) if isinstance(n, dict) else n for n in values.get("nodes", [])]
    return cls(**values)


def decode(cls: type[Message], payload: bytes, *, allow_json: bool = False,
           limit: int = MAX_PAYLOAD_BYTES) -> Message:
    """Bytes to message ``cls``, or :class:`ProtocolError` with a reason code."""
    return from_document(cls, decode_document(payload, allow_json=allow_json, limit=limit))


def decode_task(payload: bytes, limit: int = MAX_PAYLOAD_BYTES) -> TaskRequest:
    """A task request (msgpack or JSON), with its ids checked as key chunks."""
    task = decode(TaskRequest, payload, allow_json=True, limit=limit)
    assert isinstance(task, TaskRequest)
    check_key_chunk(task.id, "task id")
    if task.robot is not None:
        check_key_chunk(task.robot, "robot id")
    if not task.goal:
        raise ProtocolError("wrong-type", "TaskRequest.goal must be a non-empty node id")
    return task


def task_id_of(payload: bytes) -> str | None:
    """Best effort: the ``id`` of a task payload that failed to decode, to address the rejection."""
    try:
        doc = decode_document(payload, allow_json=True)
    except ProtocolError:
        return None
    value = doc.get("id")
    try:
        return check_key_chunk(value, "task id") if isinstance(value, str) else None
    except ProtocolError:
        return None


# -- the map on the wire --------------------------------------------------------------------

def graph_document(graph: Graph) -> dict[str, Any]:
    """The map as a native graph-form document (docs/formats.md), so robots can rebuild it."""
    edges = []
    written: set[tuple[str, str]] = set()
    for e in graph.edges():
        if e.two_way and (e.target, e.source) in written:
            continue  # the reverse lane is implied by one_way: false
        written.add((e.source, e.target))
        edges.append({"from": e.source, "to": e.target, "weight": e.distance,
                      "entry_angle": e.entry_angle, "exit_angle": e.exit_angle, "one_way": not e.two_way})
    return {"version": SCHEMA_VERSION, "name": graph.name,
            "nodes": [{"id": n.id, "x": n.x, "y": n.y} for n in graph.nodes.values()],
            "edges": edges}


def graph_from_document(doc: dict[str, Any]) -> Graph:
    graph = Graph(name=str(doc.get("name", "map")))
    for n in doc["nodes"]:
        graph.add_node(n["id"], n["x"], n["y"])
    for e in doc["edges"]:
        graph.add_edge(e["from"], e["to"], e["weight"], e["entry_angle"], e["exit_angle"], two_way=not e["one_way"])
    return graph
