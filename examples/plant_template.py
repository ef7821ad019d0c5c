#!/usr/bin/env python3
"""A plant template: the smallest complete plant of the topic contract (docs/topics.md, 2.0).

Copy this file into your own ROS 2 package and replace the `Hardware` class with the calls to
your rig.  Everything the contract asks of a plant -- the request queue, the action rule, state
re-sends, aborts, results, /diagnostics -- is in `snn_mh_contract.plant.LockstepPlant`, the
base that gym_bridge runs on too: a lockstep plant (it waits for every action, as a simulator
does) that runs one episode at a time here.  An unanswered state is re-sent every
`action_timeout_s`, at most `max_state_resends` times; then the episode is aborted so the
sampler re-runs it.

Check it, then train against it (docs/plants.md, "Bring your own plant"):

    . ros_ws/install/setup.sh
    PLANT_CMD=".venv/bin/python examples/plant_template.py" \\
        .venv/bin/python -m pytest tests/contract/test_plant_conformance.py
    make train PLANT_CMD=".venv/bin/python examples/plant_template.py"
"""

from __future__ import annotations

import math

import numpy as np

from snn_mh_contract import contract as c
from snn_mh_contract.node_support import declare_table, run_node
from snn_mh_contract.plant import HardwareBatch, LockstepPlant, LockstepSettings
from snn_mh_core.params import from_flat, param_table


class Hardware:
    """Stand-in for your rig: a cart-pole simulated with the equations of Gymnasium's
    CartPole-v1 (Barto, Sutton & Anderson 1983), explicit Euler at 50 Hz.

    Replace reset() and step() with your hardware calls, and the class constants with what your
    rig measures and does.  reset(seed) must give the same start for the same seed if you
    announce SEEDABLE = True; a rig that homes itself announces False.
    """

    ENV_ID = "CartPole-v1"  # the task: observation layout, actions, reward, termination
    OBS_DIM = 4  # [cart position m, cart velocity m/s, pole angle rad, pole velocity rad/s]
    N_ACTIONS = 2  # 0: push left, 1: push right
    MAX_EPISODE_STEPS = 500  # then the episode is truncated
    REWARD_THRESHOLD = 475.0  # mean return that counts as solved
    SEEDABLE = True

    GRAVITY, CART_MASS, POLE_MASS, HALF_LENGTH = 9.8, 1.0, 0.1, 0.5  # m/s², kg, kg, m
    FORCE, DT = 10.0, 0.02  # N, s
    X_LIMIT, ANGLE_LIMIT = 2.4, 12 * 2 * math.pi / 360  # m, rad

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode; return the first observation."""
        self.state = np.random.default_rng(seed).uniform(-0.05, 0.05, size=4)
        return self.state.copy()

    def step(self, action: int) -> tuple[np.ndarray, float, bool]:
        """Apply one action for one control period; return (observation, reward, terminated)."""
        x, x_dot, theta, theta_dot = self.state
        force = self.FORCE if action == 1 else -self.FORCE
        total_mass = self.CART_MASS + self.POLE_MASS
        pole_moment = self.POLE_MASS * self.HALF_LENGTH
        cos, sin = math.cos(theta), math.sin(theta)
        # θ'' = (g sinθ - cosθ·tmp) / (l (4/3 - m_p cos²θ / M)),  tmp = (F + m_p l θ'² sinθ) / M
        tmp = (force + pole_moment * theta_dot**2 * sin) / total_mass
        theta_acc = (self.GRAVITY * sin - cos * tmp) / (
            self.HALF_LENGTH * (4.0 / 3.0 - self.POLE_MASS * cos**2 / total_mass)
        )
        x_acc = tmp - pole_moment * theta_acc * cos / total_mass  # x'' = tmp - m_p l θ'' cosθ / M
        self.state = np.array(
            [
                x + self.DT * x_dot,
                x_dot + self.DT * x_acc,
                theta + self.DT * theta_dot,
                theta_dot + self.DT * theta_acc,
            ]
        )
        terminated = abs(self.state[0]) > self.X_LIMIT or abs(self.state[2]) > self.ANGLE_LIMIT
        return self.state.copy(), 1.0, bool(terminated)


class TemplatePlant(LockstepPlant):
    def __init__(self, hardware: Hardware | None = None):
        super().__init__("plant_template")
        settings = from_flat(LockstepSettings, declare_table(self, param_table(LockstepSettings)))
        hw = hardware or Hardware()
        info = c.PlantInfo(
            env_id=hw.ENV_ID,
            obs_dim=hw.OBS_DIM,
            n_actions=hw.N_ACTIONS,
            max_episode_steps=hw.MAX_EPISODE_STEPS,
            reward_threshold=hw.REWARD_THRESHOLD,
            plant="plant_template",
            seedable=hw.SEEDABLE,
            control_period_s=hw.DT,  # plant time per step: summary.json's plant_time_s
            return_bounds=[0.0, float(hw.MAX_EPISODE_STEPS)],  # +1 per step: within [0, steps]
            details={"action_timeout_s": settings.action_timeout_s},
        )
        self.open_lockstep(HardwareBatch(hw, hw.MAX_EPISODE_STEPS), info, settings)


def main(args=None):
    raise SystemExit(run_node(TemplatePlant, args))


if __name__ == "__main__":
    main()
