#!/bin/bash
# Source the workspace (ROS 2 comes from the venv's wheels, not /opt/ros), then run the command:
# e.g. ros_ws-style `mh_sampler_node`s as /ws/install/<pkg>/lib/<pkg>/<exe> --ros-args ...
set -e
. /ws/install/setup.sh
exec "$@"
