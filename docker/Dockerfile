# The training graph on the official ROS 2 Jazzy image: the workspace built with colcon (the
# Makefile's build step, same options) after rosdep has installed the packages' system
# dependencies, so `ros2 run <package> <executable>` works inside.  From the repository root:
#
#     docker build -f docker/Dockerfile -t snn-mh:jazzy .
#
# See docker/compose.yaml for a whole training (sampler, N worker pairs, bag recorder).
FROM ros:jazzy-ros-base

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV PYTHONUNBUFFERED=1 PIP_BREAK_SYSTEM_PACKAGES=1 PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /ws
COPY ros_ws/src src

# System dependencies declared in the package.xml files (rclpy, std_msgs, diagnostic_msgs,
# numpy, matplotlib, yaml, ...).  Keys ending in -pip have no Ubuntu package: skipped here and
# installed from requirements-image.txt below, pinned as in requirements.txt.
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-pip \
 && rosdep update --rosdistro jazzy \
 && rosdep install --from-paths src --ignore-src --rosdistro jazzy -y --skip-keys "python3-gymnasium-pip" \
 && rm -rf /var/lib/apt/lists/*

COPY docker/requirements-image.txt /tmp/requirements-image.txt
RUN pip3 install --no-cache-dir -r /tmp/requirements-image.txt

# The Makefile's build step (ros_ws: colcon build with these options)
RUN source /opt/ros/jazzy/setup.bash \
 && colcon --log-base log build --build-base build --install-base install --event-handlers console_cohesion- summary-

COPY docker/entrypoint.sh /entrypoint.sh
ENTRYPOINT ["/entrypoint.sh"]
CMD ["bash"]
