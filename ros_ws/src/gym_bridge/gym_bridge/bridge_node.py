"""gym_bridge node: a Gymnasium environment as a plant of the MH-SNN training graph.

Runs the episodes the sampler requests, one at a time in request order: resets the env
with the requested seed, publishes each state, waits for the action that answers exactly
that (episode, attempt, step), applies it, and at the end publishes the episode result.

    sub  mh/episode_request  (CONTROL_QOS)   queue an episode
    sub  policy/action       (STEP_QOS)      the action for the awaited state
    pub  plant/info          (LATCHED_QOS)   sizes, limits, solve threshold
    pub  plant/state         (STEP_QOS)      [episode_id, attempt, step, obs...]
    pub  mh/episode_result   (CONTROL_QOS)   return and steps, or status "aborted"

A state that gets no valid action within action_timeout_s is re-sent (max_state_resends
times), then the episode is aborted and reported as such: the sampler re-requests it, so a
dead or restarted policy never stalls training nor scores a wrong return.
"""
from __future__ import annotations

import time
from collections import OrderedDict, deque

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from gym_bridge.episode_runner import EnvSpecError, EpisodeRunner
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import ConfigError, DropCounters, declare, run_node

RESULT_CACHE_SIZE = 512


class GymBridge(Node):
    def __init__(self):
        super().__init__("gym_bridge")
        env_id = declare(self, "env_id", "CartPole-v1",
                         "Gymnasium environment id (1-D Box observation, Discrete actions)",
                         lambda v: bool(v.strip()), "non-empty Gymnasium id")
        self.action_timeout_s = declare(self, "action_timeout_s", 1.0,
                                        "seconds to wait for the action answering a state before re-sending it",
                                        lambda v: 0.0 < v <= 600.0, "0 < action_timeout_s <= 600")
        self.max_state_resends = declare(self, "max_state_resends", 3,
                                         "re-sends of an unanswered state before the episode is aborted",
                                         lambda v: 0 <= v <= 1000, "0 <= max_state_resends <= 1000")
        try:
            self.runner = EpisodeRunner(env_id)
        except EnvSpecError as exc:
            raise ConfigError(str(exc)) from exc
        self.info = c.PlantInfo(plant="gym_bridge", **self.runner.info)

        self.counters = DropCounters(self, hardware_id=f"gym_bridge:{env_id}")
        self.info_pub = self.create_publisher(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
        self.state_pub = self.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        self.result_pub = self.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
        self.create_subscription(String, c.TOPIC_EPISODE_REQUEST, self.on_request, c.CONTROL_QOS)
        self.create_subscription(Int64MultiArray, c.TOPIC_ACTION, self.on_action, c.STEP_QOS)
        self.watchdog = self.create_timer(min(0.1, self.action_timeout_s / 4.0), self.on_watchdog)

        self.queue: deque[c.EpisodeRequest] = deque()
        self.current: c.EpisodeRequest | None = None
        self.step_index = 0
        self.state_sent_at = 0.0
        self.resends = 0
        self.finished: OrderedDict[tuple, String] = OrderedDict()   # (episode_id, attempt) -> result

        self.info_pub.publish(c.encode_plant_info(self.info))
        self.get_logger().info(f"plant {env_id}: obs_dim={self.info.obs_dim} n_actions={self.info.n_actions} "
                               f"threshold={self.info.reward_threshold}")

    # -- episode requests ------------------------------------------------------------------
    def on_request(self, msg: String):
        req = self.counters.decode(c.decode_request, msg, "episode request")
        if req is None:
            return
        key = (req.episode_id, req.attempt)
        if key in self.finished:                 # the sampler missed our result: send it again
            self.result_pub.publish(self.finished[key])
            self.counters.count("published.mh/episode_result")
            self.counters.count("results_resent")
            return
        if (self.current is not None and (self.current.episode_id, self.current.attempt) == key) or \
                any((q.episode_id, q.attempt) == key for q in self.queue):
            self.counters.count("duplicate_requests")
            return
        self.queue.append(req)
        if self.current is None:
            self.start_next()

    def start_next(self):
        self.current = self.queue.popleft() if self.queue else None
        if self.current is None:
            return
        self.step_index = 0
        obs = self.runner.begin(self.current.seed)
        self.publish_state(obs)

    def publish_state(self, obs, resend: bool = False):
        self.last_obs = obs
        req = self.current
        self.state_pub.publish(c.encode_states([c.StateRow(req.episode_id, req.attempt, self.step_index, obs)]))
        self.counters.count("published.plant/state")
        self.state_sent_at = time.monotonic()
        self.resends = self.resends + 1 if resend else 0

    # -- actions ---------------------------------------------------------------------------
    def on_action(self, msg: Int64MultiArray):
        rows = self.counters.decode(c.decode_actions, msg, "action")
        if rows is None:
            return
        if len(rows) != 1:
            self.counters.drop("wrong_size", f"action has {len(rows)} rows, this plant runs 1 episode")
            return
        row = rows[0]
        req = self.current
        if req is None:
            self.counters.drop("stale_action", f"no episode running (action for episode {row.episode_id})")
            return
        if (row.episode_id, row.attempt, row.step) != (req.episode_id, req.attempt, self.step_index):
            reason = "stale_action" if (row.episode_id, row.attempt) == (req.episode_id, req.attempt) \
                and row.step < self.step_index else "mismatched_action"
            self.counters.drop(reason, f"got ({row.episode_id},{row.attempt},{row.step}), awaiting "
                                       f"({req.episode_id},{req.attempt},{self.step_index})")
            return
        if not 0 <= row.action < self.info.n_actions:
            self.counters.drop("bad_action", f"action {row.action} outside [0, {self.info.n_actions})")
            return
        outcome = self.runner.step(row.action)
        self.counters.count("steps")
        if outcome.done:
            self.finish(status="completed")
        else:
            self.step_index += 1
            self.publish_state(outcome.obs)

    def finish(self, status: str, reason: str = ""):
        req, out = self.current, self.runner.outcome()
        self.runner.abandon()
        result = c.EpisodeResult(episode_id=req.episode_id, attempt=req.attempt, proposal_id=req.proposal_id,
                                 role=req.role, seed=req.seed, episode_return=out.episode_return,
                                 steps=out.steps, status=status, terminated=out.terminated,
                                 truncated=out.truncated, seeded=True, plant="gym_bridge", reason=reason)
        msg = c.encode_result(result)
        self.result_pub.publish(msg)
        self.counters.count("published.mh/episode_result")
        self.finished[(req.episode_id, req.attempt)] = msg
        if len(self.finished) > RESULT_CACHE_SIZE:
            self.finished.popitem(last=False)
        self.counters.count(f"episodes_{status}")
        self.current = None
        self.start_next()

    def on_watchdog(self):
        if self.current is None or time.monotonic() - self.state_sent_at < self.action_timeout_s:
            return
        if self.resends < self.max_state_resends:
            self.publish_state(self.last_obs, resend=True)
            self.counters.count("states_resent")
            return
        self.get_logger().warning(f"episode {self.current.episode_id} attempt {self.current.attempt}: no action "
                                  f"for step {self.step_index} after {self.resends} re-sends; aborting")
        self.finish(status="aborted", reason="action_timeout")

    def close(self):
        self.counters.publish()          # final counters, for recorders and monitors
        self.runner.close()


def main(args=None):
    raise SystemExit(run_node(GymBridge, args))


if __name__ == "__main__":
    main()
