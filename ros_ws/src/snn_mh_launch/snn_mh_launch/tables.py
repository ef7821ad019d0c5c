"""The graphs' one table: which nodes each graph starts, with which parameter files and values,
and the arguments that choose them.

The launcher (`train`, `evaluate`, `deploy`: what `make train / evaluate / deploy` run) and
both launch files (`ros2 launch snn_mh_launch train.launch.py`, `controller.launch.py`) build
their graphs from here, so they cannot drift apart.  Plain Python: no rclpy, no launch.

    NodeSpec      a node: package, executable, its name (log and node name), parameter file
    PLANTS        --plant / plant:= choice -> the plant's NodeSpec and how it paces episodes
    *_ARGUMENTS   every option of a front door, with its launch-file name where it has one
    train_plan    the nodes of one training, in start order, with their values
    deploy_plan   the nodes of one deployment
"""

from __future__ import annotations

import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class NodeSpec:
    package: str
    executable: str
    name: str  # the node's name, and its log's
    params_file: str | None  # its installed parameter file, relative to share/<package>/


@dataclass(frozen=True)
class Plant:
    node: NodeSpec
    # how it paces an episode (its plant/info `timing`): a lockstep simulator can run many
    # episodes per state message; a real-time plant is one rig, stepping on its own clock
    timing: str


PLANTS = {
    "gym": Plant(
        NodeSpec("gym_bridge", "gym_bridge_node", "gym_bridge", "config/gym_bridge.yaml"),
        "lockstep",
    ),
    "emulator": Plant(
        NodeSpec("rig_emulator", "cartpole_rig_node", "cartpole_rig", "config/rig_emulator.yaml"),
        "realtime",
    ),
}
POLICY = NodeSpec("snn_policy", "snn_policy_node", "snn_policy", "config/snn_policy.yaml")
SAMPLER = NodeSpec("mh_sampler", "mh_sampler_node", "mh_sampler", "config/mh_sampler.yaml")
RECORDER = NodeSpec("snn_mh_bag", "recorder_node", "recorder", "config/snn_mh_bag.yaml")
EVALUATOR = NodeSpec("mh_sampler", "evaluator_node", "evaluator", None)
RIG = NodeSpec("rig_emulator", "cartpole_rig_node", "cartpole_rig", "config/rig_emulator.yaml")
CONTROLLER = NodeSpec(
    "snn_policy", "snn_controller_node", "snn_controller", "config/snn_controller.yaml"
)

# batch "auto" in training: the lockstep Gymnasium bridge runs AUTO_BATCH episodes per state
# message, so the whole test runs in one round (B >= test_episodes); training and validation
# run 2 episodes per generation whatever B >= 2 is.  The chain does not depend on B
# (tests/integration/test_batched.py), only the wall time does (make bench: bench/results.md).
# A real-time plant stays at 1.
AUTO_BATCH = 128
# batch "auto" in an evaluation: min(episodes, EVALUATE_AUTO_BATCH) on a lockstep plant
EVALUATE_AUTO_BATCH = 32
HOLD_EPISODES = 10  # an evaluation's episodes by default when it is a hold (--hold-s)
# SCHED_FIFO priority the rig (the robot's driver) and the controller ask for in a deployment,
# as ros2_control's controller_manager does (thread_priority 50); realtime_priority:=0 in the
# rig's or the controller's overrides turns it off.  The nodes' own default is 0 (docs/deploy.md).
REALTIME_PRIORITY = 50
# Training on a real-time plant (the emulator): its plant and policy ask for REALTIME_PRIORITY
# too, and an episode with more than TRAIN_MAX_DEADLINE_MISSES missed deadlines is aborted and
# re-run (the rig's max_deadline_misses), so a busy computer cannot score a controller
# (issue #33).  PLANT_PARAMS / POLICY_PARAMS override both.
TRAIN_MAX_DEADLINE_MISSES = 5
ROBOTS = ("rig", "none")
STATE_TOPIC = "/joint_states"  # the defaults of the controller and the rig
COMMAND_TOPIC = "/effort_controller/commands"
# the contract topics of a worker that the recorder must have matched before the sampler starts
RECORDED_TOPICS = ("plant/info", "policy/layout", "mh/episode_result")
STEP_TOPICS = ("plant/state", "policy/action")  # left out of the bag with record_steps 0


# -- arguments -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Argument:
    option: str  # the launcher's option (--seed)
    help: str
    default: str | None = None  # as text; None: no value (the node's own default, or derived)
    kind: type = str  # int, float or str: what the value must parse as
    choices: tuple = ()
    launch: str | None = None  # the launch file's name for it (seed:=...); None: launcher only
    repeat: bool = False  # NAME:=VALUE overrides: a repeatable option, "a:=1 b:=2" in a launch
    aliases: tuple = ()  # older spellings of the option that still work
    metavar: str | None = None
    required: bool = False


def batch_value(text: str) -> str | int:
    """A batch: 'auto' or an integer >= 1."""
    if str(text).strip() == "auto":
        return "auto"
    try:
        b = int(text)
    except ValueError:
        b = 0
    if b < 1:
        raise ValueError(f"must be 'auto' or an integer >= 1, not {text!r}")
    return b


OVERRIDE = "NAME:=VALUE"
TRAIN_ARGUMENTS = (
    Argument(
        "--env", "Gymnasium id (Box observation, Discrete actions)", "CartPole-v1", launch="env_id"
    ),
    Argument("--seed", "run seed", "0", int, launch="seed"),
    Argument(
        "--episodes",
        "plant budget: training + validation episodes (default: mh_sampler's `episodes`)",
        None,
        int,
        launch="episodes",
    ),
    Argument(
        "--out",
        "run folder (default: runs/<env>-seed<seed>-<time>); an unfinished one is resumed",
        None,
        launch="output_dir",
    ),
    Argument(
        "--domain-id",
        "ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else random in 1..200)",
        None,
        int,
        launch="domain_id",
    ),
    Argument("--record", "1: record a bag into <out>/bag", "1", int, (0, 1), launch="record"),
    Argument("--storage", "bag storage", "mcap", str, ("mcap", "sqlite3"), launch="storage"),
    Argument(
        "--record-steps",
        "0: leave the high-rate plant/state and policy/action topics out of the bag",
        "1",
        int,
        (0, 1),
        launch="record_steps",
    ),
    Argument(
        "--plant",
        "gym: gym_bridge (lockstep simulator); emulator: rig_emulator's real-time cart-pole rig",
        "gym",
        str,
        tuple(sorted(PLANTS)),
        launch="plant",
    ),
    Argument(
        "--batch",
        f"episodes per state message; auto: {AUTO_BATCH} on a lockstep plant, 1 on a real-time one",
        "auto",
        batch_value,
        launch="batch_size",
    ),
    Argument(
        "--workers",
        "N >= 1: N policy + plant pairs in namespaces /w0 .. /w<N-1>; 0: one pair",
        "0",
        int,
        launch="workers",
    ),
    Argument(
        "--restart",
        "1: restart a plant, policy or recorder that dies mid-run (the sampler re-runs its "
        "episodes); 0: end the run instead",
        "1",
        int,
        (0, 1),
        launch="restart",
    ),
    Argument(
        "--randomize",
        "domain randomisation of gym_bridge (its randomize parameter): rig, "
        "rig:force_n=8..12, ... (docs/randomization.md); not with the emulator or --plant-cmd",
        "",
        launch="randomize",
        metavar="SPEC",
    ),
    Argument(
        "--sampler-param",
        "extra mh_sampler parameter (repeatable)",
        launch="sampler_params",
        repeat=True,
        metavar=OVERRIDE,
    ),
    Argument(
        "--policy-param",
        "extra snn_policy parameter (repeatable)",
        launch="policy_params",
        repeat=True,
        metavar=OVERRIDE,
    ),
    Argument(
        "--plant-param",
        "extra parameter of the plant node (repeatable)",
        launch="plant_params",
        repeat=True,
        aliases=("--bridge-param",),
        metavar=OVERRIDE,
    ),
    Argument(
        "--plant-cmd",
        "start this command as the plant instead of --plant (your own plant, e.g. "
        "examples/plant_template.py; split like shell words, run without a shell; it gets "
        "--plant-param values as --ros-args -p and announces its own batch_size)",
        "",
        metavar="COMMAND",
    ),
)
EVALUATE_ARGUMENTS = (
    Argument("--run", "run folder holding best_params.json (or that file itself)", required=True),
    Argument(
        "--plant",
        "gym: gym_bridge on the run's env_id; emulator: rig_emulator's real-time cart-pole",
        "gym",
        str,
        tuple(sorted(PLANTS)),
    ),
    Argument(
        "--episodes",
        "episodes on the test seeds (default: the run's test_episodes, else 100); 0 = until "
        "Ctrl-C, then uptime and falls",
        None,
        int,
    ),
    Argument(
        "--batch",
        f"gym_bridge batch_size; auto: min(episodes, {EVALUATE_AUTO_BATCH}); the emulator: 1",
        "auto",
        batch_value,
    ),
    Argument(
        "--hold-s",
        "a hold: every episode lasts up to this much plant time (the plant's max_episode_steps "
        f"lifted); evaluation.json gets falls, times to fall and MTBF (default episodes "
        f"{HOLD_EPISODES}); 0 = the plant's own episodes",
        0.0,
        float,
    ),
    Argument("--plant-param", "extra plant parameter", repeat=True, metavar=OVERRIDE),
    Argument("--policy-param", "extra snn_policy parameter", repeat=True, metavar=OVERRIDE),
    Argument("--evaluator-param", "extra evaluator parameter", repeat=True, metavar=OVERRIDE),
    Argument(
        "--domain-id", "ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else random in 1..200)", None, int
    ),
)
DEPLOY_ARGUMENTS = (
    Argument(
        "--run",
        "run folder (its best_params.json), a best_params.json, or a policy.nir",
        launch="run",
        required=True,
    ),
    Argument(
        "--duration",
        "seconds of wall time to run (0 = until Ctrl-C)",
        "60.0",
        float,
        launch="duration",
    ),
    Argument(
        "--robot",
        "rig: the robot-mode rig emulator; none: a real robot's topics (no rig started)",
        "rig",
        str,
        ROBOTS,
        launch="robot",
    ),
    Argument(
        "--domain-id",
        "ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else random in 1..200)",
        None,
        int,
        launch="domain_id",
    ),
    Argument(
        "--rig-param",
        "extra parameter of the rig (repeatable)",
        launch="rig_params",
        repeat=True,
        metavar=OVERRIDE,
    ),
    Argument(
        "--controller-param",
        "extra parameter of snn_controller_node (repeatable; e.g. state_topic:=...)",
        launch="controller_params",
        repeat=True,
        metavar=OVERRIDE,
    ),
)


def launch_values(arguments, text: dict[str, str]) -> dict:
    """The launch file's configuration (every value a string) as the launcher's parsed values:
    {option's dest: value}, each parsed by its Argument's kind (ValueError names a bad one)."""
    out = {}
    for a in arguments:
        dest = a.option.lstrip("-").replace("-", "_")
        raw = text.get(a.launch, "").strip() if a.launch else (a.default or "")
        if a.repeat:
            out[dest] = raw.split()
        elif raw == "":
            if a.required:
                raise ValueError(f"{a.launch}:=... is required ({a.help})")
            out[dest] = None if a.default is None else a.kind(a.default)
        else:
            try:
                out[dest] = a.kind(raw)
            except ValueError as exc:
                raise ValueError(f"{a.launch}:={raw}: {exc}") from None
            if a.choices and out[dest] not in a.choices:
                raise ValueError(f"{a.launch} must be one of {list(a.choices)}, not {raw!r}")
    return out


# -- small rules both sides use ------------------------------------------------------------------
def pick_domain_id(given: int | None = None) -> int:
    """The run's ROS_DOMAIN_ID: the one given, else ROS_DOMAIN_ID if the user set one, else a
    random one in [1, 200]."""
    if given is not None:
        return int(given)
    if os.environ.get("ROS_DOMAIN_ID", "").strip():
        return int(os.environ["ROS_DOMAIN_ID"])
    return random.SystemRandom().randint(1, 200)


def default_run_folder(env_id: str, seed: int) -> str:
    return os.path.join("runs", f"{env_id}-seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}")


def next_bag(folder: Path, stem: str = "bag") -> Path:
    """stem, then stem.1, stem.2, ...: a resumed run, a restarted recorder or another
    deployment records a new bag, and every earlier one stays."""
    folder = Path(folder)
    bag, n = folder / stem, 0
    while bag.exists():
        n += 1
        bag = folder / f"{stem}.{n}"
    return bag


def resolve_batch(batch: str | int, plant: str) -> int:
    """'auto' -> AUTO_BATCH for a lockstep plant, 1 for a real-time one; a number stays."""
    if batch != "auto":
        return int(batch)
    return AUTO_BATCH if PLANTS[plant].timing == "lockstep" else 1


def param_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def param_args(params: dict) -> list[str]:
    """-p name:=value for each of params."""
    return [a for key, value in params.items() for a in ("-p", f"{key}:={param_text(value)}")]


def overrides(items) -> dict:
    """{name: value text} of NAME:=VALUE items (the last one of a name wins, as in ROS)."""
    return dict(item.split(":=", 1) for item in items if ":=" in item)


def ros_array(values) -> str:
    """A ROS parameter array literal ([-2.4, -.inf, ...])."""
    text = [".inf" if v == math.inf else "-.inf" if v == -math.inf else repr(v) for v in values]
    return "[" + ", ".join(text) + "]"


@dataclass
class NodeStart:
    """One node of a graph: what to start, where, with which values."""

    node: NodeSpec | None  # None: a command of the user's (command)
    name: str  # its log's name: the node's name, then its worker namespace (gym_bridge.w0)
    params: dict = field(default_factory=dict)  # the graph's values (-p)
    extra: list = field(default_factory=list)  # the user's NAME:=VALUE overrides (later wins)
    namespace: str = ""
    respawn: bool = False
    command: list | None = None  # argv of a program of the user's to run instead

    def ros_args(self, share) -> list[str]:
        """--params-file <installed file> -p <values> -p <overrides> [-r __ns:=<ns>];
        share(package) is the package's share directory."""
        out = []
        if self.node is not None and self.node.params_file:
            out += ["--params-file", str(Path(share(self.node.package)) / self.node.params_file)]
        out += param_args(self.params) + [a for item in self.extra for a in ("-p", item)]
        return out + (["-r", f"__ns:={self.namespace}"] if self.namespace else [])


# -- the training graph --------------------------------------------------------------------------
@dataclass
class TrainPlan:
    batch: int
    recorder: NodeStart | None  # its output_dir is the next bag, chosen at each start
    workers: list[NodeStart]  # a plant + policy pair per worker namespace
    sampler: NodeStart
    namespaces: list[str]

    @property
    def nodes(self) -> list[NodeStart]:
        return ([self.recorder] if self.recorder else []) + self.workers + [self.sampler]


def train_problem(v: dict) -> str | None:
    """Why the training's arguments (train_plan's values) cannot run, or None."""
    if v["plant_cmd"] and v["batch"] != "auto":
        return "--plant-cmd: the plant announces its own batch_size"
    if v["randomize"] and (v["plant_cmd"] or v["plant"] != "gym"):
        return (
            "--randomize (RANDOMIZE) perturbs gym_bridge's simulation; a real plant "
            "(--plant emulator, --plant-cmd) is not randomised"
        )
    if not v["plant_cmd"] and v["plant"] == "emulator":
        if resolve_batch(v["batch"], v["plant"]) != 1:
            return "the emulator is one rig: --batch must be 1 (or auto)"
        if v["env"] != "CartPole-v1":
            return f"the emulator is a cart-pole rig; it cannot run {v['env']}"
    if v["workers"] < 0:
        return f"--workers must be >= 0, not {v['workers']}"
    return None


def train_plan(v: dict, out: str, plant_cmd: list[str] | None = None) -> TrainPlan:
    """The nodes of one training from its arguments (the launcher's parsed options, or a launch
    file's launch_values); raises ValueError with train_problem's reason."""
    problem = train_problem(v)
    if problem:
        raise ValueError(problem)
    batch = 1 if plant_cmd else resolve_batch(v["batch"], v["plant"])
    plant = None if plant_cmd else PLANTS[v["plant"]].node
    plant_params = {"env_id": v["env"], "batch_size": batch} if v["plant"] == "gym" else {}
    if plant_cmd:
        plant_params = {}
    if v["randomize"]:
        plant_params["randomize"] = v["randomize"]
    policy_params = {}
    if not plant_cmd and PLANTS[v["plant"]].timing == "realtime":
        plant_params["realtime_priority"] = policy_params["realtime_priority"] = REALTIME_PRIORITY
        plant_params["max_deadline_misses"] = TRAIN_MAX_DEADLINE_MISSES
    namespaces = [f"/w{i}" for i in range(v["workers"])] or [""]
    workers = []
    for ns in namespaces:
        suffix = ns.replace("/", ".")
        workers += [
            NodeStart(
                plant,
                f"{plant.name if plant else 'plant'}{suffix}",
                dict(plant_params),
                list(v["plant_param"]),
                ns,
                respawn=True,
                command=plant_cmd,
            ),
            NodeStart(
                POLICY,
                f"{POLICY.name}{suffix}",
                dict(policy_params),
                list(v["policy_param"]),
                ns,
                respawn=True,
            ),
        ]
    recorder = None
    if v["record"]:
        recorder = NodeStart(
            RECORDER,
            RECORDER.name,
            {"storage": v["storage"], "record_steps": bool(v["record_steps"])},
            respawn=True,
        )
    sampler_params = {"seed": v["seed"]}
    if v["episodes"] is not None:
        sampler_params["episodes"] = v["episodes"]
    sampler_params["output_dir"] = out
    # the sampler starts once the policy, the plant (and the recorder) listen to its requests
    sampler_params["min_request_subscribers"] = 3 if v["record"] else 2
    if v["workers"]:
        sampler_params["workers"] = "auto"
        sampler_params["min_workers"] = v["workers"]  # every pair works from the first round
    sampler = NodeStart(SAMPLER, SAMPLER.name, sampler_params, list(v["sampler_param"]))
    return TrainPlan(batch, recorder, workers, sampler, namespaces)


# -- the deployment graph ------------------------------------------------------------------------
def plant_period(plant: str, env_id: str, plant_params: dict) -> float | None:
    """The control period a plant will announce: the rig's control_period_s (its parameter,
    else RigConfig's), or the Gymnasium env's own step."""
    if PLANTS[plant].timing == "realtime":
        from rig_emulator.cartpole_rig import RigConfig

        return float(plant_params.get("control_period_s", RigConfig().control_period_s))
    from snn_mh_core.episode_runner import control_period_of, make_env

    env = make_env(env_id)
    try:
        return control_period_of(env)
    finally:
        env.close()


def cartpole_limits(rig_params: dict) -> tuple[list, list]:
    """The controller's observation limits: the rig's fall rule, |x| <= track_limit_m and
    |θ| <= angle_limit_rad (its parameters, else RigConfig's defaults); no velocity limit."""
    from rig_emulator.cartpole_rig import RigConfig

    defaults = RigConfig()
    x = float(rig_params.get("track_limit_m", defaults.track_limit_m))
    theta = float(rig_params.get("angle_limit_rad", defaults.angle_limit_rad))
    return [-x, -math.inf, -theta, -math.inf], [x, math.inf, theta, math.inf]


@dataclass
class DeployPlan:
    recorder: NodeStart
    controller: NodeStart
    rig: NodeStart | None  # None: a real robot (robot "none")
    state_topic: str
    command_topic: str
    limits: tuple[list, list]
    rig_params: dict
    controller_params: dict


def deploy_plan(
    network_path: str, robot: str, bag: Path, rig_param, controller_param
) -> DeployPlan:
    """The nodes of one deployment, started recorder, controller, then the rig (it publishes
    once the controller and the recorder subscribe, so every state is in the bag)."""
    if robot not in ROBOTS:
        raise ValueError(f"robot must be one of {list(ROBOTS)}, not {robot!r}")
    rig_params, controller_params = overrides(rig_param), overrides(controller_param)
    state_topic = controller_params.get("state_topic", STATE_TOPIC)
    command_topic = controller_params.get("command_topic", COMMAND_TOPIC)
    if robot == "rig":  # the rig's topics are the controller's
        rig_params.setdefault("joint_state_topic", state_topic)
        rig_params.setdefault("command_topic", command_topic)
    low, high = cartpole_limits(rig_params)
    recorder = NodeStart(
        RECORDER,
        RECORDER.name,
        {"output_dir": str(bag), "topics": f"[{state_topic}, {command_topic}, /diagnostics]"},
    )
    controller = NodeStart(
        CONTROLLER,
        CONTROLLER.name,
        {
            "params_file": network_path,
            "obs_low": ros_array(low),
            "obs_high": ros_array(high),
            "realtime_priority": REALTIME_PRIORITY,
        },
        list(controller_param),
    )
    rig = None
    if robot == "rig":
        rig = NodeStart(
            RIG,
            RIG.name,
            # min_subscribers: the controller and the recorder
            {"mode": "robot", "min_subscribers": 2, "realtime_priority": REALTIME_PRIORITY},
            [f"{k}:={v}" for k, v in rig_params.items()],
        )
    return DeployPlan(
        recorder,
        controller,
        rig,
        state_topic,
        command_topic,
        (low, high),
        rig_params,
        controller_params,
    )
