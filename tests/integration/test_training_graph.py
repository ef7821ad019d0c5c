"""End-to-end training through the three node processes over DDS on loopback."""

import csv
import json
import re
import subprocess

import pytest
from conftest import assert_true_chain, launcher

from snn_mh_bag.report import reeval
from snn_mh_core.config import TrainConfig
from snn_mh_core.inprocess import train_inprocess
from snn_mh_core.randomization import PROFILES
from snn_mh_core.run_folder import EPISODE_COLUMNS, RUN_FILES, budget_line
from snn_mh_core.seeds import seeds_for_test
from snn_mh_core.task_defaults import input_scale_for
from snn_mh_launch import graph

SUMMARY_KEYS = (
    "env_id",
    "seed",
    "episodes",
    "iterations",
    "acceptance_rate",
    "best_episode_return",
    "plant_episodes",
    "plant_steps",
    "plant_episodes_to_solve",
    "training_episodes_to_solve",
    "episodes_at_solve",
    "validation",
    "test_episodes",
    "test_mean_return",
    "test_std_return",
    "test_seeds",
    "solved",
    "n_neurons",
    "n_params",
    "wall_time_s",
    "transport",
    "config",
)


def train(
    tmp_path, domain_id, env_id, seed, episodes, *sampler_params, batch=1, timeout=420, extra=()
):
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--env",
        env_id,
        "--seed",
        str(seed),
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--batch",
        str(batch),
        *extra,
    ]
    for p in sampler_params:
        cmd += ["--sampler-param", p]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"run folder: {out}" in proc.stdout
    (tmp_path / "console.txt").write_text(proc.stdout + proc.stderr)  # what `make train` shows
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    # the console's last line says what the plant paid and what the untouched test says
    assert proc.stdout.strip().splitlines()[-1] == f"[train] {budget_line(summary)}"
    return out, summary, rows


def assert_every_plant_episode_counted(out, s, rows):
    with open(out / "validation.csv") as fh:
        validation = list(csv.DictReader(fh))
    e, steps = s["plant_episodes"], s["plant_steps"]
    assert (e["training"], e["validation"], e["test"]) == (
        len(rows),
        len(validation),
        s["test_episodes"],
    )
    assert e["total"] == e["training"] + e["validation"] + e["test"]
    assert steps["training"] == sum(int(r["steps"]) for r in rows)
    assert steps["validation"] == sum(int(v["steps"]) for v in validation)
    assert steps["total"] == steps["training"] + steps["validation"] + steps["test"]
    if s["validated"]:
        at = s["episodes_at_solve"]
        assert s["plant_episodes_to_solve"] == at["training"] + at["validation"]
        assert validation[at["validation"] - 1]["verdict"] == "pass"
    return validation


def test_cartpole_solves_over_ros_and_matches_in_process_chain(tmp_path, domain_id):
    # the default config but for 20 test episodes (not 100) on a seed that validates early
    # (50 plant episodes): the chain of any batch size
    out, s, rows = train(tmp_path, domain_id, "CartPole-v1", 2, 400, "test_episodes:=20", batch=8)
    for key in SUMMARY_KEYS:
        assert key in s, key
    assert (
        s["transport"] == "ros2"
        and s["env_id"] == "CartPole-v1"
        and (s["n_neurons"], s["n_params"]) == (6, 16)
    )
    assert s["solved"] is True and s["test_mean_return"] >= 475 and s["test_episodes"] == 20
    assert 0 < s["training_episodes_to_solve"] <= s["episodes"] == len(rows)
    assert list(rows[0].keys()) == list(EPISODE_COLUMNS)
    assert s["counters"]["dropped.total"] == 0
    # the console shows the sampler's progress lines while it trains (every 2 to 10 s)
    progress = re.findall(
        r"progress: (\w+) \| (\d+)/400 episodes", (tmp_path / "console.txt").read_text()
    )
    assert progress and {phase for phase, _ in progress} <= {"training", "validation", "test"}
    assert [int(n) for _, n in progress] == sorted(int(n) for _, n in progress)
    validation = assert_every_plant_episode_counted(out, s, rows)
    # test figures are reproducible from best_params.json alone
    heldout = reeval(out / "best_params.json", seeds_for_test(s["test_episodes"]))
    assert heldout["mean"] == pytest.approx(s["test_mean_return"]) and heldout[
        "std"
    ] == pytest.approx(s["test_std_return"])
    # the ROS graph ran exactly the chain the in-process core runs with the same seed and config
    ref = train_inprocess("CartPole-v1", 2, TrainConfig.from_flat(s["config"]))
    assert [
        (int(r["episode"]), r["role"], int(r["seed"]), float(r["return"]), r["accepted"])
        for r in rows
    ] == [(r.episode, r.role, r.seed, r.episode_return, str(int(r.accepted))) for r in ref.rows]
    assert ref.episodes_to_solve == s["training_episodes_to_solve"]
    assert ref.plant_episodes_to_solve == s["plant_episodes_to_solve"]
    assert [(int(v["seed"]), float(v["return"]), v["verdict"]) for v in validation] == [
        (v.seed, v.episode_return, v.verdict) for _, v in ref.validation_rows
    ]
    # TRANSPORT=inprocess: the installed train_inprocess writes the same run folder, at any batch
    # size
    env = graph.workspace_env(domain_id)
    inproc = tmp_path / "inprocess"
    exe = graph.resolve_executable("snn_mh_core", "train_inprocess", env)
    done = subprocess.run(
        [
            str(exe),
            "--env",
            "CartPole-v1",
            "--seed",
            "2",
            "--episodes",
            "400",
            "--out",
            str(inproc),
            "--batch-size",
            "64",
            "test_episodes:=20",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (inproc / "episodes.csv").read_bytes() == (out / "episodes.csv").read_bytes()
    si = json.loads((inproc / "summary.json").read_text())
    assert si["transport"] == "inprocess" and si["config"]["batch_size"] == 64
    assert (
        si["counters"]["env_steps"] == s["counters"]["env_steps"]
    )  # every env step counted, any batch
    for key in (
        "episodes",
        "iterations",
        "acceptance_rate",
        "test_mean_return",
        "test_std_return",
        "plant_episodes",
        "plant_episodes_to_solve",
        "training_episodes_to_solve",
        "best_proposal_id",
        "solved",
        "plant_time_s",
        "test_mean_interval",
    ):
        assert si[key] == s[key], key
    assert s["plant_time_s"]["total"] == pytest.approx(s["plant_steps"]["total"] * 0.02)
    assert s["test_mean_interval"]["low"] <= s["test_mean_return"]
    ros_best, inproc_best = (
        json.loads((d / "best_params.json").read_text()) for d in (out, inproc)
    )
    assert inproc_best["theta"] == ros_best["theta"]
    # both took the task's input_scale from one table (the policy node from plant/info's env);
    # the node adds its own max_episodes
    assert {k: ros_best["settings"][k] for k in inproc_best["settings"]} == inproc_best["settings"]
    assert ros_best["settings"]["input_scale"] == input_scale_for("CartPole-v1")


def test_a_randomised_run_is_the_same_chain_over_ros_in_process_and_bag(tmp_path, domain_id):
    """The hold profile (initial states off-centre, a truncation and an angle penalty) and
    overrides, via -p: the graph's chain is the in-process one, and its bag replays it."""
    from snn_mh_bag import bag_run
    from snn_mh_core.inprocess import main as train_inprocess_main

    spec = "rig_hold:force_n=8..12,actuation_delay_s=0..0.025,truncation_penalty=20"
    out, s, rows = train(
        tmp_path,
        domain_id,
        "CartPole-v1",
        5,
        40,
        "test_episodes:=16",
        batch=16,
        extra=("--record-steps", "0", "--randomize", spec),
    )
    randomization = s["config"]["plant"]["details"]["randomization"]
    assert randomization["randomize"] == spec and randomization["force_n"] == [8.0, 12.0]
    assert randomization["initial_x_m"] == [-1.0, 1.0]
    assert randomization["truncation_penalty"] == 20.0
    assert randomization["angle_penalty"] == PROFILES["rig_hold"].angle_penalty > 0
    assert_true_chain(out)  # train_inprocess with the recorded randomisation, B = 1
    assert_every_plant_episode_counted(out, s, rows)
    run = bag_run.load(out / "bag")
    assert [(r.episode, r.episode_return) for r in run.rows] == [
        (int(r["episode"]), float(r["return"])) for r in rows
    ]
    rebuilt = bag_run.summary(run)
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == s[key], key
    # the in-process command with the same spec writes the same run folder, plant time included
    inproc = tmp_path / "inprocess"
    args = ["--seed", "5", "--episodes", "40", "--out", str(inproc), "--batch-size", "16"]
    assert train_inprocess_main([*args, "--randomize", spec, "test_episodes:=16"]) == 0
    assert (inproc / "episodes.csv").read_bytes() == (out / "episodes.csv").read_bytes()
    si = json.loads((inproc / "summary.json").read_text())
    assert si["config"]["plant"]["details"] == s["config"]["plant"]["details"]
    for key in ("plant_steps", "plant_time_s", "test_mean_return", "test_mean_interval"):
        assert si[key] == s[key], key
    # and it is not the plain CartPole-v1 chain (its first iteration: the same seeds and theta)
    first = {**s["config"], "episodes": 2, "test_episodes": 0}
    plain = train_inprocess("CartPole-v1", 5, TrainConfig.from_flat(first))
    assert [r.episode_return for r in plain.rows] != [float(r["return"]) for r in rows[:2]]


@pytest.mark.parametrize("skip", [False, True])
def test_a_hidden_layer_on_an_emulated_chip_is_the_same_chain_over_ros_and_in_process(
    tmp_path, domain_id, skip
):
    """hidden_neurons:=4 (snn_policy's parameter; and hidden_skip:=true, its skip path) on a
    non-ideal chip, 16 episodes per state message, a per-block step and prior (the sampler's
    proposal_scales, prior_scales; W_skip's too, and W_in's per input): the graph's chain,
    best_params.json and test are the in-process ones."""
    from snn_mh_core.lif import DeviceModel

    chip = ("weight_bits:=6", "mismatch_std:=0.1", "membrane_noise_std:=0.05", "device_seed:=2")
    extra = ["--record", "0"]
    for p in ("hidden_neurons:=4", *(["hidden_skip:=true"] if skip else []), *chip):
        extra += ["--policy-param", p]
    steps = "W_in=0.5, W_out=0.5" + (", W_skip=0.5" if skip else "")
    out, s, rows = train(
        tmp_path,
        domain_id,
        "CartPole-v1",
        4,
        40,
        "test_episodes:=8",
        f"proposal_scales:=[{steps}]",
        "prior_scales:=[W_out=2.0, W_in=1/0.5/1/0.5]",  # W_in: a factor per input
        batch=16,
        extra=extra,
    )
    assert s["config"]["proposal_scales"] == steps.split(", ")
    assert (s["hidden_neurons"], s["hidden_skip"], s["n_neurons"], s["n_params"]) == (
        4,
        skip,
        10,
        4 * 4 + 2 * 4 + 4 + 8 + 4 + (2 * 4 if skip else 0),
    )
    best = json.loads((out / "best_params.json").read_text())
    kind = "snn_policy/lif-2layer-skip/v1" if skip else "snn_policy/lif-2layer/v1"
    assert best["layout"]["kind"] == kind and "W_out" in best["values"]
    assert ("W_skip" in best["values"]) == skip
    device = s["config"]["policy_settings"]["device"]
    ref = train_inprocess(
        "CartPole-v1",
        4,
        TrainConfig.from_flat(s["config"]),
        device=DeviceModel(**device),
        hidden_neurons=4,
        hidden_skip=skip,
    )
    assert [(int(r["episode"]), r["role"], float(r["return"])) for r in rows] == [
        (r.episode, r.role, r.episode_return) for r in ref.rows
    ]
    assert s["test_mean_return"] == ref.final_eval["mean"]
    assert_every_plant_episode_counted(out, s, rows)
    unscaled = train_inprocess(
        "CartPole-v1",
        4,
        TrainConfig.from_flat({**s["config"], "proposal_scales": [], "prior_scales": []}),
        device=DeviceModel(**device),
        hidden_neurons=4,
        hidden_skip=skip,
    )
    assert [r.episode_return for r in unscaled.rows] != [r.episode_return for r in ref.rows]


def test_acrobot_improves_on_initial_parameters(tmp_path, domain_id):
    out, s, rows = train(
        tmp_path,
        domain_id,
        "Acrobot-v1",
        0,
        80,
        "test_episodes:=20",
        "stop_when_solved:=false",
        "validation:=false",  # no checks: this test is about learning over ROS
        batch=4,
    )
    assert (s["n_neurons"], s["n_params"]) == (9, 33) and s["episodes"] == len(rows)
    e = s["plant_episodes"]
    assert 80 - 2 < e["training"] + e["validation"] <= 80  # the budget counts both
    assert_every_plant_episode_counted(out, s, rows)
    assert s["initial_return"] == -500.0
    assert s["best_score"] >= s["initial_return"] + 200  # the best sample's training mean
    assert s["test_mean_return"] > s["initial_return"] + 200  # and it holds on the test seeds
    assert s["test_episodes"] == 20


def test_emulated_device_warm_started_runs_the_same_over_ros_in_process_and_bag(
    tmp_path, domain_id
):
    """Chip-in-the-loop training warm-started from an ideal run (INIT=, the sampler's
    init_from): the graph's chain is the in-process one, and its bag replays it."""
    from snn_mh_bag import bag_run
    from snn_mh_core.inprocess import main as train_inprocess_main
    from snn_mh_core.lif import DeviceModel
    from snn_mh_core.warm_start import from_run_config

    source = tmp_path / "source"  # ideal, adapted scale: 16 episodes in one process
    assert (
        train_inprocess_main(
            ["--out", str(source), "--seed", "2", "--episodes", "16", "--batch-size", "16"]
            + ["test_episodes:=2", "adaptation:=scale"]
        )
        == 0
    )
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--seed",
        "3",
        "--episodes",
        "20",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--batch",
        "16",
        "--record-steps",
        "0",
        "--sampler-param",
        "test_episodes:=4",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
        "--sampler-param",
        f"init_from:={source}",
    ]
    for p in ("weight_bits:=6", "mismatch_std:=0.2", "membrane_noise_std:=0.05", "device_seed:=4"):
        cmd += ["--policy-param", p]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    device = s["config"]["policy_settings"]["device"]
    assert device == {
        "weight_bits": 6,
        "mismatch_std": 0.2,
        "membrane_noise_std": 0.05,
        "device_seed": 4,
    }
    src = json.loads((source / "summary.json").read_text())
    assert s["init"]["run"] == str(source) and s["init"]["plant_episodes"] == src["plant_episodes"]
    assert f"[train] warm-started from {source}" in proc.stdout
    ref = train_inprocess(
        "CartPole-v1",
        3,
        TrainConfig.from_flat(s["config"]),
        device=DeviceModel(**device),
        init=from_run_config(s["config"]),
    )
    with open(out / "episodes.csv") as fh:
        rows = [(int(r["episode"]), float(r["return"])) for r in csv.DictReader(fh)]
    assert rows == [(r.episode, r.episode_return) for r in ref.rows]
    assert json.loads((out / "best_params.json").read_text())["settings"]["device"] == device
    # the first current sample is the source's theta, and the bag rebuilds the run
    theta = json.loads((source / "best_params.json").read_text())["theta"]
    run = bag_run.load(out / "bag")
    assert [(r.episode, r.episode_return) for r in run.rows] == rows
    rebuilt = bag_run.summary(run)
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == s[key], key
    first_current = next(r for _, r in sorted(run.requests.items()) if r.role == "current")
    assert list(first_current.theta) == theta and first_current.proposal_id == 0
