"""Episode runner: one Gymnasium environment, one episode at a time, step by step.

Plain Python/numpy (no ROS).  The bridge node drives it from messages; the in-process
path and the tests drive it from a function.  Return definition (shared by every plant):
the undiscounted sum of the rewards of every step until `terminated` or `truncated`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class EnvSpecError(ValueError):
    """The environment id is unknown or its spaces are not what the SNN policy can drive."""


def make_env(env_id: str, max_episode_steps: int | None = None):
    """gym.make(env_id), checking for a Box observation and a Discrete action space;
    `max_episode_steps`: the step limit instead of the env's own (a hold, snn_mh_core.hold)."""
    import gymnasium as gym
    from gymnasium import spaces

    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    try:
        env = gym.make(env_id, **kwargs)
    except Exception as exc:  # gymnasium raises several error types for bad ids
        raise EnvSpecError(f"cannot create Gymnasium environment {env_id!r}: {exc}") from exc
    if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise EnvSpecError(
            f"{env_id}: observation space must be a 1-D Box, got {env.observation_space}"
        )
    if not isinstance(env.action_space, spaces.Discrete):
        env.close()
        raise EnvSpecError(f"{env_id}: action space must be Discrete, got {env.action_space}")
    return env


# Bounds of one episode's return, for the validation check's bounded-mean test: CartPole
# pays +1 per step, Acrobot -1 per step until the goal, both for at most max_episode_steps.
def _return_bounds(env_id: str, max_steps: int | None):
    if max_steps is None:
        return None
    return {"CartPole-v1": [0.0, float(max_steps)], "Acrobot-v1": [-float(max_steps), 0.0]}.get(
        env_id
    )


def control_period_of(env) -> float | None:
    """Plant time per step of a Gymnasium env [s], from the unwrapped env: its integration
    step `tau` (CartPole) or `dt` (Acrobot, Pendulum, MuJoCo), else 1 / metadata["render_fps"]
    (the real-time rate it renders at), else None (unknown: the run reports no plant time)."""
    env = env.unwrapped
    for name in ("tau", "dt"):
        value = getattr(env, name, None)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
            return float(value)
    fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0:
        return 1.0 / float(fps)
    return None


def env_info(env, env_id: str) -> dict:
    """What a plant announces about itself (obs/action sizes, limits, solve threshold, plant
    time per step)."""
    spec = env.spec
    threshold = spec.reward_threshold if spec is not None else None
    return {
        "env_id": env_id,
        "obs_dim": int(env.observation_space.shape[0]),
        "n_actions": int(env.action_space.n),
        "max_episode_steps": int(spec.max_episode_steps)
        if spec and spec.max_episode_steps
        else None,
        "reward_threshold": float(threshold) if threshold is not None else None,
        "seedable": True,
        "control_period_s": control_period_of(env),
        "return_bounds": _return_bounds(
            env_id, int(spec.max_episode_steps) if spec and spec.max_episode_steps else None
        ),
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

    def __init__(self, env_id: str, max_episode_steps: int | None = None):
        self.env_id = env_id
        self.env = make_env(env_id, max_episode_steps)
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
        return EpisodeOutcome(
            self.seed, self.episode_return, self.steps, bool(self.terminated), bool(self.truncated)
        )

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


# -- batches -------------------------------------------------------------------------------------
class GymBatch:
    """B slots, one Gymnasium env each: any env id; steps the slots one after the other."""

    def __init__(self, env_id: str, batch_size: int, max_episode_steps: int | None = None):
        self.runners = [EpisodeRunner(env_id, max_episode_steps) for _ in range(batch_size)]
        self.info = self.runners[0].info
        self.max_episode_steps = self.info["max_episode_steps"]

    def begin(self, slot: int, seed: int) -> np.ndarray:
        return self.runners[slot].begin(seed)

    def step(self, slots, actions) -> tuple[np.ndarray, np.ndarray]:
        """Step the given slots; returns (obs (R, O), done (R,))."""
        outs = [self.runners[s].step(int(a)) for s, a in zip(slots, actions)]
        return np.stack([o.obs for o in outs]), np.array([o.done for o in outs])

    def outcome(self, slot: int) -> EpisodeOutcome:
        return self.runners[slot].outcome()

    def close(self):
        for runner in self.runners:
            runner.close()


class NumpyBatch:
    """Per-slot bookkeeping shared by the numpy env batches: B episode slots with a state row
    each, their seeds, returns, step counts and end flags (TimeLimit's truncation included)."""

    def __init__(self, info: dict, batch_size: int, state_dim: int):
        self.info = dict(
            info,
            seedable=True,
            return_bounds=_return_bounds(info["env_id"], info["max_episode_steps"]),
        )
        self.max_episode_steps = info["max_episode_steps"]
        self.state = np.zeros((batch_size, state_dim))
        self.seeds = [0] * batch_size
        self.returns = np.zeros(batch_size)
        self.steps = np.zeros(batch_size, dtype=np.int64)
        self.terminated = np.zeros(batch_size, dtype=bool)
        self.truncated = np.zeros(batch_size, dtype=bool)

    def _restart(self, slot: int, seed: int) -> None:
        self.seeds[slot] = int(seed)
        self.returns[slot], self.steps[slot] = 0.0, 0
        self.terminated[slot] = self.truncated[slot] = False

    def outcome(self, slot: int) -> EpisodeOutcome:
        return EpisodeOutcome(
            self.seeds[slot],
            float(self.returns[slot]),
            int(self.steps[slot]),
            bool(self.terminated[slot]),
            bool(self.truncated[slot]),
        )

    def close(self):
        pass


class CartPoleBatch(NumpyBatch):
    """B CartPole-v1 episodes in numpy arrays, bit for bit Gymnasium's CartPoleEnv + TimeLimit.

    Same constants, same operations in the same order, elementwise over the batch (the tests
    compare it with gymnasium.make("CartPole-v1") seed by seed):

        temp  = (F + m_p l θ̇² sin θ) / (m_c + m_p)
        θ̈     = (g sin θ − cos θ · temp) / (l (4/3 − m_p cos² θ / (m_c + m_p)))
        ẍ     = temp − m_p l θ̈ cos θ / (m_c + m_p)
        x ← x + τ ẋ,  ẋ ← ẋ + τ ẍ,  θ ← θ + τ θ̇,  θ̇ ← θ̇ + τ θ̈        (explicit Euler, τ = 0.02)

    reset(seed) draws the state from U(−0.05, 0.05)^4 with Gymnasium's generator for that
    seed; reward 1 per step including the terminating one; truncated at 500 steps.
    Observations are float32 values, as Gymnasium returns them.
    """

    GRAVITY, MASSCART, MASSPOLE, LENGTH, FORCE_MAG, TAU = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    THETA_THRESHOLD = 12 * 2 * math.pi / 360
    X_THRESHOLD = 2.4

    def __init__(self, batch_size: int, max_episode_steps: int = 500):
        super().__init__(
            {
                "env_id": "CartPole-v1",
                "obs_dim": 4,
                "n_actions": 2,
                "max_episode_steps": max_episode_steps,
                "reward_threshold": 475.0,
                "control_period_s": self.TAU,
            },
            batch_size,
            4,
        )
        self.total_mass = self.MASSPOLE + self.MASSCART
        self.polemass_length = self.MASSPOLE * self.LENGTH

    def begin(self, slot: int, seed: int) -> np.ndarray:
        self.state[slot] = np.random.default_rng(int(seed)).uniform(low=-0.05, high=0.05, size=(4,))
        self._restart(slot, seed)
        return self.state[slot].astype(np.float32).astype(np.float64)

    def step(self, slots, actions) -> tuple[np.ndarray, np.ndarray]:
        slots = np.asarray(slots, dtype=np.intp)
        actions = np.asarray(actions)
        if np.any((actions != 0) & (actions != 1)):
            raise ValueError("CartPole actions must be 0 or 1")
        x, x_dot, theta, theta_dot = (self.state[slots, i] for i in range(4))
        force = np.where(actions == 1, self.FORCE_MAG, -self.FORCE_MAG)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.GRAVITY * sintheta - costheta * temp) / (
            self.LENGTH * (4.0 / 3.0 - self.MASSPOLE * np.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        x = x + self.TAU * x_dot
        x_dot = x_dot + self.TAU * xacc
        theta = theta + self.TAU * theta_dot
        theta_dot = theta_dot + self.TAU * thetaacc
        new = np.stack([x, x_dot, theta, theta_dot], axis=1)
        self.state[slots] = new
        terminated = (
            (x < -self.X_THRESHOLD)
            | (x > self.X_THRESHOLD)
            | (theta < -self.THETA_THRESHOLD)
            | (theta > self.THETA_THRESHOLD)
        )
        self.returns[slots] += 1.0
        self.steps[slots] += 1
        truncated = self.steps[slots] >= self.max_episode_steps
        self.terminated[slots], self.truncated[slots] = terminated, truncated
        return new.astype(np.float32).astype(np.float64), terminated | truncated


VECTORISED_FROM = 8  # below this many slots Gymnasium's scalar step is faster than numpy's


class AcrobotBatch(NumpyBatch):
    """B Acrobot-v1 episodes in numpy arrays: Gymnasium's AcrobotEnv ("book" dynamics, RK4 with
    dt = 0.2, wrap/bound, float32 reset state and observations) + TimeLimit(500), elementwise over
    the batch with the same operations in the same order.  tests/unit/test_episode_runner.py
    compares it with gymnasium.make("Acrobot-v1") episode by episode."""

    DT = 0.2
    LINK_LENGTH_1, LINK_MASS_1, LINK_MASS_2 = 1.0, 1.0, 1.0
    LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI = 0.5, 0.5, 1.0
    MAX_VEL_1, MAX_VEL_2 = 4 * math.pi, 9 * math.pi
    TORQUES = np.array([-1.0, 0.0, 1.0])

    def __init__(self, batch_size: int, max_episode_steps: int = 500):
        super().__init__(
            {
                "env_id": "Acrobot-v1",
                "obs_dim": 6,
                "n_actions": 3,
                "max_episode_steps": max_episode_steps,
                "reward_threshold": -100.0,
                "control_period_s": self.DT,
            },
            batch_size,
            4,
        )

    @staticmethod
    def _obs(s):
        return (
            np.stack(
                [
                    np.cos(s[:, 0]),
                    np.sin(s[:, 0]),
                    np.cos(s[:, 1]),
                    np.sin(s[:, 1]),
                    s[:, 2],
                    s[:, 3],
                ],
                axis=1,
            )
            .astype(np.float32)
            .astype(np.float64)
        )

    def begin(self, slot: int, seed: int) -> np.ndarray:
        self.state[slot] = (
            np.random.default_rng(int(seed))
            .uniform(low=-0.1, high=0.1, size=(4,))
            .astype(np.float32)
        )
        self._restart(slot, seed)
        return self._obs(self.state[slot : slot + 1])[0]

    @staticmethod
    def _sq(x):
        """x**2 as Gymnasium computes it on numpy scalars (C pow), which is not always x*x."""
        return np.array([math.pow(v, 2) for v in x.tolist()])

    def _dsdt(self, y):
        m1, m2, l1 = self.LINK_MASS_1, self.LINK_MASS_2, self.LINK_LENGTH_1
        lc1, lc2, I1, I2, g = (
            self.LINK_COM_POS_1,
            self.LINK_COM_POS_2,
            self.LINK_MOI,
            self.LINK_MOI,
            9.8,
        )
        theta1, theta2, dtheta1, dtheta2, a = y[:, 0], y[:, 1], y[:, 2], y[:, 3], y[:, 4]
        pi = math.pi
        d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * np.cos(theta2)) + I1 + I2
        d2 = m2 * (lc2**2 + l1 * lc2 * np.cos(theta2)) + I2
        phi2 = m2 * lc2 * g * np.cos(theta1 + theta2 - pi / 2.0)
        phi1 = (
            -m2 * l1 * lc2 * self._sq(dtheta2) * np.sin(theta2)
            - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * np.sin(theta2)
            + (m1 * lc1 + m2 * l1) * g * np.cos(theta1 - pi / 2)
            + phi2
        )
        ddtheta2 = (
            a + d2 / d1 * phi1 - m2 * l1 * lc2 * self._sq(dtheta1) * np.sin(theta2) - phi2
        ) / (m2 * lc2**2 + I2 - self._sq(d2) / d1)
        ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
        return np.stack([dtheta1, dtheta2, ddtheta1, ddtheta2, np.zeros_like(a)], axis=1)

    def step(self, slots, actions) -> tuple[np.ndarray, np.ndarray]:
        slots = np.asarray(slots, dtype=np.intp)
        actions = np.asarray(actions)
        if np.any((actions < 0) | (actions > 2)):
            raise ValueError("Acrobot actions must be 0, 1 or 2")
        y0 = np.concatenate([self.state[slots], self.TORQUES[actions][:, None]], axis=1)
        dt = self.DT - 0
        dt2 = dt / 2.0
        k1 = self._dsdt(y0)
        k2 = self._dsdt(y0 + dt2 * k1)
        k3 = self._dsdt(y0 + dt2 * k2)
        k4 = self._dsdt(y0 + dt * k3)
        ns = (y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))[:, :4]
        pi = math.pi
        for i in (0, 1):  # wrap(x, -pi, pi), as Gymnasium's while loops
            x = ns[:, i]
            while np.any(x > pi):
                x = np.where(x > pi, x - (pi - -pi), x)
            while np.any(x < -pi):
                x = np.where(x < -pi, x + (pi - -pi), x)
            ns[:, i] = x
        ns[:, 2] = np.minimum(np.maximum(ns[:, 2], -self.MAX_VEL_1), self.MAX_VEL_1)
        ns[:, 3] = np.minimum(np.maximum(ns[:, 3], -self.MAX_VEL_2), self.MAX_VEL_2)
        self.state[slots] = ns
        terminated = -np.cos(ns[:, 0]) - np.cos(ns[:, 1] + ns[:, 0]) > 1.0
        self.returns[slots] += np.where(terminated, 0.0, -1.0)
        self.steps[slots] += 1
        truncated = self.steps[slots] >= self.max_episode_steps
        self.terminated[slots], self.truncated[slots] = terminated, truncated
        return self._obs(ns), terminated | truncated
