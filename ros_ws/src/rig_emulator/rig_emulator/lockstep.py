"""The rig emulator's model as a lockstep batch: score a controller on "the rig" in-process.

Plain numpy (no ROS).  `RigLockstepBatch` has the interface of the core's numpy env batches
(`info`, `begin(slot, seed)`, `step(slots, actions)`, `outcome(slot)`, `close()`), so a
`snn_mh_core.evaluator.BatchEvaluator(..., envs=RigLockstepBatch(B, config))` runs episodes on
it as fast as on the simulator, and bit for bit reproducibly.

It is rig_emulator.cartpole_rig.CartPoleRig (same RigConfig, mechanics, sensors, motor queue
and limits; tests/unit/test_lockstep.py drives a CartPoleRig by hand and compares), with what
the real-time node adds, replayed without a clock:

  * each slot's rig is ``CartPoleRig(config, batch=1, rng=default_rng([seed, RIG_TAG]))`` for
    the episode's seed: the homing (initial state), every sensor noise draw of the episode;
  * the first command of an episode releases the pole, so it arrives at the start of the
    first period (arrival 0, as the node resets its timer on it); every later command arrives
    `command_latency_s` into its period: the graph's state -> action round trip;
  * no deadline is ever missed (the node holds the last force on a miss; here the policy
    always answers), and the homing time between episodes is not simulated.

One batch may also run different rigs (`seed_configs`: the RigConfig of each episode seed, e.g.
the rig study's rigs drawn from the `rig` profile, `profile_rig_config`); they share the
control period, physics step, gravity, limits, homing range and episode limit of `config`.

Default latency: 0.5 ms, the measured state -> action round trip of the graph at B = 1 rounded
up (bench/results.md: p50 0.34 ms, p99 0.70 ms, plant side as the plants run it).  With the
default 1 ms physics step every latency in (0, 1 ms] gives the same force schedule.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rig_emulator.cartpole_rig import RigConfig
from snn_mh_core.randomization import CartPoleRigBatch

RIG_TAG = 0x816  # second word of each slot's rig seed
DEFAULT_COMMAND_LATENCY_S = 0.0005


class RigLockstepBatch(CartPoleRigBatch):
    """B lockstep rigs of one RigConfig; slot i's episode is seeded by its episode seed."""

    def __init__(
        self,
        batch_size: int,
        config: RigConfig = RigConfig(),
        command_latency_s: float = DEFAULT_COMMAND_LATENCY_S,
        seed_configs: dict | None = None,
    ):
        config = config.validate()
        if not 0.0 <= command_latency_s < config.control_period_s:
            raise ValueError(
                f"command_latency_s = {command_latency_s!r} must be in [0, control_period_s)"
            )
        self.config, self.command_latency_s = config, float(command_latency_s)
        self.seed_configs = {int(k): v.validate() for k, v in (seed_configs or {}).items()}
        shared = ("control_period_s", "physics_dt_s", "gravity", "track_limit_m")
        shared += ("angle_limit_rad", "reset_range", "max_episode_steps")
        for other in self.seed_configs.values():
            differ = [n for n in shared if getattr(other, n) != getattr(config, n)]
            if differ:
                raise ValueError(f"seed_configs must share {', '.join(differ)} with config")
        substeps = int(round(config.control_period_s / config.physics_dt_s))
        delay = self.command_latency_s + max(
            c.actuation_delay_s for c in [config, *self.seed_configs.values()]
        )
        super().__init__(
            {
                "env_id": "CartPole-v1",
                "obs_dim": 4,
                "n_actions": 2,
                "max_episode_steps": config.max_episode_steps,
                "reward_threshold": 475.0,
                "details": {
                    "model": "rig_emulator.lockstep",
                    **config.as_dict(),
                    "command_latency_s": self.command_latency_s,
                },
            },
            batch_size,
            substeps,
            int(delay // config.control_period_s) + 1,
            control_period_s=config.control_period_s,
            physics_dt_s=config.physics_dt_s,
            gravity=config.gravity,
            x_limit=config.track_limit_m,
            theta_limit=config.angle_limit_rad,
            finite_difference_velocities=True,
        )
        self.constants = self.constants_of(config)

    def constants_of(self, cfg: RigConfig) -> dict:
        """The batch's per-slot constants of one rig."""
        return {
            "cart_mass_kg": cfg.cart_mass_kg,
            "pole_mass_kg": cfg.pole_mass_kg,
            "pole_half_length_m": cfg.pole_half_length_m,
            "force_n": cfg.force_mag_n,
            "position_noise_std_m": cfg.position_noise_std_m,
            "angle_noise_std_rad": cfg.angle_noise_std_rad,
            "position_resolution_m": cfg.position_resolution_m,
            "angle_resolution_rad": cfg.angle_resolution_rad,
            "first_delay_s": cfg.actuation_delay_s,  # the releasing command arrives at 0
            "delay_s": self.command_latency_s + cfg.actuation_delay_s,
        }

    def rng_for(self, seed: int) -> np.random.Generator:
        """The generator of the episode with this seed: what its CartPoleRig would be built with."""
        return np.random.default_rng([int(seed), RIG_TAG])

    def begin(self, slot: int, seed: int) -> np.ndarray:
        rng = self.rng_for(seed)
        r = self.config.reset_range
        state = rng.uniform(-r, r, size=(1, 4))[0]  # CartPoleRig.reset's homing
        noise = rng.standard_normal((self.max_episode_steps + 2, 2))  # then x, θ per reading
        other = self.seed_configs.get(int(seed))
        constants = self.constants if other is None else self.constants_of(other)
        return self._load(slot, seed, state, constants, noise)


def profile_rig_config(
    values: dict, base: RigConfig = RigConfig(), latency_s: float = DEFAULT_COMMAND_LATENCY_S
) -> RigConfig:
    """The rig whose constants are a randomisation draw (snn_mh_core.randomization
    profile_rigs): masses, pole length, force, sensors; the draw's delay is from a step's
    start to the force, so the rig's actuation_delay_s is that less the graph's latency (at
    least 0).  Everything else is `base`'s."""
    return replace(
        base,
        cart_mass_kg=values["cart_mass_kg"],
        pole_mass_kg=values["pole_mass_kg"],
        pole_half_length_m=values["pole_half_length_m"],
        force_mag_n=values["force_n"],
        actuation_delay_s=max(0.0, values["actuation_delay_s"] - latency_s),
        position_noise_std_m=values["position_noise_std_m"],
        angle_noise_std_rad=values["angle_noise_std_rad"],
        position_resolution_m=values["position_resolution_m"],
        angle_resolution_rad=values["angle_resolution_rad"],
    )
