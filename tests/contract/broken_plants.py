#!/usr/bin/env python3
"""Broken plants: the plant template (examples/plant_template.py) with one rule of
docs/topics.md broken on purpose, chosen by a switch.  The suite must catch every one
(test_broken_plants.py); each names the rule it breaks and the check that must catch it.

    PYTHONPATH=examples:$PYTHONPATH .venv/bin/python tests/contract/broken_plants.py \
        --break lifo_queue

Only behaviour visible from the outside is broken: each is a mistake a plant written from the
document could make.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from plant_template import TemplatePlant
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from std_msgs.msg import MultiArrayDimension

from snn_mh_contract import contract as c
from snn_mh_contract.node_support import run_node

# break -> (the rule it breaks, the name of the check that must catch it, what it does)
BREAKS = {
    "info_not_latched": (
        "P1",
        "check_announcement",
        "plant/info is volatile: late joiners miss it",
    ),
    "info_bad_version": ("P1", "check_announcement", "announces contract_version 1.0"),
    "info_no_obs_dim": ("P1", "check_announcement", "announces no obs_dim"),
    "state_best_effort": ("P2", "check_announcement", "plant/state is best effort"),
    "first_step_one": ("P3", "check_episode", "numbers steps from 1"),
    "state_wrong_strides": ("P4", "check_episode", "state tables with strides (cols, 1)"),
    "state_extra_column": ("P4", "check_episode", "one column too many in every state row"),
    "state_nan": ("P4", "check_episode", "a NaN in the step-0 observation"),
    "steps_ahead": ("P5", "check_episode", "publishes step 1 without waiting for the answer"),
    "state_after_end": ("P7", "check_episode", "publishes one more state after the last action"),
    "steps_plus_one": ("P8", "check_episode", "result steps = actions applied + 1"),
    "wrong_proposal_id": ("P8", "check_episode", "result proposal_id is always 0"),
    "return_outside_bounds": ("P8", "check_episode", "announces return_bounds [0, 5]"),
    "ignores_seed": ("P9", "check_seeds", "announces seedable but resets at random"),
    "applies_future_step": ("P10", "check_actions", "applies an action of any later step"),
    "applies_other_episode": ("P10", "check_actions", "applies an action of any episode"),
    "clamps_bad_action": ("P10", "check_actions", "clamps an out-of-range action and applies it"),
    "applies_second_answer": ("P10", "check_actions", "applies a second answer to a state"),
    "bad_action_as_bad_field": ("P10", "check_actions", "counts bad actions as bad_field"),
    "applies_first_of_many_rows": ("P11", "check_malformed_actions", "takes row 0 of any table"),
    "no_resend": ("P12", "check_unanswered", "aborts at the first action timeout"),
    "never_aborts": ("P12", "check_unanswered", "re-sends an unanswered state forever"),
    "resend_other_values": ("P12", "check_unanswered", "a re-sent state has other values"),
    "aborted_terminated": ("P8", "check_unanswered", "an aborted result says terminated"),
    "new_attempt_ignored": ("P16", "check_unanswered", "ignores a new attempt of an episode"),
    "lifo_queue": ("P13", "check_queue", "runs the newest queued request first"),
    "runs_duplicates": ("P14", "check_queue", "queues a duplicate of a queued request again"),
    "reruns_finished": ("P15", "check_queue", "runs a finished request again"),
    "lenient_requests": ("P17", "check_bad_requests", "parses requests without validating"),
    "accepts_big_seed": ("P17", "check_bad_requests", "takes seeds >= 2^32 (mod 2^32)"),
    "roles_of_1_0": (
        "P17",
        "check_bad_requests",
        "checks roles as 1.0 did: drops validation and test requests",
    ),
    "uncounted_request_drops": (
        "P19",
        "check_bad_requests",
        "does not count dropped requests as requests_dropped",
    ),
    "ignores_request_conflict": ("P18", "check_request_conflict", "takes requests from anyone"),
    "no_diagnostics": ("P19", "check_announcement", "publishes no /diagnostics"),
    "crashes_on_bad_table": ("P20", "check_malformed_actions", "raises on a malformed table"),
}

VOLATILE_INFO = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE
)
BEST_EFFORT_STEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)


class BrokenPlant(TemplatePlant):
    def __init__(self, broken: str):
        self.broken = broken
        super().__init__()
        if broken == "ignores_seed":
            reset = self.envs.hw.reset
            self.envs.hw.reset = lambda seed: reset(int(np.random.default_rng().integers(2**31)))
        if broken == "no_diagnostics":
            self.counters._timer.cancel()
            self.counters.publish = lambda: None
        if broken in ("no_resend", "never_aborts"):  # (object.__setattr__: past its rule)
            object.__setattr__(
                self.settings, "max_state_resends", 0 if broken == "no_resend" else 10**9
            )
        if broken == "ignores_request_conflict":
            self.intake.topic = "/no/such/topic"  # counts no publishers: never a conflict
        if broken == "uncounted_request_drops":
            self.counters.drop_request = self.counters.drop
        if broken == "roles_of_1_0":
            take = self.intake.take

            def take_as_1_0(msg, n_params=None):
                req = take(msg, n_params)
                if req is not None and req.role not in ("proposal", "current", "heldout"):
                    self.intake.refuse("bad_field", f"role must be one of 1.0's, got {req.role!r}")
                    return None
                return req

            self.intake.take = take_as_1_0

    # -- announcement and QoS --------------------------------------------------------------------
    def create_publisher(self, msg_type, topic, qos, **kw):
        if topic == c.TOPIC_PLANT_INFO and self.broken == "info_not_latched":
            qos = VOLATILE_INFO
        if topic == c.TOPIC_STATE and self.broken == "state_best_effort":
            qos = BEST_EFFORT_STEP
        pub = super().create_publisher(msg_type, topic, qos, **kw)
        if topic == c.TOPIC_PLANT_INFO:
            pub.publish = self._wrap_info(pub.publish)
        return pub

    def _wrap_info(self, publish):
        def announce(msg):
            payload = json.loads(msg.data)
            if self.broken == "info_bad_version":
                payload["contract_version"] = "1.0"
            if self.broken == "info_no_obs_dim":
                del payload["obs_dim"]
            if self.broken == "return_outside_bounds":
                payload["return_bounds"] = [0.0, 5.0]
            msg.data = json.dumps(payload)
            publish(msg)

        return announce

    # -- states ---------------------------------------------------------------------------------
    def send_states(self, slots, resend=False):
        if self.broken == "resend_other_values" and resend:
            self.obs[slots] += 0.001
        super().send_states(slots, resend)
        if self.broken == "steps_ahead" and not resend and slots.size and self.ids[0, 2] == 0:
            self.ids[slots, 2] += 1
            super().send_states(slots)

    def publish_states(self, ids, obs):
        ids, obs = ids.copy(), obs.copy()
        if self.broken == "state_nan" and ids[0, 2] == 0:
            obs[:] = np.nan
        if self.broken == "first_step_one":
            ids[:, 2] += 1
        if self.broken in ("state_wrong_strides", "state_extra_column"):
            if self.broken == "state_extra_column":
                obs = np.hstack([obs, np.zeros((len(obs), 1))])
            msg = c.encode_states([c.StateRow(*map(int, i), o) for i, o in zip(ids, obs)])
            if self.broken == "state_wrong_strides":
                cols = msg.layout.dim[1].size
                msg.layout.dim = [
                    MultiArrayDimension(label="rows", size=len(ids), stride=cols),
                    MultiArrayDimension(label="fields", size=cols, stride=1),
                ]
            self.state_pub.publish(msg)
            self.counters.count("published.plant/state")
            return
        super().publish_states(ids, obs)

    # -- actions --------------------------------------------------------------------------------
    def on_action(self, data):
        if self.broken == "crashes_on_bad_table":
            c.decode_action_table(data)  # raises on a malformed table: the node dies
        if self.broken == "applies_first_of_many_rows":
            try:
                table = c.decode_action_table(data)
            except c.ContractError:
                table = None
            if table is not None and len(table) > 1:
                self.take_actions(table[:1])
                return
        super().on_action(data)

    def why_not(self, row, answered):
        reason = super().why_not(row, answered)
        slot = 0 if self.requests[0] is not None else None  # the one episode running
        awaited = int(self.ids[0, 2])
        if slot is None:
            return reason
        current = (int(self.ids[0, 0]), int(self.ids[0, 1]))
        if self.broken == "applies_future_step" and reason == "mismatched_action":
            if (row[0], row[1]) == current:
                row[2] = awaited  # applied as the answer to the awaited state
                return ""
        if self.broken == "applies_other_episode" and reason == "mismatched_action":
            if row[2] == awaited:
                row[0], row[1] = current  # applied to the running episode
                return ""
        if self.broken == "applies_second_answer" and reason == "stale_action":
            if (row[0], row[1]) == current and row[2] == awaited - 1:
                row[2] = awaited  # as if it answered this step
                self.awaiting[0] = True
                return ""
        if self.broken == "clamps_bad_action" and reason == "bad_action":
            row[3] = self.info.n_actions - 1
            return ""
        if self.broken == "bad_action_as_bad_field" and reason == "bad_action":
            return "bad_field"
        return reason

    # -- episodes -------------------------------------------------------------------------------
    def advance_round(self):
        starting = not self.awaiting.any() and any(r is None for r in self.requests)
        if self.broken == "lifo_queue" and starting and len(self.book.queue) > 1:
            self.book.queue.rotate(1)  # the newest first
        super().advance_round()

    def on_request(self, msg):
        if self.broken in ("lenient_requests", "accepts_big_seed"):
            try:
                p = json.loads(msg.data)
                if self.broken == "accepts_big_seed":
                    if isinstance(p.get("seed"), int) and p["seed"] >= c.SEED_LIMIT:
                        p["seed"] %= c.SEED_LIMIT
                        msg.data = json.dumps(p)
                else:
                    req = c.EpisodeRequest(
                        int(p["episode_id"]),
                        int(p.get("attempt", 0)),
                        int(p.get("proposal_id", 0)),
                        str(p.get("role", "proposal")),
                        int(p.get("seed", 0)) % c.SEED_LIMIT,
                        [],
                    )
                    self.book.queue.append(req)
                    self.requests_waiting()
                    return
            except Exception:
                pass
        if self.broken == "runs_duplicates":
            req = self.intake.take(msg)
            if req is not None and not self.book.is_finished((req.episode_id, req.attempt)):
                self.book.queue.append(req)
                self.requests_waiting()
            return
        if self.broken == "reruns_finished":
            self.book.finished.clear()
        if self.broken == "new_attempt_ignored":
            p = json.loads(msg.data) if msg.data.startswith("{") else {}
            if self.book.finished and p.get("attempt", 0) > 0:
                return  # "already have it"
        super().on_request(msg)

    def finish(self, req, outcome, reason="", initial_obs=None, deadline_misses=0):
        if self.broken == "state_after_end" and not reason:
            row = np.array([[req.episode_id, req.attempt, outcome.steps]])
            self.publish_states(row, self.obs[:1])
        super().finish(req, outcome, reason, initial_obs, deadline_misses)

    def result_of(self, req, outcome, reason="", initial_obs=None, deadline_misses=0):
        result = super().result_of(req, outcome, reason, initial_obs, deadline_misses)
        if self.broken == "aborted_terminated" and reason:
            result.terminated = True
        if self.broken == "steps_plus_one":
            result.steps += 1
        if self.broken == "wrong_proposal_id":
            result.proposal_id = 0
        return result


def main():
    argv = remove_ros_args(sys.argv)
    if len(argv) != 3 or argv[1] != "--break" or argv[2] not in BREAKS:
        print(f"usage: broken_plants.py --break {{{','.join(BREAKS)}}}", file=sys.stderr)
        return 2
    return run_node(lambda: BrokenPlant(argv[2]))


if __name__ == "__main__":
    raise SystemExit(main())
