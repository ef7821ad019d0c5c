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
scoring a return the policy did not earn; so is an episode with more than max_deadline_misses
misses in all (reason deadline_misses; 0: no limit), whose return says more about a busy
computer than about the controller.

The contract side -- topics, request queue and cache, the action rule, results, counters -- is
snn_mh_contract.plant.PlantNode; this node keeps the rig's clock.  Its parameters are one table
(rig_emulator.settings: the rig's RigConfig plus the node's own).

With mode:=robot the same rig runs without episodes, as a robot on standard topics
(/joint_states out, force commands in): rig_emulator.robot_mode.
"""

from __future__ import annotations

import numpy as np

from rig_emulator.cartpole_rig import N_ACTIONS, N_STATE, CartPoleRig
from rig_emulator.robot_mode import RobotMode
from rig_emulator.settings import PARAMETERS, RigSettings
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    ConfigError,
    declare_table,
    run_node,
    set_realtime_priority,
)
from snn_mh_contract.plant import PlantNode, action_problem
from snn_mh_core.episode_runner import EpisodeOutcome
from snn_mh_core.params import from_flat

PLANT_NAME = "cartpole_rig"


class CartPoleRigNode(PlantNode):
    def __init__(self):
        super().__init__("cartpole_rig")
        try:
            settings = from_flat(RigSettings, declare_table(self, PARAMETERS))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.config, self.time_scale = settings.rig, settings.time_scale
        self.max_consecutive_misses = settings.max_consecutive_misses
        self.max_deadline_misses = settings.max_deadline_misses
        self.reset_duration_s = settings.reset_duration_s
        self.start_timeout_s = settings.start_timeout_s
        self.mode = settings.mode
        set_realtime_priority(self, settings.realtime_priority)  # as ros2_control's loop
        self.rig = CartPoleRig(self.config, batch=1)  # unseeded: resets are the rig's own
        self.wall_period_ns = int(round(self.config.control_period_s / self.time_scale * 1e9))
        if self.wall_period_ns < 1_000_000:  # a Python timer cannot keep a sub-millisecond period
            raise ConfigError(
                f"control_period_s / time_scale = {self.wall_period_ns / 1e6:.3f} ms: the "
                f"wall-clock period must be at least 1 ms"
            )
        if self.mode == "robot":  # no episodes, no contract topics (robot_mode.py)
            self.robot = RobotMode(
                self, self.rig, settings.robot, self.time_scale, self.wall_period_ns
            )
            return
        info = c.PlantInfo(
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
                "max_deadline_misses": self.max_deadline_misses,
                "reset_duration_s": self.reset_duration_s,
                "start_timeout_s": self.start_timeout_s,
            },
        )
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
        self.open_plant(info, PLANT_NAME)
        self.control_timer = self.create_timer(self.wall_period_ns / 1e9, self.on_tick)
        self.get_logger().info(
            f"cart-pole rig: T={self.config.control_period_s} s, time_scale={self.time_scale}, "
            f"actuation delay {self.config.actuation_delay_s} s, resets unseeded"
        )

    def is_running(self, key: tuple) -> bool:
        return self.current is not None and (self.current.episode_id, self.current.attempt) == key

    # requests_waiting: nothing to do, the control timer starts the next episode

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
                self.end(reason="policy_timeout")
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
                self.end(reason="policy_timeout")
                return
            if 0 < self.max_deadline_misses < self.misses:
                self.get_logger().warning(
                    f"episode {self.current.episode_id} attempt {self.current.attempt}: "
                    f"{self.misses} missed deadlines; aborting"
                )
                self.end(reason="deadline_misses")
                return
        out = self.rig.advance()
        self.counters.count("steps")
        self.episode_return += float(out.reward[0])
        if out.estop[0]:
            self.counters.count("estops")
        if out.terminated[0] or out.truncated[0]:
            self.step_index += 1  # the actions applied
            self.end(terminated=bool(out.terminated[0]), truncated=bool(out.truncated[0]))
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
        self.publish_states(
            np.array([[req.episode_id, req.attempt, self.step_index]]), np.asarray(obs)[None]
        )
        self.answered = False
        self.last_publish_ns = self.get_clock().now().nanoseconds

    # -- actions ---------------------------------------------------------------------------
    def take_actions(self, table: np.ndarray):
        arrived_ns = self.get_clock().now().nanoseconds
        episode, attempt, step, action = table[0].tolist()
        reason = action_problem(
            self.is_running((episode, attempt)),
            self.book.is_finished((episode, attempt)),
            step,
            self.step_index,
            True,  # the latest state is always out
            self.answered,
            action,
            N_ACTIONS,
        )
        if reason:  # (an action for an earlier step: its deadline passed, a miss at the tick)
            latest = (
                f"latest state ({self.current.episode_id},{self.current.attempt},{self.step_index})"
                if self.current is not None
                else "no episode running"
            )
            self.counters.drop(reason, f"action ({episode},{attempt},{step}) = {action}; {latest}")
            return
        if self.holding:  # release the pole: the first period starts now, with this command
            self.holding = False
            self.control_timer.reset()
            self.tick_ns = arrived_ns
        arrival_s = max(0, arrived_ns - self.tick_ns) / 1e9 * self.time_scale  # into the period
        self.rig.command(0, action, arrival_s)
        self.answered = True
        self.counters.count("actions")

    def end(self, terminated: bool = False, truncated: bool = False, reason: str = ""):
        """The running episode's result (aborted with a reason), then homing."""
        req = self.current
        outcome = EpisodeOutcome(
            req.seed, self.episode_return, self.step_index, terminated, truncated
        )
        self.finish(req, outcome, reason, self.initial_obs, deadline_misses=self.misses)
        self.current, self.holding = None, False
        self.ready_ns = self.get_clock().now().nanoseconds + int(
            self.reset_duration_s / self.time_scale * 1e9
        )

    def close(self):
        if self.mode == "robot":
            self.robot.close()  # its final figures, delivered
            return
        super().close()


def main(args=None):
    raise SystemExit(run_node(CartPoleRigNode, args, lean=True))


if __name__ == "__main__":
    main()
