#!/bin/bash
# worker-pair.sh PLANT_COMMAND... -- POLICY_COMMAND...
# One worker pair in one container: a plant and a policy, each a node command (its own
# -r __ns:=/<ns> among its ROS arguments), e.g.
#   worker-pair.sh run-node.sh gym_bridge gym_bridge_node -r __ns:=/w_a -- run-node.sh snn_policy snn_policy_node -r __ns:=/w_a
# The container ends when either node ends (the sampler then re-runs that worker's episodes on
# the others); SIGINT / SIGTERM stop both.
set -u
plant=(); while [ $# -gt 0 ] && [ "$1" != -- ]; do plant+=("$1"); shift; done
[ $# -gt 0 ] && shift
[ ${#plant[@]} -gt 0 ] && [ $# -gt 0 ] || { echo "usage: worker-pair.sh PLANT_COMMAND... -- POLICY_COMMAND..." >&2; exit 2; }
"${plant[@]}" & p=$!
"$@" & q=$!
trap 'kill -TERM $p $q 2>/dev/null' INT TERM
wait -n $p $q
rc=$?
kill -TERM $p $q 2>/dev/null
wait $p $q
exit $rc
