# Parameters of cartpole_rig_node (defaults shown).  Use with:
#   ros2 run rig_emulator cartpole_rig_node --ros-args --params-file <this file>
/**/cartpole_rig:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    control_period_s: 0.02              # control period T, one step of an episode [s]
    physics_dt_s: 0.001                 # integration step of the emulated mechanics [s]; T must be a multiple
    force_mag_n: 10.0                   # motor force of either action [N]
    actuation_delay_s: 0.005            # delay from command arrival to force at the cart [s]
    position_noise_std_m: 0.0005        # cart position sensor noise, standard deviation [m]
    angle_noise_std_rad: 0.001          # pole angle sensor noise, standard deviation [rad]
    position_resolution_m: 0.0001       # linear encoder resolution, one count [m] (0: exact)
    angle_resolution_rad: 0.0015339808  # rotary encoder resolution, one count [rad] (0: exact)
    track_limit_m: 2.4                  # end-of-track switches at ± this cart position [m]: e-stop
    angle_limit_rad: 0.2094395102       # episode fails beyond ± this pole angle [rad]
    max_episode_steps: 500              # steps after which an episode is truncated
    reset_range: 0.05                   # initial state ~ U(± this) per component after homing [m, m/s, rad, rad/s]
    time_scale: 1.0                     # plant seconds per wall-clock second (1 = real time)
    max_consecutive_misses: 10          # missed deadlines in a row that abort the episode
    reset_duration_s: 0.2               # homing time between episodes [s of plant time]
    start_timeout_s: 5.0                # first command of an episode must come within this [s, wall clock]
    mode: episodes                      # episodes: the training contract; robot: /joint_states + effort commands
    rehome_s: 2.0                       # robot mode: re-home this long after a fall [s of plant time]
    joint_state_topic: /joint_states    # robot mode: sensor_msgs/JointState readings
    command_topic: /effort_controller/commands  # robot mode: force commands [N]
    cart_joint: cart                    # robot mode: the cart's prismatic joint
    pole_joint: pole                    # robot mode: the pole's revolute joint
    min_subscribers: 0                  # robot mode: first reading once this many subscribers match
    publish_velocities: true            # robot mode: false = positions only
