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


def test_a_batch_of_several_rigs_runs_each_episode_on_its_seeds_rig():
    """seed_configs: each seed's episode is the one a batch of that rig alone runs."""
    from dataclasses import replace

    third = RigConfig(actuation_delay_s=0.03, force_mag_n=7.5, cart_mass_kg=1.5)
    configs = {11: SECOND, 12: third}
    mixed = RigLockstepBatch(
        3,
        RigConfig(max_episode_steps=200),
        seed_configs={s: replace(c, max_episode_steps=200) for s, c in configs.items()},
    )

    def run(batch, slot, seed):
        obs = batch.begin(slot, seed)
        while True:
            got, done = batch.step([slot], [rule(obs)])
            obs = got[0]
            if done[0]:
                return batch.outcome(slot).steps, obs.tolist()

    for slot, seed in ((0, 11), (1, 12), (2, 13)):
        alone = RigLockstepBatch(1, replace(configs.get(seed, RigConfig()), max_episode_steps=200))
        assert run(mixed, slot, seed) == run(alone, 0, seed)
    with pytest.raises(ValueError, match="share max_episode_steps"):
        RigLockstepBatch(1, RigConfig(), seed_configs={1: RigConfig(max_episode_steps=9)})


def test_a_profile_draw_is_the_rig_with_those_constants():
    from rig_emulator.lockstep import profile_rig_config
    from snn_mh_core.randomization import PROFILES, profile_rigs

    rigs = profile_rigs(PROFILES["rig"])
    assert len(rigs) >= 20 and rigs[0][0] == "all low" and rigs[1][0] == "all high"
    corners = [v for name, v in rigs if name.startswith("corner")]
    assert len(corners) == 7  # the eighth is "all high"
    for name, values in rigs:
        for field, value in values.items():
            low, high = getattr(PROFILES["rig"], field)
            assert low <= value <= high, (name, field)
        config = profile_rig_config(values)
        assert config.force_mag_n == values["force_n"]
        assert config.actuation_delay_s == pytest.approx(
            max(0.0, values["actuation_delay_s"] - DEFAULT_COMMAND_LATENCY_S)
        )
    assert profile_rigs(PROFILES["rig"]) == rigs  # a fixed draw
