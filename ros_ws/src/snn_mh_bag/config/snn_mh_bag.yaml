# Parameters of recorder_node (defaults shown).  Use with:
#   ros2 run snn_mh_bag recorder_node --ros-args --params-file <this file> -p output_dir:=<new folder>
/**/recorder:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    storage: mcap                # mcap (default) or sqlite3
    topics: [""]                 # glob patterns to record; empty = every topic
    exclude_topics: ["/rosout", "/parameter_events"]
    record_steps: true           # false: leave out plant/state and policy/action
    flush_period_s: 0.5          # the bag is durable up to this long ago (SIGKILL safety)
    queue_depth: 1000            # subscription history per topic
