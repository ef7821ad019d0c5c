"""The rig emulator's core: CartPole-v1's mechanics, plus the rig's sensors, motor and limits."""

import math

import gymnasium as gym
import numpy as np
import pytest

from rig_emulator.cartpole_rig import CartPoleRig, RigConfig

IDEAL = dict(
    physics_dt_s=0.02,
    actuation_delay_s=0.0,
    position_noise_std_m=0.0,
    angle_noise_std_rad=0.0,
    position_resolution_m=0.0,
    angle_resolution_rad=0.0,
)


def test_ideal_rig_is_gymnasium_cartpole_with_semi_implicit_euler():
    """With perfect sensors, no delay and one integration step per period, the rig's readings
    are CartPole-v1's observations (finite differences equal the semi-implicit velocities)."""
    rig = CartPoleRig(RigConfig(**IDEAL), rng=np.random.default_rng(4))
    env = gym.make("CartPole-v1")
    env.unwrapped.kinematics_integrator = "semi-implicit euler"  # an attribute, not a make() kwarg
    env.reset(seed=0)
    obs = rig.reset()[0]
    env.unwrapped.state = rig.state[0].copy()
    np.testing.assert_allclose(obs, rig.state[0], atol=1e-12)
    actions = np.random.default_rng(1).integers(0, 2, size=500)
    for k, a in enumerate(actions):
        rig.command(0, int(a), arrival_s=0.0)
        out = rig.advance()
        gym_obs, reward, terminated, truncated, _ = env.step(int(a))
        np.testing.assert_allclose(out.obs[0], gym_obs, atol=1e-6)
        assert (out.reward[0], out.terminated[0], out.truncated[0]) == (
            reward,
            terminated,
            truncated,
        )
        if terminated or truncated:
            break
    assert k >= 8


def test_a_missing_command_holds_the_last_force_and_delay_shifts_it():
    cfg = RigConfig(**{**IDEAL, "physics_dt_s": 0.001})
    held, fresh = (CartPoleRig(cfg, rng=np.random.default_rng(2)) for _ in range(2))
    for rig in (held, fresh):
        rig.reset()
        rig.command(0, 1, 0.0)
        rig.advance()
    fresh.command(0, 1, 0.0)  # the same command again ...
    held.advance()  # ... or none: the force is held
    fresh.advance()
    np.testing.assert_array_equal(held.state, fresh.state)
    late = CartPoleRig(
        RigConfig(**{**IDEAL, "physics_dt_s": 0.001, "actuation_delay_s": 0.015}),
        rng=np.random.default_rng(2),
    )
    late.reset()
    late.command(0, 1, arrival_s=0.01)  # due 25 ms into the period: after its end
    late.advance()
    assert late.force[0] == 0.0  # the motor was still off for the whole period
    late.advance()
    assert late.force[0] == 10.0


def test_readings_are_quantised_and_noisy():
    cfg = RigConfig(physics_dt_s=0.001)
    rig = CartPoleRig(cfg, batch=2000, rng=np.random.default_rng(3))
    obs = rig.reset()
    counts_x = obs[:, 0] / cfg.position_resolution_m
    counts_theta = obs[:, 2] / cfg.angle_resolution_rad
    np.testing.assert_allclose(counts_x, np.round(counts_x), atol=1e-6)
    np.testing.assert_allclose(counts_theta, np.round(counts_theta), atol=1e-6)
    error = obs[:, 2] - rig.state[:, 2]
    assert 0.5 * cfg.angle_noise_std_rad < error.std() < 2 * cfg.angle_noise_std_rad


def test_track_limit_trips_the_estop():
    rig = CartPoleRig(
        RigConfig(**{**IDEAL, "angle_limit_rad": math.pi, "track_limit_m": 0.5}),
        rng=np.random.default_rng(5),
    )
    rig.reset()
    for _ in range(200):
        rig.command(0, 1, 0.0)
        out = rig.advance()
        if out.terminated[0]:
            break
    assert out.estop[0] and abs(rig.state[0, 0]) > 0.5


def test_truncation_and_unseeded_resets():
    rig = CartPoleRig(RigConfig(max_episode_steps=3, angle_limit_rad=math.pi, track_limit_m=50.0))
    rig.reset()
    flags = [bool(rig.advance().truncated[0]) for _ in range(3)]
    assert flags == [False, False, True]
    starts = {tuple(CartPoleRig(RigConfig()).reset()[0]) for _ in range(5)}
    assert len(starts) == 5  # nobody chose these initial states
    first = CartPoleRig(RigConfig(reset_range=0.05))
    first.reset()
    assert np.all(np.abs(first.state) <= 0.05)


@pytest.mark.parametrize(
    "bad",
    [
        {"control_period_s": 0.0},
        {"physics_dt_s": 0.03},
        {"physics_dt_s": 0.003},
        {"angle_noise_std_rad": -1.0},
        {"force_mag_n": float("nan")},
        {"max_episode_steps": 0},
    ],
)
def test_bad_configs_are_refused(bad):
    with pytest.raises(ValueError):
        RigConfig(**bad).validate()


def test_bad_action_is_refused():
    rig = CartPoleRig(RigConfig())
    rig.reset()
    with pytest.raises(ValueError):
        rig.command(0, 2, 0.0)
