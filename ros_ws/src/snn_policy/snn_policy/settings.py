"""The snn_policy node's parameters: its own settings, the network's architecture (its hidden
layer) and the emulated device's, in one table."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from snn_mh_core.lif import Architecture, DeviceModel
from snn_mh_core.params import (
    ParamSpec,
    in_range,
    param,
    param_table,
    realtime_priority_param,
    validate,
)
from snn_mh_core.task_defaults import AUTO, check_input_scale


@dataclass(frozen=True)
class PolicySettings:
    sim_steps: int = param(8, "LIF simulation steps M per environment step", in_range(1, 1000))
    input_scale: float = param(
        AUTO,
        "factor applied to every observation before W_in (nan = the task's default, from "
        "snn_mh_core.task_defaults for the env plant/info names; 0, its earlier spelling, is "
        "taken too)",
        (check_input_scale, "nan (auto) or > 0 and finite"),
        old_auto=(0.0,),
    )
    max_episodes: int = param(
        1024,
        "episodes whose networks are kept at once; the least "
        "recently active is forgotten first (must exceed the episodes in "
        "flight: a batched plant runs batch_size at once)",
        in_range(1, 100000),
    )
    orphan_timeout_s: float = param(
        2.0, "how long a state of a not-yet-requested episode is held", in_range(0.0, 600.0)
    )
    params_file: str = param(
        "",
        "best_params.json to deploy ('' = run the theta of each request): the network runs "
        "with the file's hidden layer, sim_steps, input_scale and device settings, not this "
        "node's (the file is the truth); plant/info must match its layout and env_id (else "
        "exit 2), and a request whose theta is not the file's is dropped (theta_mismatch)",
    )
    realtime_priority: int = realtime_priority_param("policy")

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(PolicySettings, Architecture, DeviceModel)


def split(values: dict) -> tuple[PolicySettings, Architecture, DeviceModel]:
    def of(cls):
        own = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in own})

    return of(PolicySettings), of(Architecture), of(DeviceModel)
