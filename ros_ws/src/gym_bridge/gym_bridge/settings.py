"""The gym_bridge node's parameters (one table)."""

from __future__ import annotations

from dataclasses import dataclass, field

from snn_mh_contract.plant import LockstepSettings
from snn_mh_core.params import ParamSpec, in_range, param, param_table, validate


@dataclass(frozen=True)
class BridgeSettings:
    env_id: str = param(
        "CartPole-v1",
        "Gymnasium environment id (1-D Box observation, Discrete actions)",
        (lambda v: bool(v.strip()), "a non-empty Gymnasium id"),
    )
    batch_size: int = param(
        1,
        "environments run in lockstep, one state message for all (1 = the "
        "contract a hardware rig speaks)",
        in_range(1, 4096),
    )
    randomize: str = param(
        "",
        "domain randomisation of each episode (CartPole-v1 only): PROFILE[:NAME=VALUE,...], "
        "e.g. rig or rig:force_n=8..12; '' or none = the plain env (docs/randomization.md)",
    )
    max_episode_steps: int = param(
        0,
        "step limit of every episode instead of the env's own (0), e.g. a hold "
        "(make evaluate HOLD_S=)",
        in_range(0, 10**7),
    )
    lockstep: LockstepSettings = field(default_factory=LockstepSettings)

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(BridgeSettings)
