"""The requesting side of the contract (snn_mh_contract.requester: the sampler's and the
evaluator's one episode client) with real processes over DDS:

* a plant of contract 1.x is refused at its announcement, with one line naming what changed;
* a plant that drops the requests sent to it ends the run with its own reason, instead of a
  sampler waiting forever;
* requests a plant or policy dropped as request_conflict (a second publisher too short-lived
  for the sampler's graph query) re-run what was in flight at once, and summary.json says so;
* the evaluator re-runs a restarted plant's episodes under the next attempt (none aborted).
"""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO, assert_true_chain
from std_msgs.msg import String

from snn_mh_contract import contract as c
from snn_mh_core.best_params import load_best_params
from snn_mh_core.evaluation import evaluation_seed
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_launch import graph

BROKEN_PLANTS = REPO / "tests" / "contract" / "broken_plants.py"


def start_broken_plant(nodes, broken: str, params: dict):
    env = dict(nodes.env)
    env["PYTHONPATH"] = f"{REPO / 'examples'}:{env.get('PYTHONPATH', '')}"
    log = nodes.tmp_path / f"plant_{broken}.log"
    proc = graph.start_node(
        None,
        None,
        env,
        graph.param_args(params),
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
        command=[sys.executable, str(BROKEN_PLANTS), "--break", broken],
    )
    nodes.procs["plant"], nodes.logs["plant"] = proc, log
    return proc


def test_a_plant_of_contract_1_x_is_refused_at_its_announcement(nodes, tmp_path):
    start_broken_plant(nodes, "info_bad_version", {})  # announces contract_version "1.0"
    nodes.start("snn_policy", "snn_policy_node")
    started = time.monotonic()
    sampler = nodes.start("mh_sampler", "mh_sampler_node", {"output_dir": str(tmp_path / "run")})
    assert sampler.wait(60) == 2, nodes.log("mh_sampler")
    assert time.monotonic() - started < 30  # at the announcement, not at a start-up timeout
    errors = [line for line in nodes.log("mh_sampler").splitlines() if "[ERROR]" in line]
    assert len(errors) == 1, errors
    line = errors[0]
    assert "'1.0'" in line and c.CONTRACT_VERSION in line and "What changed from 1.x" in line
    assert all(change in line for change in c.CHANGES_FROM_1)


def test_a_plant_that_drops_the_requests_sent_to_it_ends_the_run_with_its_reason(nodes, tmp_path):
    # a plant that announces 2.0 but checks roles as 1.0 did: it trains, then drops every test
    # request (bad_field) -- the case that made a sampler wait forever
    start_broken_plant(nodes, "roles_of_1_0", {"action_timeout_s": 0.3})
    nodes.start("snn_policy", "snn_policy_node")
    timeout = 4.0
    sampler = nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "episodes": 8,
            "validation": False,
            "stop_when_solved": False,
            "test_episodes": 2,
            "episode_timeout_s": timeout,
            "output_dir": str(tmp_path / "run"),
        },
    )
    assert sampler.wait(120) == 3, nodes.log("mh_sampler")
    log = nodes.log("mh_sampler")
    errors = [line for line in log.splitlines() if "[ERROR]" in line]
    assert len(errors) == 1, errors
    assert "bad_field: role must be one of 1.0's, got 'test'" in errors[0], errors[0]
    assert "requesting it again" not in log  # it ended at the first time-out, within 2 x timeout
    assert not (tmp_path / "run" / "summary.json").exists()


BLINK = r"""
import sys, time, rclpy
from rclpy.duration import Duration
from std_msgs.msg import String
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("blink")
seen = []
node.create_subscription(String, c.TOPIC_EPISODE_REQUEST, seen.append, c.CONTROL_QOS)
while len(seen) < int(sys.argv[1]):           # the run is under way
    rclpy.spin_once(node, timeout_sec=0.05)
last = c.decode_request(seen[-1])
pub = node.create_publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
while pub.get_subscription_count() < 3:        # the plant, the policy and the sampler see it
    time.sleep(0.001)
born = time.monotonic()
for episode_id in range(last.episode_id + 1, last.episode_id + 4):   # exactly the next ids
    pub.publish(c.encode_request(c.EpisodeRequest(
        episode_id=episode_id, attempt=last.attempt, proposal_id=1, role="proposal",
        seed=last.seed, theta=[5.0] * len(last.theta), layout_kind=last.layout_kind)))
pub.wait_for_all_acked(Duration(seconds=0.05))  # delivered, then gone: a blink, not a loss
node.destroy_publisher(pub)
print(f"published for {1000 * (time.monotonic() - born):.1f} ms", flush=True)
time.sleep(0.5)
"""


def test_request_conflicts_reported_by_the_plant_rerun_what_is_in_flight(nodes, probe, tmp_path):
    """A second process creates a request publisher, sends requests with exactly the next
    episode ids and destroys it within milliseconds: too briefly for the sampler's 0.25 s graph
    query, but the plant and the policy drop what comes meanwhile as request_conflict and say
    so on /diagnostics.  The sampler re-runs the episodes in flight at once under the next
    attempt (no episode waits episode_timeout_s), counts it, and the chain is the true one."""
    run = tmp_path / "run"
    probe.watch_diagnostics()
    nodes.start("gym_bridge", "gym_bridge_node", {"action_timeout_s": 0.5})
    nodes.start("snn_policy", "snn_policy_node")
    blink = subprocess.Popen(
        [sys.executable, "-c", BLINK, "12"],
        env=nodes.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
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
            "min_request_subscribers": 3,  # plant, policy and the blinking intruder listen
        },
    )
    try:
        out, _ = blink.communicate(timeout=120)
    finally:
        blink.kill()
    assert "published for" in out, out
    assert nodes.procs["mh_sampler"].wait(180) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)  # nothing the intruder sent got into the chain
    counters = summary["counters"]
    # Who notices a 12 ms publisher depends on discovery timing, and every way is a re-run at
    # once: the plant or the policy drops requests meanwhile (request_conflict, reported on
    # /diagnostics), the plant runs a forged request under a real episode's ids (its result
    # does not match), or the sampler's own graph query sees the second publisher.
    noticed = {
        key: counters.get(key, 0)
        for key in (
            "request_conflicts_reported",
            "episodes_rerun_after_mismatched_result",
            "graph_conflicts",
        )
    }
    assert sum(noticed.values()) >= 1, counters
    dropped = sum(
        probe.counter(node, "dropped.request_conflict") for node in ("/gym_bridge", "/snn_policy")
    )
    assert dropped == 0 or noticed["request_conflicts_reported"] >= 1, (dropped, counters)
    log = nodes.log("mh_sampler")
    assert "requesting it again" not in log  # no episode waited for episode_timeout_s


def test_the_evaluator_reruns_a_restarted_plants_episodes_under_the_next_attempt(
    nodes, probe, tmp_path
):
    run = tmp_path / "run"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "snn_mh_core.inprocess",
            "--env",
            "CartPole-v1",
            "--seed",
            "0",
            "--episodes",
            "60",
            "--out",
            str(run),
            "test_episodes:=0",
        ],
        env=nodes.env,
        check=True,
        capture_output=True,
    )
    params_file = run / "best_params.json"
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    plant = {"action_timeout_s": 0.3, "max_state_resends": 1}
    nodes.start("gym_bridge", "gym_bridge_node", plant)
    nodes.start("snn_policy", "snn_policy_node", {"params_file": str(params_file)})
    episodes = 8
    nodes.start(
        "mh_sampler",
        "evaluator_node",
        {"params_file": str(params_file), "episodes": episodes},
        name="evaluator",
    )
    probe.wait_for(lambda: len(results) >= 2, timeout=60, what="the evaluation under way")
    nodes.kill("gym_bridge")  # mid-episode: the policy holds that attempt's network
    nodes.start("gym_bridge", "gym_bridge_node", plant, name="gym_bridge_2")
    try:
        code = nodes.procs["evaluator"].wait(120)
    except subprocess.TimeoutExpired:
        pytest.fail("the evaluator did not end in 120 s:\n" + nodes.log("evaluator"))
    assert code == 0, nodes.log("evaluator")
    report = json.loads((run / "evaluation.json").read_text())
    counters = report["counters"]
    assert counters["plant_announcements"] >= 1, counters
    assert counters.get("episodes_aborted", 0) == 0, counters  # re-run, not re-sent and aborted
    assert "requesting it again" not in nodes.log("evaluator")
    net = load_best_params(params_file)
    seeds = [evaluation_seed(i) for i in range(episodes)]
    expected = {}
    evaluator = BatchEvaluator("CartPole-v1", 4, net.sim_steps, net.input_scale, net.device)
    jobs = [type("Job", (), {"theta": net.theta_array, "seed": s})() for s in seeds]
    evaluator.run(jobs, lambda job, ret, steps: expected.__setitem__(job.seed, ret))
    assert report["returns"] == [expected[s] for s in seeds]
    assert report["mean"] == pytest.approx(np.mean([expected[s] for s in seeds]))
