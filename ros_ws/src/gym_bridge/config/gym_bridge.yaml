# Parameters of gym_bridge_node (defaults shown).  Use with:
#   ros2 run gym_bridge gym_bridge_node --ros-args --params-file <this file>
/**/gym_bridge:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    env_id: CartPole-v1        # Gymnasium id; needs a 1-D Box observation and Discrete actions
    action_timeout_s: 1.0      # s without the answering action before the state is re-sent
    max_state_resends: 3       # re-sends before the episode is reported "aborted"
    batch_size: 1              # episodes run in lockstep, one state message for all (1 = what a rig speaks)
