"""A trained controller driving a robot, on a full ROS 2 Jazzy install: the graph `make deploy`
starts.

    ros2 launch snn_mh_launch controller.launch.py run:=runs/<run> duration:=60
    ros2 launch snn_mh_launch controller.launch.py run:=runs/<run>/policy.nir robot:=none \\
        controller_params:="state_topic:=/my_robot/joint_states"

The nodes, their parameter files and values come from snn_mh_launch.tables.deploy_plan, as the
launcher's do (`ros2 run snn_mh_launch deploy`, what `make deploy` runs): snn_controller_node
(params_file:=<run>, with the rig's track and angle limits as its observation limits), the
robot-mode rig emulator (robot:=rig; robot:=none for a real robot whose driver publishes the
state topic and takes the command topic) and the recorder, into <run folder>/deploy_bag
(deploy_bag.1, ... if it exists).  Discovery stays on loopback; domain_id:=N sets
ROS_DOMAIN_ID (empty: the environment's, else a random one in 1..200).  After duration seconds
(0: until Ctrl-C) the launch shuts everything down.

Where launch does less than the launcher: the nodes start together (the rig still waits for two
subscribers, the controller and the recorder, before its first reading, so the bag has every
state), and nothing is read back: no deploy.json and no summary lines (the figures are the
nodes' last /diagnostics, in the bag).
"""

import os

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

from snn_mh_launch import tables

ARGUMENTS = [a for a in tables.DEPLOY_ARGUMENTS if a.launch]


def setup(context):
    text = {a.launch: context.launch_configurations[a.launch] for a in ARGUMENTS}
    values = tables.launch_values(tables.DEPLOY_ARGUMENTS, text)
    run = os.path.abspath(values["run"])
    folder = run if os.path.isdir(run) else os.path.dirname(run)
    bag = tables.next_bag(folder, "deploy_bag")
    plan = tables.deploy_plan(
        run, values["robot"], bag, values["rig_param"], values["controller_param"]
    )
    domain = tables.pick_domain_id(values["domain_id"])
    actions = [
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        SetEnvironmentVariable("ROS_DOMAIN_ID", str(domain)),
        LogInfo(msg=f"ROS_DOMAIN_ID={domain}, network {run}, robot {values['robot']}, bag {bag}"),
    ]
    for start in (plan.recorder, plan.controller, plan.rig):
        if start is not None:
            actions.append(
                Node(
                    package=start.node.package,
                    executable=start.node.executable,
                    ros_arguments=start.ros_args(get_package_share_directory),
                    output="log",
                )
            )
    duration = values["duration"]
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
            DeclareLaunchArgument(a.launch, default_value=a.default or "", description=a.help)
            for a in ARGUMENTS
        ]
        + [OpaqueFunction(function=setup)]
    )
