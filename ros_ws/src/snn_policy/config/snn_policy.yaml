# Parameters of snn_policy_node (defaults shown).  Use with:
#   ros2 run snn_policy snn_policy_node --ros-args --params-file <this file>
/**/snn_policy:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    sim_steps: 8               # LIF simulation steps M per environment step
    input_scale: 1.0           # observation multiplier before W_in
    max_episodes: 1024         # episode networks kept at once (least recently active forgotten first)
    orphan_timeout_s: 2.0      # s a state waits for its episode request before it is dropped
    weight_bits: 0             # device emulation: signed N-bit weights (0 = exact)
    mismatch_std: 0.0          # device emulation: relative fixed-pattern mismatch (per device_seed)
    membrane_noise_std: 0.0    # device emulation: membrane noise per simulation step
    device_seed: 0             # device emulation: which chip
