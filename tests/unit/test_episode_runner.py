"""Episode runner on real Gymnasium environments."""
import numpy as np
import pytest

from gym_bridge.episode_runner import EnvSpecError, EpisodeRunner, run_episode


def test_cartpole_episode_return_is_sum_of_rewards_and_seeded():
    runner = EpisodeRunner("CartPole-v1")
    assert runner.info["obs_dim"] == 4 and runner.info["n_actions"] == 2
    assert runner.info["reward_threshold"] == 475.0 and runner.info["max_episode_steps"] == 500
    a = run_episode(runner, lambda obs: 0, seed=3)
    b = run_episode(runner, lambda obs: 0, seed=3)
    assert a == b and a.terminated and a.episode_return == a.steps        # +1 per step until it falls
    balanced = run_episode(runner, lambda obs: int(obs[2] + 0.5 * obs[3] > 0), seed=3)
    assert balanced.steps > a.steps


def test_acrobot_returns_are_negative_and_truncate():
    runner = EpisodeRunner("Acrobot-v1")
    assert (runner.info["obs_dim"], runner.info["n_actions"]) == (6, 3)
    out = run_episode(runner, lambda obs: 1, seed=0)
    assert out.truncated and out.steps == 500 and out.episode_return == -500.0


def test_bad_env_ids_and_actions():
    with pytest.raises(EnvSpecError, match="cannot create"):
        EpisodeRunner("NoSuchEnv-v0")
    with pytest.raises(EnvSpecError, match="Discrete"):
        EpisodeRunner("Pendulum-v1")
    runner = EpisodeRunner("CartPole-v1")
    with pytest.raises(RuntimeError):
        runner.step(0)                                                    # no episode begun
    runner.begin(0)
    with pytest.raises(ValueError):
        runner.step(2)
    assert np.all(np.isfinite(runner.obs))
