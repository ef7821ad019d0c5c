# Parameters of cartpole_rig_node, at their defaults (every rule: docs/parameters.md).
#   ros2 run rig_emulator cartpole_rig_node --ros-args --params-file <this file>
/**/cartpole_rig:  # any namespace: worker pairs run in /<ns>
  ros__parameters:
    control_period_s: 0.02          # control period T, one step of an episode [s]
    physics_dt_s: 0.001             # integration step of the emulated mechanics [s]; T must ...
    force_mag_n: 10.0               # motor force of either action [N]
    actuation_delay_s: 0.005        # delay from command arrival to force at the cart [s] ...
    position_noise_std_m: 0.0005    # cart position sensor noise, standard deviation [m]
    angle_noise_std_rad: 0.001      # pole angle sensor noise, standard deviation [rad]
    position_resolution_m: 0.0001   # linear encoder resolution, one count [m] (0: exact)
    angle_resolution_rad: 0.0015339807878856412  # rotary encoder resolution, one count [rad] (0: exact; ...
    track_limit_m: 2.4              # end-of-track switches at ± this cart position [m]: e-stop
    angle_limit_rad: 0.20943951023931953  # episode fails beyond ± this pole angle [rad] (default 12°)
    max_episode_steps: 500          # steps after which an episode is truncated
    reset_range: 0.05               # initial state ~ U(± this) per component after homing ...
    gravity: 9.8                    # gravitational acceleration [m/s²]
    cart_mass_kg: 1.0               # mass of the cart [kg]
    pole_mass_kg: 0.1               # mass of the pole [kg]
    pole_half_length_m: 0.5         # half the pole's length (pivot to centre of mass) [m]
    time_scale: 1.0                 # plant seconds per wall-clock second (1 = real time)
    max_consecutive_misses: 10      # missed deadlines in a row after which the episode is ...
    reset_duration_s: 0.2           # homing time between episodes [s of plant time]
    start_timeout_s: 5.0            # how long the rig holds the pole for the controller's ...
