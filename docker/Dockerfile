# The training graph as an image: `make setup` inside a container.  The same pinned
# requirements (requirements.txt + constraints.txt) go into a venv, and the whole of
# ros_ws/src is built with the Makefile's colcon command, on either base:
#
#   BASE=snn-mh-base:bookworm   Debian bookworm + Python 3.11, built from Debian's packages by
#                               `make docker-base` (mmdebstrap | docker import): no registry
#   BASE=ros:jazzy-ros-base     the official ROS 2 Jazzy image, where a registry is reachable
#                               (its /opt/ros is not used: ROS comes from the same wheels)
#
# The build needs no network: the wheels come from a wheelhouse that `make docker-image`
# fills on the host with the host's pip set-up (docker/wheelhouse.sh), and `docker build`
# runs with --network none.  `make docker-image` (docs/distributed.md#docker) does all of it:
#
#   docker build --network none --build-arg BASE=snn-mh-base:bookworm \
#       --build-arg WHEELS=docker/wheels/cp311 -f docker/Dockerfile -t snn-mh:latest .
ARG BASE=snn-mh-base:bookworm
FROM ${BASE}
ARG WHEELS=docker/wheels/cp311
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_CONFIG_FILE=/dev/null \
    PYTHONUNBUFFERED=1 MPLCONFIGDIR=/tmp/matplotlib HOME=/tmp \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin

# The venv: make setup's pins, offline from the wheelhouse.  The wheels stay in their layer:
# a build stage that copied only the venv out (the legacy builder has no bind mounts) cost more
# build time than the wheels cost space.  A base without ensurepip (Ubuntu without
# python3-venv) gets pip from the wheelhouse.
COPY requirements.txt constraints.txt /tmp/req/
COPY ${WHEELS} /tmp/wheels
RUN (python3 -m venv /opt/venv 2>/dev/null \
     || { python3 -m venv --without-pip /opt/venv \
          && /opt/venv/bin/python3 /tmp/wheels/pip-*.whl/pip install -q --no-index /tmp/wheels/pip-*.whl; }) \
 && /opt/venv/bin/python3 -m pip install -q --no-index --find-links /tmp/wheels \
        -r /tmp/req/requirements.txt -c /tmp/req/constraints.txt

# The Makefile's build step (ros_ws: colcon build with these options), over all of ros_ws/src
WORKDIR /ws
COPY ros_ws/src src
RUN /opt/venv/bin/colcon \
    --log-base log build --build-base build --install-base install --event-handlers console_cohesion- summary- \
 && rm -rf build log

COPY docker/entrypoint.sh docker/run-node.sh docker/worker-pair.sh /usr/local/bin/
ENTRYPOINT ["/usr/local/bin/entrypoint.sh"]
CMD ["bash"]
