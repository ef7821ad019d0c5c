# Parameters of snn_policy_node, at their defaults (every rule: docs/parameters.md).
#   ros2 run snn_policy snn_policy_node --ros-args --params-file <this file>
/**/snn_policy:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    sim_steps: 8                    # LIF simulation steps M per environment step
    input_scale: 1.0                # factor applied to every observation before W_in
    max_episodes: 1024              # episodes whose networks are kept at once; the least ...
    orphan_timeout_s: 2.0           # how long a state of a not-yet-requested episode is held
    params_file: ""                 # best_params.json to deploy ('' = run the theta of each ...
    weight_bits: 0                  # program weights as signed N-bit levels (0 = exact)
    mismatch_std: 0.0               # relative fixed-pattern mismatch of weights, thresholds ...
    membrane_noise_std: 0.0         # membrane noise per simulation step
    device_seed: 0                  # which emulated chip (mismatch pattern, noise stream)
    mismatch_per_episode: false     # draw the mismatch pattern per episode from ...
