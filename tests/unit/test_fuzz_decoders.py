"""Every decoder of every node and bag tool takes any input (issue #34): hostile JSON (deep,
huge, not UTF-8, lone surrogates, numbers beyond float64, NaN, every field mistyped), random
and mutated bytes for the raw readers, and what a bag can hold on a contract topic.  Each one
gives a value or a ContractError whose reason is in the drop-reason table -- never another
exception -- and a message that breaks several rules is counted under the first reason of the
table (docs/topics.md, "Drop reasons").

DDS-free: messages are built and (de)serialized in-process, as the middleware hands them over.
"""

import json
import random
import struct

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_bag import bag_run
from snn_mh_contract import cdr
from snn_mh_contract import contract as c
from snn_mh_contract.workers import PeerWatch
from snn_mh_core.best_params import TRANSFORMS
from snn_mh_core.lif import LifShape

REASONS = list(c.DROP_REASONS)
RNG_SEED = 34  # the number: one fixed corpus, the same on every run


def good_messages() -> dict:
    """A valid message of every JSON topic, as the nodes encode them."""
    info = c.PlantInfo(
        "CartPole-v1",
        4,
        2,
        500,
        475.0,
        control_period_s=0.02,
        return_bounds=[0.0, 500.0],
        details={"a": {"b": [1, 2.5]}},
    )
    return {
        "plant_info": json.loads(c.encode_plant_info(info).data),
        "layout": LifShape(4, 2).layout() | {"settings": {"sim_steps": 8}},
        "request": json.loads(
            c.encode_request(c.EpisodeRequest(3, 1, 2, "proposal", 7, [0.5] * 16, "k", 4)).data
        ),
        "result": json.loads(
            c.encode_result(
                c.EpisodeResult(3, 1, 2, "current", 7, 12.5, 12, initial_obs=[0.0] * 4)
            ).data
        ),
        "decision": {"iteration": 2, "chain": 0, "proposal_id": 4, "accepted": True, "u": 0.3},
        "run_info": {"run_id": "abc", "seed": 1, "config": {"episodes": 10}},
    }


JSON_DECODERS = {
    "plant_info": [c.decode_plant_info],
    "layout": [c.decode_layout],
    "request": [c.decode_request, lambda m: c.decode_request(m, n_params=16)],
    "result": [c.decode_result],
    "decision": [c.decode_decision, c.decode_json],
    "run_info": [c.decode_run_info, c.decode_json],
}
HOSTILE_VALUES = [
    None,
    True,
    0,
    -1,
    2**53,
    2**64,
    -(2**63) - 1,
    1.5,
    float("nan"),
    "x",
    "",
    [],
    {},
    [[[]]],
    {"a": None},
    "\ud800",
    "\ufffd",
    10**400,
    "1" * 5000,
    [None] * 3,
    [float("inf")],
]


def hostile_texts() -> list[str]:
    """JSON-topic texts an attacker on the domain can send (each a whole message)."""
    deep = [
        "[" * 100000,
        "{" * 50000,
        '{"a":' * 20000 + "1" + "}" * 20000,
        "[" * 33 + "]" * 33,  # one too deep, and valid
        '{"x": "' + "[" * 1000 + '"}',  # brackets in a string do not nest: not deep
        '{"x": "\\"' + "[" * 100 + "}",  # an unterminated string full of brackets
        '"' + '\\"' * 200000 + "[" * 40,  # one pass over an unterminated string
    ]
    numbers = [
        '{"n": ' + "9" * 400 + "}",
        '{"n": -' + "9" * 5000 + "}",  # beyond Python's int() digit limit
        '{"n": 1e999}',
        '{"n": -1e999}',
        '{"n": NaN}',
        '{"n": Infinity}',
        '{"n": [1, -Infinity]}',
        '{"n": 0.' + "0" * 100000 + "1}",
    ]
    texts = [
        "",
        " ",
        "null",
        "[]",
        "42",
        '"a string"',
        "{",
        "}{",
        '{"a": 1,}',
        '{"a": 1} trailing',
        '{"\\ud800": 1}',  # a lone surrogate key
        '{"a": "\\udfff"}',
        '{"a": "\\ud83d\\ude00"}',  # a surrogate pair is fine text
        '{"a": "\ufffd"}',  # what rclpy makes of bytes that are not UTF-8
        "\x00" * 10,
        "x" * (c.MAX_JSON_CHARS + 1),
        '{"a": "' + "y" * (c.MAX_JSON_CHARS - 8) + '"}',  # just within the limit
        *deep,
        *numbers,
    ]
    # every field of every valid message replaced by every hostile value, and dropped
    for payload in good_messages().values():
        for key in payload:
            for value in HOSTILE_VALUES:
                texts.append(json.dumps({**payload, key: value}))
            texts.append(json.dumps({k: v for k, v in payload.items() if k != key}))
        texts.append(json.dumps(payload))
        texts.append(json.dumps({**payload, "extra": {"x": [1e999]}}))  # an unknown field
    # random mutations of the valid ones: cut, byte flips, repeated slices
    rng = random.Random(RNG_SEED)
    for payload in good_messages().values():
        text = json.dumps(payload)
        for _ in range(60):
            chars = list(text)
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(chars))
                chars[i] = rng.choice('{}[]":,0-9eE.\\x\ud800\ufffd ')
            texts.append("".join(chars))
            texts.append(text[: rng.randrange(len(text))])
    return texts


def rclpy_strings(texts) -> list[String]:
    """The texts as the middleware delivers them, and raw byte strings that are no UTF-8 (what a
    C++ node or Publisher.publish(bytes) can send), through rclpy's own deserializer."""
    msgs = [String(data=t) for t in texts if "\ud800" not in t and "\udfff" not in t]
    for raw in (b"\xff\xfe{}", b'{"a": "\x80"}', b"\xc3", b'{"episode_id": 1\xed\xa0\x80}'):
        wire = b"\x00\x01\x00\x00" + struct.pack("<I", len(raw) + 1) + raw + b"\x00"
        msgs.append(deserialize_message(wire, String))
    return msgs


def assert_decodes_or_drops(decode, *args):
    try:
        decode(*args)
    except c.ContractError as exc:
        assert exc.reason in c.DROP_REASONS, exc.reason
        assert len(exc.detail) <= c.MAX_DETAIL_CHARS
        return exc.reason
    return None


@pytest.fixture(scope="module")
def json_corpus():
    return rclpy_strings(hostile_texts())


@pytest.mark.parametrize("topic", list(JSON_DECODERS))
def test_every_json_decoder_takes_any_text(topic, json_corpus):
    reasons = set()
    for msg in json_corpus:
        for decode in JSON_DECODERS[topic]:
            reasons.add(assert_decodes_or_drops(decode, msg))
    # the limits and the parse are reached, not just bad_field
    assert {"too_large", "too_deep", "malformed_json", "non_finite", "bad_field"} <= reasons


def test_the_limits_and_the_text_rules():
    def reason(text):
        return assert_decodes_or_drops(c.decode_json, String(data=text))

    assert reason("[" * 100000) == reason("{" * 33) == "too_deep"
    assert reason("[" * 32 + "]" * 32) == "malformed_json"  # 32 deep: parsed (not an object)
    assert reason('{"x": "' + "[" * 1000 + '"}') is None  # brackets in a string
    assert reason("x" * (c.MAX_JSON_CHARS + 1)) == "too_large"
    assert reason('{"a": "\\ud800"}') == "malformed_json"
    assert reason('{"a": "\\ud83d\\ude00"}') is None
    assert reason('{"a": "\ufffd"}') == "malformed_json"
    for number in ("1e999", "-1e999", "NaN", "-Infinity", "9" * 400, "-" + "9" * 5000):
        assert reason('{"n": [' + number + "]}") == "non_finite", number
    assert c.decode_json(String(data='{"n": ' + "9" * 300 + "}"))["n"] == int("9" * 300)
    assert set(c.LAYOUT_TRANSFORMS) == set(TRANSFORMS)


def table_corpus(cls, n=400) -> list:
    """Messages of a table type with hostile layouts and values."""
    rng = np.random.default_rng(RNG_SEED)
    values = [0.0, -1.0, 1.0, 2.5, 2.0**53, np.nan, np.inf, -np.inf, 1e308, -0.0]
    out = []
    for _ in range(n):
        m = cls()
        dims = rng.integers(0, 4)
        m.layout.dim = [
            MultiArrayDimension(
                label="x" * int(rng.integers(0, 3)),
                size=int(rng.choice([0, 1, 2, 4, 7, 2**31, 2**32 - 1])),
                stride=int(rng.choice([0, 1, 4, 7, 14, 28, 2**32 - 1])),
            )
            for _ in range(dims)
        ]
        m.layout.data_offset = int(rng.choice([0, 0, 0, 1, 2**32 - 1]))
        size = int(rng.integers(0, 30))
        if cls is Float64MultiArray:
            m.data = [float(rng.choice(values)) for _ in range(size)]
        else:
            m.data = [int(rng.choice([0, 1, -1, 2**53, 2**63 - 1, -(2**63)])) for _ in range(size)]
        out.append(m)
    return out


def byte_corpus(valid: list[bytes], n=300) -> list[bytes]:
    rng = random.Random(RNG_SEED)
    out = [b"", b"\x00", b"\x00\x01\x00", b"\x00\x01\x00\x00", b"\x00\x07\x00\x00" + b"\x00" * 40]
    out += [bytes(rng.randrange(256) for _ in range(rng.randrange(80))) for _ in range(n)]
    for raw in valid:
        for _ in range(n // len(valid)):
            b = bytearray(raw)
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            out.append(bytes(b))
            out.append(raw[: rng.randrange(len(raw))])
            out.append(raw[:4] + b"\xff\xff\xff\x7f" + raw[8:])  # a huge first length
    return out


def test_every_table_decoder_takes_any_message_and_any_bytes():
    states = table_corpus(Float64MultiArray)
    actions = table_corpus(Int64MultiArray)
    for msg in states:
        for obs_dim in (None, 4):
            assert_decodes_or_drops(c.decode_states, msg, obs_dim)
            assert_decodes_or_drops(c.decode_state_table, serialize_message(msg), obs_dim)
    for msg in actions:
        for max_rows in (None, 1):
            assert_decodes_or_drops(c.decode_actions, msg, max_rows)
            assert_decodes_or_drops(c.decode_action_table, serialize_message(msg), max_rows)
    valid_state = c.encode_state_table(np.array([[1, 0, 0], [2, 0, 3]]), np.zeros((2, 4)))
    valid_action = c.encode_action_table(np.array([[1, 0, 0, 1]]))
    for raw in byte_corpus([valid_state, valid_action]):
        assert_decodes_or_drops(c.decode_state_table, raw, 4)
        assert_decodes_or_drops(c.decode_action_table, raw)
        assert_decodes_or_drops(c.decode_joint_state, raw)
        try:
            cdr.decode_string(raw)
        except cdr.CdrError:
            pass


def test_the_controllers_state_readers_take_any_state():
    """snn_controller_node: a JointState (decoded from its bytes) or a state array, whatever
    its names, sizes, stamps and values."""
    from sensor_msgs.msg import JointState

    from snn_policy.controller_core import JointStateReader, StateRejected, read_array

    rng = random.Random(RNG_SEED)
    names = ["cart", "pole", "", "cart\x00", "\ufffd", "x" * 1000]
    values = [0.0, -0.0, 1e308, float("nan"), float("inf"), -float("inf"), 5e-324]
    reader = JointStateReader(["cart", "pole", "cart"], ["position", "position", "velocity"])
    for _ in range(500):
        msg = JointState(
            name=[rng.choice(names) for _ in range(rng.randrange(4))],
            position=[rng.choice(values) for _ in range(rng.randrange(4))],
            velocity=[rng.choice(values) for _ in range(rng.randrange(4))],
        )
        msg.header.stamp.sec = rng.choice([0, 1, 2**31 - 1, -(2**31)])
        sec, nanosec, got_names, positions, velocities = c.decode_joint_state(
            serialize_message(msg)
        )
        for stamp in (sec + nanosec * 1e-9, float("nan"), rng.choice(values)):
            try:
                reader.read(got_names, positions, velocities, stamp)
            except StateRejected as exc:
                assert exc.reason in c.DROP_REASONS
        try:
            read_array(positions, 4)
        except StateRejected as exc:
            assert exc.reason in c.DROP_REASONS


def recorded(text: str) -> bytes:
    """A std_msgs/String's bytes as a recorder writes them (raw CDR as received)."""
    return serialize_message(String(data=text))


def test_the_bag_tools_decode_any_recorded_message():
    """bag_run.decode_recorded (every message of a contract topic in a bag) and
    diagnostic_statuses (/diagnostics, for bag_check) on everything a bag can hold."""
    texts = [t for t in hostile_texts()[::3] if "\ud800" not in t and "\udfff" not in t]
    raws = [recorded(t) for t in texts] + byte_corpus([recorded('{"a": [1, 2]}')], 200)
    raws += [b"\x00\x01\x00\x00\x05\x00\x00\x00\xff\xfe\x80d\x00"]  # a String that is no UTF-8
    for topic in bag_run.DECODERS:
        for raw in raws:
            assert_decodes_or_drops(bag_run.decode_recorded, topic, bag_run.STRING, raw)
        reason = assert_decodes_or_drops(
            bag_run.decode_recorded, topic, "std_msgs/msg/Int32", b"\x00\x01\x00\x00\x01\x00"
        )
        assert reason == "bad_layout"
    assert (
        assert_decodes_or_drops(
            bag_run.decode_recorded, c.TOPIC_EPISODE_RESULT, bag_run.STRING, raws[-1]
        )
        == "malformed_json"
    )  # the U+FFFD the live sampler sees too
    for raw in raws:
        assert isinstance(bag_run.diagnostic_statuses(bag_run.DIAGNOSTICS, raw), list)
    hostile = [{"published.a": v} for v in ("²", "-1", "1e3", "9" * 30, "", "7")]
    assert bag_run.published_by(hostile, True) == bag_run.published_by(hostile, False) == {"a": 7}
    for report in hostile:
        report["resumed"] = report["published.a"]
    assert isinstance(bag_run.published_by(hostile, False), dict)


def test_a_workers_diagnostics_are_read_whatever_they_hold():
    watch = PeerWatch()
    watch.first_request("")
    for value in ("²", "-5", "1" * 5000, "nan", "", None, "3"):
        watch.report("", "plant", "/p", {"requests_dropped": value, "steps": value}, 0.0)
    assert watch.refusal("") is not None  # 3 requests dropped in the last report


def json_msg(payload) -> String:
    return String(data=payload if isinstance(payload, str) else json.dumps(payload))


def first_in_table(*reasons) -> str:
    return min(reasons, key=REASONS.index)


def test_a_message_that_breaks_several_rules_counts_under_the_first_in_table_order():
    """docs/topics.md: "a message is counted once, under the first reason of the table that
    applies to it" -- for every kind of message, with two or three broken rules at once."""
    g = good_messages()
    nan = float("nan")

    def reason(decode, payload, *args):
        return assert_decodes_or_drops(decode, json_msg(payload), *args)

    cases = [
        # (decoder, message, extra args, the rules it breaks)
        (c.decode_json, "{" * 40 + "x", (), ("too_deep", "malformed_json")),
        (c.decode_json, "{" * 40 + "x" * c.MAX_JSON_CHARS, (), ("too_large", "too_deep")),
        (c.decode_json, '{"a": NaN, ', (), ("malformed_json", "non_finite")),
        (
            c.decode_request,
            {**g["request"], "theta": [nan], "role": "x"},
            (16,),
            ("wrong_size", "bad_field", "non_finite"),
        ),
        (
            c.decode_request,
            {**g["request"], "theta": [nan] * 16, "seed": -1},
            (16,),
            ("bad_field", "non_finite"),
        ),
        (
            c.decode_result,
            {**g["result"], "episode_return": nan, "status": "x"},
            (),
            ("bad_field", "non_finite"),
        ),
        (
            c.decode_layout,
            {**g["layout"], "n_params": 17, "kind": None},
            (),
            ("bad_layout", "bad_field"),
        ),
        (
            c.decode_plant_info,
            {**g["plant_info"], "contract_version": "1.0", "env_id": ""},
            (),
            ("bad_field", "bad_version"),
        ),
        (
            c.decode_plant_info,
            {**g["plant_info"], "contract_version": 1, "reward_threshold": nan},
            (),
            ("non_finite", "bad_version"),
        ),
        (c.decode_plant_info, {"contract_version": "1.1"}, (), ("bad_field", "bad_version")),
    ]
    for decode, payload, args, broken in cases:
        assert reason(decode, payload, *args) == first_in_table(*broken), (payload, broken)

    def table(cls, rows, cols, data, offset=0, strides=None):
        m = cls()
        strides = strides or (rows * cols, cols)
        m.layout.dim = [
            MultiArrayDimension(label="rows", size=rows, stride=strides[0]),
            MultiArrayDimension(label="f", size=cols, stride=strides[1]),
        ]
        m.layout.data_offset = offset
        m.data = data
        return m

    F = Float64MultiArray
    state = [1.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4]
    tables = [
        (table(F, 1, 7, [nan] * 7, offset=1), ("bad_layout", "non_finite", "bad_field")),
        (table(F, 1, 6, [nan] * 6), ("wrong_size", "non_finite")),
        (table(F, 1, 7, [-1.0, 0, 0, nan, 0, 0, 0]), ("bad_field", "non_finite")),
        (table(F, 1, 7, [0.0] + state[1:]), ("bad_field",)),  # episode_id 0
        (table(F, 2, 7, state * 2, strides=(7, 7)), ("bad_layout",)),
    ]
    for msg, broken in tables:
        want = first_in_table(*broken)
        assert assert_decodes_or_drops(c.decode_states, msg, 4) == want, broken
        assert assert_decodes_or_drops(c.decode_state_table, serialize_message(msg), 4) == want
    too_many = table(Int64MultiArray, 2, 4, [-1, 0, 0, 0, 1, 0, 0, 0])  # 2 rows, batch_size 1
    assert assert_decodes_or_drops(c.decode_action_table, serialize_message(too_many), 1) == (
        first_in_table("wrong_size", "bad_field")
    )
    # who may publish comes first of all (checked by the nodes, before the codec)
    assert REASONS[:2] == ["request_conflict", "announcement_conflict"]
    codec = [
        "too_large",
        "too_deep",
        "malformed_json",
        "bad_layout",
        "wrong_size",
        "bad_field",
        "non_finite",
        "bad_version",
    ]
    assert REASONS[2:10] == codec
