"""Raw CDR of the step tables: plant/state and policy/action as bytes <-> numpy, no messages.

A `std_msgs/Float64MultiArray` or `Int64MultiArray` table is a small header (the layout) and
one contiguous array, so the hot path of the graph can skip building message objects and
Python lists: a publisher takes these bytes (`Publisher.publish(bytes)` publishes them
serialized as they are) and a `raw=True` subscription hands them over.  The wire format is
the one rclpy/Fast DDS writes (XCDR1, "plain CDR"), so recorders, bags and every other node
see the same messages.  Layout of the bytes (offsets after the 4-byte encapsulation header,
which is where CDR alignment counts from):

    00 01 00 00                       encapsulation: CDR little endian (00 00: big endian)
    uint32 n_dims                     layout.dim, a sequence of MultiArrayDimension:
      { uint32 len; char label[len]     string, length counts the closing NUL
        pad to 4; uint32 size; uint32 stride }   (n_dims times)
    uint32 data_offset
    uint32 n_values; pad to 8         data, a float64 / int64 sequence
    n_values x 8 bytes

Padding bytes are written as zeros (rclpy's serialize_message leaves them as whatever was in
its buffer; the value of a padding byte means nothing to any reader).

The checks are the contract's (docs/topics.md "plant/state and policy/action"), in the same
order and with the same reasons as contract.decode_states / decode_actions, which call the
same functions below on a message's fields: `check_layout` (bad_layout, wrong_size),
`check_state_values` (bad_field, non_finite), `check_action_ids` (bad_field).  Bytes that are
not such a table at all (cut short, an unknown encapsulation) raise `CdrError`: a message
object can never be like that, the middleware would not have delivered it.

The controller's state topic, `sensor_msgs/JointState`, is read here too (decode_joint_state):
its fields as Python values, without a message object.

Pure numpy and struct: no rclpy here (snn_mh_contract.contract wraps it for the nodes).
"""

from __future__ import annotations

import math
import struct

import numpy as np

MAX_EXACT_INT = 2**53  # ids travel as float64 in state rows: keep them exact
STATE_ID_COLS = 3  # episode_id, attempt, step
ACTION_COLS = 4  # episode_id, attempt, step, action

CDR_LE = b"\x00\x01\x00\x00"
CDR_BE = b"\x00\x00\x00\x00"
_ENCAPSULATIONS = {b"\x00\x01": "<", b"\x00\x00": ">"}  # XCDR1 little / big endian


class TableError(ValueError):
    """A table that breaks a contract rule: `reason` is the contract's drop reason."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class CdrError(ValueError):
    """Bytes that are not the plain-CDR serialization of a MultiArray table at all.
    `unsupported` is True for a valid-looking header of an encoding this module does not read
    (e.g. XCDR2), which the caller may hand to the middleware's own deserializer."""

    def __init__(self, detail: str, unsupported: bool = False):
        super().__init__(detail)
        self.unsupported = unsupported


# --- the contract's checks (shared with contract.decode_states / decode_actions) -----------------
def check_layout(
    dims,
    data_offset: int,
    n_values: int,
    expected_cols: int | None,
    what: str,
    max_rows: int | None = None,
    min_cols: int = 1,
):
    """(rows, cols) of a table whose layout is `dims` [(size, stride), ...]; TableError
    otherwise: 2 dims, data_offset 0, strides (rows x cols, cols) -- else bad_layout; rows >= 1
    (and <= max_rows, if given), cols == expected_cols (if given, else >= min_cols), n_values
    == rows x cols -- else wrong_size (checked in this order)."""
    if len(dims) != 2 or data_offset != 0:
        raise TableError("bad_layout", f"{what} needs 2 dims (rows, fields) and data_offset 0")
    (rows, row_stride), (cols, col_stride) = dims
    rows, cols = int(rows), int(cols)
    if (row_stride, col_stride) != (rows * cols, cols):
        raise TableError(
            "bad_layout",
            f"{what} strides ({row_stride}, {col_stride}) are not "
            f"(rows x fields, fields) = ({rows * cols}, {cols})",
        )
    if rows < 1 or (cols != expected_cols if expected_cols is not None else cols < min_cols):
        raise TableError("wrong_size", f"{what} is {rows}x{cols}, expected Nx{expected_cols}")
    if n_values != rows * cols:
        raise TableError("wrong_size", f"{what} has {n_values} values for {rows}x{cols}")
    if max_rows is not None and rows > max_rows:
        raise TableError(
            "wrong_size",
            f"{what} has {rows} rows, this plant runs {max_rows} episode(s) at once",
        )
    return rows, cols


SMALL = 8  # tables of up to this many rows are checked in Python (cheaper than numpy calls)


def check_state_values(table: np.ndarray) -> np.ndarray:
    """The id columns of a state table (R, 3 + O) as int64 (R, 3); TableError if an id is not
    an integer in [0, 2^53) or an episode_id is 0 (bad_field), then if any value is NaN/inf
    (non_finite): the contract's order."""
    if len(table) <= SMALL:  # the same rules, value by value
        rows = table.tolist()
        if not all(
            v.is_integer() and 0 <= v < MAX_EXACT_INT for row in rows for v in row[:STATE_ID_COLS]
        ) or not all(row[0] >= 1 for row in rows):
            raise TableError("bad_field", ID_RULE)
        if not all(math.isfinite(v) for row in rows for v in row):
            raise TableError("non_finite", "state contains NaN/inf")
        return np.array([row[:STATE_ID_COLS] for row in rows], dtype=np.int64)
    ids = table[:, 0:STATE_ID_COLS]
    in_range = ids.min() >= 0 and ids.max() < MAX_EXACT_INT and ids[:, 0].min() >= 1
    as_int = ids.astype(np.int64) if in_range else None  # (NaN fails every comparison)
    if as_int is None or not (as_int == ids).all():  # in range, then integral (|id| < 2^53)
        raise TableError("bad_field", ID_RULE)
    if not np.isfinite(table).all():
        raise TableError("non_finite", "state contains NaN/inf")
    return as_int


ID_RULE = "episode_id/attempt/step must be integers in [0, 2^53), episode_id >= 1"


def check_action_ids(table: np.ndarray) -> None:
    """TableError (bad_field) unless every id of an action table (R, 4) is in [0, 2^53) and
    every episode_id >= 1."""
    if len(table) <= SMALL:
        rows = table.tolist()
        ok = all(0 <= v < MAX_EXACT_INT for row in rows for v in row[:STATE_ID_COLS]) and all(
            row[0] >= 1 for row in rows
        )
    else:
        ids = table[:, 0:STATE_ID_COLS]
        ok = ids.min() >= 0 and ids.max() < MAX_EXACT_INT and ids[:, 0].min() >= 1
    if not ok:
        raise TableError("bad_field", ID_RULE)


# --- bytes -> table -------------------------------------------------------------------------
_LAST_HEADER: dict[str, tuple] = {}  # kind -> the last header parsed, and what it said


def parse_table(buf, kind: str):
    """Parse the plain-CDR bytes of a Float64MultiArray (kind "f8") or Int64MultiArray ("i8").

    Returns (dims [(size, stride), ...], data_offset, data (n_values,) as a read-only view of
    `buf`, native byte order not guaranteed); CdrError for bytes that are no such message.
    A message that starts with the same header bytes as the last one (a graph sends few
    shapes) reuses its parse.
    """
    last = _LAST_HEADER.get(kind)
    if last is not None and isinstance(buf, bytes) and buf.startswith(last[0]):
        _, endian, dims, data_offset, n_values, pos = last
    else:
        endian, dims, data_offset, n_values, pos = _parse_header(buf)
        if isinstance(buf, bytes):
            _LAST_HEADER[kind] = (buf[:pos], endian, dims, data_offset, n_values, pos)
    if pos + 8 * n_values > len(buf):
        raise CdrError(f"data of {n_values} values cut short ({len(buf)} bytes)")
    data = np.frombuffer(buf, dtype=endian + kind, count=n_values, offset=pos)
    return dims, data_offset, data


def _parse_header(buf):
    """(endian, dims, data_offset, n_values, offset of the first value) of a table's bytes."""
    mv = memoryview(buf)
    n = len(mv)
    if n < 4:
        raise CdrError(f"{n} bytes: no CDR encapsulation header")
    endian = _ENCAPSULATIONS.get(bytes(mv[0:2]))
    if endian is None:
        raise CdrError(f"encapsulation {bytes(mv[0:4]).hex()} is not plain CDR", unsupported=True)
    u32 = struct.Struct(endian + "I").unpack_from
    try:
        pos = 4
        (n_dims,) = u32(mv, pos)
        pos += 4
        if n_dims > (n - pos) // 12:  # each dimension takes at least 12 bytes
            raise CdrError(f"{n_dims} dimensions in {n} bytes")
        dims = []
        for _ in range(n_dims):
            (label_len,) = u32(mv, pos)
            pos += 4 + label_len
            pos += -(pos - 4) % 4  # align 4 (from the end of the encapsulation header)
            size, stride = struct.unpack_from(endian + "II", mv, pos)
            pos += 8
            dims.append((size, stride))
        data_offset, n_values = struct.unpack_from(endian + "II", mv, pos)
        pos += 8
    except struct.error as exc:
        raise CdrError(f"layout cut short ({n} bytes): {exc}") from None
    if n_values:
        pos += -(pos - 4) % 8  # align 8 for the float64/int64 elements
    return endian, dims, data_offset, n_values, pos


def decode_state_table(buf, obs_dim: int | None):
    """(ids int64 (R, 3), obs float64 (R, O)) of a plant/state message's bytes, with every
    check of contract.decode_states (TableError) -- CdrError for bytes that are no table.
    obs_dim None: any O >= 1 (a policy that does not know its plant yet)."""
    dims, data_offset, data = parse_table(buf, "f8")
    rows, cols = check_layout(dims, data_offset, data.size, _state_cols(obs_dim), "state", None, 4)
    table = data.reshape(rows, cols)
    ids = check_state_values(table)
    return ids, table[:, STATE_ID_COLS:].astype(np.float64)  # a native-order copy


def _state_cols(obs_dim: int | None) -> int | None:
    return None if obs_dim is None else STATE_ID_COLS + obs_dim


def decode_action_table(buf, max_rows: int | None = None) -> np.ndarray:
    """int64 (R, 4) [episode_id, attempt, step, action] of a policy/action message's bytes,
    with every check of contract.decode_actions (TableError) -- CdrError for bytes that are
    no table.  max_rows: the plant's batch_size (more rows are wrong_size)."""
    dims, data_offset, data = parse_table(buf, "i8")
    rows, cols = check_layout(dims, data_offset, data.size, ACTION_COLS, "action", max_rows)
    table = data.reshape(rows, cols).astype(np.int64)  # a native-order, writable copy
    check_action_ids(table)
    return table


# --- std_msgs/String ----------------------------------------------------------------------
def _endian(buf: bytes) -> str:
    """The struct byte order of plain-CDR bytes; CdrError if they have no such header."""
    endian = _ENCAPSULATIONS.get(buf[0:2]) if len(buf) >= 4 else None
    if endian is None:
        if len(buf) < 4:
            raise CdrError(f"{len(buf)} bytes: no CDR encapsulation header")
        raise CdrError(f"encapsulation {buf[0:4].hex()} is not plain CDR", unsupported=True)
    return endian


def decode_string(buf) -> str:
    """The text of a std_msgs/String's plain-CDR bytes (uint32 length counting the closing
    NUL, then the bytes).  Bytes that are not UTF-8 are replaced (U+FFFD), as rclpy's
    deserializer does, so a tool reading a bag sees what the live nodes saw; CdrError for
    bytes that are no String."""
    buf = bytes(buf)
    n, endian = len(buf), _endian(buf)
    if n < 8:
        raise CdrError(f"String cut short ({n} bytes)")
    (length,) = struct.unpack_from(endian + "I", buf, 4)
    if length > n - 8:
        raise CdrError(f"a string of {length} bytes in {n} bytes")
    raw = buf[8 : 8 + length]
    return (raw[:-1] if raw.endswith(b"\0") else raw).decode(errors="replace")


# --- sensor_msgs/JointState -------------------------------------------------------------------
# Layout of its plain-CDR bytes (offsets counted after the 4-byte encapsulation header, as above):
#
#     int32 stamp.sec; uint32 stamp.nanosec                      header.stamp
#     uint32 len; char frame_id[len]                             header.frame_id (len: NUL too)
#     pad to 4; uint32 n_names; n_names x { pad to 4; uint32 len; char name[len] }
#     pad to 4; uint32 n; pad to 8 (if n); n x float64           position
#     (the same for velocity and effort)
#
# Bytes after the effort sequence are ignored (the middleware pads a payload to 4 bytes), as
# Fast-CDR does.
_JS_CACHE: dict = {}  # endian -> (bytes from frame_id to the first sequence of doubles, names, pos)
_DOUBLES: dict[tuple, struct.Struct] = {}  # (endian, n) -> its Struct


def _doubles(endian: str, n: int) -> struct.Struct:
    key = (endian, n)
    packer = _DOUBLES.get(key)
    if packer is None:
        packer = _DOUBLES[key] = struct.Struct(f"{endian}{n}d")
    return packer


def decode_joint_state(buf):
    """The fields of a sensor_msgs/JointState's plain-CDR bytes, as Python values:

        (stamp_sec, stamp_nanosec, names tuple[str], positions tuple[float],
         velocities tuple[float])

    (effort is checked for length, not returned: a controller does not read it).  CdrError
    for bytes that are no JointState (cut short, a sequence longer than the bytes, an unknown
    encapsulation: `unsupported`).  A message whose frame_id and names
    are the same bytes as the last one's (a driver sends the same joints every time) reuses
    their parse.
    """
    if not isinstance(buf, bytes):
        buf = bytes(buf)
    n, endian = len(buf), _endian(buf)
    try:
        sec, nanosec = struct.unpack_from(endian + "iI", buf, 4)
        cached = _JS_CACHE.get(endian)
        if cached is not None and buf.startswith(cached[0], 12):
            _, names, pos = cached
        else:
            names, pos = _joint_names(buf, endian)
            _JS_CACHE[endian] = (buf[12:pos], names, pos)
        sequences = []
        for _ in range(3):  # position, velocity, effort
            pos += -(pos - 4) % 4
            (count,) = struct.unpack_from(endian + "I", buf, pos)
            pos += 4
            if count:
                pos += -(pos - 4) % 8
                if count > (n - pos) // 8:
                    raise CdrError(f"a sequence of {count} doubles in {n} bytes")
                sequences.append(_doubles(endian, count).unpack_from(buf, pos))
                pos += 8 * count
            else:
                sequences.append(())
    except struct.error as exc:
        raise CdrError(f"JointState cut short ({n} bytes): {exc}") from None
    return sec, nanosec, names, sequences[0], sequences[1]


def _joint_names(buf, endian: str):
    """(names, offset after them) of a JointState's bytes: header.frame_id is skipped."""
    u32 = struct.Struct(endian + "I").unpack_from
    n = len(buf)
    pos = 12
    (length,) = u32(buf, pos)
    pos += 4 + length
    if pos > n:
        raise CdrError(f"frame_id of {length} bytes in {n} bytes")
    pos += -(pos - 4) % 4
    (count,) = u32(buf, pos)
    pos += 4
    if count > (n - pos) // 4:  # each name takes at least its 4-byte length
        raise CdrError(f"{count} joint names in {n} bytes")
    names = []
    for _ in range(count):
        pos += -(pos - 4) % 4
        (length,) = u32(buf, pos)
        pos += 4
        if pos + length > n:
            raise CdrError(f"a joint name of {length} bytes in {n} bytes")
        raw = buf[pos : pos + length]
        pos += length
        # the length counts the closing NUL (0: an empty string from another writer); bytes
        # that are not UTF-8 are replaced, as rclpy's deserializer does
        names.append((raw[:-1] if raw.endswith(b"\0") else raw).decode(errors="replace"))
    return tuple(names), pos


# --- table -> bytes -------------------------------------------------------------------------
_HEADERS: dict[tuple, bytes] = {}  # (rows, cols, label, endian) -> header bytes


def table_header(rows: int, cols: int, label: str, little_endian: bool = True) -> bytes:
    """Everything of a rows x cols table's bytes before its values: encapsulation, layout
    [("rows", rows, rows*cols), (label, cols, cols)], data_offset 0, the value count and the
    padding to 8 (cached: a graph sends few distinct shapes)."""
    key = (rows, cols, label, little_endian)
    header = _HEADERS.get(key)
    if header is None:
        endian = "<" if little_endian else ">"
        out = bytearray(CDR_LE if little_endian else CDR_BE)

        def pad(to: int):
            out.extend(b"\0" * (-(len(out) - 4) % to))

        out += struct.pack(endian + "I", 2)
        for text, size, stride in (("rows", rows, rows * cols), (label, cols, cols)):
            raw = text.encode() + b"\0"
            out += struct.pack(endian + "I", len(raw)) + raw
            pad(4)
            out += struct.pack(endian + "II", size, stride)
        out += struct.pack(endian + "II", 0, rows * cols)
        pad(8)
        header = _HEADERS.setdefault(key, bytes(out))
    return header


def encode_table(table: np.ndarray, label: str, kind: str, little_endian: bool = True) -> bytes:
    """The bytes of a Float64MultiArray ("f8") / Int64MultiArray ("i8") holding the 2-D
    `table` row-major, with the contract's layout and `label` for the field dimension."""
    if table.ndim != 2 or table.shape[0] < 1:
        raise ValueError(f"a table needs 2 dims and at least one row, got shape {table.shape}")
    rows, cols = table.shape
    values = np.ascontiguousarray(table, dtype=("<" if little_endian else ">") + kind)
    return table_header(rows, cols, label, little_endian) + values.tobytes()


def state_label(obs_dim: int) -> str:
    return "episode_id,attempt,step,obs[%d]" % obs_dim


ACTION_LABEL = "episode_id,attempt,step,action"


def encode_state_table(ids, obs) -> bytes:
    """plant/state bytes of rows [episode_id, attempt, step, obs...]: ids (R, 3), obs (R, O)."""
    obs = np.asarray(obs, dtype=np.float64)
    table = np.empty((obs.shape[0], STATE_ID_COLS + obs.shape[1]))
    table[:, :STATE_ID_COLS] = ids
    table[:, STATE_ID_COLS:] = obs
    return encode_table(table, state_label(obs.shape[1]), "f8")


def encode_action_table(table) -> bytes:
    """policy/action bytes of rows [episode_id, attempt, step, action]: table (R, 4)."""
    return encode_table(np.asarray(table, dtype=np.int64), ACTION_LABEL, "i8")
