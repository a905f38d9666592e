"""The wire protocol's decoder: every limit, every id rule, and fuzzing.

The contract under test: whatever bytes arrive, ``decode`` returns a message of the class asked
for, whose fields all have their types, ranges and (for ids) key-chunk shape, or it raises
``ProtocolError`` with a stable code.  Nothing else may leave it: a ``RecursionError`` or a
``ValueError`` from Python's own parsers would reach the daemon as its own ``internal-error``
instead of an ordinary rejection.
"""

from __future__ import annotations

import dataclasses
import json
import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chronofleet.shared import protocol as P
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.protocol import (DOCUMENT_LIMITS, MAX_ID_LENGTH, MAX_PAYLOAD_BYTES, MESSAGE_LIMITS, Announce,
                             AnnounceReply, Clock, Keys, Message, PlanNode, Progress, ProtocolError, Release,
                             RobotPlan, TaskRequest, TaskStatus, check_key_chunk, decode, decode_document,
                             decode_task, encode, plain, task_id_of)

FUZZ = settings(deadline=None, max_examples=300, suppress_health_check=[HealthCheck.too_slow])

# one valid document of every message, for the field-by-field tests
VALID: dict[type[Message], dict] = {
    TaskRequest: {"id": "t1", "goal": "1,1", "robot": "r1", "priority": 3},
    TaskStatus: {"task_id": "t1", "state": "planned", "robot": "r1", "goal": "1,1", "planned_arrival_step": 9},
    RobotPlan: {"robot": "r1", "order_id": "t1", "order_update_id": 2, "start_step": 5,
                "path": ["0,0", "0,0->1,0", "1,0"],
                "nodes": [{"node_id": "0,0", "sequence_id": 0, "step": 5, "released": True},
                          {"node_id": "1,0", "sequence_id": 2, "step": 7, "released": False}],
                "epoch": 1.7e9, "step_seconds": 0.2, "released_index": 1},
    Release: {"robot": "r1", "order_id": "t1", "order_update_id": 2, "released_index": 2},
    Progress: {"robot": "r1", "step": 12, "node": "1,0", "heading": 90.0, "state": "driving", "order_id": "t1",
               "position": "1,0", "plan_index": 2, "released_index": 2},
    Announce: {"robot": "r1", "node": "0,0", "heading": None},
    AnnounceReply: {"robot": "r1", "ok": True, "reason": "", "epoch": 1.7e9, "step_seconds": 0.2, "step": 4},
    Clock: {"epoch": 1.7e9, "step_seconds": 0.2, "step": 4},
}
MESSAGES = list(VALID)


def error_of(cls: type[Message], payload: bytes, **kw) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(cls, payload, **kw)
    return info.value


def task_error(payload: bytes) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode_task(payload)
    return info.value


def nested_list_json(depth: int) -> bytes:
    return b'{"id": "t", "goal": ' + b"[" * depth + b"]" * depth + b"}"


# -- the valid documents decode ----------------------------------------------------------------

@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_every_valid_message_decodes_and_round_trips(cls):
    message = decode(cls, msgpack.packb(VALID[cls]))
    assert isinstance(message, cls)
    assert decode(cls, encode(message)) == message
    if cls is RobotPlan:
        assert message.nodes[1] == PlanNode("1,0", 2, 7, released=False)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_to_dict_is_the_document_asdict_makes_and_shares_nothing_with_the_message(cls):
    message = decode(cls, msgpack.packb(VALID[cls]))
    doc = message.to_dict()
    assert doc == dataclasses.asdict(message)
    assert [type(v) for v in doc.values()] == [type(v) for v in dataclasses.asdict(message).values()]
    for name, value in doc.items():  # lists are copies: changing the document leaves the message be
        if isinstance(value, list):
            assert value is not getattr(message, name)
            if value and isinstance(value[0], dict):
                assert isinstance(getattr(message, name)[0], PlanNode)


@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
                    lambda inner: st.lists(inner, max_size=4) | st.tuples(inner, inner)
                    | st.dictionaries(st.text(max_size=3), inner, max_size=3), max_leaves=20))
@FUZZ
def test_plain_copies_any_nesting_as_asdict_does(value):
    holder = Release(robot="r1", order_id="t", order_update_id=1, released_index=0)
    holder.order_id = value  # any value a field might hold
    assert plain(holder) == dataclasses.asdict(holder)


def test_a_plan_as_robots_receive_it_may_be_long():
    path = ["0,0"] * 50_000
    plan = RobotPlan.from_path("r1", "t1", 1, 0, path, 0.0, 1.0)
    assert len(decode(RobotPlan, encode(plan), limit=4 << 20).path) == 50_000
    status = {"robots": {f"r{i}": {"node": "0,0"} for i in range(5_000)}}  # documents: one field per robot
    assert len(decode_document(encode(status), limit=1 << 30)["robots"]) == 5_000


# -- limits: depth -----------------------------------------------------------------------------

@pytest.mark.parametrize("depth", [MESSAGE_LIMITS.max_depth, 1_000, 5_000, 30_000])
def test_json_nested_too_deep_is_too_deep_however_deep(depth):
    err = task_error(nested_list_json(depth))
    assert err.code == "too-deep" and f"limit is {MESSAGE_LIMITS.max_depth}" in err.detail


def test_json_depth_ignores_brackets_inside_strings():
    payload = b'{"id": "t-brackets", "goal": "' + b"[{" * 2_000 + b'\\"]"}'
    assert decode_task(payload).goal == "[{" * 2_000 + '"]'
    assert P.json_depth('{"a": [1, {"b": [2]}], "c": "[[[[", "d": "\\\\"}') == 4
    assert P.json_depth('{"a": "unterminated [[[[[') == 1


def test_json_depth_is_linear_on_pathological_quotes():
    # an unterminated string made of escaped quotes: a naive string regex would be quadratic
    text = '{"a": "' + '\\"' * 30_000 + "\\"
    assert P.json_depth(text) == 1
    assert task_error(text.encode()).code == "undecodable"


@pytest.mark.parametrize("depth", [MESSAGE_LIMITS.max_depth, 2_000, 60_000])
def test_msgpack_nested_too_deep_is_too_deep(depth):
    inner = b"\x91" * depth + b"\xc0"  # fixarrays of one, nested: depth + 1 levels with the top map
    payload = b"\x82\xa2id\xa1t\xa4goal" + inner
    assert task_error(payload).code == "too-deep"


def test_depth_limit_admits_the_deepest_message():
    # RobotPlan -> nodes -> node is 3 levels: one spare below the limit of 4
    assert MESSAGE_LIMITS.max_depth == 4
    doc = dict(VALID[RobotPlan], path=["0,0"])
    decode(RobotPlan, msgpack.packb(doc))
    doc["nodes"] = [{"node_id": [["x"]], "sequence_id": 0, "step": 0}]  # 5 levels
    assert error_of(RobotPlan, msgpack.packb(doc)).code == "too-deep"


# -- limits: integers and numbers --------------------------------------------------------------

@pytest.mark.parametrize("literal", [b"9" * 20, b"9" * 4_301, b"9" * 50_000, b"-" + b"9" * 5_000,
                                     b"9223372036854775808", b"-9223372036854775809"])
def test_json_integers_beyond_int64_are_out_of_range(literal):
    err = task_error(b'{"id": "t", "goal": "1,1", "priority": ' + literal + b"}")
    assert err.code == "out-of-range" and "64-bit" in err.detail


def test_json_integers_at_int64_edges_decode_then_meet_the_field_range():
    top = decode_document(b'{"n": 9223372036854775807, "m": -9223372036854775808}', allow_json=True)
    assert top == {"n": 2**63 - 1, "m": -(2**63)}
    err = task_error(b'{"id": "t", "goal": "1,1", "priority": 9223372036854775807}')
    assert err.code == "out-of-range" and "TaskRequest.priority" in err.detail


def test_msgpack_uint64_is_out_of_range():
    err = task_error(msgpack.packb({"id": "t", "goal": "1,1", "priority": 2**64 - 1}))
    assert err.code == "out-of-range"
    err = error_of(Progress, msgpack.packb({**VALID[Progress], "step": 2**63}))
    assert err.code == "out-of-range"


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400"])
def test_json_non_finite_numbers_are_out_of_range(literal):
    assert task_error(b'{"id": "t", "goal": "1,1", "x": ' + literal + b"}").code == "out-of-range"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_msgpack_non_finite_floats_are_out_of_range(value):
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "heading": value})).code == "out-of-range"


def _bounded_fields():
    for cls in [*MESSAGES, PlanNode]:
        for rule in P.field_rules(cls):
            if rule.bounds is not None:
                yield cls, rule.name, rule.bounds, rule.kind


def _with_field(cls, name, value) -> bytes:
    if cls is PlanNode:
        doc = dict(VALID[RobotPlan])
        doc["nodes"] = [dict(doc["nodes"][0], **{name: value})]
        return msgpack.packb(doc)
    return msgpack.packb({**VALID[cls], name: value})


@pytest.mark.parametrize("cls,name,bounds,kind", list(_bounded_fields()),
                         ids=lambda v: v.__name__ if isinstance(v, type) else str(v))
def test_every_numeric_field_keeps_to_its_range(cls, name, bounds, kind):
    target = RobotPlan if cls is PlanNode else cls
    for inside in (bounds.low, bounds.high):
        decode(target, _with_field(cls, name, inside))
    if kind == "int":
        outside = (bounds.low - 1, bounds.high + 1)
    else:
        outside = (bounds.low / 2 if bounds.low > 0 else bounds.low - 1, bounds.high * 2)
    for value in outside:
        if P.INT64.low <= value <= P.INT64.high:
            err = error_of(target, _with_field(cls, name, value))
            assert err.code == "out-of-range" and name in err.detail, (name, value, err)


def test_the_documented_ranges():
    assert P.STEPS == (0, 2**40) and P.PRIORITIES == (-(2**31), 2**31 - 1)
    # a forged progress with step 2**63-1 (it would keep the robot from ever being silent)
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "step": 2**63 - 1})).code == "out-of-range"
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "step": -1})).code == "out-of-range"
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "plan_index": -1})).code == "out-of-range"
    assert decode(Progress, msgpack.packb({**VALID[Progress], "released_index": -1})).released_index == -1
    assert error_of(Clock, msgpack.packb({**VALID[Clock], "step_seconds": 0.0})).code == "out-of-range"
    assert error_of(TaskRequest, msgpack.packb({**VALID[TaskRequest], "header_id": -5})).code == "out-of-range"


def test_booleans_are_not_numbers_and_numbers_are_not_booleans():
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "step": True})).code == "wrong-type"
    assert error_of(AnnounceReply, msgpack.packb({**VALID[AnnounceReply], "ok": 1})).code == "wrong-type"
    assert error_of(Progress, msgpack.packb({**VALID[Progress], "step": 3.0})).code == "wrong-type"
    assert decode(Progress, msgpack.packb({**VALID[Progress], "heading": 90})).heading == 90.0


# -- limits: strings, lists, maps --------------------------------------------------------------

@pytest.mark.parametrize("size", [MESSAGE_LIMITS.max_string + 1, 4 * MESSAGE_LIMITS.max_string + 1])
def test_strings_longer_than_the_limit_are_too_large(size):
    # below 4x the limit msgpack builds the string and the walk refuses it; above, msgpack refuses it unbuilt
    err = task_error(msgpack.packb({"id": "t", "goal": "x" * size}))
    assert err.code == "too-large" and "string" in err.detail
    err = task_error(json.dumps({"id": "t", "goal": "x" * size}).encode())
    assert err.code == "too-large"


def test_a_string_at_the_limit_is_fine_and_field_names_count_too():
    assert decode_task(msgpack.packb({"id": "t", "goal": "x" * MESSAGE_LIMITS.max_string})).goal
    err = task_error(msgpack.packb({"id": "t", "goal": "1", "k" * (MESSAGE_LIMITS.max_string + 1): 1}))
    assert err.code == "too-large" and "field name" in err.detail


def test_lists_longer_than_the_limit_are_too_large():
    n = MESSAGE_LIMITS.max_items + 1
    assert task_error(msgpack.packb({"id": "t", "goal": [0] * n})).code == "too-large"
    assert task_error(json.dumps({"id": "t", "goal": [0] * n}).encode()).code == "too-large"
    # a list at the limit passes the limit (and then fails the type check)
    assert task_error(msgpack.packb({"id": "t", "goal": [0] * (n - 1)})).code == "wrong-type"


def test_maps_with_more_fields_than_the_limit_are_too_large():
    doc = {"id": "t", "goal": "1,1", **{f"f{i}": i for i in range(MESSAGE_LIMITS.max_fields)}}
    assert task_error(msgpack.packb(doc)).code == "too-large"
    assert task_error(json.dumps(doc).encode()).code == "too-large"
    doc = {"id": "t", "goal": "1,1", **{f"f{i}": i for i in range(MESSAGE_LIMITS.max_fields - 2)}}
    err = task_error(msgpack.packb(doc))
    assert err.code == "unknown-field" and "and 57 more" in err.detail and len(err.detail) < 200


def test_the_payload_limit_comes_first():
    err = task_error(b'{"id": "t", "goal": "' + b"x" * MAX_PAYLOAD_BYTES + b'"}')
    assert err.code == "too-large" and "exceeds the limit of 65536" in err.detail


@pytest.mark.parametrize("payload,code", [
    (msgpack.packb({"id": "t", "goal": "1", b"bytes-key": 1}), "wrong-type"),          # would break sorting names
    (msgpack.packb({"id": "t", "goal": b"1,1"}, use_bin_type=True), "wrong-type"),     # bin
    (msgpack.packb({"id": "t", "goal": msgpack.ExtType(3, b"x")}), "wrong-type"),      # extension
    (b"\x82\xa2id\xa1t\xa4goal\xd6\xff\x00\x00\x00\x01", "wrong-type"),               # timestamp extension
    (b'{"id": "t", "goal": "\\ud800"}', "undecodable"),                               # lone surrogate
    (b'{"id": "t", "goal": "1", "goal": 2}', "wrong-type"),                            # JSON: the last one counts
    (b'{"id": "t", "goal": "1"} trailing', "undecodable"),
    (b'\xff{"id": "t"}', "undecodable"),
    (b'{"id": "t", "goal": "\xff"}', "undecodable"),                                 # not UTF-8
])
def test_values_the_protocol_does_not_use_are_refused(payload, code):
    assert task_error(payload).code == code


def test_error_details_are_one_bounded_line():
    err = task_error(msgpack.packb({"id": "t", "goal": "1", "x\ny" * 1000: 1}))
    assert err.code == "unknown-field" and "\n" not in str(err) and len(err.detail) <= P.MAX_DETAIL
    err = task_error(msgpack.packb({"id": "\n" * 100, "goal": "1"}))
    assert err.code == "bad-id" and "\n" not in str(err)


# -- ids ---------------------------------------------------------------------------------------

BAD_IDS = ["*", "**", "$*", "a*", "a/b", "/", "a?b", "a#b", "a@b", "a b", "a$b", "x" * (MAX_ID_LENGTH + 1),
           "tab\there", "new\nline", "nul\x00", "nbsp\u00a0", "\u200b"]
GOOD_IDS = ["r1", "robot-07", "t_1.2", "x" * MAX_ID_LENGTH, "ünïcode", "a,b", "a:b", "aside-3"]

ID_FIELDS = [(cls, name) for cls in MESSAGES for name in P._rule_set(cls, "ID_FIELDS")]


def test_every_id_field_is_declared():
    # every field that names a robot, task or order is an id, except the reply's echo of a key
    # (documented in AnnounceReply)
    named_like_ids = {(cls, f.name) for cls in MESSAGES for f in dataclasses.fields(cls)
                      if f.name in ("robot", "id", "task_id", "order_id")}
    assert named_like_ids - set(ID_FIELDS) == {(AnnounceReply, "robot")}
    assert set(ID_FIELDS) <= named_like_ids


@pytest.mark.parametrize("cls,name", ID_FIELDS, ids=lambda v: v.__name__ if isinstance(v, type) else v)
def test_every_id_field_is_a_key_chunk(cls, name):
    for bad in BAD_IDS:
        err = error_of(cls, msgpack.packb({**VALID[cls], name: bad}))
        assert err.code == "bad-id", (name, bad, err)
    assert error_of(cls, msgpack.packb({**VALID[cls], name: ""})).code == "wrong-type"
    for good in GOOD_IDS:
        assert getattr(decode(cls, msgpack.packb({**VALID[cls], name: good})), name) == good


def test_ids_in_json_tasks_are_key_chunks_too():
    assert task_error(b'{"id": "*", "goal": "1,1"}').code == "bad-id"
    assert task_error(b'{"id": "t", "goal": "1,1", "robot": "**"}').code == "bad-id"
    assert task_error(b'{"id": "t\\u0000", "goal": "1,1"}').code == "bad-id"


def test_task_id_of_reads_only_valid_ids():
    assert task_id_of(b'{"id": "t-ok", "goal": 5}') == "t-ok"
    assert task_id_of(b'{"id": "$*", "goal": "1"}') is None
    assert task_id_of(nested_list_json(5_000)) is None
    assert task_id_of(b'{"id": "t", "p": ' + b"9" * 5_000 + b"}") is None


def test_robot_of_refuses_keys_whose_id_chunk_is_not_an_id():
    keys = Keys("f1")
    assert keys.robot_of("chronofleet/f1/robots/r7/progress") == "r7"
    for chunk in ("*", "**", "$*", "a$*b", "r 1"):
        assert keys.robot_of(f"chronofleet/f1/robots/{chunk}/announce") is None, chunk
    assert keys.robot_of("chronofleet/f2/robots/r7/progress") is None
    assert keys.robot_of("chronofleet/f1/robots/r7/x/progress") is None
    assert keys.robot_of("other/f1/robots/r7/progress") is None


def test_keys_are_never_built_from_a_bad_id():
    keys = Keys("f1")
    assert keys.robot("r1", "plan") == "chronofleet/f1/robots/r1/plan"
    for bad in ("*", "**", "$*", "a/b", ""):
        with pytest.raises(ProtocolError):
            keys.robot(bad, "plan")
        with pytest.raises(ProtocolError):
            keys.task_status(bad)
    with pytest.raises(ProtocolError):
        Keys("*")


def test_check_key_chunk_reasons():
    with pytest.raises(ProtocolError, match="robot id 'r/1' must not contain '/'"):
        check_key_chunk("r/1", "robot id")
    with pytest.raises(ProtocolError, match="longer than 128 characters"):
        check_key_chunk("x" * 5000, "task id")
    with pytest.raises(ProtocolError, match="must be a non-empty string"):
        check_key_chunk(7, "task id")


def test_the_map_document_round_trips_and_a_bad_one_is_a_protocol_error():
    graph = grid_from_passable([[True, True], [True, False]], name="g")
    doc = decode_document(encode(P.graph_document(graph)), limit=1 << 26)
    assert sorted(P.graph_from_document(doc).nodes) == sorted(graph.nodes)
    for bad in ({}, {"nodes": [{"id": "a"}]}, {"nodes": [], "edges": [{"from": "a"}]}, {"nodes": 5, "edges": []},
                {"nodes": [{"id": "a", "x": 0, "y": 0}] * 2, "edges": []}):
        with pytest.raises(ProtocolError) as info:
            P.graph_from_document(bad)
        assert info.value.code == "bad-map"


# -- fuzzing -----------------------------------------------------------------------------------

def assert_decodes_or_refuses(cls: type[Message], payload: bytes, **kw) -> None:
    """The contract: a message of ``cls`` that encodes back, or a ProtocolError; nothing else."""
    try:
        message = decode(cls, payload, **kw)
    except ProtocolError as err:
        assert err.code and "\n" not in str(err) and len(err.detail) <= P.MAX_DETAIL
        return
    assert isinstance(message, cls)
    assert decode(cls, encode(message), limit=1 << 30) == message  # what is accepted can be echoed


@FUZZ
@given(st.binary(max_size=512), st.sampled_from(MESSAGES))
def test_fuzz_random_bytes(payload, cls):
    assert_decodes_or_refuses(cls, payload, allow_json=cls is TaskRequest)


@FUZZ
@given(st.binary(max_size=256))
def test_fuzz_random_bytes_after_a_brace_are_read_as_json(tail):
    assert_decodes_or_refuses(TaskRequest, b"{" + tail, allow_json=True)
    task_id = task_id_of(b"{" + tail)
    assert task_id is None or P.is_key_chunk(task_id)


# values as hostile senders make them: extremes of every type, deep and wide containers
edge_ints = st.one_of(st.integers(-(2**63), 2**64 - 1), st.sampled_from(
    [0, -1, 1, 2**31, 2**40, 2**40 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), -(2**63) - 1]))
edge_floats = st.floats(allow_nan=True, allow_infinity=True)
edge_text = st.one_of(st.text(max_size=20), st.sampled_from(BAD_IDS + GOOD_IDS + ["1,1", "0,0->1,0", "\ud800"]),
                      st.integers(4000, 5000).map(lambda n: "x" * n))
scalars = st.one_of(st.none(), st.booleans(), edge_ints, edge_floats, edge_text, st.binary(max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                       st.dictionaries(edge_text, inner, max_size=6)),
                      max_leaves=30)


@st.composite
def hostile_documents(draw, cls):
    """A valid document of ``cls`` with some fields replaced, dropped or added."""
    doc = dict(VALID[cls])
    names = [f.name for f in dataclasses.fields(cls)]
    for name in draw(st.lists(st.sampled_from(names), max_size=4)):
        doc[name] = draw(values)
    for name in draw(st.lists(st.sampled_from(names), max_size=2)):
        doc.pop(name, None)
    if draw(st.booleans()) and draw(st.booleans()):
        doc[draw(edge_text)] = draw(values)
    return doc


def _msgpack_bytes(doc) -> bytes | None:
    try:
        return msgpack.packb(doc, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return None  # not representable in msgpack (e.g. an int beyond uint64): nothing to send


def _json_bytes(doc) -> bytes | None:
    try:
        return json.dumps(doc, allow_nan=True).encode("utf-8", "surrogatepass")
    except (TypeError, ValueError):
        return None  # bytes have no JSON form


@FUZZ
@given(st.data(), st.sampled_from(MESSAGES))
def test_fuzz_hostile_documents_in_msgpack(data, cls):
    payload = _msgpack_bytes(data.draw(hostile_documents(cls)))
    if payload is not None:
        assert_decodes_or_refuses(cls, payload)


@FUZZ
@given(st.data())
def test_fuzz_hostile_tasks_in_json(data):
    payload = _json_bytes(data.draw(hostile_documents(TaskRequest)))
    if payload is not None:
        assert_decodes_or_refuses(TaskRequest, payload, allow_json=True)


@FUZZ
@given(values, st.sampled_from(MESSAGES))
def test_fuzz_any_value_as_a_message(value, cls):
    for payload in (_msgpack_bytes(value), _json_bytes(value)):
        if payload is not None:
            assert_decodes_or_refuses(cls, payload, allow_json=True)


@FUZZ
@given(st.integers(1, 3_000), st.sampled_from([b"[", b'{"a":']), st.booleans())
def test_fuzz_deep_nesting_in_json(depth, opener, closed):
    closer = b"]" if opener == b"[" else b"}"
    payload = b'{"id": "t", "goal": ' + opener * depth + b"1" + (closer * depth if closed else b"") + b"}"
    err = task_error(payload)
    assert err.code in ("too-deep", "wrong-type", "unknown-field", "undecodable")
    if depth >= MESSAGE_LIMITS.max_depth:
        assert err.code == "too-deep"


@FUZZ
@given(st.integers(1, 3_000), st.sampled_from([b"\x91", b"\x81\xa1a"]))
def test_fuzz_deep_nesting_in_msgpack(depth, opener):
    payload = b"\x82\xa2id\xa1t\xa4goal" + opener * depth + b"\x01"
    err = task_error(payload)
    assert err.code == ("too-deep" if depth >= MESSAGE_LIMITS.max_depth else "wrong-type")


@FUZZ
@given(st.integers(0, 60_000), st.sampled_from([b"", b"-"]), st.sampled_from([b"", b".5", b"e3", b"e-999999"]))
def test_fuzz_long_numbers_in_json(digits, sign, tail):
    payload = b'{"id": "t", "goal": "1,1", "priority": ' + sign + b"1" + b"0" * digits + tail + b"}"
    assert_decodes_or_refuses(TaskRequest, payload, allow_json=True)


def test_documents_have_the_same_guards_with_wider_limits():
    assert DOCUMENT_LIMITS.max_depth > MESSAGE_LIMITS.max_depth
    with pytest.raises(ProtocolError) as info:
        decode_document(b"\x91" * 5_000 + b"\xc0", limit=1 << 30)
    assert info.value.code == "too-deep"
    with pytest.raises(ProtocolError) as info:
        decode_document(msgpack.packb({"n": 2**64 - 1}), limit=1 << 30)
    assert info.value.code == "out-of-range"


def test_a_task_names_a_goal_or_a_list_of_goals_and_says_which_is_missing():
    task = decode_task(b'{"id": "t", "goals": ["3,4", "17,2"]}')
    assert task.errands == ["3,4", "17,2"] and task.goal == ""
    assert decode_task(b'{"id": "t", "goal": "3,4"}').errands == ["3,4"]
    both = task_error(b'{"id": "t", "goal": "1,1", "goals": ["3,4"]}')
    assert both.code == "wrong-type" and "not both" in both.detail
    assert task_error(b'{"id": "t", "goals": []}').code == "out-of-range"
    assert task_error(b'{"id": "t", "goals": ["3,4", ""]}').code == "wrong-type"
    missing = task_error(b'{"id": "t"}')
    assert missing.code == "missing-field" and "goal" in missing.detail and "goals" in missing.detail
    assert task_error(b'{"id": "t", "goals": "3,4"}').code == "wrong-type"


def _general_decode(cls, payload):
    """The general path alone (what ``decode`` did before the flat fast path)."""
    try:
        return P.from_document(cls, decode_document(payload, limits=cls.LIMITS))
    except ProtocolError as err:
        return err.code


@FUZZ
@given(st.data(), st.sampled_from([c for c in MESSAGES if P._flat_rules(c) is not None]))
def test_the_flat_fast_path_accepts_only_what_the_general_path_accepts_with_the_same_values(data, cls):
    doc = data.draw(st.one_of(st.just(dict(VALID[cls])), hostile_documents(cls)))
    payload = _msgpack_bytes(doc)
    if payload is None:
        return
    fast = P.accept_flat(cls, payload)
    general = _general_decode(cls, payload)
    if fast is not None:
        assert isinstance(general, cls), f"fast path took what the general path refuses ({general})"
        stamped = {"header_id", "timestamp"} - set(doc)  # made afresh for each message that lacks them
        names = [f.name for f in dataclasses.fields(cls) if f.name not in stamped]
        assert [getattr(fast, n) for n in names] == [getattr(general, n) for n in names]
        assert [type(getattr(fast, n)) for n in names] == [type(getattr(general, n)) for n in names]


def test_the_flat_fast_path_takes_every_valid_flat_message_and_leaves_lists_to_the_general_path():
    flat = [c for c in MESSAGES if P._flat_rules(c) is not None]
    assert Progress in flat and Release in flat and Announce in flat and RobotPlan not in flat
    for cls in flat:
        payload = encode(cls(**VALID[cls]))
        taken = P.accept_flat(cls, payload)
        assert taken is not None and dataclasses.asdict(taken) == dataclasses.asdict(decode(cls, payload))
    assert P.accept_flat(RobotPlan, encode(RobotPlan(**{**VALID[RobotPlan], "nodes": []}))) is None
    # an int for a float field becomes a float, as the general path makes it
    taken = P.accept_flat(Progress, encode({**VALID[Progress], "heading": 90}))
    assert taken is not None and type(taken.heading) is float
