"""Episode runner: one Gymnasium environment, one episode at a time, step by step.

Plain Python/numpy (no ROS).  The bridge node drives it from messages; the in-process
path and the tests drive it from a function.  Return definition (shared by every plant):
the undiscounted sum of the rewards of every step until `terminated` or `truncated`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class EnvSpecError(ValueError):
    """The environment id is unknown or its spaces are not what the SNN policy can drive."""


def make_env(env_id: str):
    """gym.make(env_id), checking for a Box observation and a Discrete action space."""
    import gymnasium as gym
    from gymnasium import spaces

    try:
        env = gym.make(env_id)
    except Exception as exc:  # gymnasium raises several error types for bad ids
        raise EnvSpecError(f"cannot create Gymnasium environment {env_id!r}: {exc}") from exc
    if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise EnvSpecError(f"{env_id}: observation space must be a 1-D Box, got {env.observation_space}")
    if not isinstance(env.action_space, spaces.Discrete):
        env.close()
        raise EnvSpecError(f"{env_id}: action space must be Discrete, got {env.action_space}")
    return env


def env_info(env, env_id: str) -> dict:
    """What a plant announces about itself (obs/action sizes, limits, solve threshold)."""
    spec = env.spec
    threshold = spec.reward_threshold if spec is not None else None
    return {
        "env_id": env_id,
        "obs_dim": int(env.observation_space.shape[0]),
        "n_actions": int(env.action_space.n),
        "max_episode_steps": int(spec.max_episode_steps) if spec and spec.max_episode_steps else None,
        "reward_threshold": float(threshold) if threshold is not None else None,
        "seedable": True,
    }


@dataclass
class StepOutcome:
    obs: np.ndarray
    reward: float
    done: bool


@dataclass
class EpisodeOutcome:
    seed: int
    episode_return: float
    steps: int
    terminated: bool
    truncated: bool


class EpisodeRunner:
    """Runs episodes of one environment; `begin(seed)`, then `step(action)` until done."""

    def __init__(self, env_id: str):
        self.env_id = env_id
        self.env = make_env(env_id)
        self.info = env_info(self.env, env_id)
        self.n_actions = self.info["n_actions"]
        self.seed = None
        self.obs = None
        self.episode_return = 0.0
        self.steps = 0
        self.terminated = self.truncated = False
        self.active = False

    def begin(self, seed: int) -> np.ndarray:
        self.obs, _ = self.env.reset(seed=int(seed))
        self.seed = int(seed)
        self.episode_return, self.steps = 0.0, 0
        self.terminated = self.truncated = False
        self.active = True
        return self.obs

    def step(self, action: int) -> StepOutcome:
        if not self.active:
            raise RuntimeError("no episode running")
        if not (0 <= int(action) < self.n_actions):
            raise ValueError(f"action {action} outside [0, {self.n_actions})")
        self.obs, reward, self.terminated, self.truncated, _ = self.env.step(int(action))
        self.episode_return += float(reward)
        self.steps += 1
        done = bool(self.terminated or self.truncated)
        if done:
            self.active = False
        return StepOutcome(self.obs, float(reward), done)

    def outcome(self) -> EpisodeOutcome:
        return EpisodeOutcome(self.seed, self.episode_return, self.steps,
                              bool(self.terminated), bool(self.truncated))

    def abandon(self):
        self.active = False

    def close(self):
        self.env.close()


def run_episode(runner: EpisodeRunner, act, seed: int) -> EpisodeOutcome:
    """Run one whole episode with act(obs) -> action; the in-process counterpart of the bridge."""
    obs = runner.begin(seed)
    while True:
        out = runner.step(act(obs))
        if out.done:
            return runner.outcome()
        obs = out.obs
