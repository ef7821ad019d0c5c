"""Training through the real-time cart-pole rig emulator instead of gym_bridge, with no change
to sampler or policy; and a policy killed mid-episode on the rig."""

import csv
import json
import os
import subprocess

from conftest import launcher
from std_msgs.msg import String

from snn_mh_bag import bag_run
from snn_mh_contract import contract as c


def test_make_train_through_the_emulator_records_the_plant(tmp_path, domain_id):
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--plant",
        "emulator",
        "--seed",
        "0",
        "--episodes",
        "16",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--sampler-param",
        "test_episodes:=3",
        "--plant-param",
        "time_scale:=4.0",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "on cartpole_rig" in proc.stdout and "missing 0" in proc.stdout  # the bag is complete
    s = json.loads((out / "summary.json").read_text())
    assert s["plant"] == "cartpole_rig" and s["env_id"] == "CartPole-v1"
    plant = s["config"]["plant"]
    assert (plant["timing"], plant["seedable"], plant["control_period_s"]) == (
        "realtime",
        False,
        0.02,
    )
    assert plant["details"]["time_scale"] == 4.0 and plant["details"]["actuation_delay_s"] == 0.005
    with open(out / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert (
        len(rows) == s["episodes"]
        and s["counters"]["unseeded_episodes"] == s["plant_episodes"]["total"]
    )
    for r in rows:  # +1 per control period: the return is the episode length
        assert float(r["return"]) == int(r["steps"]) and 1 <= int(r["steps"]) <= 500
    assert s["counters"]["plant_deadline_misses"] >= 0
    # as make deploy: the rig and the policy ask for SCHED_FIFO 50 (root gets it), the rig
    # aborts an episode with more than 5 misses, and the console counts the misses in one line
    assert plant["details"]["max_deadline_misses"] == 5
    for node in ("cartpole_rig", "snn_policy"):
        log = (out / "logs" / f"{node}.log").read_text()
        granted = "SCHED_FIFO priority 50 on" in log
        assert granted == (os.geteuid() == 0) or "the OS refused SCHED_FIFO" in log, log[-2000:]
    missed = [line for line in proc.stdout.splitlines() if "the plant missed" in line]
    misses = s["counters"]["plant_deadline_misses"]
    assert len(missed) == (1 if misses or s["counters"].get("episodes_aborted", 0) else 0)
    if missed:
        assert f"the plant missed {misses} deadlines" in missed[0], missed
    # it learns through the rig (a real-time plant: actions that come late count as misses)
    assert s["best_score"] > s["initial_return"], (
        f"best {s['best_score']} after initial {s['initial_return']}, "
        f"{s['counters']['plant_deadline_misses']} deadline misses"
    )
    # the bag alone still rebuilds the run, and knows the plant
    rebuilt = bag_run.load(out / "bag")
    assert rebuilt.plant["plant"] == "cartpole_rig"


def test_policy_killed_mid_episode_on_the_rig(nodes, probe, tmp_path):
    run = tmp_path / "run"
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    nodes.start("rig_emulator", "cartpole_rig_node", {"time_scale": 2.0})
    nodes.start("snn_policy", "snn_policy_node")
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    probe.wait_for(lambda: infos, what="the plant (so the probe hears every result)")
    nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {
            "seed": 4,
            "episodes": 16,
            "test_episodes": 3,
            "stop_when_solved": False,
            "validation": False,  # no checks: not what this test is about
            "output_dir": str(run),
        },
    )
    probe.wait_for(lambda: len(results) >= 4, timeout=120, what="training under way")
    nodes.kill("snn_policy")  # SIGKILL, mid-episode on a running rig
    nodes.start("snn_policy", "snn_policy_node", name="snn_policy_2")
    assert nodes.procs["mh_sampler"].wait(300) == 0, nodes.log("mh_sampler")
    decoded = [c.decode_result(m) for m in list(results)]
    aborted = [r for r in decoded if r.status == "aborted"]
    assert aborted and all(r.reason == "policy_timeout" for r in aborted)
    s = json.loads((run / "summary.json").read_text())
    # each abort was either re-run or dropped while the killed policy's ghost was still in the graph
    assert (
        s["counters"].get("episodes_aborted", 0) + s["counters"].get("dropped.graph_conflict", 0)
        >= 1
    )
    with open(run / "episodes.csv") as fh:
        rows = {(int(r["seed"]), r["role"]): r for r in csv.DictReader(fh)}
    for r in aborted:  # re-run, and scored with the re-run's full return
        if r.role not in ("proposal", "current"):
            continue
        rerun = [x for x in decoded if x.episode_id == r.episode_id and x.status == "completed"]
        assert len(rerun) == 1 and rerun[0].attempt > r.attempt
        assert float(rows[(r.seed, r.role)]["return"]) == rerun[0].episode_return


def test_an_episode_with_too_many_missed_deadlines_is_aborted_and_re_run(nodes, probe, tmp_path):
    """max_deadline_misses: a policy paused mid-episode (SIGSTOP, as a busy computer would)
    misses deadlines; past the limit the rig aborts the episode (deadline_misses) and the
    sampler re-runs it instead of scoring it."""
    import signal
    import time

    run = tmp_path / "run"
    results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
    # real-time priority where the OS grants it: only the pause, not the busy machine, misses
    realtime = {"realtime_priority": 50 if os.geteuid() == 0 else 0}
    rig = {"time_scale": 4.0, "max_deadline_misses": 3, "max_consecutive_misses": 100000}
    nodes.start("rig_emulator", "cartpole_rig_node", {**rig, **realtime})
    nodes.start("snn_policy", "snn_policy_node", realtime)
    infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
    probe.wait_for(lambda: infos, what="the plant (so the probe hears every result)")
    params = {"seed": 4, "episodes": 30, "test_episodes": 2, "validation": False}
    nodes.start("mh_sampler", "mh_sampler_node", {**params, "output_dir": str(run)})
    probe.wait_for(lambda: len(results) >= 2, timeout=120, what="training under way")
    policy, sampler = nodes.procs["snn_policy"], nodes.procs["mh_sampler"]

    def aborts():
        return [m for m in list(results) if c.decode_result(m).status == "aborted"]

    for _ in range(20):  # a pause that falls mid-episode (not between two) aborts it
        if aborts() or sampler.poll() is not None:
            break
        policy.send_signal(signal.SIGSTOP)  # 0.1 s of wall time: 20 periods at time_scale 4
        time.sleep(0.1)
        policy.send_signal(signal.SIGCONT)
        time.sleep(0.4)
    assert sampler.wait(300) == 0, nodes.log("mh_sampler")
    decoded = [c.decode_result(m) for m in list(results)]
    aborted = [r for r in decoded if r.status == "aborted"]
    assert aborted and all(r.reason == "deadline_misses" for r in aborted), aborted
    assert all(r.deadline_misses == 4 for r in aborted)  # one past the limit
    s = json.loads((run / "summary.json").read_text())
    assert s["counters"]["episodes_aborted.deadline_misses"] == len(aborted)
    for r in aborted:  # each was run again under the next attempt
        assert any(x.episode_id == r.episode_id and x.attempt > r.attempt for x in decoded)
