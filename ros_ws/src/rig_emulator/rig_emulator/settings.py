"""The cartpole_rig node's parameters (one table): the rig itself (RigConfig: mechanics, sensors,
actuator, episodes) and how the node runs it in real time."""

from __future__ import annotations

from dataclasses import dataclass, field

from rig_emulator.cartpole_rig import RigConfig
from snn_mh_core.params import ParamSpec, in_range, param, param_table, validate


@dataclass(frozen=True)
class RigSettings:
    rig: RigConfig = field(default_factory=RigConfig)
    time_scale: float = param(
        1.0, "plant seconds per wall-clock second (1 = real time)", in_range(0.01, 100.0)
    )
    max_consecutive_misses: int = param(
        10,
        "missed deadlines in a row after which the episode is aborted (policy gone)",
        in_range(1, 100000),
    )
    reset_duration_s: float = param(
        0.2, "homing time between episodes [s of plant time]", in_range(0.0, 60.0)
    )
    start_timeout_s: float = param(
        5.0,
        "how long the rig holds the pole for the controller's first command before aborting "
        "the episode [s, wall clock]",
        in_range(0.0, 600.0, lo_open=True),
    )

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(RigSettings)
