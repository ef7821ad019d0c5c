"""The gym_bridge node's parameters (one table)."""

from __future__ import annotations

from dataclasses import dataclass

from snn_mh_core.params import ParamSpec, in_range, param, param_table, validate


@dataclass(frozen=True)
class BridgeSettings:
    env_id: str = param(
        "CartPole-v1",
        "Gymnasium environment id (1-D Box observation, Discrete actions)",
        (lambda v: bool(v.strip()), "a non-empty Gymnasium id"),
    )
    action_timeout_s: float = param(
        1.0,
        "seconds to wait for the action answering a state before re-sending it",
        in_range(0.0, 600.0, lo_open=True),
    )
    max_state_resends: int = param(
        3, "re-sends of an unanswered state before the episode is aborted", in_range(0, 1000)
    )
    batch_size: int = param(
        1,
        "environments run in lockstep, one state message for all (1 = the "
        "contract a hardware rig speaks)",
        in_range(1, 4096),
    )

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(BridgeSettings)
