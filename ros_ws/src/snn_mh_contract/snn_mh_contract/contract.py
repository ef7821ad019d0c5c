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
import json
import math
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
    'contract_version is "2.0" and another major version is refused at once (P1)',
    "roles are proposal, current, validation and test, 1.0's heldout is gone (P17)",
    "seeds are below 2^32 (P17)",
    "requests are dropped while more than one node publishes them, as request_conflict (P18)",
    "/diagnostics is WARN once anything was dropped and carries requests_dropped, "
    "last_request_drop and a plant's steps (P19)",
    "a second answer to a state is a dropped stale_action (P10)",
    "table strides are checked and more rows than batch_size is wrong_size (P4, P11)",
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
# same table (a unit test compares them, and every reason the code passes to drop()).
DROP_REASONS = {
    # the codec: any node, any message
    "malformed_json": ("any", "a JSON topic's text is not JSON, or its top level is not an object"),
    "non_finite": ("any", "NaN or ±inf in any number of any message (JSON or table)"),
    "bad_field": (
        "any",
        "a required field is missing or of the wrong type, an id or seed is out of range "
        "(ids: integers in [0, 2^53), episode_id >= 1; seed in [0, 2^32)), role/status/timing "
        "is not one of its values, or a table's id column is negative or not an integer; a "
        "JointState without one of the controller's joints, or naming a joint twice",
    ),
    "wrong_size": (
        "any",
        "a table with 0 rows, the wrong number of columns, a data length other than "
        "rows x columns, or more rows than the plant's batch_size; theta of a length other "
        "than the layout's n_params (policy, sampler); a JointState whose position or velocity "
        "array is not one per name, a state array of another size than the network's input, "
        "a command of the robot-mode rig of other than 1 value (controller, rig)",
    ),
    "bad_layout": (
        "any",
        "a table whose layout is not 2 dims, whose data_offset is not 0 or whose strides "
        "are not (rows x columns, columns); a policy/layout whose block sizes do not add "
        "up to n_params; for a node that reads a table's serialized bytes, bytes that are not "
        "a serialized table at all (cut short, unreadable header), or (controller, rig) not a "
        "serialized message of the topic's type",
    ),
    "bad_version": ("any", "a plant/info whose contract_version is not of major version 2"),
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
    # plants and the policy: requests
    "request_conflict": (
        "plant, policy",
        "an episode request that arrived while more than one node publishes on mh/episode_request",
    ),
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
    "mismatched_result": (
        "sampler",
        "a result whose proposal_id, role or seed differs from the outstanding request's",
    ),
    "stale_attempt": (
        "sampler",
        "a result of another attempt than the outstanding one, or from a worker the "
        "episode is not assigned to",
    ),
    "graph_conflict": (
        "sampler",
        "a result that arrived while a worker topic had more than one publisher",
    ),
    # the recorder
    "ambiguous_type": ("recorder", "a topic announced with more than one message type"),
    "unknown_type": ("recorder", "a topic whose message type cannot be imported"),
    "message_lost": ("recorder", "DDS reported messages of a recorded topic as lost"),
}


class ContractError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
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


def _from_json_msg(msg: String) -> dict:
    try:
        payload = json.loads(msg.data, parse_constant=_reject_constant)
    except ContractError:
        raise
    except (ValueError, TypeError) as exc:
        raise ContractError("malformed_json", str(exc)) from exc
    if not isinstance(payload, dict):
        raise ContractError("malformed_json", "top level is not an object")
    return payload


def _reject_constant(name):
    raise ContractError("non_finite", f"JSON constant {name}")


def _int_field(payload, name, minimum=0):
    value = payload.get(name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError("bad_field", f"{name} must be an integer, got {value!r}")
    if value < minimum or value >= MAX_EXACT_INT:
        raise ContractError("bad_field", f"{name}={value} out of range")
    return value


def _float_field(payload, name):
    value = payload.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ContractError("bad_field", f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ContractError("non_finite", f"{name}={value}")
    return float(value)


def _float_list_field(payload, name):
    values = payload.get(name)
    if not isinstance(values, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in values
    ):
        raise ContractError("bad_field", f"{name} must be a list of numbers")
    if not all(math.isfinite(x) for x in values):
        raise ContractError("non_finite", f"{name} contains NaN/inf")
    return [float(x) for x in values]


def _seed_field(payload):
    seed = _int_field(payload, "seed", 0)
    if seed >= SEED_LIMIT:
        raise ContractError("bad_field", f"seed={seed} out of range [0, 2^32)")
    return seed


def _version_field(payload) -> str:
    """contract_version as "MAJOR.MINOR"; bad_version unless the major version is ours."""
    value = payload.get("contract_version")
    if isinstance(value, int) and not isinstance(value, bool):
        value = f"{value}.0"
    major, _, minor = str(value).partition(".")
    if not (isinstance(value, str) and major == str(CONTRACT_MAJOR) and minor.isdigit()):
        raise ContractError(
            "bad_version",
            f"contract_version {payload.get('contract_version')!r} is not {CONTRACT_MAJOR}.x",
        )
    return value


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


def _role_field(payload):
    role = payload.get("role")
    if role not in ROLES:
        raise ContractError("bad_field", f"role must be one of {ROLES}, got {role!r}")
    return role


# --- plant info / layout -------------------------------------------------------------------
def encode_plant_info(info: PlantInfo) -> String:
    return _to_json_msg(asdict(info))


def decode_plant_info(msg: String) -> PlantInfo:
    p = _from_json_msg(msg)
    version = _version_field(p)
    if not isinstance(p.get("env_id"), str) or not p["env_id"]:
        raise ContractError(
            "bad_field", f"env_id must be a non-empty string, got {p.get('env_id')!r}"
        )
    if not isinstance(p.get("seedable", True), bool):
        raise ContractError("bad_field", "seedable must be true or false")
    info = PlantInfo(
        env_id=p["env_id"],
        obs_dim=_int_field(p, "obs_dim", 1),
        n_actions=_int_field(p, "n_actions", 2),
        max_episode_steps=_optional(p, "max_episode_steps", int),
        reward_threshold=_optional(p, "reward_threshold", float),
        plant=str(p.get("plant", "unknown")),
        seedable=p.get("seedable", True),
        contract_version=version,
        timing=p.get("timing", "lockstep"),
        control_period_s=p.get("control_period_s"),
        batch_size=_int_field(p, "batch_size", 1) if "batch_size" in p else 1,
        details=p.get("details") or {},
    )
    if info.timing not in TIMINGS:
        raise ContractError("bad_field", f"timing must be one of {TIMINGS}, got {info.timing!r}")
    if info.control_period_s is not None:
        info.control_period_s = _float_field(p, "control_period_s")
        if info.control_period_s <= 0:
            raise ContractError(
                "bad_field", f"control_period_s={info.control_period_s} must be > 0"
            )
    if not isinstance(info.details, dict):
        raise ContractError("bad_field", "details must be an object")
    bounds = p.get("return_bounds")
    if bounds is not None:
        if not (
            isinstance(bounds, list)
            and len(bounds) == 2
            and all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b)
                for b in bounds
            )
            and bounds[0] < bounds[1]
        ):
            raise ContractError(
                "bad_field", f"return_bounds must be [low, high] with low < high, got {bounds!r}"
            )
        info.return_bounds = [float(bounds[0]), float(bounds[1])]
    return info


def encode_layout(layout: dict) -> String:
    return _to_json_msg(layout)


def decode_layout(msg: String) -> dict:
    p = _from_json_msg(msg)
    n_params = _int_field(p, "n_params", 1)
    blocks = p.get("blocks")
    if not isinstance(blocks, list) or not blocks:
        raise ContractError("bad_field", "layout needs a non-empty blocks list")
    for block in blocks:  # (a block that is no object, or no integer size, is no layout)
        if not isinstance(block, dict):
            raise ContractError("bad_field", f"a layout block must be an object, got {block!r}")
        _int_field(block, "size", 1)
    if sum(block["size"] for block in blocks) != n_params:
        raise ContractError("bad_layout", "block sizes do not add up to n_params")
    for key in ("kind", "obs_dim", "n_actions"):
        if key not in p:
            raise ContractError("bad_field", f"layout missing {key}")
    return p


# --- episode requests / results -----------------------------------------------------------------
def encode_request(req: EpisodeRequest) -> String:
    payload = asdict(req)
    payload["theta"] = [float(x) for x in req.theta]
    return _to_json_msg(payload)


def decode_request(msg: String, n_params: int | None = None) -> EpisodeRequest:
    p = _from_json_msg(msg)
    theta = p.get("theta")
    if not isinstance(theta, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in theta
    ):
        raise ContractError("bad_field", "theta must be a list of numbers")
    if n_params is not None and len(theta) != n_params:
        raise ContractError("wrong_size", f"theta has {len(theta)} values, layout has {n_params}")
    if not all(math.isfinite(x) for x in theta):
        raise ContractError("non_finite", "theta contains NaN/inf")
    return EpisodeRequest(
        episode_id=_int_field(p, "episode_id", 1),
        attempt=_int_field(p, "attempt", 0),
        proposal_id=_int_field(p, "proposal_id", 0),
        role=_role_field(p),
        seed=_seed_field(p),
        theta=[float(x) for x in theta],
        layout_kind=str(p.get("layout_kind", "")),
        iteration=_int_field(p, "iteration", 0) if "iteration" in p else 0,
    )


def encode_result(res: EpisodeResult) -> String:
    return _to_json_msg(asdict(res))


def decode_result(msg: String) -> EpisodeResult:
    p = _from_json_msg(msg)
    status = p.get("status")
    if status not in RESULT_STATUSES:
        raise ContractError("bad_field", f"status must be one of {RESULT_STATUSES}, got {status!r}")
    return EpisodeResult(
        episode_id=_int_field(p, "episode_id", 1),
        attempt=_int_field(p, "attempt", 0),
        proposal_id=_int_field(p, "proposal_id", 0),
        role=_role_field(p),
        seed=_seed_field(p),
        episode_return=_float_field(p, "episode_return"),
        steps=_int_field(p, "steps", 0),
        status=status,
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


def encode_json(payload: dict) -> String:
    """Encode a free-form JSON topic of the contract (decision, run info)."""
    return _to_json_msg(payload)


def decode_json(msg: String) -> dict:
    """Decode any JSON String topic of the contract (decisions, run info, for tools and tests)."""
    return _from_json_msg(msg)


# --- state / action rows --------------------------------------------------------------------------
# The checks live in snn_mh_contract.cdr, shared by the message codec below and the raw-bytes
# codec of the hot path (*_table functions at the end): one implementation of the rules.
def _set_layout(msg, rows: int, cols: int, col_label: str):
    msg.layout.dim = [
        MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
        MultiArrayDimension(label=col_label, size=cols, stride=cols),
    ]
    msg.layout.data_offset = 0


def _rows_of(msg, expected_cols: int | None, what: str) -> np.ndarray:
    data = np.asarray(msg.data)
    try:
        rows, cols = cdr.check_layout(
            [(d.size, d.stride) for d in msg.layout.dim],
            msg.layout.data_offset,
            data.size,
            expected_cols,
            what,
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


def decode_states(msg: Float64MultiArray, obs_dim: int) -> list[StateRow]:
    table = _rows_of(msg, len(STATE_ID_FIELDS) + obs_dim, "state")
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


def decode_actions(msg: Int64MultiArray) -> list[ActionRow]:
    table = _rows_of(msg, len(ACTION_FIELDS), "action")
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


def decode_state_table(buf, obs_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids int64 (R, 3), obs float64 (R, O)) of plant/state bytes, checked as decode_states."""
    try:
        return cdr.decode_state_table(buf, obs_dim)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    except cdr.CdrError as exc:
        rows = decode_states(_deserialized(buf, Float64MultiArray, exc), obs_dim)
    ids = np.array([(r.episode_id, r.attempt, r.step) for r in rows], dtype=np.int64)
    return ids, np.stack([r.obs for r in rows])


def decode_action_table(buf) -> np.ndarray:
    """int64 (R, 4) of policy/action bytes, checked as decode_actions."""
    try:
        return cdr.decode_action_table(buf)
    except cdr.TableError as exc:
        raise ContractError(exc.reason, exc.detail) from None
    except cdr.CdrError as exc:
        rows = decode_actions(_deserialized(buf, Int64MultiArray, exc))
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
