"""Batched evaluation over ROS: gym_bridge runs B episodes in lockstep with one state message
per round, the policy answers all rows with one action message.  Episodes of different
lengths share a batch without slowing or corrupting one another, and batched training of
several chains at once gives exactly the in-process chains of B = 1."""

import json
import subprocess
import time

import numpy as np
import pytest
from conftest import assert_true_chain, launcher
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from snn_mh_bag import bag_run
from snn_mh_contract import contract as c
from snn_mh_core.episode_runner import EpisodeRunner, run_episode
from snn_mh_launch import graph

ZEROS16 = [0.0] * 16


def push(obs):
    return 0  # falls in ~10 steps


def balance(obs):
    return int(obs[2] + 0.5 * obs[3] > 0)  # a crude controller: hundreds of steps


def test_ragged_batch_keeps_every_episode_moving_and_exact(nodes, probe):
    nodes.start("gym_bridge", "gym_bridge_node", {"batch_size": 4, "action_timeout_s": 5.0})
    states = probe.collect(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    requests = probe.publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
    actions = probe.publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
    probe.wait_for(lambda: infos, what="plant/info")
    assert c.decode_plant_info(infos[0]).batch_size == 4
    probe.wait_for_subscribers(requests)
    probe.wait_for_subscribers(actions)
    policies = {1: push, 2: push, 3: balance, 4: balance, 5: balance}
    seeds = {e: 70 + e for e in policies}
    for e in policies:  # five episodes for four slots: 5 waits for a free one
        requests.publish(c.encode_request(c.EpisodeRequest(e, 0, e, "proposal", seeds[e], ZEROS16)))
    answered, rounds = 0, []
    deadline = time.monotonic() + 60
    while (
        len(results) < 5 and time.monotonic() < deadline
    ):  # play the policy: one answer per message
        with probe.lock:
            pending = list(states[answered:])
        for msg in pending:
            rows = c.decode_states(msg, 4)
            rounds.append({r.episode_id: r.step for r in rows})
            actions.publish(
                c.encode_actions(
                    [
                        c.ActionRow(r.episode_id, r.attempt, r.step, policies[r.episode_id](r.obs))
                        for r in rows
                    ]
                )
            )
        answered += len(pending)
        time.sleep(0.001)
    got = {c.decode_result(m).episode_id: c.decode_result(m) for m in list(results)}
    assert sorted(got) == [1, 2, 3, 4, 5]
    runner = EpisodeRunner("CartPole-v1")
    for e, res in got.items():  # each return is exactly its own env's, alone
        alone = run_episode(runner, policies[e], seeds[e])
        assert (res.status, res.episode_return, res.steps) == (
            "completed",
            alone.episode_return,
            alone.steps,
        )
    assert max(len(r) for r in rounds) == 4  # never more rows than slots
    for e in policies:  # in every round from its start to its end: never held up
        present = [i for i, r in enumerate(rounds) if e in r]
        assert present == list(range(present[0], present[0] + got[e].steps))
        assert [rounds[i][e] for i in present] == list(range(got[e].steps))
    last_round = {e: max(i for i, r in enumerate(rounds) if e in r) for e in policies}
    first_with_5 = min(i for i, r in enumerate(rounds) if 5 in r)
    assert first_with_5 == min(last_round[1], last_round[2]) + 1  # took the first slot that freed


def test_two_chains_batched_over_ros_are_the_b1_chains(tmp_path, domain_id):
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--seed",
        "2",
        "--episodes",
        "64",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--record-steps",
        "0",
        "--plant-param",
        "batch_size:=8",
        "--sampler-param",
        "chains:=2",
        "--sampler-param",
        "evals_per_iteration:=2",
        "--sampler-param",
        "test_episodes:=20",
        "--sampler-param",
        "stop_when_solved:=false",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = assert_true_chain(out)  # the in-process core, one episode at a time
    assert (
        summary["config"]["plant"]["batch_size"] == 8 and summary["counters"]["dropped.total"] == 0
    )
    assert [(ch["seed"], ch["episodes"]) for ch in summary["chains"]] == [(4, 32), (5, 32)]
    # bag_report rebuilds the run from the bag alone: the sampler's chain set replayed on its
    # returns
    env = graph.workspace_env(domain_id)
    bag_report = str(graph.resolve_executable("snn_mh_bag", "bag_report", env))
    report = tmp_path / "report"
    proc = subprocess.run(
        [bag_report, str(out / "bag"), "--out", str(report)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert (report / "episodes.csv").read_bytes() == (out / "episodes.csv").read_bytes()
    rebuilt = json.loads((report / "summary.json").read_text())
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == summary[key], key
    assert (
        json.loads((report / "best_params.json").read_text())["theta"]
        == json.loads((out / "best_params.json").read_text())["theta"]
    )
    # a bag that does not hold its whole run is refused, not rebuilt wrong
    run = bag_run.load(out / "bag")
    del run.scored[max(run.scored)]
    with pytest.raises(bag_run.BagError, match="ends before"):
        bag_run.summary(run)
    run = bag_run.load(out / "bag")
    run.requests[5].theta[0] += 1e-9
    with pytest.raises(bag_run.BagError, match="not the bag's request"):
        bag_run.summary(run)


def test_policy_killed_mid_batch_costs_reruns_not_wrong_returns(nodes, probe, tmp_path):
    run = tmp_path / "run"
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    nodes.start(
        "gym_bridge",
        "gym_bridge_node",
        {"batch_size": 4, "action_timeout_s": 0.3, "max_state_resends": 1},
    )
    nodes.start("snn_policy", "snn_policy_node")
    probe.wait_for(lambda: infos, what="the plant (so the probe hears every result)")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "seed": 3,
            "episodes": 64,
            "evals_per_iteration": 2,
            "test_episodes": 8,
            "stop_when_solved": False,
            "validation": False,  # no checks: not what this test is about
            "output_dir": str(run),
        },
    )
    probe.wait_for(lambda: len(results) >= 8, timeout=120, what="training under way")
    nodes.kill("snn_policy")
    nodes.start("snn_policy", "snn_policy_node", name="snn_policy_2")
    assert nodes.procs["mh_sampler"].wait(300) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)
    counters = summary[
        "counters"
    ]  # re-runs: after an abort, or after the killed policy's ghost left
    assert counters.get("episodes_aborted", 0) + counters.get("dropped.graph_conflict", 0) >= 1
    assert np.isfinite(summary["test_mean_return"])
