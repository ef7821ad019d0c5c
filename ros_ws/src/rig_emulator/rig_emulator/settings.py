"""The cartpole_rig node's parameters (one table): the rig itself (RigConfig: mechanics, sensors,
actuator, episodes), how the node runs it in real time, and robot mode (RobotSettings:
no episodes, /joint_states out, force commands in; rig_emulator.robot_mode)."""

from __future__ import annotations

from dataclasses import dataclass, field

from rig_emulator.cartpole_rig import RigConfig
from snn_mh_core.params import (
    ParamSpec,
    in_range,
    one_of,
    param,
    param_table,
    realtime_priority_param,
    validate,
)


def _name():
    return (lambda v: bool(v.strip()) and " " not in v), "a name without spaces"


@dataclass(frozen=True)
class RobotSettings:
    """Parameters of robot mode (declared by cartpole_rig_node in either mode)."""

    rehome_s: float = param(
        2.0,
        "robot mode: after a fall the rig re-homes after this long [s of plant time]",
        in_range(0.0, 600.0),
    )
    joint_state_topic: str = param(
        "/joint_states", "robot mode: topic of the sensor_msgs/JointState readings", _name()
    )
    command_topic: str = param(
        "/effort_controller/commands",
        "robot mode: topic of the force commands (std_msgs/Float64MultiArray, 1 value [N])",
        _name(),
    )
    cart_joint: str = param("cart", "robot mode: name of the cart's prismatic joint", _name())
    pole_joint: str = param("pole", "robot mode: name of the pole's revolute joint", _name())
    min_subscribers: int = param(
        0,
        "robot mode: publish the first reading only once this many subscribers (controller, "
        "recorder) are matched on joint_state_topic; the pole is held meanwhile (0: at once)",
        in_range(0, 1000),
    )
    publish_velocities: bool = param(
        True,
        "robot mode: publish the rig's velocity readings (false: positions only, as a driver "
        "without velocity interfaces)",
    )

    def __post_init__(self):
        validate(self)
        if self.cart_joint == self.pole_joint:
            raise ValueError("cart_joint and pole_joint must differ")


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
    max_deadline_misses: int = param(
        0,
        "missed deadlines in one episode after which it is aborted (deadline_misses), so the "
        "sampler re-runs it rather than score a controller on a late graph (0 = no limit)",
        in_range(0, 100000),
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

    mode: str = param(
        "episodes",
        "episodes: a plant of the training contract (docs/topics.md); robot: no episodes, "
        "/joint_states out, force commands in (docs/deploy.md)",
        one_of(("episodes", "robot")),
    )
    robot: RobotSettings = field(default_factory=RobotSettings)
    realtime_priority: int = realtime_priority_param("rig emulator")

    def __post_init__(self):
        validate(self)


PARAMETERS: list[ParamSpec] = param_table(RigSettings)
