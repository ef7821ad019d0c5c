"""The rig emulator's lockstep model is the rig: CartPoleRig driven by hand, episode by episode."""

import numpy as np
import pytest

from rig_emulator.cartpole_rig import CartPoleRig, RigConfig
from rig_emulator.lockstep import DEFAULT_COMMAND_LATENCY_S, RigLockstepBatch

SECOND = RigConfig(
    cart_mass_kg=1.2,
    pole_mass_kg=0.12,
    pole_half_length_m=0.6,
    position_noise_std_m=0.001,
    angle_noise_std_rad=0.002,
    actuation_delay_s=0.01,
    force_mag_n=9.0,
)


def rule(obs):
    return int(0.1 * obs[0] + 0.5 * obs[1] + 3.0 * obs[2] + obs[3] > 0)


@pytest.mark.parametrize(
    "config, latency",
    [
        (RigConfig(), DEFAULT_COMMAND_LATENCY_S),
        (SECOND, 0.0013),
        (RigConfig(actuation_delay_s=0.033), 0.0199),  # commands queue beyond one period
        (RigConfig(actuation_delay_s=0.0, physics_dt_s=0.004), 0.0),
    ],
)
def test_lockstep_rig_is_a_cartpole_rig_driven_by_hand(config, latency):
    """Each slot is CartPoleRig(config, rng=batch.rng_for(seed)): reset, then per period the
    command (the first at 0, later ones `latency` into the period) and advance()."""
    batch = RigLockstepBatch(3, config, command_latency_s=latency)
    for slot, seed in ((2, 4_100_000_000), (0, 7)):
        rig = CartPoleRig(config, rng=batch.rng_for(seed))
        obs = rig.reset()[0]
        np.testing.assert_array_equal(batch.begin(slot, seed), obs)
        flips = np.random.default_rng(seed).random(120) < 0.1  # some actions against the rule
        for k in range(120):
            action = rule(obs) ^ int(flips[k])
            rig.command(0, action, arrival_s=0.0 if k == 0 else latency)
            out = rig.advance()
            got, done = batch.step([slot], [action])
            obs = out.obs[0]
            np.testing.assert_array_equal(got[0], obs)
            assert bool(done[0]) == bool(out.terminated[0] or out.truncated[0])
            if done[0]:
                break
        assert batch.outcome(slot).steps == k + 1 > 20


def test_lockstep_rig_episodes_depend_on_their_seed_only():
    """Five episodes at once in slots of a B = 8 batch (stepped in reverse slot order) return
    what each returns alone."""
    seeds = [1, 2, 3, 4, 5]

    def episodes(batch, slots):
        obs = {sl: batch.begin(sl, s) for sl, s in zip(slots, seeds)}
        active, returns = dict(zip(slots, seeds)), {}
        while active:
            order = sorted(active, reverse=True)
            got, done = batch.step(order, [rule(obs[sl]) for sl in order])
            for i, sl in enumerate(order):
                obs[sl] = got[i]
                if done[i]:
                    returns[active.pop(sl)] = batch.outcome(sl).episode_return
        return returns

    def alone(seed):
        batch = RigLockstepBatch(1, RigConfig(max_episode_steps=150))
        obs = batch.begin(0, seed)
        while True:
            got, done = batch.step([0], [rule(obs)])
            obs = got[0]
            if done[0]:
                return batch.outcome(0).episode_return

    together = episodes(RigLockstepBatch(8, RigConfig(max_episode_steps=150)), [6, 0, 3, 1, 5])
    assert together == {s: alone(s) for s in seeds}


def test_bad_latency_and_info():
    with pytest.raises(ValueError, match="command_latency_s"):
        RigLockstepBatch(1, RigConfig(), command_latency_s=0.02)
    info = RigLockstepBatch(2, SECOND).info
    assert info["control_period_s"] == 0.02 and info["return_bounds"] == [0.0, 500.0]
    assert info["details"]["actuation_delay_s"] == 0.01
    assert info["details"]["command_latency_s"] == DEFAULT_COMMAND_LATENCY_S
