"""cartpole_rig node: a real-time cart-pole rig emulator that speaks the plant contract.

A drop-in replacement for gym_bridge (same topics, QoS and messages, docs/topics.md) that
behaves like hardware instead of a simulator:

    sub  mh/episode_request  (CONTROL_QOS)   queue an episode (its seed cannot be applied)
    sub  policy/action       (STEP_QOS)      the action answering the latest state
    pub  plant/info          (LATCHED_QOS)   sizes, threshold, timing "realtime", rig settings
    pub  plant/state         (STEP_QOS)      [episode_id, attempt, step, readings...] every period
    pub  mh/episode_result   (CONTROL_QOS)   return, steps, deadline misses; seeded = false

After homing, the rig holds the pole at its (unseeded) initial state and publishes step 0
until the controller's first command arrives (re-sent every 0.25 s, aborted after
start_timeout_s: no controller), then releases it.  From then on a timer on the node clock
ticks every control period (0.02 s of plant time; time_scale > 1 runs the emulated plant
faster than the wall clock).  Each tick integrates the mechanics over the period that ended
and publishes the next reading -- it never waits for the policy.
An action counts only if it answers the latest state; it takes effect actuation_delay_s
after it arrives.  A state left unanswered at the next tick is a missed deadline: the last
force is held.  After max_consecutive_misses misses in a row the policy is taken to be gone:
the episode is aborted (reason policy_timeout) so the sampler re-runs it rather than
scoring a return the policy did not earn.

With mode:=robot the same rig runs without episodes, as a robot on standard topics
(/joint_states out, force commands in): rig_emulator.robot_mode.
"""

from __future__ import annotations

import math

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from rig_emulator.cartpole_rig import N_ACTIONS, N_STATE, CartPoleRig, RigConfig
from rig_emulator.robot_mode import ROBOT_PARAMETERS, RobotMode, RobotSettings
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    ConfigError,
    DropCounters,
    declare,
    declare_table,
    from_several_senders,
    reject_unknown_parameters,
    run_node,
)
from snn_mh_contract.plant_support import EpisodeBook

PLANT_NAME = "cartpole_rig"
# Parameter name -> (description with unit, check); defaults come from RigConfig.
RIG_PARAMETERS = {
    "control_period_s": (
        "control period T, one step of an episode [s]",
        lambda v: 0.001 <= v <= 1.0,
    ),
    "physics_dt_s": (
        "integration step of the emulated mechanics [s]; T must be a multiple",
        lambda v: v > 0,
    ),
    "force_mag_n": ("motor force of either action [N]", lambda v: 0 < v <= 1000),
    "actuation_delay_s": (
        "delay from command arrival to force at the cart [s]",
        lambda v: 0 <= v <= 1.0,
    ),
    "position_noise_std_m": (
        "cart position sensor noise, standard deviation [m]",
        lambda v: 0 <= v <= 1.0,
    ),
    "angle_noise_std_rad": (
        "pole angle sensor noise, standard deviation [rad]",
        lambda v: 0 <= v <= 1.0,
    ),
    "position_resolution_m": (
        "linear encoder resolution, one count [m] (0: exact)",
        lambda v: 0 <= v <= 1.0,
    ),
    "angle_resolution_rad": (
        "rotary encoder resolution, one count [rad] (0: exact)",
        lambda v: 0 <= v <= 1.0,
    ),
    "track_limit_m": (
        "end-of-track switches at ± this cart position [m]: e-stop",
        lambda v: 0 < v <= 100,
    ),
    "angle_limit_rad": ("episode fails beyond ± this pole angle [rad]", lambda v: 0 < v <= math.pi),
    "max_episode_steps": ("steps after which an episode is truncated", lambda v: 1 <= v <= 10**7),
    "reset_range": (
        "initial state ~ U(± this) per component after homing [m, m/s, rad, rad/s]",
        lambda v: 0 <= v <= 0.2,
    ),
}


class CartPoleRigNode(Node):
    def __init__(self):
        super().__init__("cartpole_rig")
        defaults = RigConfig()
        values = {}
        for name, (description, check) in RIG_PARAMETERS.items():
            values[name] = declare(
                self,
                name,
                getattr(defaults, name),
                description,
                check,
                f"see the description of {name}",
            )
        try:
            self.config = RigConfig(**values).validate()
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.time_scale = declare(
            self,
            "time_scale",
            1.0,
            "plant seconds per wall-clock second (1 = real time)",
            lambda v: 0.01 <= v <= 100.0,
            "0.01 <= time_scale <= 100",
        )
        self.max_consecutive_misses = declare(
            self,
            "max_consecutive_misses",
            10,
            "missed deadlines in a row after which the episode is aborted (policy gone)",
            lambda v: 1 <= v <= 100000,
            "1 <= max_consecutive_misses <= 100000",
        )
        self.reset_duration_s = declare(
            self,
            "reset_duration_s",
            0.2,
            "homing time between episodes [s of plant time]",
            lambda v: 0.0 <= v <= 60.0,
            "0 <= reset_duration_s <= 60",
        )
        self.start_timeout_s = declare(
            self,
            "start_timeout_s",
            5.0,
            "how long the rig holds the pole for the controller's first command "
            "before aborting the episode [s, wall clock]",
            lambda v: 0.0 < v <= 600.0,
            "0 < start_timeout_s <= 600",
        )
        # mode:=robot runs no episodes: /joint_states and effort commands (robot_mode.py)
        self.mode = declare(
            self,
            "mode",
            "episodes",
            "episodes: a plant of the training contract (docs/topics.md); robot: no "
            "episodes, /joint_states out, force commands in (docs/deploy.md)",
            lambda v: v in ("episodes", "robot"),
            "one of episodes, robot",
        )
        try:
            robot_settings = RobotSettings(
                **declare_table(self, ROBOT_PARAMETERS, check_unknown=False)
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        reject_unknown_parameters(self)
        self.rig = CartPoleRig(self.config, batch=1)  # unseeded: resets are the rig's own
        self.wall_period_ns = int(round(self.config.control_period_s / self.time_scale * 1e9))
        if self.wall_period_ns < 1_000_000:  # a Python timer cannot keep a sub-millisecond period
            raise ConfigError(
                f"control_period_s / time_scale = {self.wall_period_ns / 1e6:.3f} ms: the "
                f"wall-clock period must be at least 1 ms"
            )
        if self.mode == "robot":
            self.robot = RobotMode(
                self, self.rig, robot_settings, self.time_scale, self.wall_period_ns
            )
            return
        self.info = c.PlantInfo(
            env_id="CartPole-v1",
            obs_dim=N_STATE,
            n_actions=N_ACTIONS,
            max_episode_steps=self.config.max_episode_steps,
            reward_threshold=475.0,
            plant=PLANT_NAME,
            seedable=False,
            timing="realtime",
            control_period_s=self.config.control_period_s,
            return_bounds=[0.0, float(self.config.max_episode_steps)],  # +1 per step, as CartPole
            details={
                **self.config.as_dict(),
                "time_scale": self.time_scale,
                "max_consecutive_misses": self.max_consecutive_misses,
                "reset_duration_s": self.reset_duration_s,
                "start_timeout_s": self.start_timeout_s,
            },
        )

        self.counters = DropCounters(self, hardware_id=PLANT_NAME)
        self.info_pub = self.create_publisher(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
        # the step topics travel as serialized bytes (snn_mh_contract.cdr): no message objects
        self.state_pub = self.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        self.result_pub = self.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
        self.create_subscription(String, c.TOPIC_EPISODE_REQUEST, self.on_request, c.CONTROL_QOS)
        self.request_topic = self.resolve_topic_name(c.TOPIC_EPISODE_REQUEST)
        self.create_subscription(
            Int64MultiArray, c.TOPIC_ACTION, self.on_action, c.STEP_QOS, raw=True
        )

        self.book = EpisodeBook(self.counters, self.result_pub)  # request queue, result cache
        self.current: c.EpisodeRequest | None = None
        self.step_index = 0
        self.answered = False  # the latest state has its action
        self.holding = False  # step 0 published, pole held until the first command
        self.held_since_ns = self.last_publish_ns = 0
        self.episode_return = 0.0
        self.misses = 0
        self.misses_in_row = 0
        self.initial_obs: list | None = None
        self.tick_ns = self.get_clock().now().nanoseconds
        self.ready_ns = self.tick_ns  # homing done; the next episode may start
        self.control_timer = self.create_timer(self.wall_period_ns / 1e9, self.on_tick)

        self.info_pub.publish(c.encode_plant_info(self.info))
        self.get_logger().info(
            f"cart-pole rig: T={self.config.control_period_s} s, time_scale={self.time_scale}, "
            f"actuation delay {self.config.actuation_delay_s} s, resets unseeded"
        )

    # -- episode requests ------------------------------------------------------------------
    def on_request(self, msg: String):
        if from_several_senders(self, self.counters, self.request_topic):
            return

        def running(key):
            return (
                self.current is not None and (self.current.episode_id, self.current.attempt) == key
            )

        self.book.on_request(msg, running)  # started by the control timer

    # -- the control period ----------------------------------------------------------------------
    def on_tick(self):
        now = self.get_clock().now().nanoseconds
        if now - self.tick_ns > 1.5 * self.wall_period_ns and self.current is not None:
            self.counters.count("tick_overruns")  # the emulated plant paused for a while
        self.tick_ns = now
        if self.current is None:
            if self.book.queue and now >= self.ready_ns:
                self.start_episode()
            return
        if self.holding:  # no controller yet: the clock has not started
            if now - self.held_since_ns > self.start_timeout_s * 1e9:
                self.get_logger().warning(
                    f"episode {self.current.episode_id} attempt {self.current.attempt}: no "
                    f"first command after {self.start_timeout_s} s; aborting"
                )
                self.finish("aborted", terminated=False, truncated=False, reason="policy_timeout")
            elif now - self.last_publish_ns >= 0.25e9:
                self.publish_state(np.asarray(self.initial_obs))
                self.counters.count("states_resent")
            return
        if self.answered:
            self.misses_in_row = 0
        else:  # zero-order hold: the last force stays on
            self.misses += 1
            self.misses_in_row += 1
            self.counters.count("deadline_misses")
            if self.misses_in_row >= self.max_consecutive_misses:
                self.get_logger().warning(
                    f"episode {self.current.episode_id} attempt {self.current.attempt}: "
                    f"no action for {self.misses_in_row} periods; aborting"
                )
                self.finish("aborted", terminated=False, truncated=False, reason="policy_timeout")
                return
        out = self.rig.advance()
        self.counters.count("steps")
        self.episode_return += float(out.reward[0])
        if out.estop[0]:
            self.counters.count("estops")
        if out.terminated[0] or out.truncated[0]:
            self.finish(
                "completed", terminated=bool(out.terminated[0]), truncated=bool(out.truncated[0])
            )
            return
        self.step_index += 1
        self.publish_state(out.obs[0])

    def start_episode(self):
        self.current = self.book.next_request()
        self.step_index, self.episode_return, self.misses, self.misses_in_row = 0, 0.0, 0, 0
        obs = self.rig.reset()[0]
        self.initial_obs = [float(v) for v in obs]
        self.holding, self.held_since_ns = True, self.get_clock().now().nanoseconds
        self.publish_state(obs)

    def publish_state(self, obs: np.ndarray):
        req = self.current
        self.state_pub.publish(
            c.encode_state_table(
                np.array([[req.episode_id, req.attempt, self.step_index]]), np.asarray(obs)[None]
            )
        )
        self.counters.count("published.plant/state")
        self.answered = False
        self.last_publish_ns = self.get_clock().now().nanoseconds

    # -- actions ---------------------------------------------------------------------------
    def on_action(self, data: bytes):
        arrived_ns = self.get_clock().now().nanoseconds
        table = self.counters.decode(c.decode_action_table, data, "action")
        if table is None:
            return
        if len(table) != 1:
            self.counters.drop(
                "wrong_size", f"action has {len(table)} rows, this plant runs 1 episode"
            )
            return
        row, req = c.ActionRow(*table[0].tolist()), self.current
        if req is None:
            finished = self.book.is_finished((row.episode_id, row.attempt))
            self.counters.drop(
                "stale_action" if finished else "mismatched_action",
                f"no episode running (action for episode {row.episode_id})",
            )
            return
        same_episode = (row.episode_id, row.attempt) == (req.episode_id, req.attempt)
        if not same_episode or row.step > self.step_index:
            self.counters.drop(
                "mismatched_action",
                f"got ({row.episode_id},{row.attempt},{row.step}), latest "
                f"state ({req.episode_id},{req.attempt},{self.step_index})",
            )
            return
        if row.step < self.step_index:  # its deadline has passed (counted as a miss at the tick)
            self.counters.drop(
                "stale_action", f"action for step {row.step} arrived during step {self.step_index}"
            )
            return
        if self.answered:  # e.g. the answer to a re-sent step 0: this state has its action
            self.counters.drop(
                "stale_action", f"step {row.step} already has its action (a second answer)"
            )
            return
        if not 0 <= row.action < N_ACTIONS:
            self.counters.drop("bad_action", f"action {row.action} outside [0, {N_ACTIONS})")
            return
        if self.holding:  # release the pole: the first period starts now, with this command
            self.holding = False
            self.control_timer.reset()
            self.tick_ns = arrived_ns
        arrival_s = (
            max(0, arrived_ns - self.tick_ns) / 1e9 * self.time_scale
        )  # plant time into the period
        self.rig.command(0, row.action, arrival_s)
        self.answered = True
        self.counters.count("actions")

    def finish(self, status: str, terminated: bool, truncated: bool, reason: str = ""):
        req = self.current
        result = c.EpisodeResult(
            episode_id=req.episode_id,
            attempt=req.attempt,
            proposal_id=req.proposal_id,
            role=req.role,
            seed=req.seed,
            episode_return=self.episode_return,
            steps=self.step_index + (1 if status == "completed" else 0),
            status=status,
            terminated=terminated,
            truncated=truncated,
            seeded=False,
            plant=PLANT_NAME,
            reason=reason,
            deadline_misses=self.misses,
            initial_obs=self.initial_obs,
        )
        self.book.publish_result(result)
        self.current, self.holding = None, False
        self.ready_ns = self.get_clock().now().nanoseconds + int(
            self.reset_duration_s / self.time_scale * 1e9
        )

    def close(self):
        if self.mode == "robot":
            self.robot.close()  # its final figures, delivered
            return
        self.counters.publish()  # final counters, for recorders and monitors


def main(args=None):
    raise SystemExit(run_node(CartPoleRigNode, args, lean=True))


if __name__ == "__main__":
    main()
