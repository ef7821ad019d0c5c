"""Faults with real processes: a plant killed and restarted, a second policy or plant joining
mid-run, a sampler killed and resumed, and two trainings on different domains at once (the
plant kill and the resume with a batched plant and two chains).  Each run must end with
exactly the chain the in-process core computes for the same seed and config."""

import signal
import subprocess

import pytest
from conftest import assert_true_chain, launcher, new_domain_id
from std_msgs.msg import String

from snn_mh_contract import contract as c

SAMPLER = {
    "episodes": 30,
    "test_episodes": 5,
    "stop_when_solved": False,
    "validation": False,  # no checks: not what this test is about
    "episode_timeout_s": 20.0,
}


BATCHED = {"batch": 4, "chains": 2}


def plant_params(batch):
    return {"action_timeout_s": 0.3, "max_state_resends": 1, "batch_size": batch}


def start_graph(nodes, probe, run, seed, batch=1, chains=1, **sampler):
    """Plant, policy, then the sampler (`sampler`: more of its parameters, e.g. init_from)."""
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    nodes.start("gym_bridge", "gym_bridge_node", plant_params(batch))
    nodes.start("snn_policy", "snn_policy_node")
    probe.wait_for(lambda: infos, what="the plant (so the probe hears every result)")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {**SAMPLER, "seed": seed, "output_dir": str(run), "chains": chains, **sampler},
    )
    return results


def test_killed_plant_is_restarted_and_its_episode_rerun(nodes, probe, tmp_path):
    run = tmp_path / "run"
    results = start_graph(nodes, probe, run, seed=5, **BATCHED)
    probe.wait_for(lambda: len(results) >= 6, timeout=60, what="training under way")
    nodes.kill("gym_bridge")  # SIGKILL mid-batch
    nodes.start(
        "gym_bridge", "gym_bridge_node", plant_params(BATCHED["batch"]), name="gym_bridge_2"
    )
    assert nodes.procs["mh_sampler"].wait(240) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)
    assert summary["counters"]["plant_announcements"] >= 1


@pytest.mark.parametrize("second", ["snn_policy", "gym_bridge"])
def test_second_policy_or_plant_is_detected_and_not_mixed_in(nodes, probe, tmp_path, second):
    run = tmp_path / "run"
    probe.watch_diagnostics()
    results = start_graph(nodes, probe, run, seed=6)
    probe.wait_for(lambda: len(results) >= 4, timeout=60, what="training under way")
    exe = {"snn_policy": "snn_policy_node", "gym_bridge": "gym_bridge_node"}[second]
    nodes.start(second, exe, name="intruder")
    probe.wait_for(
        lambda: probe.counter("/mh_sampler", "graph_conflicts") >= 1,
        timeout=30,
        what="the sampler to notice two of a kind",
    )
    assert "pausing" in nodes.log("mh_sampler")
    nodes.kill(
        "intruder", signal.SIGINT
    )  # leaves the graph at once (a SIGKILLed one lingers ~20 s)
    assert nodes.procs["mh_sampler"].wait(240) == 0, nodes.log("mh_sampler")
    summary = assert_true_chain(run)
    assert summary["counters"]["graph_conflicts"] == 1


def test_two_trainings_on_two_domains_do_not_interfere(tmp_path):
    procs = []
    for seed in (0, 2):
        out = tmp_path / f"run{seed}"
        procs.append(
            (
                out,
                subprocess.Popen(
                    [
                        *launcher("train"),
                        "--seed",
                        str(seed),
                        "--episodes",
                        "30",
                        "--out",
                        str(out),
                        "--domain-id",
                        str(new_domain_id()),
                        "--record",
                        "0",
                        "--sampler-param",
                        "test_episodes:=5",
                    ],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                ),
            )
        )
    for out, proc in procs:
        log, _ = proc.communicate(timeout=400)
        assert proc.returncode == 0, log.decode()[-3000:]
        summary = assert_true_chain(out)
        assert summary["counters"]["dropped.total"] == 0


def test_killed_sampler_resumes_from_its_checkpoint(nodes, probe, tmp_path):
    """A warm-started run (init_from) killed and resumed is the uninterrupted warm-started run."""
    from snn_mh_core.inprocess import main as train_inprocess

    source = tmp_path / "source"  # a barely trained source: its episodes stay short
    assert (
        train_inprocess(
            ["--out", str(source), "--seed", "1", "--episodes", "4", "test_episodes:=1"]
            + ["adaptation:=scale"]
        )
        == 0
    )
    run = tmp_path / "run"
    sampler = {**SAMPLER, "seed": 7, "output_dir": str(run), "chains": BATCHED["chains"]}
    sampler["init_from"] = str(source)
    results = start_graph(nodes, probe, run, seed=7, init_from=str(source), **BATCHED)
    probe.wait_for(lambda: len(results) >= 10, timeout=60, what="training under way")
    nodes.kill("mh_sampler")  # SIGKILL: no chance to write anything
    assert (run / "checkpoint.json").stat().st_size > 0 and not (run / "summary.json").exists()
    nodes.start("mh_sampler", "mh_sampler_node", sampler, name="mh_sampler_2")
    assert nodes.procs["mh_sampler_2"].wait(240) == 0, nodes.log("mh_sampler_2")
    assert "resuming from" in nodes.log("mh_sampler_2")
    summary = assert_true_chain(run)  # the chain of an uninterrupted run
    assert summary["counters"]["resumed"] == 1 and summary["init"]["run"] == str(source)
    # the counters cover the whole run, the episodes before the kill included
    assert summary["counters"]["env_steps"] == summary["plant_steps"]["total"]
    assert not (run / "checkpoint.json").exists()  # finished: nothing left to resume


def test_a_checkpoint_of_an_older_version_is_refused_with_the_reason(nodes, probe, tmp_path):
    """Versions before the JSON checkpoint wrote checkpoint.pkl, a format that runs code when
    loaded: the sampler must not read it, and must say why it stops."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pkl").write_bytes(b"\x80\x04\x95 written by an older sampler")
    start_graph(nodes, probe, run, seed=3)
    assert nodes.procs["mh_sampler"].wait(60) == 3
    log = nodes.log("mh_sampler")
    assert "checkpoint of an older version" in log and "can run code" in log, log
    assert not (run / "summary.json").exists() and not (run / "checkpoint.json").exists()
