#!/usr/bin/env bash
# base.sh IMAGE: make sure the base image of docker/Dockerfile is here (make docker-base).
# snn-mh-base:<tag> (the default snn-mh-base:bookworm) is built from Debian's packages
# (mmdebstrap | docker import: Debian bookworm with Python 3.11, no image registry needed);
# any other name (ros:jazzy-ros-base) is pulled.  An image that is already here is kept (the
# machine's image store is the cache).
set -euo pipefail
image=$1
docker image inspect "$image" >/dev/null 2>&1 && exit 0
if [ "${image%%:*}" != snn-mh-base ]; then
  docker pull "$image" >/dev/null 2>/tmp/snn-mh-pull.log \
    || { echo "docker: cannot pull $image: $(tail -1 /tmp/snn-mh-pull.log) (DOCKER_BASE=snn-mh-base:bookworm needs no registry)"; exit 2; }
  exit 0
fi
command -v mmdebstrap >/dev/null || { echo "docker: mmdebstrap is missing (make docker-engine installs it)"; exit 2; }
start=$(date +%s)
mmdebstrap --variant=apt --include=python3,python3-venv,python3-pip,ca-certificates bookworm - \
    2>/tmp/snn-mh-mmdebstrap.log | docker import - "$image" >/dev/null \
  || { echo "docker: building $image failed: $(grep -m1 -E '^E:' /tmp/snn-mh-mmdebstrap.log || tail -1 /tmp/snn-mh-mmdebstrap.log)"; exit 2; }
echo "docker: built $image from Debian's packages in $(( $(date +%s) - start )) s"
