#!/bin/bash
# run-node.sh PACKAGE EXECUTABLE [ROS ARGUMENTS...]
# `ros2 run` in the image: /ws/install/PACKAGE/lib/PACKAGE/EXECUTABLE with the package's
# installed parameter file, then the given ROS arguments (-p name:=value, -r __ns:=/w1; later
# wins), e.g.  run-node.sh gym_bridge gym_bridge_node -p env_id:=Acrobot-v1 -r __ns:=/w_a
set -eu
pkg=$1 exe=$2; shift 2
exec "/ws/install/$pkg/lib/$pkg/$exe" --ros-args --params-file "/ws/install/$pkg/share/$pkg/config/$pkg.yaml" "$@"
