"""The raw CDR codec of the step tables (snn_mh_contract.cdr, contract.*_table): its bytes are the
wire format every other reader and writer uses, and it checks tables exactly as the message codec.

Independent references: rclpy's serialize_message / deserialize_message (the middleware's own
Fast-CDR) and the rosbags package's CDR codec (what the bag tools read with).
"""

import struct
import subprocess
import sys

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension

from snn_mh_contract import cdr
from snn_mh_contract import contract as c

STORE = get_typestore(Stores.ROS2_JAZZY)
F64, I64 = "std_msgs/msg/Float64MultiArray", "std_msgs/msg/Int64MultiArray"
SHAPES = [(1, 4), (2, 4), (3, 6), (64, 4), (7, 12), (256, 4), (5, 100)]  # (rows, obs_dim)


def random_states(rows, obs_dim, seed=0):
    rng = np.random.default_rng(seed)
    ids = np.stack(
        [rng.integers(1, 2**53, rows), rng.integers(0, 9, rows), rng.integers(0, 10**6, rows)], 1
    )
    return ids, rng.normal(size=(rows, obs_dim)) * 10.0 ** rng.integers(-300, 300, (rows, obs_dim))


def state_msg(ids, obs):
    return c.encode_states(
        [c.StateRow(int(e), int(a), int(s), o) for (e, a, s), o in zip(ids, obs)]
    )


def random_actions(rows, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.integers(1, 2**53, rows),
            rng.integers(0, 9, rows),
            rng.integers(0, 10**6, rows),
            rng.integers(-(2**63), 2**63 - 1, rows),  # the action column is the plant's to check
        ],
        1,
    )


def action_msg(table):
    return c.encode_actions([c.ActionRow(*r) for r in table.tolist()])


def padding_positions(labels) -> set[int]:
    """Byte positions of a two-dim MultiArray's alignment padding, from the CDR rules alone
    (alignment counts from the end of the 4-byte encapsulation header): after each label
    string to 4, and before the 8-byte values to 8."""
    pads, pos = set(), 4 + 4  # header, n_dims
    for label in labels:
        pos += 4 + len(label) + 1  # length, characters, NUL
        pads |= set(range(pos, pos + (-(pos - 4) % 4)))
        pos += -(pos - 4) % 4 + 8  # size, stride
    pos += 8  # data_offset, n_values
    return pads | set(range(pos, pos + (-(pos - 4) % 8)))


def rosbags_msg(typename, rows, cols, label, data):
    dim = STORE.types["std_msgs/msg/MultiArrayDimension"]
    layout = STORE.types["std_msgs/msg/MultiArrayLayout"]
    return STORE.types[typename](
        layout=layout(dim=[dim("rows", rows, rows * cols), dim(label, cols, cols)], data_offset=0),
        data=np.asarray(data),
    )


@pytest.mark.parametrize("rows,obs_dim", SHAPES)
def test_state_bytes_are_the_wire_format(rows, obs_dim):
    ids, obs = random_states(rows, obs_dim)
    raw = c.encode_state_table(ids, obs)
    msg = state_msg(ids, obs)
    table = np.hstack([ids.astype(np.float64), obs])
    # rosbags writes the same bytes, padding included
    label = "episode_id,attempt,step,obs[%d]" % obs_dim
    ref = STORE.serialize_cdr(rosbags_msg(F64, rows, 3 + obs_dim, label, table.ravel()), F64)
    assert raw == bytes(ref)
    # rclpy's serializer: the same bytes except for its padding, which holds whatever was in its
    # buffer (often not zero; ours is always zero)
    theirs = serialize_message(msg)
    pads = padding_positions(["rows", label])
    assert len(raw) == len(theirs)
    assert [i for i in range(len(raw)) if raw[i] != theirs[i] and i not in pads] == []
    assert all(raw[i] == 0 for i in pads)
    # and both deserializers read back the message the message codec builds
    back = deserialize_message(raw, Float64MultiArray)
    assert back.layout == msg.layout and back.data.tobytes() == msg.data.tobytes()
    bag = STORE.deserialize_cdr(raw, F64)
    assert [(d.label, d.size, d.stride) for d in bag.layout.dim] == [
        (d.label, d.size, d.stride) for d in msg.layout.dim
    ]
    assert bag.layout.data_offset == 0 and bag.data.tobytes() == table.tobytes()


def test_what_rclpys_serialize_message_writes_differently():
    """ "rclpy's serialize_message re-pads some types" (the recorder's docstring), exactly: its
    padding bytes are not written (whatever its buffer held), and its length is Fast-CDR's
    size estimate, which for an empty float64 sequence still counts the alignment to 8: an
    empty table is 4 bytes longer than its content.  Readers ignore both."""
    empty = serialize_message(Float64MultiArray())
    content = bytes(
        STORE.serialize_cdr(
            STORE.types[F64](
                layout=STORE.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                data=np.zeros(0),
            ),
            F64,
        )
    )
    assert len(content) == 16 and len(empty) == 20 and empty[:16] == content
    assert deserialize_message(empty, Float64MultiArray) == Float64MultiArray()
    assert reason_of(c.decode_state_table, empty, 4) == reason_of(
        c.decode_states, Float64MultiArray(), 4
    )


@pytest.mark.parametrize("rows", [1, 2, 3, 64, 256])
def test_action_bytes_are_the_wire_format(rows):
    table = random_actions(rows)
    raw = c.encode_action_table(table)
    msg = action_msg(table)
    ref = STORE.serialize_cdr(rosbags_msg(I64, rows, 4, cdr.ACTION_LABEL, table.ravel()), I64)
    assert raw == bytes(ref)
    theirs = serialize_message(msg)
    pads = padding_positions(["rows", cdr.ACTION_LABEL])
    assert len(raw) == len(theirs)
    assert [i for i in range(len(raw)) if raw[i] != theirs[i] and i not in pads] == []
    back = deserialize_message(raw, Int64MultiArray)
    assert back.layout == msg.layout and back.data.tobytes() == msg.data.tobytes()
    assert STORE.deserialize_cdr(raw, I64).data.tobytes() == table.tobytes()


@pytest.mark.parametrize("rows,obs_dim", SHAPES)
def test_decoding_bytes_gives_what_the_message_codec_gives(rows, obs_dim):
    ids, obs = random_states(rows, obs_dim, seed=rows)
    msg = state_msg(ids, obs)
    want = c.decode_states(msg, obs_dim)
    table = np.hstack([ids.astype(np.float64), obs])
    label = "episode_id,attempt,step,obs[%d]" % obs_dim
    sources = {
        "rclpy": serialize_message(msg),
        "rosbags": STORE.serialize_cdr(
            rosbags_msg(F64, rows, 3 + obs_dim, label, table.ravel()), F64
        ),
        "rosbags big endian": STORE.serialize_cdr(
            rosbags_msg(F64, rows, 3 + obs_dim, "x", table.ravel()), F64, little_endian=False
        ),
        "ours": c.encode_state_table(ids, obs),
    }
    for name, raw in sources.items():
        got_ids, got_obs = c.decode_state_table(raw, obs_dim)
        assert got_ids.dtype == np.int64 and got_obs.dtype == np.float64, name
        assert got_ids.tolist() == [[r.episode_id, r.attempt, r.step] for r in want], name
        assert got_obs.tobytes() == np.stack([r.obs for r in want]).tobytes(), name
    actions = random_actions(rows, seed=rows)
    amsg = action_msg(actions)
    want_rows = [[r.episode_id, r.attempt, r.step, r.action] for r in c.decode_actions(amsg)]
    for raw in (
        serialize_message(amsg),
        STORE.serialize_cdr(
            rosbags_msg(I64, rows, 4, "y", actions.ravel()), I64, little_endian=False
        ),
        c.encode_action_table(actions),
    ):
        got = c.decode_action_table(raw)
        assert got.dtype == np.int64 and got.tolist() == want_rows


def table_msg(cls, dims, data, offset=0):
    msg = cls()
    msg.layout.dim = [MultiArrayDimension(label=lab, size=s, stride=st) for lab, s, st in dims]
    msg.layout.data_offset = offset
    msg.data = data
    return msg


GOOD_STATE = [1.0, 0.0, 2.0, 0.1, 0.2, 0.3, 0.4]
MALFORMED_STATES = {  # name -> (dims, data, data_offset)
    "one dim": ([("rows", 7, 7)], GOOD_STATE, 0),
    "three dims": ([("rows", 1, 7), ("f", 7, 7), ("z", 1, 1)], GOOD_STATE, 0),
    "no dims": ([], GOOD_STATE, 0),
    "data_offset 1": ([("rows", 1, 7), ("f", 7, 7)], GOOD_STATE, 1),
    "row stride": ([("rows", 1, 6), ("f", 7, 7)], GOOD_STATE, 0),
    "field stride": ([("rows", 1, 7), ("f", 7, 1)], GOOD_STATE, 0),
    "column-major strides": ([("rows", 2, 7), ("f", 7, 1)], GOOD_STATE * 2, 0),
    "stride overflowing 32 bits": ([("rows", 2**31, 0), ("f", 7, 7)], GOOD_STATE, 0),
    "0 rows": ([("rows", 0, 0), ("f", 7, 7)], [], 0),
    "6 fields": ([("rows", 1, 6), ("f", 6, 6)], GOOD_STATE[:6], 0),
    "8 fields": ([("rows", 1, 8), ("f", 8, 8)], GOOD_STATE + [0.5], 0),
    "too few values": ([("rows", 2, 14), ("f", 7, 7)], GOOD_STATE, 0),
    "too many values": ([("rows", 1, 7), ("f", 7, 7)], GOOD_STATE * 2, 0),
    "no values": ([("rows", 1, 7), ("f", 7, 7)], [], 0),
    "NaN observation": ([("rows", 1, 7), ("f", 7, 7)], GOOD_STATE[:6] + [float("nan")], 0),
    "inf id": ([("rows", 1, 7), ("f", 7, 7)], [float("inf")] + GOOD_STATE[1:], 0),
    "episode_id 0": ([("rows", 1, 7), ("f", 7, 7)], [0.0] + GOOD_STATE[1:], 0),
    "-inf observation": ([("rows", 1, 7), ("f", 7, 7)], GOOD_STATE[:4] + [-np.inf] * 3, 0),
    "negative id": ([("rows", 1, 7), ("f", 7, 7)], [-1.0] + GOOD_STATE[1:], 0),
    "fractional step": ([("rows", 1, 7), ("f", 7, 7)], [1.0, 0.0, 2.5] + GOOD_STATE[3:], 0),
    "id 2^53": ([("rows", 1, 7), ("f", 7, 7)], [1.0, float(2**53)] + GOOD_STATE[2:], 0),
    "bad second row": (
        [("rows", 2, 14), ("f", 7, 7)],
        GOOD_STATE + [3.0, -0.0, -2.0] + GOOD_STATE[3:],
        0,
    ),
}
GOOD_ACTION = [1, 0, 2, 1]
MALFORMED_ACTIONS = {
    "one dim": ([("rows", 4, 4)], GOOD_ACTION, 0),
    "data_offset 1": ([("rows", 1, 4), ("f", 4, 4)], GOOD_ACTION, 1),
    "strides (4, 1)": ([("rows", 1, 4), ("f", 4, 1)], GOOD_ACTION, 0),
    "3 fields": ([("rows", 1, 3), ("f", 3, 3)], GOOD_ACTION[:3], 0),
    "0 rows": ([("rows", 0, 0), ("f", 4, 4)], [], 0),
    "2x4 with 4 values": ([("rows", 2, 8), ("f", 4, 4)], GOOD_ACTION, 0),
    "negative episode_id": ([("rows", 1, 4), ("f", 4, 4)], [-5, 0, 2, 1], 0),
    "episode_id 0": ([("rows", 1, 4), ("f", 4, 4)], [0, 0, 2, 1], 0),
    "step 2^53": ([("rows", 1, 4), ("f", 4, 4)], [1, 0, 2**53, 1], 0),
    "id -2^63": ([("rows", 1, 4), ("f", 4, 4)], [1, -(2**63), 0, 1], 0),
}


def reason_of(decode, *args):
    with pytest.raises(c.ContractError) as exc:
        decode(*args)
    return exc.value.reason, exc.value.detail


@pytest.mark.parametrize("name", MALFORMED_STATES)
def test_every_malformed_state_gets_the_message_codecs_reason(name):
    dims, data, offset = MALFORMED_STATES[name]
    msg = table_msg(Float64MultiArray, dims, data, offset)
    want = reason_of(c.decode_states, msg, 4)
    assert want[0] in ("bad_layout", "wrong_size", "bad_field", "non_finite")
    assert reason_of(c.decode_state_table, serialize_message(msg), 4) == want
    bag = STORE.serialize_cdr(STORE.deserialize_cdr(serialize_message(msg), F64), F64)
    assert reason_of(c.decode_state_table, bag, 4) == want


@pytest.mark.parametrize("name", MALFORMED_ACTIONS)
def test_every_malformed_action_gets_the_message_codecs_reason(name):
    dims, data, offset = MALFORMED_ACTIONS[name]
    msg = table_msg(Int64MultiArray, dims, data, offset)
    want = reason_of(c.decode_actions, msg)
    assert want[0] in ("bad_layout", "wrong_size", "bad_field")
    assert reason_of(c.decode_action_table, serialize_message(msg)) == want


def test_the_expected_reasons_of_the_contract():
    """docs/topics.md: layout -> bad_layout, sizes -> wrong_size, ids -> bad_field, NaN/inf ->
    non_finite (the raw codec on a few of the cases above)."""
    expected = {
        "one dim": "bad_layout",
        "data_offset 1": "bad_layout",
        "column-major strides": "bad_layout",
        "0 rows": "wrong_size",
        "8 fields": "wrong_size",
        "too many values": "wrong_size",
        "NaN observation": "non_finite",
        "inf id": "bad_field",  # an id that is no integer: bad_field comes before non_finite
        "episode_id 0": "bad_field",
        "fractional step": "bad_field",
        "id 2^53": "bad_field",
    }
    for name, reason in expected.items():
        dims, data, offset = MALFORMED_STATES[name]
        raw = serialize_message(table_msg(Float64MultiArray, dims, data, offset))
        assert reason_of(c.decode_state_table, raw, 4)[0] == reason, name


@pytest.mark.parametrize("rows", [1, cdr.SMALL, cdr.SMALL + 1, 64])
def test_a_bad_value_in_any_row_of_a_small_or_large_table(rows):
    """Small tables are checked value by value, large ones with numpy: the same rules."""
    good = np.tile(np.array(GOOD_STATE), (rows, 1))
    good[:, 0] = np.arange(1, rows + 1)
    cases = {
        (rows - 1, 5, np.nan): "non_finite",
        (rows - 1, 1, np.inf): "bad_field",  # an id that is no integer (before non_finite)
        (rows - 1, 0, 0.0): "bad_field",  # episode_id 0
        (0, 6, -np.inf): "non_finite",
        (rows - 1, 2, 0.5): "bad_field",
        (rows // 2, 0, -1.0): "bad_field",
        (rows - 1, 1, float(2**53)): "bad_field",
        (rows - 1, 2, float(2**53 - 1)): None,
        (rows - 1, 1, -0.0): None,
    }
    for (row, col, value), reason in cases.items():
        table = good.copy()
        table[row, col] = value
        dims = [("rows", rows, rows * 7), ("f", 7, 7)]
        msg = table_msg(Float64MultiArray, dims, table.ravel().tolist())
        raw = c.encode_state_table(table[:, :3], table[:, 3:]) if reason is None else None
        if reason is None:
            assert c.decode_state_table(raw, 4)[0].tolist() == table[:, :3].astype(int).tolist()
            assert len(c.decode_states(msg, 4)) == rows
        else:
            got = reason_of(c.decode_state_table, serialize_message(msg), 4)
            assert got == reason_of(c.decode_states, msg, 4) and got[0] == reason, (row, col)
    actions = np.tile(np.array(GOOD_ACTION), (rows, 1))
    for (row, col, value), reason in {
        (rows - 1, 0, -1): "bad_field",
        (rows - 1, 0, 0): "bad_field",  # episode_id 0
        (rows // 2, 2, 2**53): "bad_field",
        (rows - 1, 1, 2**53 - 1): None,
        (rows - 1, 3, -7): None,  # the action itself is the plant's to check (bad_action)
    }.items():
        table = actions.copy()
        table[row, col] = value
        msg = table_msg(Int64MultiArray, [("rows", rows, rows * 4), ("f", 4, 4)], table.ravel())
        if reason is None:
            assert c.decode_action_table(serialize_message(msg)).tolist() == table.tolist()
        else:
            got = reason_of(c.decode_action_table, serialize_message(msg))
            assert got == reason_of(c.decode_actions, msg) and got[0] == reason, (row, col)


def test_a_repeated_header_is_parsed_once_and_still_checked():
    """parse_table reuses the parse of the last header it saw: a message with the same header
    but cut short, or a different header, is still read right."""
    one = c.encode_state_table(np.array([[1, 0, 2]]), np.array([[0.1, 0.2, 0.3, 0.4]]))
    two = c.encode_state_table(np.array([[1, 0, 3], [2, 0, 0]]), np.zeros((2, 4)))
    for raw in (one, one, two, one, two, two):
        ids, _ = c.decode_state_table(raw, 4)
        assert len(ids) == (1 if raw is one else 2)
    with pytest.raises(c.ContractError) as exc:
        c.decode_state_table(two[:-8], 4)  # the header of `two`, one value short
    assert exc.value.reason == "bad_layout"


def xcdr2(rows, cols, data):
    """A state table in XCDR2 little endian (encapsulation 00 07; 8-byte values aligned to 4),
    which another middleware may send: cdr does not read it, rclpy's deserializer does."""
    out = bytearray(b"\x00\x07\x00\x00") + struct.pack("<I", 2)
    for label, size, stride in (("rows", rows, rows * cols), ("f", cols, cols)):
        text = label.encode() + b"\0"
        out += struct.pack("<I", len(text)) + text
        out += b"\0" * (-(len(out) - 4) % 4)
        out += struct.pack("<II", size, stride)
    out += struct.pack("<II", 0, len(data)) + np.asarray(data, "<f8").tobytes()
    return bytes(out)


def test_bytes_that_are_no_table_are_a_bad_layout_and_other_encodings_are_read():
    good = c.encode_state_table(np.array([[1, 0, 2]]), np.array([[0.1, 0.2, 0.3, 0.4]]))
    for raw in (b"", b"\x00\x01", good[:20], good[:-1], good[:4] + b"\xff\xff\xff\x7f" + good[8:]):
        with pytest.raises(c.ContractError) as exc:
            c.decode_state_table(raw, 4)
        assert exc.value.reason == "bad_layout", raw
    ids, obs = c.decode_state_table(xcdr2(1, 7, GOOD_STATE), 4)
    assert ids.tolist() == [[1, 0, 2]] and obs.tolist() == [GOOD_STATE[3:]]
    assert reason_of(c.decode_state_table, xcdr2(1, 7, GOOD_STATE[:6] + [np.nan]), 4)[0] == (
        "non_finite"
    )
    # a buffer one serializer padded at its end (rclpy does for some types) still reads
    assert c.decode_state_table(good + b"\x55" * 4, 4)[0].tolist() == [[1, 0, 2]]


def test_decoded_tables_are_native_writable_copies():
    raw = c.encode_state_table(np.array([[1, 0, 2]]), np.array([[0.1, 0.2, 0.3, 0.4]]))
    ids, obs = c.decode_state_table(raw, 4)
    obs[0, 0] = 9.0  # no view of the (immutable) message bytes
    actions = c.decode_action_table(c.encode_action_table(np.array([[1, 0, 2, 1]])))
    actions[0, 3] = 0
    assert obs.dtype.isnative and actions.dtype.isnative


def test_the_codec_module_needs_no_rclpy():
    code = "import sys, snn_mh_contract.cdr; assert 'rclpy' not in sys.modules, 'rclpy imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


# --- sensor_msgs/JointState (the controller's state topic) -----------------------------------
JS = "sensor_msgs/msg/JointState"


def random_joint_states(n, seed=0):
    """JointStates of every shape a driver may send: 0..5 joints with names of 0..40 characters
    (non-ASCII too, so strings of odd byte lengths shift the alignment of what follows), frame
    ids of 0..9 characters, empty or full velocity and effort arrays, any doubles."""
    rng = np.random.default_rng(seed)
    alphabet = list("abcxyz_09") + ["é", "θ", "日"]
    for k in range(n):
        joints = int(rng.integers(0, 6))
        names = ["".join(rng.choice(alphabet, int(rng.integers(0, 41)))) for _ in range(joints)]
        msg = JointState(name=names)
        msg.header.frame_id = "".join(rng.choice(alphabet[:6], int(rng.integers(0, 10))))
        msg.header.stamp.sec = int(rng.integers(-(2**31), 2**31))
        msg.header.stamp.nanosec = int(rng.integers(0, 10**9))
        values = lambda: rng.normal(size=joints) * 10.0 ** rng.integers(-300, 300, joints)  # noqa: E731
        msg.position = values().tolist()
        msg.velocity = values().tolist() if k % 3 else []  # every third one: no velocities
        msg.effort = values().tolist() if k % 2 else []
        yield msg


def fields_of(msg):
    s = msg.header.stamp
    return s.sec, s.nanosec, tuple(msg.name), tuple(msg.position), tuple(msg.velocity)


def test_joint_state_bytes_decode_as_rclpys_deserializer_reads_them():
    """Against rclpy's serialize_message (little endian) and the rosbags codec (also big
    endian), on many messages; the cache of the last names must never leak into the next."""
    decoded = 0
    for msg in random_joint_states(300):
        want = fields_of(msg)
        raw = serialize_message(msg)
        assert fields_of(deserialize_message(raw, JointState)) == want  # the reference itself
        got = cdr.decode_joint_state(raw)
        assert got == want and all(type(v) is float for v in got[3] + got[4])
        assert c.decode_joint_state(raw) == want
        bag = STORE.types[JS](
            header=STORE.types["std_msgs/msg/Header"](
                stamp=STORE.types["builtin_interfaces/msg/Time"](
                    sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec
                ),
                frame_id=msg.header.frame_id,
            ),
            name=list(msg.name),
            position=np.array(msg.position),
            velocity=np.array(msg.velocity),
            effort=np.array(msg.effort),
        )
        for little in (True, False):
            assert (
                cdr.decode_joint_state(bytes(STORE.serialize_cdr(bag, JS, little_endian=little)))
                == want
            )
        decoded += 1
    assert decoded == 300


def test_a_driver_repeating_its_joints_reuses_the_parse_and_only_then():
    a = JointState(name=["cart", "pole"], position=[1.0, 2.0], velocity=[3.0, 4.0])
    b = JointState(name=["cart", "polf"], position=[5.0, 6.0])
    c_ = JointState(name=["cart", "pole"], position=[7.0, 8.0])
    c_.header.frame_id = "x"  # the same names after another frame_id
    for msg in (a, b, a, c_, a, a):
        assert cdr.decode_joint_state(serialize_message(msg)) == fields_of(msg)


def test_bytes_that_are_no_joint_state_are_a_bad_layout_never_a_crash():
    msg = JointState(name=["cart", "pole"], position=[0.1, 0.2], velocity=[0.3, 0.4])
    msg.effort = [1.0, 0.0]
    raw = serialize_message(msg)
    cut = [raw[:n] for n in range(len(raw) - 7)]  # the last doubles cut short (or more)
    rng = np.random.default_rng(4)
    noise = [b"\x00\x01\x00\x00" + rng.bytes(int(rng.integers(0, 80))) for _ in range(300)]
    huge = raw[:4] + struct.pack("<iII", 0, 1, 0) + struct.pack("<I", 2**31)  # 2^31 names
    for bad in cut + [huge, b"\x00\x01\x00\x00 these bytes are no JointState"]:
        with pytest.raises(cdr.CdrError):
            cdr.decode_joint_state(bad)
        assert reason_of(c.decode_joint_state, bad)[0] == "bad_layout"
    for bad in noise:  # random bytes: refused as above, or (rarely) some JointState
        try:
            sec, nanosec, names, positions, velocities = c.decode_joint_state(bad)
        except c.ContractError as exc:
            assert exc.reason == "bad_layout"
        else:
            assert all(type(v) is float for v in positions + velocities)
    # trailing bytes (a payload padded to 4) are ignored, as Fast-CDR ignores them
    assert cdr.decode_joint_state(raw + b"\x55" * 4) == fields_of(msg)


def test_another_encoding_of_a_joint_state_goes_to_the_middlewares_deserializer():
    """An encapsulation cdr does not read (here: an unknown one) is handed to rclpy, whose
    refusal is a bad_layout too."""
    raw = serialize_message(JointState(name=["cart"], position=[0.5]))
    with pytest.raises(cdr.CdrError) as exc:
        cdr.decode_joint_state(b"\x00\x0b" + raw[2:])
    assert exc.value.unsupported
    assert reason_of(c.decode_joint_state, b"\x00\x0b" + raw[2:])[0] == "bad_layout"
