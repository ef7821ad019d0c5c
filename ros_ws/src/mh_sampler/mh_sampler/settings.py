"""The mh_sampler node's parameters: one table, from the core's configs plus the node's own.

`PARAMETERS` is what the node declares (name, type, default, description, constraint), what
docs/parameters.md shows and what config/mh_sampler.yaml must agree with (tests).  The
training fields come from snn_mh_core's TrainConfig and MHConfig; `SamplerSettings` holds
the ones only a node over ROS needs (its run folder, resume, and the requester's timeouts and
workers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from snn_mh_contract.requester import RequesterSettings
from snn_mh_core.config import TrainConfig, resolve_reward_shift
from snn_mh_core.params import (
    AUTO_COUNT,
    AUTO_REAL,
    ParamSpec,
    from_flat,
    in_range,
    param,
    param_table,
    validate,
)
from snn_mh_core.seeds import MAX_CHAIN_SEED, STREAM_SIZE

CHECKPOINT_HINT = "output_dir/checkpoint.json"


@dataclass(frozen=True)
class SamplerSettings:
    """What the sampler node needs beyond the training config: its seed, its run folder, and
    how it treats its workers (snn_mh_contract.requester)."""

    seed: int = param(
        0,
        "seed of the chain and of the training episode seeds (with N chains: seed * N + c < 4000)",
        in_range(0, MAX_CHAIN_SEED, hi_open=True),
    )
    output_dir: str = param(
        "runs/latest", "run folder to write", (lambda v: bool(v.strip()), "a non-empty path")
    )
    resume: bool = param(
        True,
        f"continue from {CHECKPOINT_HINT} if it exists (an unfinished "
        f"run; a finished run removes it)",
    )
    init_from: str = param(
        "",
        "warm start: a finished run folder; every chain starts at its best_params.json theta "
        "(and adapted proposal scale); empty = from the prior",
    )
    requester: RequesterSettings = field(default_factory=RequesterSettings)

    def __post_init__(self):
        validate(self)


# The node's reward_shift defaults to the auto nan: c = max_episode_steps + 1 with the shifted
# rule (the core's TrainConfig has no plant to ask, its default is 0).
_REWARD_SHIFT = ParamSpec(
    "reward_shift",
    float,
    AUTO_REAL,
    "c of the shifted rule; nan = max_episode_steps + 1",
    "finite, or nan",
    lambda v: math.isnan(v) or math.isfinite(v),
)

# The node's test_episodes defaults to the auto -1: what fits the plant, once it has announced
# itself.
AUTO_TEST_EPISODES = {"lockstep": 100, "realtime": 20}  # a rig's test costs real plant time
_TEST_EPISODES = ParamSpec(
    "test_episodes",
    int,
    AUTO_COUNT,
    "test episodes run once at the end on the chosen best, for the report only (no decision "
    "reads them); 0 = none; -1 = 100 on a lockstep plant, 20 on a realtime one",
    f"-1, or in [0, {STREAM_SIZE}]",
    lambda v: v == AUTO_COUNT or 0 <= v <= STREAM_SIZE,
)
_NODE_RULES = {"reward_shift": _REWARD_SHIFT, "test_episodes": _TEST_EPISODES}

PARAMETERS: list[ParamSpec] = [
    _NODE_RULES.get(spec.name, spec) for spec in param_table(SamplerSettings, TrainConfig)
]


def resolve_test_episodes(params: dict, timing: str) -> dict:
    """The parameters with a concrete test_episodes: -1 (the node's default) means what fits
    the plant's timing (AUTO_TEST_EPISODES)."""
    if params.get("test_episodes", AUTO_COUNT) != AUTO_COUNT:
        return params
    return {**params, "test_episodes": AUTO_TEST_EPISODES.get(timing, 100)}


def configs(
    values: dict, timing: str = "lockstep", max_episode_steps: int | None = None
) -> tuple[SamplerSettings, TrainConfig, dict]:
    """(node settings, training config, the parameters as the run records them) from the
    declared values, the one place the sampler builds its config; ValueError (one line) if
    they do not fit together.  The autos (test_episodes -1, reward_shift nan) take the values
    for the plant's `timing` and `max_episode_steps`; before the plant has announced itself
    the node calls this with the defaults, to refuse bad values at start-up."""
    settings = from_flat(SamplerSettings, values)
    params = resolve_test_episodes(
        resolve_reward_shift(dict(sorted(values.items())), max_episode_steps), timing
    )
    config = TrainConfig.from_flat(params)
    if settings.seed >= MAX_CHAIN_SEED // config.chains:
        raise ValueError(
            f"seed must be < {MAX_CHAIN_SEED // config.chains} with {config.chains} chains "
            f"(chain c uses seed * chains + c)"
        )
    return settings, config, params
