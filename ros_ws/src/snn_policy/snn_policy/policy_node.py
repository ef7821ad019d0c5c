"""snn_policy node: the LIF SNN answering plant states with actions.

    sub  plant/info          (LATCHED_QOS)   sizes the network (obs_dim inputs, n_actions outputs;
                                             hidden_neurons and hidden_skip, parameters,
                                             in between)
    pub  policy/layout       (LATCHED_QOS)   parameter layout + settings, for the sampler
    sub  mh/episode_request  (CONTROL_QOS)   the parameters theta of one episode
    sub  plant/state         (STEP_QOS)      [episode_id, attempt, step, obs...]
    pub  policy/action       (STEP_QOS)      [episode_id, attempt, step, action]

With `params_file` (a run folder's best_params.json) the node deploys that one trained
network: it takes sim_steps, input_scale and the emulated device from the file (the file is
the truth), refuses a plant whose plant/info does not fit the file's layout or task (one
error line, exit code 2), announces the deployed network with its layout, and runs it for
every episode requested with the file's theta (an evaluator sends exactly that; a request
with any other theta is dropped as `theta_mismatch`, so a sampler can never score something
this policy does not run).  Parsing and checks live in snn_mh_core.best_params.

Every episode gets its own network (membrane state persists across the steps of that
episode only), a slot of one LifPool: a state message with R rows (a batched plant runs R
episodes at once) is answered with one vectorised LIF call and one action message.  Each
action answers one specific state; a re-sent state gets the same action again, a state for
an episode whose request has not arrived yet is held briefly (the request and the first
state travel on different topics), and anything else that does not fit is dropped and
counted.

The step topics travel as serialized bytes (snn_mh_contract.cdr: the same wire format, no
message objects), and the bookkeeping of a message is array work: the common message, every
row the next step of a known episode, is matched to its pool slots with a few numpy
operations; only a message with a row that needs attention (a held, re-sent, stale or early
state, a duplicate) goes through the per-row loop, which gives every row the same answer.
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from snn_mh_contract import contract as c
from snn_mh_contract.announcements import CONFIRM, DROPPED, TAKEN, Announcements
from snn_mh_contract.node_support import (
    EXIT_CONFIG_ERROR,
    ConfigError,
    DropCounters,
    RequestIntake,
    declare_table,
    run_node,
    set_realtime_priority,
)
from snn_mh_core.best_params import (
    BestParamsError,
    DeployedNetwork,
    check_against,
    load_best_params,
)
from snn_mh_core.lif import Architecture, LifPool, LifShape, policy_settings, scale_text
from snn_mh_core.params import is_auto
from snn_mh_core.task_defaults import resolve_input_scale
from snn_policy.settings import PARAMETERS, split

MAX_ORPHANS = 256


class SnnPolicy(Node):
    def __init__(self):
        super().__init__("snn_policy")
        try:
            settings, architecture, self.device = split(declare_table(self, PARAMETERS))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.sim_steps, self.input_scale = settings.sim_steps, settings.input_scale
        self.architecture = architecture  # the hidden layer and its skip path
        self.max_episodes, self.orphan_timeout_s = settings.max_episodes, settings.orphan_timeout_s
        self.deployed: DeployedNetwork | None = None
        if settings.params_file:
            self.deploy(settings.params_file)
        self.finished = Future()  # set only to stop the node: a plant the file cannot drive
        self.counters = DropCounters(self, hardware_id="snn_policy")
        self.layout_pub = self.create_publisher(String, c.TOPIC_POLICY_LAYOUT, c.LATCHED_QOS)
        # the step topics travel as serialized bytes (snn_mh_contract.cdr): no message objects
        self.action_pub = self.create_publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
        # its plant's announcements, from the topic's one publisher only
        self.plant_info = Announcements(
            self, c.TOPIC_PLANT_INFO, self.counters, "plant info", self.on_plant_info
        )
        self.create_subscription(String, c.TOPIC_EPISODE_REQUEST, self.on_request, c.CONTROL_QOS)
        self.intake = RequestIntake(self, self.counters)  # P18, decoding, requests_dropped
        self.create_subscription(
            Float64MultiArray, c.TOPIC_STATE, self.on_state, c.STEP_QOS, raw=True
        )
        self.create_timer(0.5, self.expire_orphans)
        set_realtime_priority(self, settings.realtime_priority)  # a real-time plant's partner

        self.shape: LifShape | None = None
        self.layout: dict | None = None
        self.episodes: dict[int, int] = {}  # episode_id -> pool slot of its network
        # states of episodes whose request has not arrived: (episode, attempt) -> (ids, obs, t)
        self.orphans: OrderedDict[tuple, tuple] = OrderedDict()
        self.get_logger().info("waiting for plant/info")

    def reset_slots(self):
        """Per pool slot: the episode it holds (-1: free), the [attempt, step] its next state
        must have, the action given to the last one, and when it was last active (a tick; the
        least recently active episode is forgotten first when all slots are taken)."""
        n = self.max_episodes
        self.slot_episode = np.full(n, -1, dtype=np.int64)
        self.slot_expect = np.zeros((n, 2), dtype=np.int64)
        self.slot_attempt = self.slot_expect[:, 0]  # views
        self.slot_next_step = self.slot_expect[:, 1]  # = last step answered + 1
        self.slot_last_action = np.full(n, -1, dtype=np.int64)
        self.slot_active = np.zeros(n, dtype=np.int64)
        self.tick = 0
        self.episodes.clear()
        self.free_slots = list(range(n))
        self.episode_set = 0  # version of self.episodes (+1 at every change of its keys)
        self.sorted_ids = self.sorted_slots = self.row_slots = None  # look-ups, by version

    def deploy(self, path: str):
        """Run the network of best_params.json `path`, with the file's settings."""
        try:
            net = load_best_params(path)
        except BestParamsError as exc:
            raise ConfigError(f"params_file: {exc}") from exc
        ignored = [
            f"{name}={mine!r}"
            for name, mine, theirs in (
                ("sim_steps", self.sim_steps, net.sim_steps),
                ("input_scale", self.input_scale, net.input_scale),
                ("device", self.device.as_dict(), net.device.as_dict()),
                ("hidden_neurons", self.architecture.hidden_neurons, net.shape.hidden_neurons),
                ("hidden_skip", self.architecture.hidden_skip, net.shape.hidden_skip),
            )
            if mine != theirs and not (name == "input_scale" and is_auto(mine))
        ]
        self.deployed = net
        self.sim_steps, self.input_scale, self.device = net.sim_steps, net.input_scale, net.device
        self.architecture = Architecture(net.shape.hidden_neurons, net.shape.hidden_skip)
        self.get_logger().info(
            f"deploying {net.describe()}"
            + (
                f" (the file's settings; this node's {', '.join(ignored)} unused)"
                if ignored
                else ""
            )
        )

    # -- network shape from the plant -------------------------------------------------------
    def on_plant_info(self, msg: String, confirmed: bool) -> str:
        """A plant/info of the topic's one publisher (snn_mh_contract.announcements); one that
        would stop this node or resize a running network counts only once confirmed."""
        info = self.counters.decode(c.decode_plant_info, msg, "plant info")
        if info is None:
            return DROPPED
        if self.deployed is not None:
            problem = check_against(self.deployed, info.__dict__)
            if problem:
                if not confirmed:
                    return CONFIRM
                self.get_logger().error(f"configuration error: {problem}")
                if not self.finished.done():
                    self.finished.set_result(EXIT_CONFIG_ERROR)
                return DROPPED
        shape = self.architecture.shape(info.obs_dim, info.n_actions)
        if shape == self.shape:
            return TAKEN
        if self.shape is not None and not confirmed:
            return CONFIRM
        self.shape = shape
        self.reset_slots()
        # input_scale 0: the task's default (a deployed file always brings its own)
        input_scale = resolve_input_scale(self.input_scale, info.env_id)
        self.pool = LifPool(
            shape,
            self.max_episodes,
            sim_steps=self.sim_steps,
            input_scale=input_scale,
            device=self.device,
        )
        self.layout = shape.layout()
        self.layout["settings"] = {
            **policy_settings(self.sim_steps, input_scale, self.device),
            "max_episodes": self.max_episodes,
        }
        if self.deployed is not None:
            self.layout["deployed"] = self.deployed.announcement()
        self.layout_pub.publish(c.encode_layout(self.layout))
        self.get_logger().info(
            f"plant {info.env_id} ({info.plant}): {shape.n_neurons} neurons, "
            f"{shape.n_params} parameters, input_scale {scale_text(input_scale)}; layout announced"
        )
        return TAKEN

    # -- episode parameters -------------------------------------------------------------------
    def on_request(self, msg: String):
        # the table's order: request_conflict and the codec (intake), theta_mismatch, no_layout
        req = self.intake.take(msg, n_params=None if self.shape is None else self.shape.n_params)
        if req is None:
            return
        if self.deployed is not None and not self.deployed.same_theta(req.theta):
            self.intake.refuse(
                "theta_mismatch",
                f"episode {req.episode_id}: its theta is not the deployed network's "
                f"({self.deployed.path}); this policy runs only that one",
            )
            return
        if self.shape is None:
            self.intake.refuse("no_layout", "episode request before plant/info")
            return
        index = self.episodes.get(req.episode_id)
        if index is not None and self.slot_attempt[index] == req.attempt:
            return  # a re-sent request: keep the running network
        if index is None:  # (a new attempt reprograms the same slot)
            if not self.free_slots:  # forget the least recently active episode
                oldest = int(np.argmin(self.slot_active))  # every slot is taken
                del self.episodes[int(self.slot_episode[oldest])]
                self.free_slots.append(oldest)
            index = self.free_slots.pop()
            self.episodes[req.episode_id] = index
            self.episode_set += 1
        self.pool.load(index, req.theta, noise_seed=req.seed)
        self.slot_episode[index], self.slot_expect[index] = req.episode_id, (req.attempt, 0)
        self.slot_last_action[index] = -1
        self.slot_active[index], self.tick = self.tick, self.tick + 1
        held = self.orphans.pop((req.episode_id, req.attempt), None)
        if held is not None:
            self.answer(held[0][None, :], held[1][None, :])

    # -- states -> actions ------------------------------------------------------------------------
    def on_state(self, data: bytes):
        obs_dim = None if self.shape is None else self.shape.obs_dim  # (the codec first)
        table = self.counters.decode(c.decode_state_table, data, "state", obs_dim)
        if table is None:
            return
        if self.shape is None:
            self.counters.drop("no_layout", "state before plant/info")
            return
        self.answer(*table)

    def answer(self, ids: np.ndarray, obs: np.ndarray):
        """Answer the rows [episode_id, attempt, step] ids (R, 3), observations obs (R, O): one
        action row per new step or re-sent state, in row order, in one message."""
        if self.answer_all_new_steps(ids, obs):  # the common case, as array work
            return
        actions = []  # [episode_id, attempt, step, action] or None (filled after the LIF call)
        to_step = []  # (index into actions, pool slot, row) of new steps
        stepping = set()  # episode ids in to_step
        for row, (episode, attempt, step) in enumerate(ids.tolist()):
            index = self.episodes.get(episode)
            if index is None or attempt > self.slot_attempt[index]:
                self.orphans[(episode, attempt)] = (ids[row], obs[row], time.monotonic())
                self.counters.count("states_held")
                if len(self.orphans) > MAX_ORPHANS:
                    (old, old_attempt), _ = self.orphans.popitem(last=False)
                    self.counters.drop(
                        "unknown_episode", f"no request for episode {old} attempt {old_attempt}"
                    )
                continue
            if attempt < self.slot_attempt[index]:
                self.counters.drop("stale_state", f"episode {episode} attempt {attempt} superseded")
                continue
            last_step = int(self.slot_next_step[index]) - 1
            if step == last_step:  # plant re-sent the state: same answer again
                self.counters.count("actions_resent")
                actions.append([episode, attempt, step, int(self.slot_last_action[index])])
            elif step == last_step + 1:
                if episode in stepping:
                    self.counters.drop("duplicate_state", f"episode {episode} twice in one message")
                    continue
                stepping.add(episode)
                to_step.append((len(actions), index, row))
                actions.append(None)
            else:
                reason = "stale_state" if step < last_step else "step_gap"
                self.counters.drop(
                    reason, f"episode {episode} step {step}, last answered {last_step}"
                )
        if to_step:  # every new state of the message in one call
            slots = np.array([index for _, index, _ in to_step], dtype=np.intp)
            rows = [row for _, _, row in to_step]
            chosen = self.pool.step(slots, obs[rows])
            self.took_steps(slots, ids[rows, 2], chosen)
            for (i, _, row), action in zip(to_step, chosen.tolist()):
                actions[i] = [*ids[row].tolist(), action]
        if actions:
            self.publish_actions(np.array(actions, dtype=np.int64))

    def answer_all_new_steps(self, ids: np.ndarray, obs: np.ndarray) -> bool:
        """The common case as array work: every row is the next step of a known episode and
        attempt, each episode once.  Answers and returns True; False (nothing done) otherwise,
        for the per-row loop, which gives the same answer to these rows."""
        episode = ids[:, 0]
        cached = self.row_slots  # the rows of a plant's messages change only between episodes
        if (
            cached is not None
            and cached[0] == self.episode_set
            and np.array_equal(cached[1], episode)
        ):
            slots = cached[2]
        else:
            slots = self.slots_of(episode)
            if slots is None:
                return False
            self.row_slots = (self.episode_set, episode, slots)
        if not np.array_equal(self.slot_expect[slots], ids[:, 1:]):
            return False  # a re-sent, stale or early state, or another attempt
        chosen = self.pool.step(slots, obs)
        self.took_steps(slots, ids[:, 2], chosen)
        self.publish_actions(np.column_stack([ids, chosen]))
        return True

    def slots_of(self, episode: np.ndarray) -> np.ndarray | None:
        """Pool slots of the episodes `episode` (R,), or None if one of them has no slot (its
        request has not arrived) or comes twice."""
        if self.sorted_ids is None or self.sorted_ids[0] != self.episode_set:
            pairs = sorted(self.episodes.items())
            self.sorted_ids = (self.episode_set, np.array([e for e, _ in pairs], dtype=np.int64))
            self.sorted_slots = np.array([i for _, i in pairs], dtype=np.intp)
        known = self.sorted_ids[1]
        if known.size == 0:
            return None
        pos = np.minimum(np.searchsorted(known, episode), known.size - 1)
        if not np.array_equal(known[pos], episode) or np.unique(pos).size != pos.size:
            return None
        return self.sorted_slots[pos]

    def took_steps(self, slots: np.ndarray, steps: np.ndarray, chosen: np.ndarray):
        """Record the answered steps (recently active, in row order: evicted last)."""
        self.slot_next_step[slots], self.slot_last_action[slots] = steps + 1, chosen
        self.slot_active[slots] = self.tick + np.arange(slots.size)
        self.tick += slots.size
        self.counters.count("actions", slots.size)

    def publish_actions(self, table: np.ndarray):
        self.action_pub.publish(c.encode_action_table(table))
        self.counters.count("published.policy/action")

    def expire_orphans(self):
        now = time.monotonic()
        for key in [k for k, (*_, t) in self.orphans.items() if now - t > self.orphan_timeout_s]:
            del self.orphans[key]
            self.counters.drop(
                "unknown_episode", f"no request for episode {key[0]} attempt {key[1]}"
            )

    def close(self):
        self.counters.publish_final()  # final counters, for recorders and monitors


def main(args=None):
    raise SystemExit(run_node(SnnPolicy, args, lean=True))


if __name__ == "__main__":
    main()
