"""The wire protocol between coordinator, robots and dispatchers: keys, messages and codecs.

Both sides import this one module, so a key or a field cannot drift apart.  It is pure (no Zenoh
import): the shells hand it bytes and get dataclasses back.  docs/protocol.md documents every key
and message; the field names follow VDA 5050 where it has one (header id, timestamp, version,
order id and order update id, nodes with sequence ids and a released flag).

Encoding: msgpack maps.  Task requests are also accepted as JSON (a payload whose first
non-blank byte is ``{``), for people typing ``z_put`` by hand.  Every message carries ``version``
(:data:`SCHEMA_VERSION`); a decoder refuses other versions with a reason.

Decoding trusts nothing.  Whatever the bytes, :func:`decode` either returns a message whose every
field has its type, its range and (for ids) the shape of a key chunk, or raises
:class:`ProtocolError` with a stable reason code; no other exception leaves it.  Before a message
is even looked at, its document must keep within explicit :class:`DecodeLimits` (nesting depth,
string length, list length, fields per map) and every number in it must be a finite float or an
integer that fits in a signed 64-bit int.  Without these, Python's own parsers answer hostile
input with ``RecursionError`` (JSON nested ~1,000 deep) or ``ValueError`` (an integer of more
than 4,300 digits), which a daemon would take for its own bug.
"""

from __future__ import annotations

import copy
import functools
import itertools
import json
import math
import re
import time
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar, Iterable, NamedTuple, TypeVar

import msgpack
import numpy as np

from chronofleet.shared.graph import Graph, GraphError

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest message a coordinator decodes; bigger ones are rejected as ``too-large``."""

TASK_STATES = ("accepted", "rejected", "planned", "active", "done", "failed")
ROBOT_STATES = ("idle", "driving", "waiting", "arrived", "error")


# -- limits ---------------------------------------------------------------------------------

class Bounds(NamedTuple):
    """A closed range ``low <= value <= high`` a numeric field must lie in."""

    low: float
    high: float


INT64 = Bounds(-(2**63), 2**63 - 1)
"""Every integer anywhere in a document must fit in a signed 64-bit int (what msgpack and any
other language's decoder can hold)."""

MAX_STEP = 2**40
"""Steps are counted from the coordinator's epoch: 2**40 steps of 10 ms are 348 years."""
MAX_INDEX = 2**31 - 1
"""Indices into a plan's path (which the list limit keeps far shorter anyway)."""

STEPS = Bounds(0, MAX_STEP)
INDICES = Bounds(0, MAX_INDEX)
RELEASED_INDICES = Bounds(-1, MAX_INDEX)   # -1: the whole path (RobotPlan's default)
SEQUENCE_IDS = Bounds(0, 2 * MAX_INDEX)    # VDA 5050 sequence ids: 0, 2, 4, ... per plan node
COUNTERS = Bounds(0, INT64.high)           # header ids, order update ids
PRIORITIES = Bounds(-(2**31), 2**31 - 1)
STEP_SECONDS = Bounds(1e-6, 86_400.0)       # a step between a microsecond and a day


@dataclass(frozen=True)
class DecodeLimits:
    """How big a decoded document may be before it is refused unread.

    Depth counts containers: the top-level map is level 1, a list in it level 2, a map in that
    list level 3.  Strings are counted in characters (field names too), lists in items, maps in
    fields.  msgpack stops at the first string, list or map beyond them without building it; JSON
    is checked for depth before it is parsed, and for the rest right after.
    """

    max_depth: int
    max_string: int
    max_items: int
    max_fields: int


MESSAGE_LIMITS = DecodeLimits(max_depth=4, max_string=4096, max_items=1024, max_fields=64)
"""For messages: the deepest (RobotPlan: plan -> nodes -> node) has 3 levels, the widest 12
fields, no string needs more than a reason sentence."""
PLAN_LIMITS = DecodeLimits(max_depth=4, max_string=4096, max_items=1 << 20, max_fields=64)
"""For plans: as messages, but a path may be long (a robot decodes plans of up to 4 MiB)."""
DOCUMENT_LIMITS = DecodeLimits(max_depth=16, max_string=65_536, max_items=1 << 24, max_fields=1 << 24)
"""For the queryables' documents (timeline, status, map): lists and maps as large as the payload
limit the caller chose allows (the status has one field per robot, the map one item per node)."""

MAX_ID_LENGTH = 128
MAX_DETAIL = 300
"""Error details are cut to this many characters: they are echoed in rejected statuses and logs."""


# -- errors ---------------------------------------------------------------------------------

class ProtocolError(ValueError):
    """A message that cannot be accepted.  ``code`` is a stable reason for counting."""

    def __init__(self, code: str, detail: str):
        detail = detail.replace("\r", "\\r").replace("\n", "\\n")  # one line, whatever it quotes
        if len(detail) > MAX_DETAIL:
            detail = detail[: MAX_DETAIL - 3] + "..."
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


# -- keys -----------------------------------------------------------------------------------

_KEY_SPECIAL = frozenset("/*$?#@ ")


def check_key_chunk(value: Any, what: str) -> str:
    """Ids become key chunks: refuse anything Zenoh gives meaning to, or that a key cannot hold.

    A key chunk is a non-empty printable string of at most :data:`MAX_ID_LENGTH` characters
    without ``/ * $ ? # @`` or space, so ``*``, ``**``, ``$*`` (wildcards that would address every
    robot) and ``a/b`` (two chunks) are all refused.
    """
    if not isinstance(value, str) or not value:
        raise ProtocolError("wrong-type", f"{what} must be a non-empty string")
    if len(value) > MAX_ID_LENGTH:
        raise ProtocolError("bad-id", f"{what} is longer than {MAX_ID_LENGTH} characters ({len(value)})")
    bad = set(value) & _KEY_SPECIAL
    if bad:
        raise ProtocolError("bad-id", f"{what} {value!r} must not contain {''.join(sorted(bad))!r}")
    if not value.isprintable():
        raise ProtocolError("bad-id", f"{what} {value!r} must hold printable characters only")
    return value


def numbered_ids(prefix: str, count: int) -> list[str]:
    """The ids of ``count`` numbered robots: ``PREFIX0`` .. zero-padded to one width (``r00`` ..
    ``r19`` for 20), so they sort as they count.  ``chronofleet swarm`` names its robots so, and
    a fleet description's ``{prefix, count}`` gives the same ids."""
    width = len(str(max(0, count - 1)))
    return [f"{prefix}{i:0{width}d}" for i in range(count)]


def is_key_chunk(value: Any) -> bool:
    try:
        check_key_chunk(value, "id")
    except ProtocolError:
        return False
    return True


@dataclass(frozen=True)
class Keys:
    """Every key expression of one fleet (``chronofleet/<fleet>/...``).

    The methods that put an id into a key check it: a key is never built from an id that would
    turn it into a wildcard (a plan put on ``robots/*/plan`` would reach every robot).
    """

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
        return f"{self.prefix}/tasks/{check_key_chunk(task_id, 'task id')}/status"

    @property
    def all_task_status(self) -> str:
        return f"{self.prefix}/tasks/*/status"

    def robot(self, robot_id: str, leaf: str) -> str:
        return f"{self.prefix}/robots/{check_key_chunk(robot_id, 'robot id')}/{leaf}"

    def all_robots(self, leaf: str) -> str:
        return f"{self.prefix}/robots/*/{leaf}"

    @property
    def timeline(self) -> str:
        return f"{self.prefix}/timeline"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def status_summary(self) -> str:
        """The status without its per-robot map (``robots`` empty, ``robot_count`` kept): what a
        tool that polls it needs, at a cost that does not grow with the fleet."""
        return f"{self.prefix}/status?robots=none"

    @property
    def map(self) -> str:
        return f"{self.prefix}/map"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def task_of(self, key: str) -> str | None:
        """The task id in ``chronofleet/<fleet>/tasks/<id>/status``, or None (a wildcard, another key)."""
        parts = key.split("/")
        if len(parts) == 5 and parts[0] == "chronofleet" and parts[1] == self.fleet and parts[2] == "tasks" \
                and parts[4] == "status" and is_key_chunk(parts[3]):
            return parts[3]
        return None

    def robot_of(self, key: str) -> str | None:
        """The robot id in ``chronofleet/<fleet>/robots/<id>/<leaf>``, or None.

        None also when the id chunk is not a valid id: a sample or query on
        ``robots/*/progress`` or ``robots/$*/announce`` names no robot.
        """
        parts = key.split("/")
        if len(parts) == 5 and parts[0] == "chronofleet" and parts[1] == self.fleet and parts[2] == "robots" \
                and is_key_chunk(parts[3]):
            return parts[3]
        return None


# -- messages -------------------------------------------------------------------------------

_header_ids = itertools.count(1)


def _now() -> float:
    return time.time()


DEFERRED_REASON = "deferred:"
"""How the reason of an ``accepted`` status begins when the coordinator puts the task off for its
goal (the goal-wait deferral, docs/planning.md): robots planned earlier drive through the goal
until long after a robot could be there.  Published once, at the first deferral; the ``planned``
status that follows has an empty reason again."""

_ATOMIC = frozenset({str, int, float, bool, type(None)})


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


def plain(value: Any) -> Any:
    """``value`` with every dataclass in it turned into a dict, lists, tuples and dicts copied:
    the document ``dataclasses.asdict`` makes of a message, equal to it (tests/test_protocol.py).

    Why not asdict: it deep-copies every value one by one, each string of a plan's path through
    ``copy.deepcopy``; with 5,000 robots that was 10 s of the daemon's 190 s (profiled).  Here a
    list of plain values (a path) is copied whole, and only what may hold a dataclass is walked.
    """
    kind: type = type(value)
    if kind in _ATOMIC:
        return value
    if kind is list:
        return list(value) if set(map(type, value)) <= _ATOMIC else [plain(v) for v in value]
    if kind is dict:
        return {plain(k): plain(v) for k, v in value.items()}
    if kind is tuple:
        return tuple(plain(v) for v in value)
    if hasattr(kind, "__dataclass_fields__"):
        return {name: plain(getattr(value, name)) for name in _field_names(kind)}
    return copy.deepcopy(value)  # anything else a message might carry, copied as asdict does (none does today)


@dataclass
class Message:
    """Fields every message has (VDA 5050's header), and the rules its decoder enforces.

    Each message class declares its rules next to its fields: ``ID_FIELDS`` (field -> what it
    names) are checked with :func:`check_key_chunk`; ``BOUNDS`` (field -> :class:`Bounds`) give
    numeric fields their range (an integer field without one may be any 64-bit int); ``LIMITS``
    bound the size of the document.  Rules of a base class apply to its subclasses too.
    """

    KIND: ClassVar[str] = "message"
    ID_FIELDS: ClassVar[dict[str, str]] = {}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"header_id": COUNTERS}
    LIMITS: ClassVar[DecodeLimits] = MESSAGE_LIMITS
    header_id: int = field(default_factory=lambda: next(_header_ids), kw_only=True)
    timestamp: float = field(default_factory=_now, kw_only=True)
    version: int = field(default=SCHEMA_VERSION, kw_only=True)

    def to_dict(self) -> dict[str, Any]:
        """The message as a plain document: what ``dataclasses.asdict`` gives, made faster
        (:func:`plain`)."""
        return plain(self)


@dataclass
class TaskRequest(Message):
    """Put on ``tasks``: send a robot (given, or the nearest idle one) to ``goal``, or through the
    errands ``goals`` in order (a pick, then a drop: a League of Robot Runners task).

    A task names ``goal`` or ``goals``, not both.  A task of several goals is done when its robot
    reaches the last; once its first errand is done it belongs to the robot that did it (LoRR's
    rule: the load is on that robot), as if it had named it.
    """

    KIND: ClassVar[str] = "task"
    ID_FIELDS: ClassVar[dict[str, str]] = {"id": "task id", "robot": "robot id"}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"priority": PRIORITIES}
    id: str
    goal: str = ""
    robot: str | None = None
    priority: int = 0
    goals: list[str] | None = None

    @property
    def errands(self) -> list[str]:
        """The goals in the order the robot must reach them (one for a single-goal task)."""
        return list(self.goals) if self.goals else [self.goal]


@dataclass
class TaskStatus(Message):
    """Published on ``tasks/<id>/status`` at every change of the task's state."""

    KIND: ClassVar[str] = "task-status"
    ID_FIELDS: ClassVar[dict[str, str]] = {"task_id": "task id", "robot": "robot id"}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"planned_arrival_step": STEPS}
    task_id: str
    state: str
    reason: str = ""
    robot: str | None = None
    goal: str | None = None                 # where the robot is sent now (the current errand's goal)
    planned_arrival_step: int | None = None
    errand: int | None = None               # tasks of several goals: the index of the current one ...
    errands: int | None = None              # ... of this many (null for a single-goal task)


@dataclass
class PlanNode:
    """One node of a robot's order, VDA 5050 style: even sequence ids, in driving order."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {"sequence_id": SEQUENCE_IDS, "step": STEPS}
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
    ID_FIELDS: ClassVar[dict[str, str]] = {"robot": "robot id", "order_id": "order id"}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"order_update_id": COUNTERS, "start_step": STEPS,
                                           "step_seconds": STEP_SECONDS, "released_index": RELEASED_INDICES}
    LIMITS: ClassVar[DecodeLimits] = PLAN_LIMITS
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
    ID_FIELDS: ClassVar[dict[str, str]] = {"robot": "robot id", "order_id": "order id"}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"order_update_id": COUNTERS, "released_index": RELEASED_INDICES}
    robot: str
    order_id: str
    order_update_id: int
    released_index: int


@dataclass
class Progress(Message):
    """Published by a robot on ``robots/<id>/progress`` every step."""

    KIND: ClassVar[str] = "progress"
    ID_FIELDS: ClassVar[dict[str, str]] = {"robot": "robot id", "order_id": "order id"}
    BOUNDS: ClassVar[dict[str, Bounds]] = {"step": STEPS, "plan_index": INDICES,
                                           "released_index": RELEASED_INDICES}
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
    ID_FIELDS: ClassVar[dict[str, str]] = {"robot": "robot id"}
    robot: str
    node: str
    heading: float | None = None


@dataclass
class AnnounceReply(Message):
    """The coordinator's answer to an announce: accepted (with the clock) or refused.

    ``robot`` echoes the id in the announce's key and is not checked as an id: a refusal of an
    announce on a key that names no valid robot (``robots/*/announce``) carries ``""``.
    """

    KIND: ClassVar[str] = "announce-reply"
    BOUNDS: ClassVar[dict[str, Bounds]] = {"step": STEPS, "step_seconds": STEP_SECONDS}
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
    BOUNDS: ClassVar[dict[str, Bounds]] = {"step": STEPS, "step_seconds": STEP_SECONDS}
    epoch: float
    step_seconds: float
    step: int


RECORDS: dict[str, type] = {"PlanNode": PlanNode}
"""Dataclasses that appear inside messages (as list items), by their annotation name."""


# -- codecs: bytes to a checked document ----------------------------------------------------

def encode(message: Message | dict[str, Any]) -> bytes:
    """msgpack bytes of a message (or of a plain document such as a timeline)."""
    doc = message.to_dict() if isinstance(message, Message) else message
    return msgpack.packb(doc, use_bin_type=True)


def decode_document(payload: bytes, *, allow_json: bool = False, limit: int = MAX_PAYLOAD_BYTES,
                    limits: DecodeLimits = DOCUMENT_LIMITS) -> dict[str, Any]:
    """Bytes to a mapping within ``limits``, or a :class:`ProtocolError` saying exactly what is wrong."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("wrong-type", f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    if len(payload) > limit:
        raise ProtocolError("too-large", f"payload of {len(payload)} bytes exceeds the limit of {limit}")
    if not payload:
        raise ProtocolError("undecodable", "empty payload")
    is_json = allow_json and payload.lstrip()[:1] == b"{"
    doc = _load_json(payload, limits) if is_json else _load_msgpack(payload, limits, allow_json)
    if not isinstance(doc, dict):
        raise ProtocolError("wrong-type", f"message must be a map, got {type(doc).__name__}")
    check_document(doc, limits, from_json=is_json)
    return doc


_MSGPACK_LIMIT = re.compile(r"(\d+) exceeds max_(str|bin|array|map|ext)_len\((\d+)\)")
_MSGPACK_WHAT = {"str": "a string of {n} bytes", "bin": "binary data of {n} bytes", "array": "a list of {n} items",
                 "map": "a map of {n} fields", "ext": "an extension value of {n} bytes"}


def _load_msgpack(payload: bytes, limits: DecodeLimits, allow_json: bool) -> Any:
    try:
        # strings: up to 4 bytes per character; bin and ext are refused by check_document anyway
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, max_str_len=4 * limits.max_string,
                               max_bin_len=limits.max_string, max_ext_len=limits.max_string,
                               max_array_len=limits.max_items, max_map_len=limits.max_fields)
    except msgpack.StackError:
        raise ProtocolError("too-deep", f"nested deeper than msgpack's own stack; the limit is {limits.max_depth} "
                                        "levels") from None
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError) as exc:
        over = _MSGPACK_LIMIT.search(str(exc))
        if over is not None:
            n, kind, most = over.groups()
            raise ProtocolError("too-large", f"{_MSGPACK_WHAT[kind].format(n=n)} exceeds the limit of {most}") from None
        kinds = "msgpack or JSON" if allow_json else "msgpack"
        raise ProtocolError("undecodable", f"not valid {kinds} ({type(exc).__name__}: {exc})") from None


# A JSON string literal (escapes included), or an unterminated one running to the end: the
# pattern never fails once it has started, so stripping strings is linear whatever the input.
_JSON_STRING = re.compile(r'"(?:[^"\\]+|\\.?)*"?', re.DOTALL)
_OPENERS = np.array([ord("{"), ord("[")], dtype=np.uint8)
_CLOSERS = np.array([ord("}"), ord("]")], dtype=np.uint8)


def json_depth(text: str) -> int:
    """How deep the brackets of a JSON text nest (strings skipped), without parsing it.

    Python's parser recurses once per level and raises RecursionError past about 1,000; this
    finds too deep a payload first, in C speed (a regex and a cumulative sum).
    """
    bare = _JSON_STRING.sub("", text)
    opened = bare.count("{") + bare.count("[")
    if opened <= 1:
        return opened
    codes = np.frombuffer(bare.encode("utf-8"), dtype=np.uint8)
    delta = np.isin(codes, _OPENERS).astype(np.int64) - np.isin(codes, _CLOSERS)
    return int(np.cumsum(delta).max())


def _json_int(text: str) -> int:
    digits = len(text) - text.startswith("-")
    if digits > 19:  # 2**63 has 19 digits: longer cannot fit, and int() of 4,300+ digits raises
        raise ProtocolError("out-of-range", f"integer of {digits} digits does not fit in a signed 64-bit int")
    value = int(text)
    if not INT64.low <= value <= INT64.high:
        raise ProtocolError("out-of-range", f"integer {value} does not fit in a signed 64-bit int")
    return value


def _json_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError("out-of-range", f"number {text[:40]} is too large for a float")
    return value


def _json_constant(name: str) -> float:
    raise ProtocolError("out-of-range", f"{name} is not a finite number (and not JSON)")


def _load_json(payload: bytes, limits: DecodeLimits) -> Any:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError("undecodable", f"not valid JSON (not UTF-8: {exc})") from None
    depth = json_depth(text)
    if depth > limits.max_depth:
        raise ProtocolError("too-deep", f"JSON nested {depth} levels deep; the limit is {limits.max_depth}")
    try:
        return json.loads(text, parse_int=_json_int, parse_float=_json_float, parse_constant=_json_constant)
    except ProtocolError:
        raise
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise ProtocolError("undecodable", f"not valid JSON ({exc})") from None


def check_document(doc: Any, limits: DecodeLimits, *, from_json: bool = False) -> None:
    """Refuse a decoded document beyond ``limits``, or holding anything but maps with string keys,
    lists, strings, finite floats, 64-bit ints, booleans and null (msgpack's binary, extension
    and timestamp values are not used by this protocol).

    ``from_json``: also refuse strings with lone surrogates (JSON's ``"\\ud800"``), which no
    UTF-8 encoder can write back out, so echoing them in a status would fail.
    """
    stack: list[tuple[Any, int, str]] = [(doc, 1, "message")]
    while stack:
        container, depth, where = stack.pop()
        if depth > limits.max_depth:
            raise ProtocolError("too-deep", f"{where} is nested {depth} levels deep; the limit is {limits.max_depth}")
        if type(container) is dict:
            if len(container) > limits.max_fields:
                raise ProtocolError("too-large", f"{where} has {len(container)} fields; the limit is "
                                                 f"{limits.max_fields}")
            for key in container:
                if type(key) is not str:
                    raise ProtocolError("wrong-type", f"{where}: field names must be strings, got {type(key).__name__}")
                _check_string(key, limits, from_json, f"{where}: a field name")
            entries: Iterable[tuple[Any, Any]] = container.items()
        else:
            if len(container) > limits.max_items:
                raise ProtocolError("too-large", f"{where} has {len(container)} items; the limit is {limits.max_items}")
            entries = enumerate(container)
        for key, value in entries:
            kind = type(value)
            if kind is str:
                _check_string(value, limits, from_json, where)
            elif kind is int:
                if not INT64.low <= value <= INT64.high:
                    raise ProtocolError("out-of-range", f"{where}: integer {_short(value)} does not fit in a signed "
                                                        "64-bit int")
            elif kind is float:
                if not math.isfinite(value):
                    raise ProtocolError("out-of-range", f"{where}: {value} is not a finite number")
            elif kind is dict or kind is list:
                inner = f"{where}.{_name(key)}" if type(container) is dict else f"{where}[{key}]"
                stack.append((value, depth + 1, inner))
            elif value is not None and kind is not bool:
                raise ProtocolError("wrong-type", f"{where}: {kind.__name__} values are not used by this protocol")


def _check_string(value: str, limits: DecodeLimits, from_json: bool, where: str) -> None:
    if len(value) > limits.max_string:
        raise ProtocolError("too-large", f"{where}: a string of {len(value)} characters exceeds the limit of "
                                         f"{limits.max_string}")
    if from_json and not value.isascii():
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise ProtocolError("undecodable", f"{where}: a string holds a lone surrogate (\\ud800-\\udfff)") from None


def _name(key: str) -> str:
    """A field name as error details show it: escaped if it is not plain, and short."""
    return key if len(key) <= 40 and key.isprintable() else _short(repr(key)[1:-1])


def _short(value: Any, most: int = 40) -> str:
    text = str(value)
    return text if len(text) <= most else text[: most - 3] + "..."


# -- codecs: a checked document to a message ------------------------------------------------

@dataclass(frozen=True)
class _FieldRule:
    """How one field of a message is checked, compiled once per class from its annotations."""

    name: str
    kind: str                 # "str", "int", "float", "bool" or "list"
    optional: bool
    required: bool
    item: str | None          # list items: "str", or the name of a dataclass in RECORDS
    bounds: Bounds | None
    id_of: str | None         # what the id names ("robot id"), for ids


def _rule_set(cls: type, name: str) -> dict[str, Any]:
    merged: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        merged.update(klass.__dict__.get(name, {}))
    return merged


@functools.cache
def field_rules(cls: type) -> tuple[_FieldRule, ...]:
    """The checks :func:`from_document` applies to ``cls``'s fields, in field order."""
    ids, bounds = _rule_set(cls, "ID_FIELDS"), _rule_set(cls, "BOUNDS")
    rules = []
    for f in fields(cls):
        annotation = str(f.type)
        optional = annotation.endswith("| None")
        kind = annotation.replace("| None", "").strip()
        item = None
        if kind.startswith("list[") and kind.endswith("]"):
            kind, item = "list", kind[5:-1]
            if item != "str" and item not in RECORDS:
                raise TypeError(f"{cls.__name__}.{f.name}: list of {item} is not a type the decoder checks")
        elif kind not in ("str", "int", "float", "bool"):
            raise TypeError(f"{cls.__name__}.{f.name}: {annotation} is not a type the decoder checks")
        required = f.default is MISSING and f.default_factory is MISSING
        rules.append(_FieldRule(f.name, kind, optional, required, item, bounds.get(f.name), ids.get(f.name)))
    unknown = (set(ids) | set(bounds)) - {r.name for r in rules}
    if unknown:
        raise TypeError(f"{cls.__name__}: rules for fields it does not have: {', '.join(sorted(unknown))}")
    return tuple(rules)


def from_document(cls: type, doc: dict[str, Any], *, where: str | None = None) -> Any:
    """Build message ``cls`` from a decoded mapping, checking version, fields, types, ranges and ids.

    ``where`` names a record nested in a message (``RobotPlan.nodes[3]``) in error details.
    """
    owner = where or cls.__name__
    if not isinstance(doc, dict):
        raise ProtocolError("wrong-type", f"{owner} must be a map, got {type(doc).__name__}")
    if issubclass(cls, Message):
        version = doc.get("version", SCHEMA_VERSION)
        if type(version) is not int or version != SCHEMA_VERSION:
            raise ProtocolError("bad-version", f"schema version {_short(repr(version))} is not supported (this build "
                                               f"speaks {SCHEMA_VERSION})")
    rules = field_rules(cls)
    known = {r.name for r in rules}
    unknown = [k for k in doc if k not in known]
    if unknown:
        names = ", ".join(_name(str(k)) for k in sorted(map(str, unknown))[:5])
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise ProtocolError("unknown-field", f"{owner} has no field(s) {names}{more}")
    values: dict[str, Any] = {}
    for rule in rules:
        if rule.name not in doc:
            if rule.required:
                raise ProtocolError("missing-field", f"{owner} needs field {rule.name!r}")
            continue
        values[rule.name] = _check_field(owner, rule, doc[rule.name])
    return cls(**values)


def _check_field(owner: str, rule: _FieldRule, value: Any) -> Any:
    name = f"{owner}.{rule.name}"
    if value is None:
        if rule.optional:
            return None
        raise ProtocolError("wrong-type", f"{name} must not be null")
    kind = rule.kind
    if kind == "list":
        if type(value) is not list:
            raise ProtocolError("wrong-type", f"{name} must be a list, got {type(value).__name__}")
        if rule.item == "str":
            for i, item in enumerate(value):
                if type(item) is not str:
                    raise ProtocolError("wrong-type", f"{name}[{i}] must be str, got {type(item).__name__}")
            return value
        assert rule.item is not None  # every list rule names its items
        record = RECORDS[rule.item]
        return [from_document(record, item, where=f"{name}[{i}]") for i, item in enumerate(value)]
    if kind == "str":
        if type(value) is not str:
            raise ProtocolError("wrong-type", f"{name} must be str, got {type(value).__name__}")
        if rule.id_of is not None:
            check_key_chunk(value, rule.id_of)
        return value
    if kind == "bool":
        if type(value) is not bool:
            raise ProtocolError("wrong-type", f"{name} must be bool, got {type(value).__name__}")
        return value
    # numbers: a bool is an int to Python, never to this protocol
    if type(value) is bool or not isinstance(value, (int, float)) or (kind == "int" and not isinstance(value, int)):
        raise ProtocolError("wrong-type", f"{name} must be {kind}, got {type(value).__name__}")
    if kind == "float":
        value = float(value)
        if not math.isfinite(value):
            raise ProtocolError("out-of-range", f"{name} must be a finite number")
    bounds = rule.bounds or (INT64 if kind == "int" else None)
    if bounds is not None and not bounds.low <= value <= bounds.high:
        raise ProtocolError("out-of-range", f"{name} = {_short(value)} is outside {_bounds_text(bounds)}")
    return value


def _bounds_text(bounds: Bounds) -> str:
    def show(x: float) -> str:
        if isinstance(x, int) and abs(x) >= 2**20:
            power = round(math.log2(abs(x) + 1))
            return ("-" if x < 0 else "") + f"2**{power}" + ("-1" if abs(x) == 2**power - 1 else "")
        return f"{x:g}"
    return f"{show(bounds.low)}..{show(bounds.high)}"


M = TypeVar("M", bound=Message)


def decode(cls: type[M], payload: bytes, *, allow_json: bool = False,
           limit: int = MAX_PAYLOAD_BYTES) -> M:
    """Bytes to message ``cls``, or :class:`ProtocolError` with a reason code (never anything else).

    Generic in ``cls``: ``decode(Progress, data)`` is typed as a :class:`Progress`.

    A flat message in msgpack (every field a scalar: progress, releases, announces, the clock)
    that is plainly good is taken by :func:`accept_flat` in one pass; anything else, good or
    bad, goes the general way, which also explains what is wrong.
    """
    if not allow_json:
        message = accept_flat(cls, payload, limit)
        if message is not None:
            return message
    return from_document(cls, decode_document(payload, allow_json=allow_json, limit=limit, limits=cls.LIMITS))


@functools.cache
def _flat_rules(cls: type) -> tuple[dict[str, _FieldRule], int] | None:
    """``cls``'s field rules by name and how many fields are required, if no field is a list."""
    rules = field_rules(cls)
    if any(rule.kind == "list" for rule in rules):
        return None
    return {rule.name: rule for rule in rules}, sum(rule.required for rule in rules)


@functools.lru_cache(maxsize=1 << 16)
def _is_id(value: str) -> bool:
    """:func:`is_key_chunk`, remembered: the same robot and order ids come in every step."""
    return is_key_chunk(value)


def accept_flat(cls: type[M], payload: bytes, limit: int = MAX_PAYLOAD_BYTES) -> M | None:
    """The message if ``payload`` is a plainly good msgpack document of flat message ``cls``; else None.

    Why: a coordinator decodes a progress report per robot per step (10,000 a second with 1,000
    robots at 0.1 s steps), and the general path (:func:`decode_document`, then
    :func:`from_document`) walks every value twice with a function call each.  This accepts only
    what the general path accepts, with the same values (an int given for a float field becomes
    a float), in one loop over the fields; on anything unusual it returns None and the caller
    takes the general path, which gives the precise :class:`ProtocolError`.  ``tests/test_protocol``
    checks that both agree.
    """
    flat = _flat_rules(cls)  # type: ignore[arg-type]
    if flat is None or type(payload) is not bytes or not payload or len(payload) > limit:
        return None
    rules, required_count = flat
    limits: DecodeLimits = cls.LIMITS  # type: ignore[attr-defined]
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_str_len=4 * limits.max_string,
                              max_bin_len=limits.max_string, max_ext_len=limits.max_string,
                              max_array_len=limits.max_items, max_map_len=limits.max_fields)
    except Exception:  # the general path says what is wrong
        return None
    if type(doc) is not dict or len(doc) > limits.max_fields:
        return None
    required = 0
    values: dict[str, Any] = {}
    for key, value in doc.items():
        rule = rules.get(key)
        if rule is None:
            return None
        kind = type(value)
        if value is None:
            if not rule.optional:
                return None
        elif rule.kind == "str":
            if kind is not str or len(value) > limits.max_string or rule.id_of is not None and not _is_id(value):
                return None
        elif rule.kind == "int":
            bounds = rule.bounds or INT64
            if kind is not int or not bounds.low <= value <= bounds.high:
                return None
        elif rule.kind == "float":
            if kind is int:
                if not INT64.low <= value <= INT64.high:
                    return None
                value = float(value)
            elif kind is not float:
                return None
            if not math.isfinite(value) or rule.bounds is not None and not rule.bounds.low <= value <= rule.bounds.high:
                return None
        elif kind is not bool:  # rule.kind == "bool"
            return None
        values[key] = value
        required += rule.required
    if required != required_count or values.get("version", SCHEMA_VERSION) != SCHEMA_VERSION:
        return None
    return cls(**values)


def decode_task(payload: bytes, limit: int = MAX_PAYLOAD_BYTES) -> TaskRequest:
    """A task request (msgpack or JSON); its ids are checked as key chunks by :func:`decode`."""
    task = decode(TaskRequest, payload, allow_json=True, limit=limit)
    if task.goals is not None:
        if task.goal:
            raise ProtocolError("wrong-type", "a task names goal or goals, not both")
        if not task.goals or len(task.goals) > MAX_ERRANDS:
            raise ProtocolError("out-of-range", f"TaskRequest.goals must list 1..{MAX_ERRANDS} node ids, "
                                                f"got {len(task.goals)}")
        if not all(task.goals):
            raise ProtocolError("wrong-type", "TaskRequest.goals must be non-empty node ids")
        return task
    if not task.goal:
        raise ProtocolError("missing-field" if "goal" not in _task_fields(payload) else "wrong-type",
                            "TaskRequest needs a non-empty goal (a node id) or goals (a list of node ids)")
    return task


MAX_ERRANDS = 64
"""The most goals one task may list."""


def _task_fields(payload: bytes) -> set[str]:
    """The field names of a task payload that decoded (for the wording of an error)."""
    try:
        return set(decode_document(payload, allow_json=True, limits=TaskRequest.LIMITS))
    except ProtocolError:
        return set()


def task_id_of(payload: bytes) -> str | None:
    """Best effort: the ``id`` of a task payload that failed to decode, to address the rejection."""
    try:
        doc = decode_document(payload, allow_json=True, limits=TaskRequest.LIMITS)
    except ProtocolError:
        return None
    value = doc.get("id")
    return value if is_key_chunk(value) else None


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
    """Rebuild the map of :func:`graph_document`; a document that is not one is a ProtocolError."""
    try:
        graph = Graph(name=str(doc.get("name", "map")))
        for n in doc["nodes"]:
            graph.add_node(n["id"], n["x"], n["y"])
        for e in doc["edges"]:
            graph.add_edge(e["from"], e["to"], e["weight"], e["entry_angle"], e["exit_angle"], two_way=not e["one_way"])
    except (KeyError, TypeError, ValueError, AttributeError, GraphError) as exc:
        raise ProtocolError("bad-map", f"not a map document ({type(exc).__name__}: {exc})") from None
    return graph
