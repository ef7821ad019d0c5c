"""Deploying a trained controller (`make evaluate`, tools/evaluate_graph.py): snn_policy runs
a run folder's best_params.json (params_file), the evaluator node scores it on the test
seeds through each plant and writes evaluation.json; a network that does not fit the plant,
or a file that cannot be run, is refused with exit code 2 and its reason on one line."""

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import launcher

from snn_mh_core import best_params
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.inprocess import main as train_inprocess
from snn_mh_core.seeds import TEST_SEED_BASE, seeds_for_test
from snn_mh_launch import graph

LAUNCHER = launcher("evaluate")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two tiny in-process runs: a weak CartPole controller (short episodes: the rig tests
    stay quick and see falls) and an Acrobot one (the wrong network for a cart-pole)."""
    base = tmp_path_factory.mktemp("trained")
    for env_id, seed, budget, extra in (
        ("CartPole-v1", 1, 8, ["test_episodes:=8"]),
        ("Acrobot-v1", 0, 2, ["test_episodes:=1", "validation:=false"]),
    ):
        out = base / env_id
        args = ["--env", env_id, "--seed", str(seed), "--episodes", str(budget), "--out", str(out)]
        assert train_inprocess(args + extra) == 0
    return base


def copy_run(trained, env_id, tmp_path):
    return shutil.copytree(trained / env_id, tmp_path / "run")


def launch(run, domain_id, *args, timeout=120):
    cmd = [*LAUNCHER, "--run", str(run), "--domain-id", str(domain_id), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def in_process_returns(params_file, env_id, seeds):
    """The same network on the same seeds with no ROS at all (snn_mh_core's evaluator)."""
    net = best_params.load_best_params(params_file)
    evaluator = BatchEvaluator(
        env_id,
        1,
        net.sim_steps,
        net.input_scale,
        net.device,
        hidden_neurons=net.shape.hidden_neurons,
        hidden_skip=net.shape.hidden_skip,
    )
    jobs = [type("Job", (), {"theta": net.theta_array, "seed": s})() for s in seeds]
    returns = {}
    try:
        evaluator.run(jobs, lambda job, ret, _steps: returns.__setitem__(job.seed, ret))
    finally:
        evaluator.close()
    return [returns[s] for s in seeds]


def test_evaluate_on_gym_is_the_in_process_evaluation(trained, tmp_path, domain_id):
    """Default episode count (the run's test_episodes, 8), batched bridge: the returns are
    those of the same theta on the same test seeds in-process, value for value, and so
    repeat the run's own test."""
    run = copy_run(trained, "CartPole-v1", tmp_path)
    proc = launch(run, domain_id)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    ev = json.loads((run / "evaluation.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    assert (ev["plant"], ev["env_id"], ev["mode"], ev["episodes"]) == (
        "gym_bridge",
        "CartPole-v1",
        "episodes",
        8,
    )
    assert ev["plant_info"]["batch_size"] == 8  # all eight in one state message
    ref = in_process_returns(run / "best_params.json", "CartPole-v1", seeds_for_test(8))
    assert ev["returns"] == ref
    assert (ev["mean"], ev["std"], ev["min"]) == (
        float(np.mean(ref)),
        float(np.std(ref)),
        float(np.min(ref)),
    )
    assert ev["mean"] == summary["test_mean_return"]  # the run's test, repeated on the graph
    assert ev["failures"] == sum(r < 475.0 for r in ref) and ev["deadline_misses"] == 0
    assert ev["steps"] == sum(ref) and ev["terminated"] + ev["truncated"] == 8
    assert ev["seeds"]["first"] == TEST_SEED_BASE and ev["seeds"]["last"] == TEST_SEED_BASE + 7
    assert ev["seeds"]["seeded"] and ev["counters"]["dropped.total"] == 0
    assert ev["proposal_id"] == json.loads((run / "best_params.json").read_text())["proposal_id"]
    assert (run / "evaluation.png").read_bytes()[:8] == PNG_MAGIC
    assert f"8 episodes, mean {ev['mean']:.1f}" in proc.stdout
    policy_log = (run / "logs" / "evaluate-gym" / "snn_policy.log").read_text()
    assert "deploying" in policy_log and "dropped input" not in policy_log


def test_a_network_with_the_skip_path_deploys_as_it_was_trained(tmp_path, domain_id):
    """A run trained with hidden_neurons:=4 hidden_skip:=true: snn_policy takes its hidden layer
    and skip path from the file (whatever its own parameters say), and the evaluation's
    returns are the in-process ones, value for value."""
    run = tmp_path / "skip"
    args = ["--seed", "3", "--episodes", "8", "--out", str(run), "test_episodes:=4"]
    assert train_inprocess([*args, "hidden_neurons:=4", "hidden_skip:=true"]) == 0
    proc = launch(run, domain_id, "--episodes", "4")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    ev = json.loads((run / "evaluation.json").read_text())
    assert ev["returns"] == in_process_returns(
        run / "best_params.json", "CartPole-v1", seeds_for_test(4)
    )
    policy_log = (run / "logs" / "evaluate-gym" / "snn_policy.log").read_text()
    assert "4 hidden, a skip path, 2 actions" in policy_log
    assert "hidden_neurons=0, hidden_skip=False unused" in policy_log


def test_evaluate_on_the_rig_emulator(trained, tmp_path, domain_id):
    """Two episodes on the rig; the evaluator is given no file here: it evaluates the network
    that the deployed policy announces (its layout's `deployed` entry)."""
    run = copy_run(trained, "CartPole-v1", tmp_path)
    proc = launch(
        run,
        domain_id,
        *("--plant", "emulator", "--episodes", "2", "--plant-param", "time_scale:=2"),
        *("--evaluator-param", "params_file:=''"),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "network: the one the policy deploys" in proc.stderr
    ev = json.loads((run / "evaluation.json").read_text())
    assert Path(ev["params_file"]).resolve() == (run / "best_params.json").resolve()
    assert (ev["plant"], ev["env_id"], ev["episodes"]) == ("cartpole_rig", "CartPole-v1", 2)
    assert (
        ev["plant_info"]["timing"] == "realtime" and ev["plant_info"]["details"]["time_scale"] == 2
    )
    assert not ev["seeds"]["seeded"] and ev["counters"]["unseeded_episodes"] == 2
    # +1 per control period: the returns are the episode lengths, in plant time T = 0.02 s each
    assert ev["steps"] == sum(ev["returns"]) and all(1 <= r <= 500 for r in ev["returns"])
    assert ev["plant_time_s"] == pytest.approx(ev["steps"] * 0.02)
    # the mean's 95 % interval from the rig's announced return bounds [0, 500]
    interval = ev["mean_interval"]
    assert 0.0 <= interval["low"] <= ev["mean"] <= interval["high"] <= 500.0
    assert ev["deadline_misses"] == ev["counters"]["plant_deadline_misses"] >= 0
    assert 0 <= ev["failures"] <= 2 and (run / "evaluation.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("plant", ["gym", "emulator"])
def test_a_hold_lifts_the_episode_limit_and_reports_falls_and_mtbf(
    trained, tmp_path, domain_id, plant
):
    """--hold-s: the plant's episodes last up to hold_s of plant time; evaluation.json's hold
    is snn_mh_core.hold's figure of them (on gym_bridge: the in-process hold, value for
    value), and the console line names it."""
    from snn_mh_core.batches import make_batch
    from snn_mh_core.hold import run_hold

    run = copy_run(trained, "CartPole-v1", tmp_path)
    args = ["--hold-s", "12", "--episodes", "3"]
    if plant == "emulator":
        args += ["--plant", "emulator", "--plant-param", "time_scale:=4"]
    proc = launch(run, domain_id, *args)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    ev = json.loads((run / "evaluation.json").read_text())
    hold = ev["hold"]
    assert ev["plant_info"]["max_episode_steps"] == 600 == hold["hold_steps"]
    assert hold["episodes"] == 3 and hold["hold_s"] == pytest.approx(12.0)
    assert hold["steps"] == [int(r) for r in ev["returns"]]  # +1 per step: returns are lengths
    assert hold["falls"] == ev["terminated"] and hold["held"] == ev["truncated"]
    assert hold["plant_time_s"] == pytest.approx(ev["plant_time_s"])
    if hold["falls"]:
        assert hold["mtbf_s"] == pytest.approx(hold["plant_time_s"] / hold["falls"])
    if plant == "gym":
        net = best_params.load_best_params(run / "best_params.json")
        envs = make_batch("CartPole-v1", 3, max_episode_steps=600)
        ref = run_hold(net.theta_array, envs, seeds_for_test(3))
        assert {k: hold[k] for k in ref} == ref
    assert f"{hold['falls']} falls in" in proc.stdout and "MTBF" in proc.stdout
    bad = launch(run, domain_id, "--hold-s", "12", "--plant-param", "max_episode_steps:=500")
    assert bad.returncode == 2 and "max_episode_steps:=600" in bad.stderr, bad.stderr[-2000:]


def test_episodes_0_balances_on_the_rig_until_ctrl_c(trained, tmp_path, domain_id):
    """--episodes 0: episodes follow one another until SIGINT; the evaluator is stopped first
    and reports uptime (plant and wall time), episodes, falls and mean steps; exit 0."""
    run = copy_run(trained, "CartPole-v1", tmp_path)
    err = tmp_path / "launcher.err"
    cmd = [*LAUNCHER, "--run", str(run), "--domain-id", str(domain_id), "--plant", "emulator"]
    cmd += ["--episodes", "0", "--plant-param", "time_scale:=2"]
    with open(err, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=fh, text=True)
    try:
        deadline = time.monotonic() + 60
        while "episodes 1:" not in err.read_text():  # the first episode has ended
            assert proc.poll() is None and time.monotonic() < deadline, err.read_text()[-3000:]
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout + err.read_text()[-3000:]
    ev = json.loads((run / "evaluation.json").read_text())
    assert ev["mode"] == "continuous" and ev["stopped_by"] == "signal" and ev["episodes"] >= 1
    assert ev["falls"] == ev["terminated"] <= ev["episodes"]
    assert ev["mean_steps"] == pytest.approx(ev["steps"] / ev["episodes"])
    up = ev["uptime"]
    assert up["steps"] == ev["steps"] + ev["unfinished_steps"] and up["wall_s"] > 1.0
    assert up["plant_s"] == pytest.approx(up["steps"] * 0.02)
    assert f"{ev['falls']} falls" in stdout and "[evaluate] wrote" in stdout
    assert "Traceback" not in stdout + err.read_text()


def test_a_network_that_does_not_fit_the_plant_is_refused(trained, tmp_path, domain_id):
    """An Acrobot network on a CartPole plant: exit 2, the reason on one line, no report."""
    run = copy_run(trained, "Acrobot-v1", tmp_path)
    proc = launch(run, domain_id, "--plant-param", "env_id:=CartPole-v1")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2 and "Traceback" not in out, out[-3000:]
    reason = (
        "holds a network for Acrobot-v1 (6 observations, 3 actions), but plant gym_bridge "
        "runs CartPole-v1 (4 observations, 2 actions)"
    )
    assert any(reason in line for line in out.splitlines()), out[-3000:]
    assert not (run / "evaluation.json").exists()


def test_a_file_that_cannot_be_deployed_is_one_line(trained, tmp_path, domain_id):
    """No file, a half-edited file: the launcher refuses before any node starts; the policy
    node refuses the same file itself (exit 2, `params_file: ...`)."""
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = launch(empty, domain_id)
    reason, code = proc.stderr.strip().splitlines()  # the reason, then the exit code's meaning
    assert proc.returncode == 2 and code.startswith("[evaluate] exit code 2: configuration"), code
    assert "cannot read" in reason and "No such file" in reason
    run = copy_run(trained, "CartPole-v1", tmp_path)
    params = json.loads((run / "best_params.json").read_text())
    params["theta"][0] += 1.0  # theta edited, values not: which one is the network?
    (run / "best_params.json").write_text(json.dumps(params))
    proc = launch(run, domain_id)
    reason, code = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and code.startswith("[evaluate] exit code 2: configuration"), code
    assert "values.W_in does not follow from theta" in reason
    env = graph.workspace_env(domain_id)
    policy = subprocess.run(
        [
            str(graph.resolve_executable("snn_policy", "snn_policy_node", env)),
            "--ros-args",
            "-p",
            f"params_file:={run / 'best_params.json'}",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert policy.returncode == 2 and "Traceback" not in policy.stderr, policy.stderr
    assert "params_file:" in policy.stderr and "does not follow from theta" in policy.stderr


def test_the_checks_name_what_differs(trained):
    """The core's checks, without a graph: sizes, task, and a policy run with other settings."""
    net = best_params.load_best_params(trained / "CartPole-v1" / "best_params.json")
    plant = {"plant": "p", "env_id": "CartPole-v1", "obs_dim": 4, "n_actions": 2}
    assert best_params.check_against(net, plant) is None
    assert "trained on CartPole-v1, but plant p runs CartPole-v2" in best_params.check_against(
        net, {**plant, "env_id": "CartPole-v2"}
    )
    layout = {**net.shape.layout(), "settings": {**net.settings(), "max_episodes": 16}}
    assert best_params.check_layout(net, layout) is None
    other = {**layout, "settings": {**layout["settings"], "sim_steps": 16}}
    assert "start snn_policy with params_file" in best_params.check_layout(net, other)
    wrong = {**layout, "deployed": {"theta": [0.0] * net.shape.n_params}}
    assert "deploys another network" in best_params.check_layout(net, wrong)
    assert best_params.from_layout({**layout, "deployed": net.announcement()}).theta == net.theta
