# One training as containers: the sampler, N worker pairs (gym_bridge + snn_policy in one
# container, in a ROS namespace of their own) and the bag recorder, sharing a run-folder volume.
#
#   docker compose -f docker/compose.yaml up --build --scale worker=4 \
#       --abort-on-container-exit --exit-code-from sampler
#
# Environment (all optional): ROS_DOMAIN_ID (default 42: pick one per run), ROS_AUTOMATIC_DISCOVERY_RANGE
# (default SUBNET: the containers find each other on the compose network, nothing beyond it),
# ENV_ID (default CartPole-v1), SEED (0), EPISODES (400), CHAINS (1), MIN_WORKERS (1: start training once
# this many worker pairs are ready; set it to the --scale count), RUN (run folder name under the
# `runs` volume, default `run`; the bag goes to <run>/bag).  Hosts of a LAN: see README "Distributed".
x-ros: &ros
  image: snn-mh:jazzy
  environment:
    ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-42}
    ROS_AUTOMATIC_DISCOVERY_RANGE: ${ROS_AUTOMATIC_DISCOVERY_RANGE:-SUBNET}
  networks: [graph]

services:
  sampler:
    <<: *ros
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: >-
      ros2 run mh_sampler mh_sampler_node --ros-args
      --params-file /ws/install/mh_sampler/share/mh_sampler/config/mh_sampler.yaml
      -p workers:=auto -p min_request_subscribers:=3 -p seed:=${SEED:-0} -p episodes:=${EPISODES:-400}
      -p chains:=${CHAINS:-1} -p min_workers:=${MIN_WORKERS:-1} -p output_dir:=/runs/${RUN:-run}
    volumes:
      - runs:/runs
    depends_on: [recorder, worker]

  # One policy + plant pair per container, namespaced by the container's host name, so
  # `--scale worker=N` gives N pairs; the sampler (workers:=auto) finds each one as it starts.
  worker:
    <<: *ros
    command:
      - bash
      - -c
      - >-
        ns=/w_$$(hostname | tr -c '[:alnum:]' _);
        ros2 run gym_bridge gym_bridge_node --ros-args
        --params-file /ws/install/gym_bridge/share/gym_bridge/config/gym_bridge.yaml
        -r __ns:=$$ns -p env_id:=${ENV_ID:-CartPole-v1} &
        ros2 run snn_policy snn_policy_node --ros-args
        --params-file /ws/install/snn_policy/share/snn_policy/config/snn_policy.yaml -r __ns:=$$ns &
        wait -n
    deploy:
      replicas: 2

  recorder:
    <<: *ros
    command: >-
      ros2 run snn_mh_bag recorder_node --ros-args
      --params-file /ws/install/snn_mh_bag/share/snn_mh_bag/config/snn_mh_bag.yaml
      -p output_dir:=/runs/${RUN:-run}/bag -p record_steps:=false
    volumes:
      - runs:/runs

volumes:
  runs: {}

networks:
  graph: {}
