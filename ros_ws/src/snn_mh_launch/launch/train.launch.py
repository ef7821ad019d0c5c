"""One training on a full ROS 2 Jazzy install: the graph `make train` starts.

    ros2 launch snn_mh_launch train.launch.py env_id:=CartPole-v1 seed:=0 batch_size:=auto
    ros2 launch snn_mh_launch train.launch.py plant:=emulator plant_params:="time_scale:=2.0"

The nodes, their parameter files and values come from snn_mh_launch.tables.train_plan, as the
launcher's do (`ros2 run snn_mh_launch train`, what `make train` runs); the arguments are its
options (tables.TRAIN_ARGUMENTS, each with its launch name).  Discovery stays on loopback
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST); domain_id:=N sets ROS_DOMAIN_ID (empty: the
environment's, else a random one in 1..200).  When the sampler exits (run folder written), the
launch shuts everything down.  restart:=1 respawns a plant or policy that dies.

Where launch does less than the launcher: the nodes start together (the sampler waits for the
recorder as a third subscriber of mh/episode_request, not for its "matched" lines), a dead
recorder is not restarted into a new bag, a finished run in output_dir is not moved aside (the
sampler trains afresh and says so), and there is no final bag_check line (run `bag_check`).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    LogInfo,
    OpaqueFunction,
    RegisterEventHandler,
    SetEnvironmentVariable,
)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch_ros.actions import Node

from snn_mh_launch import tables

ARGUMENTS = [a for a in tables.TRAIN_ARGUMENTS if a.launch]


def setup(context):
    text = {a.launch: context.launch_configurations[a.launch] for a in ARGUMENTS}
    values = tables.launch_values(tables.TRAIN_ARGUMENTS, text)
    out = os.path.abspath(values["out"] or tables.default_run_folder(values["env"], values["seed"]))
    plan = tables.train_plan(values, out)  # ValueError: the launcher's one-line reason
    os.makedirs(out, exist_ok=True)
    if plan.recorder:
        plan.recorder.params["output_dir"] = str(tables.next_bag(out))
    domain = tables.pick_domain_id(values["domain_id"])
    actions = [
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        SetEnvironmentVariable("ROS_DOMAIN_ID", str(domain)),
        LogInfo(msg=f"ROS_DOMAIN_ID={domain}, run folder {out}, plant {values['plant']}"),
    ]
    for start in plan.nodes:
        sampler = start is plan.sampler
        actions.append(
            Node(
                package=start.node.package,
                executable=start.node.executable,
                namespace=start.namespace or None,  # None: the root namespace
                ros_arguments=start.ros_args(get_package_share_directory),
                respawn=start.respawn and values["restart"] == 1 and start is not plan.recorder,
                respawn_delay=1.0,
                output="screen" if sampler else "log",
                emulate_tty=sampler,
            )
        )
    actions.append(
        RegisterEventHandler(
            OnProcessExit(
                target_action=actions[-1],  # the sampler, started last
                on_exit=[
                    LogInfo(msg=f"mh_sampler finished; run folder {out}"),
                    EmitEvent(event=Shutdown(reason="mh_sampler finished")),
                ],
            )
        )
    )
    return actions


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(a.launch, default_value=a.default or "", description=a.help)
            for a in ARGUMENTS
        ]
        + [OpaqueFunction(function=setup)]
    )
