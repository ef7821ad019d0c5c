# Parameters of recorder_node, at their defaults (every rule: docs/parameters.md).
#   ros2 run snn_mh_bag recorder_node --ros-args --params-file <this file>
/**/recorder:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    output_dir: bag                 # bag folder to create (must not exist)
    storage: mcap                   # rosbag2 storage: mcap or sqlite3
    topics: [""]                    # topics to record (glob patterns); empty = all
    exclude_topics: ["/rosout", "/parameter_events"]  # topics never recorded (globs)
    record_steps: true              # record the high-rate plant/state and policy/action topics
    flush_period_s: 0.5             # make the bag durable this often (a SIGKILL loses at ...
    queue_depth: 1000               # subscription history depth per topic
    drain_period_s: 0.005           # take the queued step-topic messages this often (their ...
