"""The training procedure's settings (a documented config dataclass, one rule per field)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from snn_mh_core.mh import MHConfig
from snn_mh_core.params import in_range, param, param_table, validate
from snn_mh_core.seeds import STREAM_SIZE, TRAIN_SEED_STRIDE
from snn_mh_core.validation import CheckConfig


@dataclass(frozen=True)
class TrainConfig:
    """How one run trains: the plant budget, scoring, validation, the final test, chains, and
    the settings of the validation check (`check`) and of the MH chain (`mh`).  Every field is
    also an mh_sampler parameter of the same name (nested ones flattened)."""

    episodes: int = param(
        400,
        "plant budget: training + validation episodes (test episodes come on top, once)",
        in_range(2, TRAIN_SEED_STRIDE, hi_open=True),
    )
    evals_per_iteration: int = param(
        1, "episodes per role per iteration (1 = paper)", in_range(1, 1000)
    )
    common_random_numbers: bool = param(True, "score proposal and current sample on the same seeds")
    validation: bool = param(
        True,
        "check a new best on fresh validation seeds once its training score reaches the "
        "candidate bar (candidate_margin; gives plant_episodes_to_solve; a passed candidate is "
        "the run's best)",
    )
    candidate_min_episodes: int = param(
        1,
        "training episodes a held sample needs before it can be a candidate for a check "
        "(the candidate gate, with candidate_z; 1 and 0.0 = no gate: the best, once its "
        "training score reaches the candidate bar)",
        in_range(1, 10000),
    )
    candidate_z: float = param(
        0.0,
        "the candidate gate: a held sample's lower bound mean - z * s / sqrt(n) of its "
        "training returns (s: the chain's pooled within-sample std) must reach the candidate "
        "bar",
        in_range(0.0, 100.0),
    )
    candidate_margin: float = param(
        0.2,
        "the candidate bar, threshold + candidate_margin * (high - threshold): the training "
        "score a best (with the gate: the lower bound a held sample) needs before it is "
        "checked against the threshold; a fraction of the way from the threshold to the "
        "plant's best return (return_bounds high; no bounds: bar = threshold)",
        in_range(0.0, 1.0, hi_open=True),
    )
    stop_when_solved: bool = param(True, "end training once a validation check passes")
    test_episodes: int = param(
        100,
        "test episodes run once at the end on the chosen best, for the report only (no "
        "decision reads them); 0 = none",
        in_range(0, STREAM_SIZE),
    )
    chains: int = param(
        1,
        "independent chains run at once (chain c: seed * chains + c, "
        "episodes // chains); fills a batched plant",
        in_range(1, 4000),
    )
    check: CheckConfig = field(default_factory=CheckConfig)
    mh: MHConfig = field(default_factory=MHConfig)

    def __post_init__(self):
        validate(self)
        if 2 * self.evals_per_iteration > self.episodes // self.chains:
            raise ValueError(
                f"episodes budget per chain ({self.episodes} // {self.chains} chains) "
                f"smaller than one iteration (2 * evals_per_iteration)"
            )

    @classmethod
    def from_flat(cls, params: dict) -> TrainConfig:
        """Build from flat parameter names (as the node declares them and summary.json records
        them); names that are not config fields are ignored, missing ones take the defaults."""
        nested = {"check": CheckConfig, "mh": MHConfig}
        parts = {
            name: kind(**{k: v for k, v in params.items() if k in kind.__dataclass_fields__})
            for name, kind in nested.items()
        }
        own = set(cls.__dataclass_fields__) - set(nested)
        return cls(**parts, **{k: v for k, v in params.items() if k in own})


def flat_defaults() -> dict:
    """Every TrainConfig parameter (MH ones included) with its default, by name."""
    return {spec.name: spec.default for spec in param_table(TrainConfig)}


def resolve_reward_shift(params: dict, max_episode_steps: int | None) -> dict:
    """The parameters with a concrete reward_shift: a nan (the nodes' default) means c =
    max_episode_steps + 1 for the shifted rule (every shifted return > 0), else 0."""
    shift = params.get("reward_shift", math.nan)
    if isinstance(shift, float) and math.isnan(shift):
        steps = max_episode_steps or 0
        shift = (
            float(steps + 1) if params.get("acceptance", MHConfig.acceptance) == "shifted" else 0.0
        )
    return {**params, "reward_shift": shift}
