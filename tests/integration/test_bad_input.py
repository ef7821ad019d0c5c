"""Malformed, stale and mismatched messages are dropped and counted; nodes keep running;
lost messages and late nodes cost time, never a stall or a wrong return."""

import json
import signal
import subprocess
import sys

import numpy as np
from conftest import assert_true_chain
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_contract import contract as c

ZEROS16 = [0.0] * 16


def json_msg(payload) -> String:
    m = String()
    m.data = payload if isinstance(payload, str) else json.dumps(payload)  # json.dumps writes NaN
    return m


def int_array(data, rows=1, cols=4) -> Int64MultiArray:
    m = Int64MultiArray()
    m.layout.dim = [
        MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
        MultiArrayDimension(label="f", size=cols, stride=cols),
    ]
    m.data = data
    return m


def states_of(msgs, obs_dim=4):
    return [r for m in msgs for r in c.decode_states(m, obs_dim)]


def test_bridge_applies_only_the_action_that_answers_the_state(nodes, probe):
    nodes.start("gym_bridge", "gym_bridge_node", {"action_timeout_s": 0.3, "max_state_resends": 2})
    probe.watch_diagnostics()
    states = probe.collect(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    requests = probe.publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
    actions = probe.publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
    probe.wait_for_subscribers(requests)
    probe.wait_for_subscribers(actions)

    requests.publish(json_msg("{this is not json"))
    requests.publish(c.encode_request(c.EpisodeRequest(5, 0, 1, "proposal", 123, ZEROS16)))
    probe.wait_for(lambda: len(states) >= 1, what="first state")
    assert [(r.episode_id, r.attempt, r.step) for r in states_of(states)] == [(5, 0, 0)]

    actions.publish(c.encode_actions([c.ActionRow(5, 0, 0, 7)]))  # outside Discrete(2)
    actions.publish(c.encode_actions([c.ActionRow(5, 0, 3, 0)]))  # answers no state sent
    actions.publish(c.encode_actions([c.ActionRow(6, 0, 0, 0)]))  # another episode
    actions.publish(int_array([5, 0, 0], cols=3))  # wrong row size
    actions.publish(c.encode_actions([c.ActionRow(5, 0, 0, 1), c.ActionRow(5, 0, 0, 1)]))  # 2 rows
    actions.publish(c.encode_actions([c.ActionRow(5, 0, 0, 1)]))  # the right one
    probe.wait_for(lambda: any(r.step == 1 for r in states_of(states)), what="state of step 1")
    actions.publish(c.encode_actions([c.ActionRow(5, 0, 0, 1)]))  # duplicate: now stale

    # no more answers: the state is re-sent twice, then the episode is aborted, not scored
    probe.wait_for(lambda: len(results) >= 1, timeout=10, what="aborted result")
    res = c.decode_result(results[0])
    assert (res.episode_id, res.status, res.reason, res.steps) == (
        5,
        "aborted",
        "action_timeout",
        1,
    )
    assert sum(1 for r in states_of(states) if r.step == 1) == 3

    requests.publish(
        c.encode_request(c.EpisodeRequest(5, 0, 1, "proposal", 123, ZEROS16))
    )  # re-request
    probe.wait_for(lambda: len(results) >= 2, what="re-sent result")
    assert c.decode_result(results[1]) == res
    expected = {
        "dropped.bad_action": 1,
        "dropped.mismatched_action": 2,
        "dropped.wrong_size": 2,
        "dropped.stale_action": 1,
        "dropped.malformed_json": 1,
        "states_resent": 2,
        "episodes_aborted": 1,
        "results_resent": 1,
    }
    probe.wait_for(
        lambda: all(probe.counter("/gym_bridge", k) >= v for k, v in expected.items()),
        timeout=5,
        what=f"bridge counters {expected}",
    )
    assert {k: probe.counter("/gym_bridge", k) for k in expected} == expected
    assert nodes.alive("gym_bridge")


def test_policy_drops_bad_states_and_requests_and_answers_each_state_once(nodes, probe):
    nodes.start("snn_policy", "snn_policy_node", {"orphan_timeout_s": 0.5})
    probe.watch_diagnostics()
    layouts = probe.collect(String, c.TOPIC_POLICY_LAYOUT, c.LATCHED_QOS)
    acts = probe.collect(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
    info = probe.publisher(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    requests = probe.publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
    states = probe.publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
    info.publish(c.encode_plant_info(c.PlantInfo("CartPole-v1", 4, 2, 500, 475.0, plant="test")))
    probe.wait_for(lambda: layouts, what="layout")
    assert c.decode_layout(layouts[-1])["n_params"] == 16
    probe.wait_for_subscribers(requests)
    probe.wait_for_subscribers(states)

    good = json.loads(c.encode_request(c.EpisodeRequest(1, 0, 1, "proposal", 0, ZEROS16)).data)
    requests.publish(json_msg({**good, "theta": [0.0] * 15}))  # wrong size
    requests.publish(json_msg({**good, "theta": [float("nan")] * 16}))  # NaN
    requests.publish(json_msg({**good, "role": "oracle"}))  # unknown role
    theta = np.random.default_rng(0).normal(0, 1, 16).tolist()
    requests.publish(c.encode_request(c.EpisodeRequest(1, 0, 1, "proposal", 0, theta)))
    obs = np.array([0.01, 0.2, -0.03, -0.3])
    states.publish(c.encode_states([c.StateRow(1, 0, 0, obs)]))
    probe.wait_for(lambda: acts, what="first action")
    first = c.decode_actions(acts[0])
    assert [(a.episode_id, a.attempt, a.step) for a in first] == [(1, 0, 0)]

    bad = c.encode_states([c.StateRow(1, 0, 1, obs)])
    bad.data = [1.0, 0.0, 1.0, float("nan"), 0.0, 0.0, 0.0]
    states.publish(bad)  # NaN observation
    short = c.encode_states([c.StateRow(1, 0, 1, obs[:3])])
    states.publish(short)  # 3 observations, not 4
    states.publish(c.encode_states([c.StateRow(1, 0, 0, obs)]))  # re-sent: same answer again
    states.publish(c.encode_states([c.StateRow(1, 0, 5, obs)]))  # skips steps 1..4
    states.publish(c.encode_states([c.StateRow(99, 0, 0, obs)]))  # never requested
    states.publish(c.encode_states([c.StateRow(1, 0, 1, obs)]))  # the real next state
    probe.wait_for(lambda: len(acts) >= 3, what="answers")
    answered = [(a.episode_id, a.step, a.action) for m in acts for a in c.decode_actions(m)]
    assert answered[:3] == [
        (1, 0, first[0].action),
        (1, 0, first[0].action),
        (1, 1, answered[2][2]),
    ]
    expected = {
        "dropped.wrong_size": 2,
        "dropped.non_finite": 2,
        "dropped.bad_field": 1,
        "dropped.step_gap": 1,
        "dropped.unknown_episode": 1,
        "actions_resent": 1,
        "actions": 2,
    }
    probe.wait_for(
        lambda: all(probe.counter("/snn_policy", k) >= v for k, v in expected.items()),
        timeout=5,
        what=f"policy counters {expected}",
    )
    assert {k: probe.counter("/snn_policy", k) for k in expected} == expected
    assert nodes.alive("snn_policy")


INTRUDER = r"""
import json, sys, time, rclpy
from std_msgs.msg import String
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("intruder")
seen = []
node.create_subscription(String, c.TOPIC_EPISODE_REQUEST, seen.append, c.CONTROL_QOS)
forged = node.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
ahead = node.create_publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
while not seen:                                    # the sampler's first request
    rclpy.spin_once(node, timeout_sec=0.1)
req = c.decode_request(seen[0])
true = c.EpisodeResult(req.episode_id, req.attempt, req.proposal_id, req.role, req.seed, 500.0, 500)
abort = c.EpisodeResult(**{**true.__dict__, "status": "aborted", "reason": "policy_timeout"})
print("forging", flush=True)
while True:                                        # until the test stops it
    forged.publish(String(data="][ garbage"))
    forged.publish(c.encode_result(true))          # an exact copy with a fake return
    for _ in range(10):                            # a burst of forged aborts
        forged.publish(c.encode_result(abort))
    for episode_id in range(req.episode_id + 100, req.episode_id + 104):   # ahead of the sampler
        ahead.publish(c.encode_request(c.EpisodeRequest(
            episode_id=episode_id, attempt=0, proposal_id=1, role="proposal", seed=3_000_001,
            theta=[5.0] * 16, layout_kind=req.layout_kind, iteration=1)))
    rclpy.spin_once(node, timeout_sec=1.0)
"""


def test_forged_results_and_requests_from_a_second_node_never_steer_the_run(nodes, probe, tmp_path):
    """A second node on mh/episode_result and mh/episode_request publishes an exact copy of an
    outstanding result with a fake return, bursts of forged aborts, junk, and requests ahead of
    the sampler's ids.  The sampler, plant and policy see a second publisher where only one may
    be: the sampler pauses and drops every result meanwhile, plant and policy ignore every
    request meanwhile; once the intruder is gone the run resumes under higher attempts and
    computes exactly the true chain."""
    run = tmp_path / "run"
    probe.watch_diagnostics()
    nodes.start(
        "gym_bridge",
        "gym_bridge_node",
        {"action_timeout_s": 1.0, "max_state_resends": 0, "batch_size": 4},
    )  # a batched plant, two chains
    nodes.start("snn_policy", "snn_policy_node")
    intruder = subprocess.Popen(
        [sys.executable, "-c", INTRUDER],
        env=nodes.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        nodes.start(
            "mh_sampler",
            "mh_sampler_node",
            {
                "seed": 3,
                "episodes": 40,
                "test_episodes": 4,
                "stop_when_solved": False,
                "validation": False,  # no checks: not what this test is about
                "output_dir": str(run),
                "chains": 2,
                "min_request_subscribers": 3,  # plant, policy and the intruder listen
            },
        )
        probe.wait_for(
            lambda: (
                probe.counter("/mh_sampler", "dropped.graph_conflict") >= 11
                and probe.counter("/mh_sampler", "dropped.malformed_json") >= 1
            ),
            timeout=60,
            what="the forged results to be dropped",
        )
        probe.wait_for(
            lambda: (
                probe.counter("/gym_bridge", "dropped.request_conflict") >= 4
                and probe.counter("/snn_policy", "dropped.request_conflict") >= 4
            ),
            timeout=30,
            what="the plant and the policy to ignore the forged requests",
        )
    finally:
        intruder.send_signal(signal.SIGINT)  # a clean exit leaves the graph at once
        intruder.wait(20)
    assert nodes.procs["mh_sampler"].wait(240) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)  # no forged 500, abort or theta got into the chain
    counters = summary["counters"]
    assert counters["dropped.malformed_json"] >= 1 and counters["dropped.graph_conflict"] >= 11
    assert counters["graph_conflicts"] >= 1  # and it did not give up on the forged aborts


def test_late_policy_costs_aborted_episodes_not_wrong_returns(nodes, probe, tmp_path):
    run = tmp_path / "run"
    probe.watch_diagnostics()
    nodes.start(
        "gym_bridge",
        "gym_bridge_node",
        {"action_timeout_s": 0.2, "max_state_resends": 1, "batch_size": 4},
    )
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    probe.wait_for(lambda: infos, what="the plant (so the probe hears every result)")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "seed": 4,
            "episodes": 30,
            "test_episodes": 5,
            "stop_when_solved": False,
            "validation": False,  # no checks: not what this test is about
            "output_dir": str(run),
            "max_attempts": 1000,
        },
    )
    # the sampler waits for a layout, so give it one policy, kill it, and let episodes time out
    nodes.start("snn_policy", "snn_policy_node", name="first_policy")
    probe.wait_for(lambda: len(results) >= 4, timeout=30, what="training to start")
    nodes.kill("first_policy")
    probe.wait_for(
        lambda: probe.counter("/mh_sampler", "episodes_aborted") >= 2,
        timeout=30,
        what="aborted episodes while no policy runs",
    )
    nodes.start("snn_policy", "snn_policy_node", name="second_policy")
    assert nodes.procs["mh_sampler"].wait(180) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)  # aborted episodes re-run, same returns
    assert summary["counters"]["episodes_aborted"] >= 2
    assert summary["episodes"] + summary["plant_episodes"]["validation"] == 30
