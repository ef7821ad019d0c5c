#!/bin/bash
# Source ROS 2 Jazzy and the workspace, then run the command (e.g. `ros2 run mh_sampler mh_sampler_node`).
set -e
source /opt/ros/jazzy/setup.bash
source /ws/install/setup.bash
exec "$@"
