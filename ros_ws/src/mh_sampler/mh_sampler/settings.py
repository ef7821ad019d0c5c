"""The mh_sampler node's parameters: one table, from the core's configs plus the node's own.

`PARAMETERS` is what the node declares (name, type, default, description, constraint), what
docs/parameters.md shows and what config/mh_sampler.yaml must agree with (tests).  The
training fields come from snn_mh_core's TrainConfig and MHConfig; `SamplerSettings` holds
the ones only a node over ROS needs (timeouts, workers, resume).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from snn_mh_core.config import TrainConfig
from snn_mh_core.params import ParamSpec, in_range, param, param_table, positive_finite, validate
from snn_mh_core.seeds import MAX_CHAIN_SEED

CHECKPOINT_HINT = "output_dir/checkpoint.json"


def _workers_rule():
    def check(v):
        return v in ("", "auto") or all(ns.strip().startswith("/") for ns in v.split(","))

    return check, "'', 'auto' or a list /ns1,/ns2,..."


@dataclass(frozen=True)
class SamplerSettings:
    """What the sampler node needs beyond the training config."""

    seed: int = param(
        0,
        "seed of the chain and of the training episode seeds (with N chains: seed * N + c < 4000)",
        in_range(0, MAX_CHAIN_SEED, hi_open=True),
    )
    output_dir: str = param(
        "runs/latest", "run folder to write", (lambda v: bool(v.strip()), "a non-empty path")
    )
    episode_timeout_s: float = param(
        60.0, "re-request an episode without result after this many seconds", positive_finite()
    )
    max_attempts: int = param(
        5, "aborted runs of one episode before training fails", in_range(1, 1000)
    )
    max_in_flight: int = param(
        0,
        "episode requests outstanding at once (0: the plant's "
        "batch_size + 1, so it always has one queued)",
        in_range(0, 100000),
    )
    min_request_subscribers: int = param(
        2,
        "start only when this many nodes subscribe to "
        "mh/episode_request (plant + policy; +1 for a recorder)",
        in_range(0, 10000),
    )
    conflict_timeout_s: float = param(
        120.0,
        "give up if more than one plant or policy publishes "
        "for this long (a SIGKILLed node stays in the graph until "
        "its DDS lease expires, about 20 s)",
        positive_finite(),
    )
    workers: str = param(
        "",
        "where the policy + plant pairs are: '' = this node's own namespace "
        "(one pair); 'auto' = every namespace that publishes plant/info; or a "
        "comma-separated list of namespaces, e.g. /w0,/w1",
        _workers_rule(),
    )
    min_workers: int = param(
        1,
        "start training only once this many workers are ready "
        "(workers:=auto or a list); more may join later at any time",
        in_range(1, 10000),
    )
    resume: bool = param(
        True,
        f"continue from {CHECKPOINT_HINT} if it exists (an unfinished "
        f"run; a finished run removes it)",
    )
    startup_timeout_s: float = param(
        60.0, "wait this long for plant/info and policy/layout", positive_finite()
    )

    def __post_init__(self):
        validate(self)


# The node's reward_shift defaults to nan: c = max_episode_steps + 1 with the shifted rule.
_REWARD_SHIFT = ParamSpec(
    "reward_shift",
    float,
    math.nan,
    "c of the shifted rule; nan = max_episode_steps + 1",
    "finite, or nan",
    lambda v: math.isnan(v) or math.isfinite(v),
)

PARAMETERS: list[ParamSpec] = [
    _REWARD_SHIFT if spec.name == "reward_shift" else spec
    for spec in param_table(SamplerSettings, TrainConfig)
]


def split(values: dict) -> tuple[SamplerSettings, dict]:
    """(node settings, training parameters) from the declared values."""
    own = {f.name for f in dataclasses.fields(SamplerSettings)}
    return (
        SamplerSettings(**{k: v for k, v in values.items() if k in own}),
        {k: v for k, v in values.items() if k not in own},
    )
