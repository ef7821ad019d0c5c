"""snn_controller_node's parameters (one table): the network, the state and command topics,
how the observation is read from the robot's joints, the command table, the watchdog and the
observation limits.

List-valued parameters are tuples here (a dataclass default must be immutable) and ROS
arrays on the node: `commands:=[-10.0, 10.0]`, `joints:=[cart, cart, pole, pole]`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from snn_mh_core.params import (
    ParamSpec,
    in_range,
    one_of,
    param,
    param_table,
    realtime_priority_param,
    validate,
)
from snn_policy.controller_core import FIELDS

STATE_TYPES = ("joint_state", "array")


def _floats(allow_inf: bool):
    """A tuple of numbers: finite, or (allow_inf) also ±inf; never NaN."""

    def check(v):
        return all(
            isinstance(x, float) and (math.isfinite(x) or (allow_inf and not math.isnan(x)))
            for x in v
        )

    return check, "numbers, ±inf allowed (no limit)" if allow_inf else "finite numbers"


def _names():
    return (lambda v: len(v) >= 1 and all(isinstance(x, str) and x for x in v)), (
        "one or more non-empty names"
    )


def _topic():
    return (lambda v: bool(v.strip()) and " " not in v), "a topic name"


@dataclass(frozen=True)
class ControllerSettings:
    """Settings of one deployed controller (docs/deploy.md, "Driving a robot")."""

    params_file: str = param(
        "",
        "the network: a run folder, its best_params.json, or a policy.nir (make export); "
        "required. best_params.json runs as snn_policy runs it, policy.nir through "
        "snn_mh_core.nir_sim",
    )
    state_type: str = param(
        "joint_state",
        "joint_state: sensor_msgs/JointState on state_topic, read through joints and fields; "
        "array: std_msgs/Float64MultiArray whose data is the observation",
        one_of(STATE_TYPES),
    )
    state_topic: str = param("/joint_states", "topic of the robot's state", _topic())
    joints: tuple = param(
        ("cart", "cart", "pole", "pole"),
        "joint of each observation entry, in the network's input order (state_type joint_state)",
        _names(),
    )
    fields: tuple = param(
        ("position", "velocity", "position", "velocity"),
        "field of each observation entry: position or velocity (a velocity the joint does "
        "not report is the finite difference of its positions)",
        ((lambda v: len(v) >= 1 and set(v) <= set(FIELDS)), f"each one of {', '.join(FIELDS)}"),
    )
    differentiate: bool = param(
        False,
        "finite-difference every velocity entry from successive positions, even where the "
        "joint reports a velocity",
    )
    command_topic: str = param(
        "/effort_controller/commands",
        "std_msgs/Float64MultiArray command topic (a ros2_control forward command controller's "
        "~/commands)",
        _topic(),
    )
    commands: tuple = param(
        (-10.0, 10.0),
        "command of each action, command_size values per action, action 0 first (the rig's "
        "training force: -10 N for action 0, +10 N for action 1)",
        _floats(allow_inf=False),
    )
    command_size: int = param(1, "values per command (joints commanded)", in_range(1, 1000))
    safe_command: tuple = param(
        (0.0,),
        "the command sent when no state came for state_timeout_s and while the observation "
        "is outside the limits",
        _floats(allow_inf=False),
    )
    state_timeout_s: float = param(
        0.1,
        "watchdog: no usable state for this long -> the safe command, one warning, a "
        "watchdog event, and the network restarts at the next state [s, wall clock]",
        in_range(0.001, 60.0),
    )
    obs_low: tuple = param(
        (),
        "lower limit of each observation entry ([] = no limits): below it -> the safe "
        "command and an e-stop",
        _floats(allow_inf=True),
    )
    obs_high: tuple = param(
        (),
        "upper limit of each observation entry ([] = no limits); leaving the limits is one "
        "e-stop event, coming back restarts the network",
        _floats(allow_inf=True),
    )
    realtime_priority: int = realtime_priority_param("controller")

    def __post_init__(self):
        validate(self)
        if len(self.joints) != len(self.fields):
            raise ValueError(
                f"joints and fields name one observation entry each: {len(self.joints)} "
                f"joints, {len(self.fields)} fields"
            )
        if len(self.commands) % self.command_size or not self.commands:
            raise ValueError(
                f"commands has {len(self.commands)} values, not a multiple of command_size "
                f"{self.command_size}"
            )
        if len(self.safe_command) != self.command_size:
            raise ValueError(
                f"safe_command has {len(self.safe_command)} values, command_size is "
                f"{self.command_size}"
            )
        if len(self.obs_low) != len(self.obs_high):
            raise ValueError(
                f"obs_low has {len(self.obs_low)} values, obs_high {len(self.obs_high)}"
            )
        if any(lo > hi for lo, hi in zip(self.obs_low, self.obs_high)):
            raise ValueError("every obs_low must be <= its obs_high")

    @property
    def command_table(self) -> list[list[float]]:
        """commands as rows: row a is the command of action a."""
        k = self.command_size
        return [list(self.commands[i : i + k]) for i in range(0, len(self.commands), k)]


PARAMETERS: list[ParamSpec] = param_table(ControllerSettings)
