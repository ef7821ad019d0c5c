#!/usr/bin/env bash
# image.sh PYTHON BASE IMAGE: build IMAGE from docker/Dockerfile on BASE (make docker-image).
# The wheelhouse for BASE's Python is filled on the host first (docker/wheelhouse.sh, with
# PYTHON's pip and the host's pip configuration) and rebuilt only when requirements.txt or
# constraints.txt change; the build itself runs with --network none and docker's layer cache.
set -eu
py=$1 base=$2 image=$3
cd "$(dirname "$0")/.."
quiet() {  # quiet PATTERN COMMAND...: COMMAND's output without lines matching PATTERN; its status
  local pattern=$1; shift
  "$@" 2>&1 | grep -v -E "$pattern"
  return "${PIPESTATUS[0]}"
}
pyver=$(docker run --rm --network none --entrypoint python3 "$base" -c 'import sys; print("%d.%d" % sys.version_info[:2])') \
  || { echo "docker: base image $base has no python3"; exit 2; }
wheels=docker/wheels/cp${pyver/./}
stamp=$wheels/.complete
if [ ! -f "$stamp" ] || [ requirements.txt -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
  rm -rf "$wheels"
  quiet "^WARNING: Location" docker/wheelhouse.sh "$py" "$wheels" "$pyver" \
    || { echo "docker: filling the wheelhouse $wheels failed (above)"; exit 2; }
  touch "$stamp"
fi
quiet "^ ---> |^Removing intermediate|DEPRECATED|BuildKit|buildx|^ *$|docs.docker.com" \
    docker build --network none --build-arg "BASE=$base" --build-arg "WHEELS=$wheels" \
    -f docker/Dockerfile -t "$image" . || { echo "docker: building $image failed (above)"; exit 2; }
docker image inspect "$image" --format "docker: $image built on $base: {{.Size}} bytes"
