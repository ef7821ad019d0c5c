#!/bin/bash
# worker-pair.sh NAMESPACE PLANT_PACKAGE PLANT_EXECUTABLE [ARGS...] -- [POLICY ARGS...]
# One worker pair in one container: the plant and snn_policy (run-node.sh each), both in ROS
# namespace NAMESPACE.  The container ends when either node ends (the sampler then re-runs
# that worker's episodes on the others); SIGINT / SIGTERM stop both.
set -u
ns=$1; shift
plant=(); while [ $# -gt 0 ] && [ "$1" != -- ]; do plant+=("$1"); shift; done
[ $# -gt 0 ] && shift
run-node.sh "${plant[@]}" -r "__ns:=$ns" & p=$!
run-node.sh snn_policy snn_policy_node "$@" -r "__ns:=$ns" & q=$!
trap 'kill -TERM $p $q 2>/dev/null' INT TERM
wait -n $p $q
rc=$?
kill -TERM $p $q 2>/dev/null
wait $p $q
exit $rc
