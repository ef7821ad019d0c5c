"""The topic contract between mh_sampler, snn_policy and any plant (gym_bridge or hardware).

This module is the only implementation of the contract documented in docs/topics.md:
topic names, QoS profiles and the codec between ROS messages (common_interfaces only) and
plain Python records.  Every decoder raises `ContractError(reason, detail)`; `reason` is a
short fixed key that nodes use as the name of their drop counter.

Topic names are relative, so a whole graph (or one worker pair) can be pushed into a
namespace with `--ros-args -r __ns:=/worker1`.
"""

from __future__ import annotations

import array
import itertools
import json
import math
import re
import sys
from dataclasses import asdict, dataclass, field

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_contract import cdr
from snn_mh_core.seeds import Role

# "MAJOR.MINOR": a minor version only adds what a node of the same major version can ignore; a
# receiver accepts every version of its major one and refuses any other at the announcement (an
# integer 1 is read as "1.0").  What changed from 1.x (docs/topics.md, "What changed from 1.x"):
# the one line a refused 1.x plant is told.
CONTRACT_VERSION = "2.0"
CONTRACT_MAJOR = 2
CHANGES_FROM_1 = (
    'new in 2.0: contract_version is "2.0" and another major version is refused at once (P1)',
    "new in 2.0: /diagnostics carries requests_dropped, last_request_drop and a plant's steps "
    "(P19)",
    "since 1.1: roles are proposal, current, validation and test, 1.0's heldout is gone (P17)",
    "since 1.1: seeds are below 2^32 (P17)",
    "since 1.1: requests are dropped while more than one node publishes them, as "
    "request_conflict (P18)",
    "since 1.1: /diagnostics is WARN once anything was dropped (P19)",
    "since 1.1: a second answer to a state is a dropped stale_action (P10)",
    "since 1.1: table strides are checked and more rows than batch_size is wrong_size (P4, P11)",
)

# --- topics --------------------------------------------------------------------------------
TOPIC_PLANT_INFO = "plant/info"  # String(JSON PlantInfo), latched, by the plant
TOPIC_POLICY_LAYOUT = "policy/layout"  # String(JSON layout), latched, by the policy
TOPIC_EPISODE_REQUEST = "mh/episode_request"  # String(JSON EpisodeRequest), by the sampler
TOPIC_EPISODE_RESULT = "mh/episode_result"  # String(JSON EpisodeResult), by the plant
TOPIC_DECISION = "mh/decision"  # String(JSON Decision), by the sampler
TOPIC_RUN_INFO = "mh/run_info"  # String(JSON run info), latched, by the sampler
TOPIC_PROGRESS = "mh/progress"  # String(JSON progress figures), low rate, by the sampler
TOPIC_STATE = "plant/state"  # Float64MultiArray rows, by the plant
TOPIC_ACTION = "policy/action"  # Int64MultiArray rows, by the policy
TOPIC_DIAGNOSTICS = "/diagnostics"  # diagnostic_msgs/DiagnosticArray, every node

ROLES = tuple(role.value for role in Role)  # what an episode is for (snn_mh_core.seeds)
RESULT_STATUSES = ("completed", "aborted")
# How a plant paces an episode: "lockstep" waits for the action answering each state (a
# simulator); "realtime" steps every control period whether or not the action has arrived
# (a rig), holding the last action when one is late.
TIMINGS = ("lockstep", "realtime")

# --- QoS profiles --------------------------------------------------------------------------
# Announcements: a late joiner must still get the last one.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# Requests, results, decisions: low rate, none may be lost while both ends are up.
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=256,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# State/action lockstep: one message in flight per episode; reliable so a loss costs a
# retransmission, not an action timeout.  The lockstep pair needs depth 1, but a reliable
# KEEP_LAST writer drops what a slow reader (a recorder on a busy machine) has not yet
# acknowledged once its history is full: 1000 lets a recorder lag ~0.2 s without a loss.
STEP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=16,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# Row layouts of the step messages: leading id columns, then the payload.
STATE_ID_FIELDS = ("episode_id", "attempt", "step")
ACTION_FIELDS = ("episode_id", "attempt", "step", "action")
MAX_EXACT_INT = 2**53  # ids travel as float64 in state rows: keep them exact
SEED_LIMIT = 2**32  # every seed fits a 32-bit firmware seed and numpy's legacy np.random.seed

# Every reason a node of this repository counts a dropped input under (dropped.<reason> on
# /diagnostics), with the node(s) that count it and its exact trigger.  docs/topics.md holds the
# same table (a unit test compares them, and every reason the code passes to drop()).  The
# order is the order of the checks: a message is counted once, under the first reason of this
# table that applies to it (the decoders below check in this order; tests/unit checks it).
DROP_REASONS = {
    # who may publish: checked when a message arrives, before it is read
    "request_conflict": (
        "plant, policy",
        "an episode request that arrived while more than one node publishes on "
        "mh/episode_request (whatever it holds)",
    ),
    "announcement_conflict": (
        "sampler, evaluator, policy",
        "a plant/info or policy/layout that arrived while more than one node publishes on its "
        "topic, or one that would end the run or change the network (another major version, "
        "another plant, other sizes) and is not what the topic's one publisher announces when "
        "read again (a forger that has left)",
    ),
    # the codec: any node, any message
    "too_large": ("any", "a JSON topic's text of more than 2^22 characters"),
    "too_deep": ("any", "a JSON topic's text nested more than 32 arrays or objects deep"),
    "malformed_json": (
        "any",
        "a JSON topic's text is not JSON (invalid UTF-8, which arrives as U+FFFD, and lone "
        "surrogates included), or its top level is not an object",
    ),
    "bad_layout": (
        "any",
        "a table whose layout is not 2 dims, whose data_offset is not 0 or whose strides "
        "are not (rows x columns, columns); a policy/layout whose block sizes do not add "
        "up to n_params; for a node that reads a table's serialized bytes, bytes that are not "
        "a serialized table at all (cut short, unreadable header), or (controller, rig) not a "
        "serialized message of the topic's type",
    ),
    "wrong_size": (
        "any",
        "a table with 0 rows, the wrong number of columns, a data length other than "
        "rows x columns, or more rows than the plant's batch_size; theta of a length other "
        "than the layout's n_params (policy, sampler); a JointState whose position or velocity "
        "array is not one per name, a state array of another size than the network's input, "
        "a command of the robot-mode rig of other than 1 value (controller, rig)",
    ),
    "bad_field": (
        "any",
        "a required field is missing or of the wrong type, an id or seed is out of range "
        "(ids: integers in [0, 2^53), episode_id >= 1, in JSON and tables alike: a table's "
        "id that is negative, not an integer or not finite; seed in [0, 2^32)), "
        "role/status/timing is not one of its values, a contract_version is missing or not "
        '"MAJOR.MINOR"; a JointState without one of the controller\'s joints, or naming a '
        "joint twice",
    ),
    "non_finite": (
        "any",
        "NaN or ±inf in any number of any message (JSON: a NaN or Infinity constant or an "
        "integer beyond float64's range anywhere, or a number that reads as ±inf, such as "
        "1e999, in a field the node uses)",
    ),
    "bad_version": (
        "any",
        "a well-formed plant/info whose contract_version is of another major version than 2",
    ),
    # plants: actions
    "mismatched_action": (
        "plant",
        "an action for an (episode_id, attempt) that is neither running nor finished on "
        "this plant, or for a step the plant has not published yet",
    ),
    "stale_action": (
        "plant",
        "an action for a finished (episode_id, attempt), for an earlier step of a running "
        "one, for a state that already has its action (e.g. the answer to a re-sent "
        "state), or, on a realtime plant, one that arrived after its deadline",
    ),
    "bad_action": ("plant", "the action answering the awaited state is not in [0, n_actions)"),
    # the policy
    "theta_mismatch": (
        "policy",
        "a deployed policy (params_file) got a request whose theta is not its network's",
    ),
    "no_layout": ("policy", "a request or state before plant/info has arrived"),
    "unknown_episode": (
        "policy, sampler",
        "policy: a state whose episode request did not arrive within orphan_timeout_s; "
        "sampler: a result for an episode_id that is not outstanding",
    ),
    "stale_state": (
        "policy, controller",
        "a state of an earlier attempt, or of an earlier step than the last one answered; "
        "controller: a JointState stamped no later than the last one used",
    ),
    "step_gap": ("policy", "a state more than one step past the last one answered"),
    "duplicate_state": ("policy", "two rows of the same episode in one state message"),
    # the sampler: results
    "duplicate_result": ("sampler", "a second result for an episode already scored"),
    "graph_conflict": (
        "sampler",
        "a result that arrived while a worker topic had more than one publisher",
    ),
    "mismatched_result": (
        "sampler",
        "a result whose proposal_id, role or seed differs from the outstanding request's",
    ),
    "stale_attempt": (
        "sampler",
        "a result of another attempt than the outstanding one, or from a worker the "
        "episode is not assigned to",
    ),
    # the recorder
    "ambiguous_type": ("recorder", "a topic announced with more than one message type"),
    "unknown_type": ("recorder", "a topic whose message type cannot be imported"),
    "message_lost": ("recorder", "DDS reported messages of a recorded topic as lost"),
}
MAX_JSON_CHARS = 2**22  # too_large beyond this (a theta of 10^5 values takes ~2.5 MB)
MAX_JSON_DEPTH = 32  # too_deep beyond this (the contract's messages nest 6 deep at most)
MAX_DETAIL_CHARS = 300  # of a ContractError's detail: a hostile field is not logged whole


class ContractError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        if len(detail) > MAX_DETAIL_CHARS:
            detail = detail[: MAX_DETAIL_CHARS - 3] + "..."
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# --- records ---------------------------------------------------------------------------------
@dataclass
class PlantInfo:
    env_id: str
    obs_dim: int
    n_actions: int
    max_episode_steps: int | None
    reward_threshold: float | None
    plant: str = "gym_bridge"
    seedable: bool = True
    contract_version: str = CONTRACT_VERSION
    timing: str = "lockstep"  # one of TIMINGS
    control_period_s: float | None = None  # plant time per step (realtime plants)
    batch_size: int = 1  # episodes the plant runs at once (rows per state message)
    details: dict = field(default_factory=dict)  # plant-specific settings, for the run folder
    return_bounds: list | None = None  # [low, high] of one episode's return, if known


@dataclass
class EpisodeRequest:
    episode_id: int
    attempt: int
    proposal_id: int
    role: str
    seed: int
    theta: list
    layout_kind: str = ""
    iteration: int = 0  # training iteration this episode scores (0: held-out)

    @classmethod
    def of_job(cls, job, attempt: int, layout_kind: str) -> "EpisodeRequest":
        """The request for one snn_mh_core.trainer.EpisodeJob under `attempt`."""
        return cls(
            episode_id=job.episode_id,
            attempt=attempt,
            proposal_id=job.proposal_id,
            role=job.role,
            seed=job.seed,
            theta=job.theta.tolist(),
            layout_kind=layout_kind,
            iteration=job.iteration,
        )


@dataclass
class EpisodeResult:
    episode_id: int
    attempt: int
    proposal_id: int
    role: str
    seed: int
    episode_return: float
    steps: int
    status: str = "completed"
    terminated: bool = False
    truncated: bool = False
    seeded: bool = True
    plant: str = "gym_bridge"
    reason: str = ""
    deadline_misses: int = 0  # realtime plants: steps whose action came too late
    initial_obs: list | None = None  # the observation of step 0 (what the reset produced)


@dataclass
class StateRow:
    episode_id: int
    attempt: int
    step: int
    obs: np.ndarray = field(repr=False)


@dataclass
class ActionRow:
    episode_id: int
    attempt: int
    step: int
    action: int


# --- JSON helpers ------------------------------------------------------------------------------
def _to_json_msg(payload: dict) -> String:
    msg = String()
    msg.data = json.dumps(payload, allow_nan=False, separators=(",", ":"))
    return msg


class _Parsed(dict):
    """A JSON message's top-level object, and the first NaN/±inf constant or integer beyond
    float64 in its text (the decoders raise non_finite after their bad_field checks: the
    table's order)."""

    non_finite: str | None = None

    def check_finite(self, numbers=(), walk=()) -> None:
        """non_finite for what the text held, for a float of `numbers` (the message's fields
        a decoder keeps) that is not finite (a literal beyond float64 such as 1e999 reads as
        inf), and for any in the objects of `walk` (the free-form parts it keeps)."""
        if self.non_finite is not None:
            raise ContractError("non_finite", self.non_finite)
        if not all(map(math.isfinite, numbers)):
            raise ContractError("non_finite", "a number is not finite (or beyond float64)")
        stack = list(walk)
        while stack:
            item = stack.pop()
            if isinstance(item, float) and not math.isfinite(item):
                raise ContractError("non_finite", f"a value {item} in a free-form field")
            if isinstance(item, dict):
                stack.extend(item.values())
            elif isinstance(item, list):
                stack.extend(item)


_BRACKETS = re.compile(r"[\[\]{}]")
_STRINGS = re.compile(r'"(?:[^"\\]|\\.)*"?')  # a string, or an unterminated one: one pass
_NESTING = {"[": 1, "{": 1, "]": -1, "}": -1}
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")
_FLOAT_MAX = sys.float_info.max


def _depth(text: str) -> int:
    """How deep arrays and objects nest in a JSON text (brackets in strings do not count)."""
    brackets = _BRACKETS.findall(_STRINGS.sub("", text))
    return max(itertools.accumulate(map(_NESTING.__getitem__, brackets)), default=0)


def _parse(msg) -> _Parsed:
    """The JSON object of a String message, checked in the table's order up to non_finite:
    too_large, too_deep, malformed_json (not JSON, not valid Unicode, not an object); a
    number that is not finite is noted (`non_finite`), not raised.  Any text gives a
    _Parsed or a ContractError, nothing else."""
    text = msg.data
    if not isinstance(text, str):
        raise ContractError("malformed_json", f"the message holds {type(text).__name__}, not text")
    if len(text) > MAX_JSON_CHARS:
        raise ContractError("too_large", f"{len(text)} characters, at most {MAX_JSON_CHARS}")
    if text.count("[") + text.count("{") > MAX_JSON_DEPTH and _depth(text) > MAX_JSON_DEPTH:
        raise ContractError("too_deep", f"nested more than {MAX_JSON_DEPTH} deep")
    if "\ufffd" in text:  # rclpy (and the bag tools) read bytes that are not UTF-8 as U+FFFD
        raise ContractError("malformed_json", "the text is not valid UTF-8")
    found: list[str] = []  # (floats are C's: a decoder checks those it keeps, check_finite)

    def number(literal: str, value: float):
        if not found:
            found.append(f"number {literal[:40]} is not finite (or beyond float64)")
        return value

    def parse_int(literal: str):
        sign = -1.0 if literal.startswith("-") else 1.0
        if len(literal) > 310:  # beyond float64 for sure (and int() refuses > 4300 digits)
            return number(literal, sign * math.inf)
        value = int(literal)
        return value if abs(value) <= _FLOAT_MAX else number(literal, sign * math.inf)

    def parse_constant(name: str) -> float:
        return number(name, float(name.replace("Infinity", "inf")))

    try:
        payload = json.loads(text, parse_int=parse_int, parse_constant=parse_constant)
    except RecursionError:  # (the depth check above makes this unreachable; kept as a guard)
        raise ContractError("too_deep", "nested too deep to parse") from None
    except (ValueError, TypeError) as exc:
        raise ContractError("malformed_json", str(exc)) from None
    if not isinstance(payload, dict):
        raise ContractError("malformed_json", "top level is not an object")
    if _SURROGATE_ESCAPE.search(text):  # \ud800-\udfff: a lone one is no Unicode text
        try:
            json.dumps(payload, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError:
            raise ContractError("malformed_json", "a string holds a lone surrogate") from None
    parsed = _Parsed(payload)
    parsed.non_finite = found[0] if found else None
    return parsed


def _from_json_msg(msg) -> dict:
    """A free-form JSON message's object (every check of _parse, non_finite included)."""
    payload = _parse(msg)
    payload.check_finite(walk=[payload])
    return dict(payload)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_NUMBER_TYPES = {int, float}


def _all_numbers(values: list) -> bool:
    """Every value an int or a float (not a bool): the fast check of long lists (theta)."""
    return set(map(type, values)) <= _NUMBER_TYPES


def _numbers(*values) -> list:
    """The values that are not None (optional fields), for check_finite."""
    return [v for v in values if v is not None]


def _int_field(payload, name, minimum=0):
    value = payload.get(name)
    if not _is_int(value):
        raise ContractError("bad_field", f"{name} must be an integer, got {value!r}")
    if value < minimum or value >= MAX_EXACT_INT:
        raise ContractError("bad_field", f"{name}={value} out of range")
    return value


def _float_field(payload, name):
    """A number (NaN/inf pass here: _Parsed.check_finite drops them after the bad_field
    checks, in the table's order)."""
    value = payload.get(name)
    if not _is_number(value):
        raise ContractError("bad_field", f"{name} must be a number, got {value!r}")
    return float(value)


def _float_list_field(payload, name):
    values = payload.get(name)
    if not isinstance(values, list) or not _all_numbers(values):
        raise ContractError("bad_field", f"{name} must be a list of numbers")
    return [float(x) for x in values]


def _seed_field(payload):
    seed = _int_field(payload, "seed", 0)
    if seed >= SEED_LIMIT:
        raise ContractError("bad_field", f"seed={seed} out of range [0, 2^32)")
    return seed


_VERSION = re.compile(r"(\d{1,9})\.(\d{1,9})")


def _version_field(payload) -> tuple[str, bool]:
    """(contract_version as "MAJOR.MINOR", whether its major version is ours).  A missing or
    malformed one (not "N.M" nor an integer N, read as "N.0") is a bad_field."""
    value = payload.get("contract_version")
    if _is_int(value) and 0 <= value < 10**9:
        value = f"{value}.0"
    match = _VERSION.fullmatch(value) if isinstance(value, str) else None
    if match is None:
        raise ContractError(
            "bad_field",
            f'contract_version must be a string "MAJOR.MINOR", got '
            f"{payload.get('contract_version')!r}",
        )
    return value, int(match.group(1)) == CONTRACT_MAJOR


def _refuse_version(payload) -> None:
    raise ContractError(
        "bad_version",
        f"contract_version {payload.get('contract_version')!r} is not {CONTRACT_MAJOR}.x",
    )


def version_refusal(exc: ContractError) -> str:
    """The one line that tells why a plant of another contract version cannot serve a node,
    from decode_plant_info's bad_version error."""
    return (
        f"its plant announces {exc.detail.split(' is not ')[0]}, but this node speaks the topic "
        f"contract {CONTRACT_VERSION}; what changed from 1.x: {'; '.join(CHANGES_FROM_1)} "
        f'(docs/topics.md, "What changed from 1.x")'
    )


def _optional(payload, name, kind):
    value = payload.get(name)
    if value is None:
        return None
    return _int_field(payload, name, 1) if kind is int else _float_field(payload, name)


def _one_of(payload, name, values, default=None):
    value = payload.get(name, default)
    if not isinstance(value, str) or value not in values:
        raise ContractError("bad_field", f"{name} must be one of {values}, got {value!r}")
    return value


def _role_field(payload):
    return _one_of(payload, "role", ROLES)


# --- plant info / layout -------------------------------------------------------------------
def encode_plant_info(info: PlantInfo) -> String:
    return _to_json_msg(asdict(info))


def decode_plant_info(msg: String) -> PlantInfo:
    """The codec's checks in the table's order: ... bad_field, non_finite, then bad_version
    (a well-formed announcement of another major version)."""
    p = _parse(msg)
    if not isinstance(p.get("env_id"), str) or not p["env_id"]:
        raise ContractError(
            "bad_field", f"env_id must be a non-empty string, got {p.get('env_id')!r}"
        )
    if not isinstance(p.get("seedable", True), bool):
        raise ContractError("bad_field", "seedable must be true or false")
    details = p.get("details") or {}
    if not isinstance(details, dict):
        raise ContractError("bad_field", "details must be an object")
    version, ours = _version_field(p)
    info = PlantInfo(
        env_id=p["env_id"],
        obs_dim=_int_field(p, "obs_dim", 1),
        n_actions=_int_field(p, "n_actions", 2),
        max_episode_steps=_optional(p, "max_episode_steps", int),
        reward_threshold=_optional(p, "reward_threshold", float),
        plant=str(p.get("plant", "unknown")),
        seedable=p.get("seedable", True),
        contract_version=version,
        timing=_one_of(p, "timing", TIMINGS, "lockstep"),
        control_period_s=_optional(p, "control_period_s", float),
        batch_size=_int_field(p, "batch_size", 1) if "batch_size" in p else 1,
        details=details,
    )
    if info.control_period_s is not None and not info.control_period_s > 0:
        if math.isfinite(info.control_period_s):  # (NaN: non_finite below)
            raise ContractError(
                "bad_field", f"control_period_s={info.control_period_s} must be > 0"
            )
    bounds = p.get("return_bounds")
    if bounds is not None:
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(map(_is_number, bounds))):
            raise ContractError(
                "bad_field", f"return_bounds must be [low, high] with low < high, got {bounds!r}"
            )
        if all(map(math.isfinite, bounds)) and not bounds[0] < bounds[1]:
            raise ContractError("bad_field", f"return_bounds need low < high, got {bounds!r}")
        info.return_bounds = [float(bounds[0]), float(bounds[1])]
    p.check_finite(
        _numbers(info.reward_threshold, info.control_period_s, *(info.return_bounds or ())),
        [details],
    )
    if not ours:
        _refuse_version(p)
    return info


def encode_layout(layout: dict) -> String:
    return _to_json_msg(layout)


LAYOUT_TRANSFORMS = ("identity", "sigmoid", "exp")  # snn_mh_core.best_params.TRANSFORMS


def decode_layout(msg: String) -> dict:
    """The codec's checks in the table's order: ... bad_layout (block sizes that do not add up
    to n_params), bad_field (every field of docs/topics.md's layout table), non_finite."""
    p = _parse(msg)
    n_params, blocks = p.get("n_params"), p.get("blocks")
    if (
        _is_int(n_params)
        and isinstance(blocks, list)
        and all(isinstance(b, dict) and _is_int(b.get("size")) for b in blocks)
        and blocks
        and sum(b["size"] for b in blocks) != n_params
    ):
        raise ContractError("bad_layout", "block sizes do not add up to n_params")
    _int_field(p, "n_params", 1)
    if not isinstance(blocks, list) or not blocks:
        raise ContractError("bad_field", "layout needs a non-empty blocks list")
    offset = 0
    for block in blocks:  # (a block that is no object, or no integer size, is no layout)
        if not isinstance(block, dict):
            raise ContractError("bad_field", f"a layout block must be an object, got {block!r}")
        size, shape = _int_field(block, "size", 1), block.get("shape")
        if not isinstance(block.get("name"), str):
            raise ContractError("bad_field", f"a layout block needs a name, got {block!r}")
        if not (isinstance(shape, list) and all(_is_int(n) and n >= 1 for n in shape)):
            raise ContractError("bad_field", f"block {block['name']}: shape {shape!r}")
        if math.prod(shape) != size or block.get("offset") != offset:
            raise ContractError(
                "bad_field",
                f"block {block['name']}: size {size} at offset {block.get('offset')!r}, shape "
                f"{shape} at offset {offset} expected",
            )
        _one_of(block, "transform", LAYOUT_TRANSFORMS)
        offset += size
    if not isinstance(p.get("kind"), str) or not p["kind"]:
        raise ContractError(
            "bad_field", f"layout kind must be a non-empty string, got {p.get('kind')!r}"
        )
    _int_field(p, "obs_dim", 1)
    _int_field(p, "n_actions", 1)
    _int_field(p, "n_neurons", 1)
    for key in ("settings", "deployed"):
        if not isinstance(p.get(key, {}), dict):
            raise ContractError("bad_field", f"layout {key} must be an object")
    p.check_finite(walk=[p])
    return dict(p)


# --- episode requests / results -----------------------------------------------------------------
def encode_request(req: EpisodeRequest) -> String:
    payload = asdict(req)
    payload["theta"] = [float(x) for x in req.theta]
    return _to_json_msg(payload)


def decode_request(msg: String, n_params: int | None = None) -> EpisodeRequest:
    """The codec's checks in the table's order: ... wrong_size (theta's length, if n_params is
    given), bad_field, non_finite."""
    p = _parse(msg)
    theta = p.get("theta")
    if n_params is not None and isinstance(theta, list) and len(theta) != n_params:
        raise ContractError("wrong_size", f"theta has {len(theta)} values, layout has {n_params}")
    if not isinstance(theta, list) or not _all_numbers(theta):
        raise ContractError("bad_field", "theta must be a list of numbers")
    req = EpisodeRequest(
        episode_id=_int_field(p, "episode_id", 1),
        attempt=_int_field(p, "attempt", 0),
        proposal_id=_int_field(p, "proposal_id", 0),
        role=_role_field(p),
        seed=_seed_field(p),
        theta=[float(x) for x in theta],
        layout_kind=str(p.get("layout_kind", "")),
        iteration=_int_field(p, "iteration", 0) if "iteration" in p else 0,
    )
    p.check_finite(req.theta)
    return req


def encode_result(res: EpisodeResult) -> String:
    return _to_json_msg(asdict(res))


def decode_result(msg: String) -> EpisodeResult:
    """The codec's checks in the table's order: ... bad_field, non_finite."""
    p = _parse(msg)
    res = EpisodeResult(
        episode_id=_int_field(p, "episode_id", 1),
        attempt=_int_field(p, "attempt", 0),
        proposal_id=_int_field(p, "proposal_id", 0),
        role=_role_field(p),
        seed=_seed_field(p),
        episode_return=_float_field(p, "episode_return"),
        steps=_int_field(p, "steps", 0),
        status=_one_of(p, "status", RESULT_STATUSES),
        terminated=bool(p.get("terminated", False)),
        truncated=bool(p.get("truncated", False)),
        seeded=bool(p.get("seeded", True)),
        plant=str(p.get("plant", "unknown")),
        reason=str(p.get("reason", "")),
        deadline_misses=_int_field(p, "deadline_misses", 0) if "deadline_misses" in p else 0,
        initial_obs=_float_list_field(p, "initial_obs")
        if p.get("initial_obs") is not None
        else None,
    )
    p.check_finite([res.episode_return, *(res.initial_obs or ())])
    return res


def encode_json(payload: dict) -> String:
    """Encode a free-form JSON topic of the contract (decision, run info)."""
    return _to_json_msg(payload)


def decode_json(msg: String) -> dict:
    """Decode any JSON String topic of the contract (for tools and tests): an object, with
    the codec's checks up to non_finite."""
    return _from_json_msg(msg)


def decode_decision(msg: String) -> dict:
    """An mh/decision: what the bag tools read of it checked (bad_field), the rest free."""
    p = _parse(msg)
    _int_field(p, "iteration", 1)
    _int_field(p, "proposal_id", 0)
    if "chain" in p:
        _int_field(p, "chain", 0)
    if not isinstance(p.get("accepted"), bool):
        raise ContractError(
            "bad_field", f"accepted must be true or false, got {p.get('accepted')!r}"
        )
    p.check_finite(walk=[p])
    return dict(p)


def decode_run_info(msg: String) -> dict:
    """An mh/run_info: run_id (a non-empty string), seed (an integer >= 0), config (an
    object) checked (bad_field), the rest free."""
    p = _parse(msg)
    if not isinstance(p.get("run_id"), str) or not p["run_id"]:
        raise ContractError(
            "bad_field", f"run_id must be a non-empty string, got {p.get('run_id')!r}"
        )
    _int_field(p, "seed", 0)
    if not isinstance(p.get("config"), dict):
        raise ContractError("bad_field", "config must be an object")
    p.check_finite(walk=[p])
    return dict(p)


# --- state / action rows --------------------------------------------------------------------------
# The checks live in snn_mh_contract.cdr, shared by the message codec below and the raw-bytes
# codec of the hot path (*_table functions at the end): one implementation of the rules.
def _set_layout(msg, rows: int, cols: int, col_label: str):
    msg.layout.dim = [
        MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
        MultiArrayDimension(label=col_label, size=cols, stride=cols),
    ]
    msg.layout.data_offset = 0


def _rows_of(msg, expected_cols: int | None, what: str, max_rows=None, min_cols=1):
    data = np.asarray(msg.data)
    try:
        rows, cols = cdr.check_layout(
            [(d.size, d.stride) for d in msg.layout.dim],
            msg.layout.data_offset,
            data.size,
            expected_cols,
            what,
            max_rows,
            min_cols,
        )
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    return data.reshape(rows, cols)


def encode_states(rows: list[StateRow]) -> Float64MultiArray:
    """One message for B rows: [episode_id, attempt, step, obs_0 .. obs_{O-1}] each."""
    ids = np.array([(r.episode_id, r.attempt, r.step) for r in rows], dtype=np.float64)
    table = np.hstack([ids, np.stack([r.obs for r in rows])])
    msg = Float64MultiArray()
    _set_layout(msg, len(rows), table.shape[1], cdr.state_label(table.shape[1] - 3))
    # array.array skips the generated setter's per-element type check (the hot path at large B)
    msg.data = array.array("d", table.tobytes())
    return msg


def decode_states(msg: Float64MultiArray, obs_dim: int | None) -> list[StateRow]:
    """The rows of a state message; obs_dim None: any observation size (a policy that does
    not know its plant yet checks the rest)."""
    cols = None if obs_dim is None else len(STATE_ID_FIELDS) + obs_dim
    table = _rows_of(msg, cols, "state", None, len(STATE_ID_FIELDS) + 1)
    try:
        ids = cdr.check_state_values(table)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    obs = table[:, 3:].copy()
    return [StateRow(e, a, s, o) for (e, a, s), o in zip(ids.tolist(), obs)]


def encode_actions(rows: list[ActionRow]) -> Int64MultiArray:
    msg = Int64MultiArray()
    _set_layout(msg, len(rows), len(ACTION_FIELDS), ",".join(ACTION_FIELDS))
    msg.data = array.array(
        "q", [int(v) for r in rows for v in (r.episode_id, r.attempt, r.step, r.action)]
    )
    return msg


def decode_actions(msg: Int64MultiArray, max_rows: int | None = None) -> list[ActionRow]:
    """The rows of an action message; max_rows: the plant's batch_size (more: wrong_size)."""
    table = _rows_of(msg, len(ACTION_FIELDS), "action", max_rows)
    try:
        cdr.check_action_ids(table)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    return [ActionRow(*r) for r in table.tolist()]


# --- the same tables as serialized bytes (raw=True subscriptions, Publisher.publish(bytes)) ----
# Same wire format, same checks and reasons as the message codec above; no message objects.
def encode_state_table(ids, obs) -> bytes:
    """plant/state bytes: ids (R, 3) [episode_id, attempt, step], obs (R, O)."""
    return cdr.encode_state_table(ids, obs)


def encode_action_table(table) -> bytes:
    """policy/action bytes: table (R, 4) [episode_id, attempt, step, action]."""
    return cdr.encode_action_table(table)


def decode_state_table(buf, obs_dim: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(ids int64 (R, 3), obs float64 (R, O)) of plant/state bytes, checked as decode_states."""
    try:
        return cdr.decode_state_table(buf, obs_dim)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    except cdr.CdrError as exc:
        rows = decode_states(_deserialized(buf, Float64MultiArray, exc), obs_dim)
    ids = np.array([(r.episode_id, r.attempt, r.step) for r in rows], dtype=np.int64)
    return ids, np.stack([r.obs for r in rows])


def decode_action_table(buf, max_rows: int | None = None) -> np.ndarray:
    """int64 (R, 4) of policy/action bytes, checked as decode_actions."""
    try:
        return cdr.decode_action_table(buf, max_rows)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    except cdr.CdrError as exc:
        rows = decode_actions(_deserialized(buf, Int64MultiArray, exc), max_rows)
    return np.array([(r.episode_id, r.attempt, r.step, r.action) for r in rows], dtype=np.int64)


def decode_joint_state(buf):
    """(stamp_sec, stamp_nanosec, names, positions, velocities) of sensor_msgs/JointState bytes
    (cdr.decode_joint_state); ContractError bad_layout for bytes that are no JointState."""
    try:
        return cdr.decode_joint_state(buf)
    except cdr.CdrError as exc:
        from sensor_msgs.msg import JointState  # only for an encoding cdr does not read

        msg = _deserialized(buf, JointState, exc)
    stamp = msg.header.stamp
    return stamp.sec, stamp.nanosec, tuple(msg.name), tuple(msg.position), tuple(msg.velocity)


def _deserialized(buf, msg_type, exc: cdr.CdrError):
    """An encoding cdr does not read (e.g. XCDR2 from another middleware): the middleware's own
    deserializer; bytes that are no such message at all are a bad_layout."""
    if exc.unsupported:
        try:
            return deserialize_message(bytes(buf), msg_type)
        except Exception as err:  # rclpy raises RMWError and others on bytes it cannot read
            raise ContractError("bad_layout", f"{exc}; deserializing: {err}") from None
    raise ContractError("bad_layout", f"not a serialized {msg_type.__name__}: {exc}") from None
