#!/usr/bin/env python3
"""A policy template: the smallest complete policy of the topic contract (docs/topics.md, 2.0).

Copy this file and replace the `Network` class with the calls to your network (a chip, a
simulator); the node around it already keeps every policy rule (Q1..Q15):

    sub  plant/info          sizes the network; the layout is announced again for other sizes
    pub  policy/layout       the parameter vector theta the network takes, once, latched
    sub  mh/episode_request  programs one network per episode from the request's theta
    sub  plant/state         [episode_id, attempt, step, obs...] per row
    pub  policy/action       [episode_id, attempt, step, action]: one message per state message
    pub  /diagnostics        drop counters (dropped.<reason>, dropped.total) and progress

A re-sent state gets the same action again; a state whose request has not arrived is held
`orphan_timeout_s`; a stale, gapped or duplicate row is dropped and counted.

Check it, then train against it (docs/policies.md, "Bring your own policy"):

    POLICY_CMD=".venv/bin/python examples/policy_template.py" \
        .venv/bin/python -m pytest tests/contract/test_policy_conformance.py
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    DropCounters,
    RequestIntake,
    declare_table,
    run_node,
)
from snn_mh_core.params import in_range, param, param_table


@dataclass
class EpisodeNet:
    """One episode's network: its weights and its state (zero at the episode's start)."""

    weights: np.ndarray  # W (A, O)
    leak: np.ndarray  # λ (A,), 0 < λ < 1
    v: np.ndarray  # state (A,)


class Network:
    """Stand-in for your network: one leaky linear unit per action.

        v[t] = λ ⊙ v[t-1] + (1 - λ) ⊙ (W · obs[t]),   v[-1] = 0
        action[t] = argmax_a v[t]_a                       (the lowest index on a tie)

    theta holds W row by row, then logit(λ).  Replace program() (load one episode's weights)
    and step() (advance the networks of R episodes by one observation each) with your calls.
    """

    KIND = "policy_template/leaky-linear/v1"

    def __init__(self, obs_dim: int, n_actions: int):
        self.obs_dim, self.n_actions = obs_dim, n_actions
        self.n_params = n_actions * obs_dim + n_actions

    def layout(self) -> dict:
        """What the sampler must know of theta: its blocks, each mapped to its value."""
        A, O = self.n_actions, self.obs_dim  # noqa: E741
        W = dict(name="W", shape=[A, O], offset=0, size=A * O, transform="identity")
        leak = dict(name="leak", shape=[A], offset=A * O, size=A, transform="sigmoid")
        W["constraint"], leak["constraint"] = "real", "0 < leak < 1"  # (sigmoid: 1/(1+e^-x))
        return {
            "kind": self.KIND,
            "obs_dim": O,
            "n_actions": A,
            "n_neurons": A,  # one unit per action
            "n_params": self.n_params,
            "blocks": [W, leak],
        }

    def program(self, theta: list) -> EpisodeNet:
        theta = np.asarray(theta, dtype=np.float64)
        split = self.n_actions * self.obs_dim
        weights = theta[:split].reshape(self.n_actions, self.obs_dim)
        leak = 1.0 / (1.0 + np.exp(-theta[split:]))  # sigmoid: unconstrained -> (0, 1)
        return EpisodeNet(weights, leak, np.zeros(self.n_actions))

    def step(self, nets: list[EpisodeNet], obs: np.ndarray) -> np.ndarray:
        """One step of R networks on obs (R, O), in one vectorised call; actions (R,)."""
        W, leak = np.stack([n.weights for n in nets]), np.stack([n.leak for n in nets])
        v = np.stack([n.v for n in nets])
        v = leak * v + (1.0 - leak) * np.einsum("rao,ro->ra", W, obs)
        for net, row in zip(nets, v):
            net.v = row
        return np.argmax(v, axis=1)


@dataclass(frozen=True)
class Settings:
    """The node's parameters (`--ros-args -p name:=value`), each checked as it is declared."""

    orphan_timeout_s: float = param(
        2.0, "how long a state waits for its episode's request [s]", in_range(0.0, 600.0)
    )
    max_episodes: int = param(
        1024,
        "episodes whose networks are kept at once; the least recently active goes first",
        in_range(1, 10**6),
    )


@dataclass
class Episode:
    attempt: int
    net: EpisodeNet
    next_step: int = 0  # the step its next state must have (= last answered + 1)
    last_action: int = -1  # the answer to step next_step - 1, for a re-sent state


class TemplatePolicy(Node):
    MAX_HELD = 256  # states held for requests that have not arrived

    def __init__(self):
        super().__init__("policy_template")
        self.settings = Settings(**declare_table(self, param_table(Settings)))
        self.counters = DropCounters(self, hardware_id="policy_template")
        self.layout_pub = self.create_publisher(String, c.TOPIC_POLICY_LAYOUT, c.LATCHED_QOS)
        self.action_pub = self.create_publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
        self.create_subscription(String, c.TOPIC_PLANT_INFO, self.on_plant_info, c.LATCHED_QOS)
        self.create_subscription(String, c.TOPIC_EPISODE_REQUEST, self.on_request, c.CONTROL_QOS)
        self.create_subscription(Float64MultiArray, c.TOPIC_STATE, self.on_state, c.STEP_QOS)
        self.intake = RequestIntake(self, self.counters)  # Q5 and decoding, drops counted
        self.sizes, self.network = None, None  # (obs_dim, n_actions) of plant/info
        self.episodes: OrderedDict[int, Episode] = OrderedDict()  # least recently active first
        self.held: OrderedDict[tuple, tuple] = OrderedDict()  # (episode, attempt) -> (row, t)
        self.create_timer(0.25, self.drop_expired)  # a held state goes within 0.25 s of its time

    def on_plant_info(self, msg: String):
        info = self.counters.decode(c.decode_plant_info, msg, "plant info")
        if info is None or self.sizes == (info.obs_dim, info.n_actions):
            return  # a bad one (counted), or a restarted plant: its episodes go on
        self.sizes = (info.obs_dim, info.n_actions)
        self.network = Network(*self.sizes)
        self.episodes.clear()
        self.held.clear()
        layout = self.network.layout()
        layout["settings"] = {
            "max_episodes": self.settings.max_episodes,
            "state": "reset at episode start",
        }
        self.layout_pub.publish(c.encode_layout(layout))

    def on_request(self, msg: String):
        n_params = None if self.network is None else self.network.n_params
        req = self.intake.take(msg, n_params=n_params)  # None: dropped, counted
        if req is not None and self.network is None:
            return self.intake.refuse("no_layout", "episode request before plant/info")
        known = req and self.episodes.get(req.episode_id)
        if req is None or (known and known.attempt == req.attempt):
            return  # a bad request (counted), or a re-sent one: its network runs on
        self.episodes[req.episode_id] = Episode(req.attempt, self.network.program(req.theta))
        self.episodes.move_to_end(req.episode_id)
        if len(self.episodes) > self.settings.max_episodes:
            self.episodes.popitem(last=False)
        held = self.held.pop((req.episode_id, req.attempt), None)
        if held is not None:
            self.answer([held[0]])

    def on_state(self, msg: Float64MultiArray):
        obs_dim = None if self.network is None else self.network.obs_dim
        rows = self.counters.decode(c.decode_states, msg, "state", obs_dim)  # None: dropped
        if rows is not None and self.network is None:
            return self.counters.drop("no_layout", "state before plant/info")
        if rows is not None:
            self.answer(rows)

    def answer(self, rows: list[c.StateRow]):
        """One action row per new or re-sent state, in row order, in one message."""
        answers, new = [], {}  # new: episode_id -> (index into answers, its row)
        for row in rows:
            ep, key = self.episodes.get(row.episode_id), (row.episode_id, row.attempt)
            if ep is None or row.attempt > ep.attempt:  # its request may still come: hold it
                self.held[key] = (row, time.monotonic())
                self.counters.count("states_held")
                if len(self.held) > self.MAX_HELD:
                    oldest, _ = self.held.popitem(last=False)
                    self.counters.drop("unknown_episode", f"no request for {oldest}: too many")
            elif row.attempt < ep.attempt or row.step < ep.next_step - 1:
                self.counters.drop("stale_state", f"{key} step {row.step}: superseded")
            elif row.step == ep.next_step - 1:  # the plant re-sent it: the same answer again
                answers.append(c.ActionRow(*key, row.step, ep.last_action))
                self.counters.count("actions_resent")
            elif row.step > ep.next_step:
                self.counters.drop("step_gap", f"{key} step {row.step}, next is {ep.next_step}")
            elif row.episode_id in new:
                self.counters.drop("duplicate_state", f"{key} twice in one message")
            else:
                new[row.episode_id] = (len(answers), row)
                answers.append(None)  # filled below, after the network's one call
        if new:
            eps = [self.episodes[e] for e in new]
            obs = np.stack([row.obs for _, row in new.values()])
            actions = self.network.step([ep.net for ep in eps], obs)
            for ep, (i, row), action in zip(eps, new.values(), actions.tolist()):
                ep.next_step, ep.last_action = row.step + 1, action
                answers[i] = c.ActionRow(row.episode_id, row.attempt, row.step, action)
                self.episodes.move_to_end(row.episode_id)
            self.counters.count("actions", len(new))
        if answers:
            self.action_pub.publish(c.encode_actions(answers))
            self.counters.count("published.policy/action")

    def drop_expired(self):
        oldest = time.monotonic() - self.settings.orphan_timeout_s
        for key in [key for key, (_, held_at) in self.held.items() if held_at < oldest]:
            del self.held[key]
            self.counters.drop("unknown_episode", f"no request for episode {key} in time")

    def close(self):
        self.counters.publish()  # a last report on /diagnostics


def main(args=None):
    raise SystemExit(run_node(TemplatePolicy, args))


if __name__ == "__main__":
    main()
