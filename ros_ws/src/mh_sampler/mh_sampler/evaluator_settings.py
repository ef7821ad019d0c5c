"""The evaluator node's parameters (one table): which network, how many episodes, where the
report goes, and the requester's timeouts, retries and workers (the sampler's, same names)."""

from __future__ import annotations

from dataclasses import dataclass, field

from snn_mh_contract.requester import RequesterSettings
from snn_mh_core.params import ParamSpec, in_range, param, param_table, positive_finite, validate
from snn_mh_core.seeds import STREAM_SIZE


@dataclass(frozen=True)
class EvaluatorSettings:
    params_file: str = param(
        "",
        "best_params.json whose network is evaluated; its theta goes out with every request "
        "('' = the network a snn_policy started with params_file announces)",
    )
    output_dir: str = param(
        "",
        "folder for evaluation.json and evaluation.png ('' = the folder of params_file)",
    )
    episodes: int = param(
        100,
        "episodes to run, on the test seeds 4.1e9 + i; 0 = run episodes until SIGINT/SIGTERM, "
        "then report uptime and falls",
        in_range(0, STREAM_SIZE),
    )
    hold_s: float = param(
        0.0,
        "a hold (docs/deploy.md): the plant's episodes last up to this much plant time (its "
        "max_episode_steps must be hold_s / control_period_s), and evaluation.json gets the "
        "falls, the time to each fall and the MTBF; 0 = no hold",
        in_range(0.0, 1e7),
    )
    progress_period_s: float = param(
        10.0, "log a progress line at most this often", positive_finite()
    )
    requester: RequesterSettings = field(default_factory=RequesterSettings)

    def __post_init__(self):
        validate(self)
        if self.hold_s > 0 and self.episodes == 0:
            raise ValueError("hold_s needs episodes > 0 (a hold is a number of long episodes)")


PARAMETERS: list[ParamSpec] = param_table(EvaluatorSettings)
