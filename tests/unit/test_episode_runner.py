"""Episode runner on real Gymnasium environments."""

import numpy as np
import pytest

from snn_mh_core.batches import make_batch
from snn_mh_core.episode_runner import (
    AcrobotBatch,
    EnvSpecError,
    EpisodeRunner,
    run_episode,
)


def test_cartpole_episode_return_is_sum_of_rewards_and_seeded():
    runner = EpisodeRunner("CartPole-v1")
    assert runner.info["obs_dim"] == 4 and runner.info["n_actions"] == 2
    assert runner.info["reward_threshold"] == 475.0 and runner.info["max_episode_steps"] == 500
    a = run_episode(runner, lambda obs: 0, seed=3)
    b = run_episode(runner, lambda obs: 0, seed=3)
    assert a == b and a.terminated and a.episode_return == a.steps  # +1 per step until it falls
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
        runner.step(0)  # no episode begun
    runner.begin(0)
    with pytest.raises(ValueError):
        runner.step(2)
    assert np.all(np.isfinite(runner.obs))


def test_numpy_cartpole_batch_is_gymnasium_bit_for_bit():
    """The vectorised CartPole used for batches gives exactly gymnasium.make('CartPole-v1')'s
    observations, returns, lengths and flags, seed by seed, whatever the batch composition."""
    from snn_mh_core.episode_runner import CartPoleBatch

    rng = np.random.default_rng(11)
    seeds = list(range(900, 940))
    policies = {
        s: rng.integers(0, 2, size=600) if s % 2 else None for s in seeds
    }  # random or balancing

    def act(s, k, obs):
        return int(policies[s][k]) if policies[s] is not None else int(obs[2] + 0.5 * obs[3] > 0)

    runner = EpisodeRunner("CartPole-v1")
    want = {}
    for s in seeds:
        obs, k, trace = runner.begin(s), 0, []
        while True:
            trace.append(np.asarray(obs, dtype=np.float64))
            out = runner.step(act(s, k, obs))
            k += 1
            if out.done:
                want[s] = (trace, runner.outcome())
                break
            obs = out.obs
    batch = CartPoleBatch(8)
    queue, active, traces = list(seeds), {}, {}
    while queue or active:
        for slot in range(8):
            if slot not in active and queue:
                s = queue.pop(0)
                active[slot] = [s, 0, batch.begin(slot, s)]
                traces[s] = []
        slots = sorted(active)
        for slot in slots:
            traces[active[slot][0]].append(active[slot][2])
        obs, done = batch.step(
            slots, [act(active[sl][0], active[sl][1], active[sl][2]) for sl in slots]
        )
        for i, slot in enumerate(slots):
            active[slot][1] += 1
            active[slot][2] = obs[i]
            if done[i]:
                s = active.pop(slot)[0]
                assert batch.outcome(slot) == want[s][1]
                np.testing.assert_array_equal(np.array(traces[s]), np.array(want[s][0]))
    assert set(traces) == set(seeds)


def test_acrobot_batch_is_gymnasiums_acrobot_bit_for_bit():
    import gymnasium as gym

    B, rng = 6, np.random.default_rng(3)
    batch = AcrobotBatch(B)
    envs = [gym.make("Acrobot-v1") for _ in range(B)]
    for i in range(B):
        obs, _ = envs[i].reset(seed=1000 + i)
        np.testing.assert_array_equal(obs.astype(np.float64), batch.begin(i, 1000 + i))
    active, steps = list(range(B)), 0
    while active and steps < 2000:
        actions = rng.integers(0, 3, len(active))
        obs, done = batch.step(active, actions)
        for j, (i, a) in enumerate(zip(active, actions)):
            o, _, term, trunc, _ = envs[i].step(int(a))
            np.testing.assert_array_equal(o.astype(np.float64), obs[j])
            assert bool(term or trunc) == bool(done[j])
            steps += 1
        active = [i for j, i in enumerate(active) if not done[j]]
    assert steps > 500


def test_make_batch_vectorises_cartpole_and_acrobot_only():
    assert type(make_batch("Acrobot-v1", 8)).__name__ == "AcrobotBatch"
    assert type(make_batch("CartPole-v1", 8)).__name__ == "CartPoleBatch"
    assert type(make_batch("MountainCar-v0", 8)).__name__ == "GymBatch"
    assert type(make_batch("Acrobot-v1", 2)).__name__ == "GymBatch"  # below VECTORISED_FROM
