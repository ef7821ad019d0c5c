#!/usr/bin/env bash
# engine.sh: make sure a docker engine answers here (make docker-engine; the docker test).
# Installs docker.io, docker-compose and mmdebstrap with apt-get when they are missing and
# starts dockerd when none runs (both need root); otherwise says in one line why it cannot.
set -u
missing=()
command -v dockerd >/dev/null 2>&1 || command -v docker >/dev/null 2>&1 || missing+=(docker.io)
command -v docker-compose >/dev/null 2>&1 || docker compose version >/dev/null 2>&1 || missing+=(docker-compose)
command -v mmdebstrap >/dev/null 2>&1 || missing+=(mmdebstrap)
if [ ${#missing[@]} -gt 0 ]; then
  [ "$(id -u)" = 0 ] || { echo "docker: ${missing[*]} missing and not root, so apt-get cannot install them"; exit 2; }
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -qq "${missing[@]}" >/tmp/snn-mh-apt.log 2>&1 \
    || { apt-get update -qq >>/tmp/snn-mh-apt.log 2>&1 && apt-get install -y -qq "${missing[@]}" >>/tmp/snn-mh-apt.log 2>&1; } \
    || { echo "docker: apt-get install ${missing[*]} failed: $(tail -1 /tmp/snn-mh-apt.log)"; exit 2; }
fi
why=$(docker info 2>&1 >/dev/null) && exit 0
why=$(printf '%s\n' "$why" | grep -v '^ *$' | tail -1)
[ "$(id -u)" = 0 ] || { echo "docker: no engine answers this user ($why); only root can start dockerd"; exit 2; }
command -v dockerd >/dev/null 2>&1 || { echo "docker: no engine answers ($why) and there is no dockerd to start"; exit 2; }
log=/var/log/snn-mh-dockerd.log
setsid dockerd >"$log" 2>&1 </dev/null &
for _ in $(seq 120); do
  docker info >/dev/null 2>&1 && { echo "docker: started dockerd (log $log)"; exit 0; }
  kill -0 $! 2>/dev/null || break
  sleep 0.5
done
echo "docker: dockerd did not come up: $(grep -i -m1 -E 'error|fail' "$log" || tail -1 "$log")"
exit 2
