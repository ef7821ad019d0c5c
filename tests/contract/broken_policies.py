#!/usr/bin/env python3
"""Broken policies: the policy template (examples/policy_template.py) with one rule of
docs/topics.md broken on purpose, chosen by a switch.  The suite must catch every one
(test_broken_policies.py); each names the rule it breaks and the check that must catch it.

    PYTHONPATH=examples:$PYTHONPATH .venv/bin/python tests/contract/broken_policies.py \
        --break one_network

Only behaviour visible from the outside is broken: each is a mistake a policy written from the
document could make.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from policy_template import TemplatePolicy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from std_msgs.msg import MultiArrayDimension

from snn_mh_contract import contract as c
from snn_mh_contract import node_support
from snn_mh_contract.node_support import run_node

# break -> (the rule it breaks, the name of the check that must catch it, what it does)
BREAKS = {
    "layout_not_latched": (
        "Q1",
        "check_announcement",
        "policy/layout is volatile: late joiners miss it",
    ),
    "layout_fixed_sizes": ("Q1", "check_announcement", "sizes itself for CartPole, always"),
    "layout_blocks_short": ("Q1", "check_announcement", "n_params one more than its blocks"),
    "action_best_effort": ("Q2", "check_announcement", "policy/action is best effort"),
    "info_subscription_volatile": (
        "Q2",
        "check_announcement",
        "subscribes plant/info volatile: misses a plant that announced before it started",
    ),
    "early_input_uncounted": (
        "Q3",
        "check_announcement",
        "drops requests and states before plant/info without counting them",
    ),
    "ignores_theta_length": ("Q4", "check_bad_requests", "pads or cuts theta to n_params"),
    "lenient_requests": ("Q4", "check_bad_requests", "checks only JSON and theta's length"),
    "ignores_request_conflict": ("Q5", "check_request_conflict", "takes requests from anyone"),
    "action_attempt_zero": ("Q6", "check_answers", "answers every state under attempt 0"),
    "action_one_based": ("Q6", "check_answers", "numbers its actions from 1"),
    "one_message_per_row": ("Q7", "check_vectorised", "answers each row in a message of its own"),
    "resent_state_dropped": ("Q8", "check_answers", "drops a re-sent state as stale"),
    "orphans_dropped_at_once": (
        "Q9",
        "check_orphans",
        "drops a state whose request has not arrived at once",
    ),
    "orphans_kept_forever": ("Q9", "check_orphans", "never drops a held state"),
    "steps_over_gaps": ("Q10", "check_stale_rows", "answers a state more than one step ahead"),
    "duplicate_rows_answered": (
        "Q10",
        "check_stale_rows",
        "answers both rows of one episode in a message",
    ),
    "reads_any_layout": (
        "Q11",
        "check_bad_states",
        "ignores the dimensions, strides and offset of a state table",
    ),
    "one_network": ("Q12", "check_capacity", "keeps only the latest request's network"),
    "shared_state": ("Q13", "check_determinism", "one state for all episodes (one core)"),
    "new_attempt_keeps_state": (
        "Q13",
        "check_determinism",
        "a new attempt goes on from the old attempt's state",
    ),
    "resets_on_resent_request": (
        "Q13",
        "check_determinism",
        "a re-sent request restarts its running network",
    ),
    "unseeded_noise": ("Q13", "check_determinism", "adds unseeded noise to the state"),
    "no_diagnostics": ("Q14", "check_announcement", "publishes no /diagnostics"),
    "diagnostics_level_ok": ("Q14", "check_stale_rows", "reports level OK whatever it dropped"),
    "crashes_on_bad_request": ("Q15", "check_bad_requests", "raises on a request not JSON"),
    "crashes_on_bad_state": ("Q15", "check_bad_states", "raises on a state table not 2-D"),
}

VOLATILE = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE
)
BEST_EFFORT = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)


class BrokenPolicy(TemplatePolicy):
    def __init__(self, broken: str):
        self.broken = broken
        super().__init__()
        if broken == "no_diagnostics":
            self.counters._timer.cancel()
            self.counters.publish = lambda: None
        if broken == "diagnostics_level_ok":
            publish = self.counters._pub.publish

            def level_ok(msg):
                for status in msg.status:
                    status.level = status.OK
                publish(msg)

            self.counters._pub.publish = level_ok
        if broken == "early_input_uncounted":
            drop = self.counters.drop
            self.counters.drop = lambda reason, detail="": (
                reason == "no_layout" or drop(reason, detail)
            )
        if broken == "ignores_request_conflict":
            self.intake.topic = "/no/such/topic"  # counts no publishers: never a conflict
        if broken in ("ignores_theta_length", "lenient_requests", "crashes_on_bad_request"):
            c.decode_request = getattr(self, broken)(c.decode_request)
            node_support.decode_request = c.decode_request  # what RequestIntake decodes with

    # -- QoS and announcements ----------------------------------------------------------------
    def create_publisher(self, msg_type, topic, qos, **kw):
        if topic == c.TOPIC_POLICY_LAYOUT and self.broken == "layout_not_latched":
            qos = VOLATILE
        if topic == c.TOPIC_ACTION and self.broken == "action_best_effort":
            qos = BEST_EFFORT
        pub = super().create_publisher(msg_type, topic, qos, **kw)
        if topic == c.TOPIC_POLICY_LAYOUT:
            pub.publish = self._wrap_layout(pub.publish)
        if topic == c.TOPIC_ACTION:
            pub.publish = self._wrap_actions(pub.publish)
        return pub

    def create_subscription(self, msg_type, topic, callback, qos, **kw):
        if topic == c.TOPIC_PLANT_INFO and self.broken == "info_subscription_volatile":
            qos = VOLATILE
        return super().create_subscription(msg_type, topic, callback, qos, **kw)

    def _wrap_layout(self, publish):
        def announce(msg):
            if self.broken == "layout_blocks_short":
                payload = json.loads(msg.data)
                payload["n_params"] += 1
                msg.data = json.dumps(payload)
            publish(msg)

        return announce

    def _wrap_actions(self, publish):
        def answer(msg):
            rows = c.decode_actions(msg)
            if self.broken == "action_attempt_zero":
                msg = c.encode_actions(
                    [c.ActionRow(r.episode_id, 0, r.step, r.action) for r in rows]
                )
            if self.broken == "action_one_based":
                msg = c.encode_actions(
                    [c.ActionRow(r.episode_id, r.attempt, r.step, r.action + 1) for r in rows]
                )
            if self.broken == "one_message_per_row":
                for row in rows:
                    publish(c.encode_actions([row]))
                return
            publish(msg)

        return answer

    def on_plant_info(self, msg):
        if self.broken == "layout_fixed_sizes":
            payload = json.loads(msg.data)
            payload.update(obs_dim=4, n_actions=2)
            msg.data = json.dumps(payload)
        network = self.network
        super().on_plant_info(msg)
        if self.network is not network and self.broken in ("shared_state", "unseeded_noise"):
            self.network.step = getattr(self, self.broken)(self.network.step)

    # -- requests -------------------------------------------------------------------------------
    def ignores_theta_length(self, decode):
        def fitted(msg, n_params=None):
            req = decode(msg)
            req.theta = (req.theta + [0.0] * n_params)[:n_params]
            return req

        return fitted

    def lenient_requests(self, decode):
        def lenient(msg, n_params=None):
            p, n = c.decode_json(msg), n_params
            if not isinstance(p.get("theta"), list) or len(p["theta"]) != n:
                raise c.ContractError("wrong_size", f"theta of {n_params} values expected")
            ids = [int(p.get(k) or 0) for k in ("episode_id", "attempt", "proposal_id", "seed")]
            return c.EpisodeRequest(ids[0], ids[1], ids[2], str(p.get("role")), ids[3], p["theta"])

        return lenient

    def crashes_on_bad_request(self, decode):
        return lambda msg, n_params=None: (json.loads(msg.data), decode(msg, n_params))[1]

    def on_request(self, msg):
        before = dict(self.episodes)
        super().on_request(msg)
        if self.broken == "one_network":
            while len(self.episodes) > 1:
                self.episodes.popitem(last=False)
        if self.broken in ("new_attempt_keeps_state", "resets_on_resent_request"):
            try:
                req = c.decode_request(msg, self.network.n_params)
            except (c.ContractError, AttributeError):  # (AttributeError: no network yet)
                return
            old, now = before.get(req.episode_id), self.episodes.get(req.episode_id)
            if old is not None and now is not old and self.broken == "new_attempt_keeps_state":
                now.net.v = old.net.v.copy()
            if old is not None and now is old and self.broken == "resets_on_resent_request":
                old.net = self.network.program(req.theta)

    # -- states ---------------------------------------------------------------------------------
    def on_state(self, msg):
        if self.broken == "crashes_on_bad_state" and len(msg.layout.dim) != 2:
            raise ValueError("unexpected table")
        if self.broken == "reads_any_layout" and self.network is not None:
            cols = 3 + self.network.obs_dim
            rows = max(1, len(msg.data) // cols)
            msg.layout.dim = [
                MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
                MultiArrayDimension(label="fields", size=cols, stride=cols),
            ]
            msg.layout.data_offset = 0
        super().on_state(msg)

    def answer(self, rows):
        kept = []
        for row in rows:
            ep = self.episodes.get(row.episode_id)
            if ep is None or row.attempt > ep.attempt:  # a state the template would hold
                if self.broken == "orphans_dropped_at_once":
                    self.counters.drop("unknown_episode", "no request (yet)")
                    continue
            elif row.attempt == ep.attempt:
                if self.broken == "resent_state_dropped" and row.step == ep.next_step - 1:
                    self.counters.drop("stale_state", "answered already")
                    continue
                if self.broken == "steps_over_gaps" and row.step > ep.next_step:
                    ep.next_step = row.step
            kept.append(row)
        ids = [r.episode_id for r in kept]
        if self.broken == "duplicate_rows_answered" and len(set(ids)) < len(ids):
            for row in kept:
                super().answer([row])
        else:
            super().answer(kept)

    def drop_expired(self):
        if self.broken != "orphans_kept_forever":
            super().drop_expired()

    # -- the network --------------------------------------------------------------------------
    def shared_state(self, step):
        shared = [np.zeros(self.network.n_actions)]

        def one_state(nets, obs):
            for net in nets:
                net.v = shared[0]
            actions = step(nets, obs)
            shared[0] = nets[-1].v
            return actions

        return one_state

    def unseeded_noise(self, step):
        rng = np.random.default_rng()

        def noisy(nets, obs):
            for net in nets:
                net.v = net.v + rng.normal(0.0, 2.0, net.v.shape)
            return step(nets, obs)

        return noisy


def main():
    argv = remove_ros_args(sys.argv)
    if len(argv) != 3 or argv[1] != "--break" or argv[2] not in BREAKS:
        print(f"usage: broken_policies.py --break {{{','.join(BREAKS)}}}", file=sys.stderr)
        return 2
    return run_node(lambda: BrokenPolicy(argv[2]))


if __name__ == "__main__":
    raise SystemExit(main())
