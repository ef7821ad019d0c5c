"""A trained controller driving a robot, on a full ROS 2 Jazzy install: the graph that
tools/deploy_graph.py (`make deploy`) starts.

    ros2 launch snn_policy controller.launch.py run:=runs/<run> duration:=60
    ros2 launch snn_policy controller.launch.py run:=runs/<run>/policy.nir robot:=none \\
        controller_params:="state_topic:=/my_robot/joint_states"

Nodes: snn_controller_node (params_file:=<run>, with the cart-pole's observation limits:
the rig's track and angle limits), the robot-mode rig emulator (robot:=rig; robot:=none for a
real robot whose driver publishes the state topic and takes the command topic) and the
recorder, into <run folder>/deploy_bag (deploy_bag.1, ... if it exists), of the state and
command topics and /diagnostics.  Every node gets its installed parameter file, then the
values below (-p), then the *_params overrides ("name:=value name:=value").  Discovery stays
on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST); domain_id:=N sets ROS_DOMAIN_ID
(empty: the environment's, else a random one in 1..200).  After duration seconds (0: until
Ctrl-C) the launch shuts everything down.

Differences from deploy_graph.py: the nodes start together (the rig still waits for two
subscribers, the controller and the recorder, before its first reading, so the bag has every
state), and nothing is read back: no deploy.json and no summary lines (the figures are the
nodes' last /diagnostics, in the bag).

The arguments are deploy_graph.py's options (tools/deploy_graph.py LAUNCH_ARGUMENTS maps
them; tests/unit/test_launch_static.py checks names, defaults, packages, executables and
parameter files against the built workspace).
"""

import math
import os
import random

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    LogInfo,
    OpaqueFunction,
    SetEnvironmentVariable,
    TimerAction,
)
from launch.events import Shutdown
from launch_ros.actions import Node

# name, default, description: deploy_graph.py's options (LAUNCH_ARGUMENTS), same defaults
ARGUMENTS = [
    ("run", "", "run folder (its best_params.json), a best_params.json or a policy.nir"),
    ("duration", "60.0", "seconds to run (0 = until Ctrl-C)"),
    ("robot", "rig", "rig: the robot-mode rig emulator; none: a real robot's topics"),
    ("domain_id", "", "ROS_DOMAIN_ID (empty: the environment's, else random in 1..200)"),
    ("rig_params", "", "extra parameters of the rig, 'name:=value name:=value'"),
    ("controller_params", "", "extra snn_controller_node parameters"),
]
ROBOTS = ("rig", "none")
STATE_TOPIC = "/joint_states"  # the defaults of the controller and the rig
COMMAND_TOPIC = "/effort_controller/commands"
REALTIME_PRIORITY = 50  # SCHED_FIFO of the rig and the controller, as tools/deploy_graph.py
# node -> (package, executable, node name): tools/deploy_graph.py RIG, CONTROLLER, RECORDER
RIG = ("rig_emulator", "cartpole_rig_node", "cartpole_rig")
CONTROLLER = ("snn_policy", "snn_controller_node", "snn_controller")
RECORDER = ("snn_mh_bag", "recorder_node", "recorder")
# node name -> its parameter file, relative to share/<package>/
PARAM_FILES = {
    "cartpole_rig": "config/rig_emulator.yaml",
    "snn_controller": "config/snn_controller.yaml",
    "recorder": "config/snn_mh_bag.yaml",
}


def overrides(text: str) -> dict:
    """{name: value} of 'name:=value name:=value' (the last one of a name wins)."""
    return dict(item.split(":=", 1) for item in text.split() if ":=" in item)


def ros_array(values) -> str:
    """A ROS parameter array literal ([-2.4, -.inf, ...])."""
    text = [".inf" if v == math.inf else "-.inf" if v == -math.inf else repr(v) for v in values]
    return "[" + ", ".join(text) + "]"


def next_bag(run: str) -> str:
    """deploy_bag, then deploy_bag.1, .2, ... (deploy_graph.next_bag)."""
    bag, n = os.path.join(run, "deploy_bag"), 0
    while os.path.exists(bag):
        n += 1
        bag = os.path.join(run, f"deploy_bag.{n}")
    return bag


def setup(context):
    from rig_emulator.cartpole_rig import RigConfig

    def arg(name: str) -> str:
        return context.launch_configurations[name].strip()

    def node(spec, params: dict, extra: dict):
        package, executable, name = spec
        ros_arguments = [
            "--params-file",
            os.path.join(get_package_share_directory(package), PARAM_FILES[name]),
        ]
        for key, value in {**params, **extra}.items():
            ros_arguments += ["-p", f"{key}:={value}"]
        return Node(
            package=package, executable=executable, ros_arguments=ros_arguments, output="log"
        )

    run, robot, duration = arg("run"), arg("robot"), float(arg("duration"))
    if not run:
        raise ValueError("run:=<run folder, best_params.json or policy.nir> is required")
    if robot not in ROBOTS:
        raise ValueError(f"robot must be one of {list(ROBOTS)}, not {robot!r}")
    run = os.path.abspath(run)
    folder = run if os.path.isdir(run) else os.path.dirname(run)
    rig_params, controller_params = (
        overrides(arg("rig_params")),
        overrides(arg("controller_params")),
    )
    state_topic = controller_params.get("state_topic", STATE_TOPIC)
    command_topic = controller_params.get("command_topic", COMMAND_TOPIC)
    defaults = RigConfig()  # the controller's limits: the rig's fall rule
    x = float(rig_params.get("track_limit_m", defaults.track_limit_m))
    theta = float(rig_params.get("angle_limit_rad", defaults.angle_limit_rad))
    domain = arg("domain_id") or os.environ.get("ROS_DOMAIN_ID", "").strip()
    domain = domain or str(random.SystemRandom().randint(1, 200))
    bag = next_bag(folder)
    actions = [
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        SetEnvironmentVariable("ROS_DOMAIN_ID", domain),
        LogInfo(msg=f"ROS_DOMAIN_ID={domain}, network {run}, robot {robot}, bag {bag}"),
        node(
            RECORDER,
            {"output_dir": bag, "topics": f"[{state_topic}, {command_topic}, /diagnostics]"},
            {},
        ),
        node(
            CONTROLLER,
            {
                "params_file": run,
                "obs_low": ros_array([-x, -math.inf, -theta, -math.inf]),
                "obs_high": ros_array([x, math.inf, theta, math.inf]),
                "realtime_priority": REALTIME_PRIORITY,
            },
            controller_params,
        ),
    ]
    if robot == "rig":
        rig_params.setdefault("joint_state_topic", state_topic)
        rig_params.setdefault("command_topic", command_topic)
        rig = {"mode": "robot", "min_subscribers": 2, "realtime_priority": REALTIME_PRIORITY}
        actions.append(node(RIG, rig, rig_params))
    if duration > 0:
        actions.append(
            TimerAction(
                period=duration,
                actions=[EmitEvent(event=Shutdown(reason=f"{duration:g} s are up"))],
            )
        )
    return actions


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(name, default_value=default, description=description)
            for name, default, description in ARGUMENTS
        ]
        + [OpaqueFunction(function=setup)]
    )
