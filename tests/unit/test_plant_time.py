"""Plant time and the test's confidence interval in the run folder: the control period of a
Gymnasium env (snn_mh_core.episode_runner.control_period_of, the one rule gym_bridge and the
in-process mode announce), summary.json's plant_time_s and test_mean_interval, and the
console's last line (run_folder.budget_line)."""

import json

import gymnasium as gym
import pytest

from snn_mh_core.batches import make_batch
from snn_mh_core.episode_runner import (
    GymBatch,
    control_period_of,
    env_info,
    make_env,
)
from snn_mh_core.randomization import PROFILES
from snn_mh_core.run_folder import NO_PLANT_TIME, budget_line


class NoClockEnv(gym.Env):
    """An env that says nothing about its time step."""

    metadata = {}
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Discrete(2)


@pytest.mark.parametrize(
    "env_id, period",
    [
        ("CartPole-v1", 0.02),  # tau
        ("Acrobot-v1", 0.2),  # dt (its render_fps, 15, is not its step)
        ("Pendulum-v1", 0.05),  # dt
        ("MountainCar-v0", 1 / 30),  # neither: 1 / render_fps
    ],
)
def test_the_control_period_is_the_envs_own_step(env_id, period):
    env = gym.make(env_id)
    assert control_period_of(env) == pytest.approx(period)
    env.close()
    if env_id != "Pendulum-v1":  # (continuous actions: no plant of this project)
        env = make_env(env_id)
        assert env_info(env, env_id)["control_period_s"] == pytest.approx(period)
        env.close()


def test_an_env_without_a_clock_has_no_control_period():
    assert control_period_of(NoClockEnv()) is None


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_the_numpy_batches_announce_what_gymnasium_does(env_id):
    numpy_batch, gym_batch = make_batch(env_id, 8), GymBatch(env_id, 1)
    assert type(numpy_batch) is not GymBatch
    assert numpy_batch.info == gym_batch.info  # control_period_s included
    gym_batch.close()
    randomized = make_batch("CartPole-v1", 2, randomization=PROFILES["rig"])
    assert randomized.info["control_period_s"] == 0.02


def test_the_in_process_summary_has_plant_time_and_the_test_interval(tmp_path, capsys):
    from snn_mh_core.inprocess import main

    out = tmp_path / "run"
    args = ["--seed", "1", "--episodes", "12", "--out", str(out), "test_episodes:=6"]
    assert main([*args, "--randomize", "rig"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["plant"]["control_period_s"] == 0.02
    assert s["validation"]["candidate_bar"] == 480.0  # 475 + 0.2 * (500 - 475)
    steps, time_s = s["plant_steps"], s["plant_time_s"]
    assert set(time_s) == {"training", "validation", "test", "total"}
    for role, n in steps.items():
        assert time_s[role] == pytest.approx(n * 0.02), role
    assert time_s["test"] > 0 and s["plant_time_note"] is None
    interval = s["test_mean_interval"]
    assert interval["level"] == 0.95 and "betting" in interval["rule"]
    assert 0.0 <= interval["low"] <= s["test_mean_return"] <= interval["high"] <= 500.0
    assert interval["high"] - interval["low"] < 500.0  # 6 episodes already say something
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"[train] {budget_line(s)}"
    assert f"95 % CI [{interval['low']:.1f}, {interval['high']:.1f}]" in last
    assert f"in {time_s['test']:.0f} s of plant time" in last


def summary_of(**change) -> dict:
    """A finished run's summary.json fields that the last line reads."""
    summary = {
        "plant_episodes": {"training": 94, "validation": 32, "test": 100, "total": 226},
        "validated": True,
        "episodes_at_solve": {"training": 94, "validation": 32},
        "test_episodes": 100,
        "test_mean_return": 500.0,
        "test_std_return": 0.0,
        "plant_time_s": {"training": 450.0, "validation": 300.0, "test": 1000.0},
        "test_mean_interval": {"level": 0.95, "low": 488.25, "high": 500.0},
    }
    return {**summary, **change}


def test_the_last_line_says_plant_time_and_interval_only_when_known():
    assert budget_line(summary_of()) == (
        "trained in 94 training + 32 validation episodes (12.5 min of plant time); test 500.0 "
        "± 0.0 over 100 episodes, 95 % CI [488.2, 500.0] in 16.7 min of plant time (never used "
        "for a decision)"
    )
    bare = budget_line(summary_of(plant_time_s=None, test_mean_interval=None))
    assert bare == (
        "trained in 94 training + 32 validation episodes; test 500.0 ± 0.0 over 100 episodes "
        "(never used for a decision)"
    )
    # episodes run past the passing check (stop_when_solved false): the plant time is of all
    assert "(12.5 min of plant time, 94 + 40 run in all)" in budget_line(
        summary_of(plant_episodes={"training": 94, "validation": 40, "test": 100, "total": 234})
    )
    unvalidated = budget_line(summary_of(validated=False, episodes_at_solve=None))
    assert unvalidated.startswith(
        "not validated within the budget (94 training + 32 validation episodes, 12.5 min of "
        "plant time); test"
    )
    assert "plant/info" in NO_PLANT_TIME


def test_a_plant_that_missed_deadlines_says_so_in_one_line():
    from snn_mh_core.run_folder import deadline_line

    quiet = {"counters": {"plant_deadline_misses": 0}, "plant_steps": {"total": 1000}}
    assert deadline_line(quiet) is None and deadline_line({}) is None
    busy = {
        "counters": {
            "plant_deadline_misses": 2195,
            "episodes_aborted": 40,
            "episodes_aborted.policy_timeout": 36,
            "episodes_aborted.deadline_misses": 4,
        },
        "plant_steps": {"total": 50000},
    }
    line = deadline_line(busy)
    assert "\n" not in line and "missed 2195 deadlines (4.39% of 50000 scored steps)" in line
    assert "4 for deadline_misses, 36 for policy_timeout" in line
