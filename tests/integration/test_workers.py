"""Several policy + plant worker pairs, each in its own ROS namespace, serving one sampler
(workers:=auto): every worker gets episodes, workers join and leave at run time, a lost
worker's episodes are re-run elsewhere and nothing is counted twice -- the run is exactly
the in-process chain of the same seed and config."""

import json
import subprocess
import time

from conftest import assert_true_chain, launcher
from std_msgs.msg import String

from snn_mh_bag import bag_run
from snn_mh_bag.report import write_report
from snn_mh_contract import contract as c


def test_two_worker_pairs_run_the_single_worker_chain_and_bag(tmp_path, domain_id):
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--seed",
        "1",
        "--episodes",
        "48",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--workers",
        "2",
        "--record-steps",
        "0",
        "--sampler-param",
        "evals_per_iteration:=2",
        "--sampler-param",
        "test_episodes:=12",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = assert_true_chain(out)
    counters = summary["counters"]
    assert counters["results./w0"] > 0 and counters["results./w1"] > 0  # both kept busy
    assert (
        counters["results./w0"] + counters["results./w1"] >= summary["episodes"] + 12
    )  # + held-out
    assert counters["workers_joined"] == 2 and counters["dropped.total"] == 0
    assert summary["worker_namespaces"] == ["/w0", "/w1"]
    # the bag holds both workers' topics; the report rebuilt from it equals the live run
    report = tmp_path / "report"
    write_report(out / "bag", report)
    assert (report / "episodes.csv").read_bytes() == (out / "episodes.csv").read_bytes()
    rebuilt = json.loads((report / "summary.json").read_text())
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == summary[key], key
    topics = bag_run.completeness(out / "bag")[
        "topics"
    ]  # step topics were left out (--record-steps 0)
    assert {
        t: v
        for t, v in topics.items()
        if v["recorded"] < v["published"] and not t.endswith(("/plant/state", "/policy/action"))
    } == {}
    assert (
        topics["/w1/mh/episode_request"]["recorded"] > 0
        and topics["/w0/mh/episode_result"]["recorded"] > 0
    )


def start_worker(nodes, ns):
    remap = ["-r", f"__ns:={ns}"]
    nodes.start(
        "gym_bridge",
        "gym_bridge_node",
        name=f"bridge_{ns[1:]}",
        extra_args=remap,
        params={"action_timeout_s": 0.5, "max_state_resends": 1},
    )
    nodes.start("snn_policy", "snn_policy_node", name=f"policy_{ns[1:]}", extra_args=remap)


def test_workers_join_and_leave_at_run_time(nodes, probe, tmp_path):
    run = tmp_path / "run"
    first = probe.collect(String, "/w0/mh/episode_result", c.CONTROL_QOS)
    second = probe.collect(String, "/w1/mh/episode_result", c.CONTROL_QOS)
    start_worker(nodes, "/w0")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "workers": "auto",
            "seed": 4,
            # long enough that the run is still training when the second worker is ready: on
            # a quiet machine one worker ran the 80 episodes this had in ~3 s, before the
            # second one joined (it joins ~2.5 s in, at about episode 60 of these 160)
            "episodes": 160,
            "evals_per_iteration": 2,
            "chains": 2,
            "test_episodes": 8,
            "stop_when_solved": False,
            "validation": False,  # no checks: not what this test is about
            "episode_timeout_s": 4.0,
            "output_dir": str(run),
        },
    )
    probe.wait_for(lambda: len(first) >= 4, timeout=60, what="training on the first worker")
    start_worker(nodes, "/w1")  # joins mid-run
    probe.wait_for(lambda: len(second) >= 4, timeout=60, what="the second worker to get episodes")
    nodes.kill("bridge_w0")  # the first worker dies mid-episode
    nodes.kill("policy_w0")
    assert nodes.procs["mh_sampler"].wait(300) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)  # nothing lost, nothing twice
    counters = summary["counters"]
    assert counters["workers_joined"] == 2
    assert counters.get("episodes_redispatched", 0) >= 1, counters
    assert "running it on another worker" in nodes.log("mh_sampler") or "lost;" in nodes.log(
        "mh_sampler"
    )


def test_sampler_waits_for_min_workers_then_uses_them_all(nodes, probe, tmp_path):
    run = tmp_path / "run"
    first = probe.collect(String, "/w0/mh/episode_request", c.CONTROL_QOS)
    start_worker(nodes, "/w0")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "workers": "auto",
            "min_workers": 2,
            "seed": 2,
            "episodes": 16,
            "test_episodes": 4,
            "stop_when_solved": False,
            "validation": False,  # no checks: not what this test is about
            "output_dir": str(run),
        },
    )
    probe.wait_for(
        lambda: "1 of min_workers=2 workers ready; waiting" in nodes.log("mh_sampler"),
        timeout=60,
        what="the sampler to see the first worker",
    )
    time.sleep(2.0)
    assert first == [], "training started with fewer than min_workers workers"
    start_worker(nodes, "/w1")
    assert nodes.procs["mh_sampler"].wait(120) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)
    counters = summary["counters"]
    assert counters["results./w0"] > 0 and counters["results./w1"] > 0, counters
    assert summary["worker_namespaces"] == ["/w0", "/w1"]


def test_installed_parameter_files_apply_in_a_worker_namespace(nodes, probe, tmp_path):
    from snn_mh_launch import graph

    text = graph.default_params_file("gym_bridge", nodes.env).read_text()
    assert "    batch_size: 1 " in text
    params = tmp_path / "gym_bridge.yaml"
    params.write_text(text.replace("    batch_size: 1 ", "    batch_size: 3 "))
    infos = probe.collect(String, "/w7/plant/info", c.LATCHED_QOS)
    nodes.start(
        "gym_bridge",
        "gym_bridge_node",
        extra_args=["--params-file", str(params), "-r", "__ns:=/w7"],
    )
    probe.wait_for(lambda: infos, what="/w7/plant/info")
    assert c.decode_plant_info(infos[0]).batch_size == 3  # "/**/gym_bridge" matches /w7/gym_bridge
