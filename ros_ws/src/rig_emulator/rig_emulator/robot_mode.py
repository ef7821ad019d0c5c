"""Robot mode of the cart-pole rig emulator (`cartpole_rig_node mode:=robot`): a robot on
standard ROS 2 topics instead of a plant of the training contract.

    pub  /joint_states                 sensor_msgs/JointState, every control period
    sub  /effort_controller/commands   std_msgs/Float64MultiArray [force on the cart, N]
    pub  /diagnostics                  uptime, falls, commands received, drops

No episodes: the rig runs until it is stopped.  The mechanics, sensors and delays are those
of episode mode -- the same CartPoleRig core, the same parameters (rig_node.py):

    joint_states   a prismatic joint `cart` (position x [m]) and a revolute joint `pole`
                   (position θ [rad]): positions are the encoder readings, velocities the
                   rig's finite differences of them (what its firmware reports); effort is
                   the force at the cart [N] (and 0 for the unactuated pole).  The header
                   stamp is the rig's plant clock (the wall clock at time_scale 1).
    commands       one value, the force on the cart: it acts actuation_delay_s after it
                   arrives and is held until the next one (zero-order hold); beyond
                   ±force_mag_n it is saturated (counted).
    homing         after homing the rig holds the pole at its (unseeded) initial state and
                   publishes that reading until the first command releases it, as in
                   episode mode; so the clock of the uptime starts with the controller.
    a fall         |θ| > angle_limit_rad, or the cart at an end-of-track switch (|x| >
                   track_limit_m, an e-stop): counted; the motor is off, the pole drops onto
                   its stop (θ = ±90°, on the side it fell to; the cart stays where it is)
                   and lies still for rehome_s of plant time -- the encoders go on reading
                   it -- then the rig re-homes.  Commands meanwhile are counted and ignored.
    uptime         plant time balancing (released and not fallen); the balance intervals
                   between falls are reported one by one.

RobotRig is the ROS-free core (the tests drive it directly); RobotMode wires it to the node.
"""

from __future__ import annotations

import json
import math

import numpy as np
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from rig_emulator.cartpole_rig import CartPoleRig
from rig_emulator.settings import RobotSettings
from snn_mh_contract.node_support import DropCounters

HOLDING, BALANCING, FALLEN = "holding", "balancing", "fallen"
# ros2_control's joint_state_broadcaster and forward command controllers: reliable, depth 10
ROBOT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)
MAX_INTERVALS = 1000  # balance intervals kept for /diagnostics (the most recent)
POLE_STOP_RAD = math.pi / 2  # a fallen pole lies on the track, far outside any limit


class RobotRig:
    """One cart-pole rig without episodes: holding -> balancing -> fallen -> (re-homed)
    holding ..., one `tick()` per control period, `command(force, arrival_s)` in between.

    Plant time advances by control_period_s at every tick, in every state."""

    def __init__(self, rig: CartPoleRig, rehome_s: float):
        self.rig, self.config, self.rehome_s = rig, rig.config, float(rehome_s)
        self.plant_time_s = 0.0
        self.uptime_s = 0.0  # plant time balancing, over the whole run
        self.balance_s = 0.0  # of the current balance (0 unless balancing)
        self.intervals: list[float] = []  # completed balances (each ended by a fall), in s
        self.falls = self.estops = 0
        self.commands = self.ignored = self.saturated = self.silent_periods = 0
        self.commanded = False  # a command arrived during the current period
        self.home()

    def home(self) -> None:
        """Home the rig: a new unseeded initial state, held until the next command."""
        self.reading = self.rig.reset()[0]
        self.state, self.fallen_at = HOLDING, None

    def command(self, force: float, arrival_s: float) -> bool:
        """A force command arrived arrival_s of plant time into the current period; False if
        the rig ignores it (fallen).  The first one after homing releases the pole: its
        period starts now (the caller restarts its timer), with this force."""
        self.commands += 1
        if self.state == FALLEN:
            self.ignored += 1
            return False
        limit = self.config.force_mag_n
        if abs(force) > limit:
            self.saturated += 1
            force = math.copysign(limit, force)
        if self.state == HOLDING:
            self.state, arrival_s = BALANCING, 0.0
        self.rig.command_force(0, force, arrival_s)
        self.commanded = True
        return True

    def tick(self) -> np.ndarray:
        """The control period that ended: integrate it (balancing), or wait; the reading
        (x, ẋ, θ, θ̇) to publish now."""
        T = self.config.control_period_s
        self.plant_time_s += T
        if self.state == BALANCING:
            if not self.commanded:
                self.silent_periods += 1  # the last force is held
            self.commanded = False
            out = self.rig.advance()
            self.reading = out.obs[0]
            self.uptime_s += T
            self.balance_s += T
            if out.terminated[0]:  # a fall (or the end-of-track switch): motor off
                self.falls += 1
                self.estops += int(out.estop[0])
                self.intervals = (self.intervals + [self.balance_s])[-MAX_INTERVALS:]
                self.balance_s, self.state, self.fallen_at = 0.0, FALLEN, self.plant_time_s
                x, theta = self.rig.state[0, 0], self.rig.state[0, 2]
                self.rig.state[0] = (x, 0.0, math.copysign(POLE_STOP_RAD, theta), 0.0)
                self.rig.force[0] = 0.0
                self.rig.pending[0].clear()
        elif self.state == FALLEN:
            if self.plant_time_s - self.fallen_at >= self.rehome_s - 1e-9:
                self.home()
            else:
                self.reading = self.rig.read()[0]  # the pole on its stop
        return self.reading

    @property
    def force(self) -> float:
        """The force at the cart now [N] (0 unless balancing)."""
        return float(self.rig.force[0]) if self.state == BALANCING else 0.0

    def figures(self) -> dict:
        """What /diagnostics reports (plant seconds)."""
        return {
            "state": self.state,
            "plant_time_s": round(self.plant_time_s, 6),
            "uptime_s": round(self.uptime_s, 6),
            "balance_s": round(self.balance_s, 6),
            "longest_balance_s": round(max([self.balance_s, *self.intervals]), 6),
            "balances_s": json.dumps([round(x, 6) for x in self.intervals]),
            "falls": self.falls,
            "track_estops": self.estops,
            "commands_received": self.commands,
            "commands_ignored": self.ignored,
            "commands_saturated": self.saturated,
            "periods_without_command": self.silent_periods,
        }


class RobotCounters(DropCounters):
    """Drop and progress counters plus the rig's figures on /diagnostics."""

    def __init__(self, node, robot: RobotRig):
        self.robot = robot
        super().__init__(node, hardware_id="cartpole_rig")

    def snapshot(self) -> dict:
        return {**super().snapshot(), **self.robot.figures()}


class RobotMode:
    """The node side of robot mode: a timer every control period (wall: control_period_s /
    time_scale), /joint_states out, commands in.  `node` is the cartpole_rig node."""

    def __init__(
        self,
        node,
        rig: CartPoleRig,
        settings: RobotSettings,
        time_scale: float,
        wall_period_ns: int,
    ):
        self.node, self.settings, self.time_scale = node, settings, time_scale
        self.robot = RobotRig(rig, settings.rehome_s)
        self.counters = RobotCounters(node, self.robot)
        self.joint_pub = node.create_publisher(JointState, settings.joint_state_topic, ROBOT_QOS)
        # raw: the bytes are deserialized here, so bytes that are no command are dropped
        node.create_subscription(
            Float64MultiArray, settings.command_topic, self.on_command, ROBOT_QOS, raw=True
        )
        self.start_ns = node.get_clock().now().nanoseconds  # the plant clock's zero
        self.tick_ns = self.start_ns
        self.wall_period_ns = wall_period_ns
        self.timer = node.create_timer(wall_period_ns / 1e9, self.on_tick)
        self.gated = settings.min_subscribers > 0  # no reading before the subscribers match
        if not self.gated:
            self.publish(self.robot.reading)
        cfg = rig.config
        node.get_logger().info(
            f"cart-pole rig, robot mode: {settings.joint_state_topic} every "
            f"{cfg.control_period_s} s (time_scale {time_scale}), force commands on "
            f"{settings.command_topic} (±{cfg.force_mag_n} N, actuation delay "
            f"{cfg.actuation_delay_s} s), re-homing {settings.rehome_s} s after a fall"
        )

    def close(self):
        self.counters.publish_final()

    def on_tick(self):
        now = self.node.get_clock().now().nanoseconds
        if self.gated:
            if self.joint_pub.get_subscription_count() < self.settings.min_subscribers:
                return
            self.gated = False
            self.node.get_logger().info(
                f"{self.settings.min_subscribers} subscribers matched; publishing readings"
            )
        if now - self.tick_ns > 1.5 * self.wall_period_ns and self.robot.state == BALANCING:
            self.counters.count("tick_overruns")  # the emulated plant paused for a while
        self.tick_ns = now
        falls, state = self.robot.falls, self.robot.state
        reading = self.robot.tick()
        if self.robot.falls > falls:
            self.node.get_logger().warning(
                f"fall {self.robot.falls} after {self.robot.intervals[-1]:.2f} s balancing "
                f"(x {reading[0]:.3f} m, θ {reading[2]:.3f} rad); re-homing in "
                f"{self.settings.rehome_s} s"
            )
        elif state == FALLEN and self.robot.state == HOLDING:
            self.node.get_logger().info("re-homed; holding the pole until the next command")
        self.publish(reading)

    def publish(self, reading: np.ndarray):
        s = self.settings
        msg = JointState()
        stamp_ns = self.start_ns + int(round(self.robot.plant_time_s * 1e9))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        msg.name = [s.cart_joint, s.pole_joint]
        msg.position = [float(reading[0]), float(reading[2])]
        if s.publish_velocities:
            msg.velocity = [float(reading[1]), float(reading[3])]
        msg.effort = [self.robot.force, 0.0]
        self.joint_pub.publish(msg)
        self.counters.count("joint_states")

    def on_command(self, data: bytes):
        arrived_ns = self.node.get_clock().now().nanoseconds
        try:
            msg = deserialize_message(data, Float64MultiArray)
        except Exception as exc:  # rclpy raises RMWError on bytes it cannot read
            self.counters.drop("bad_layout", f"not a serialized Float64MultiArray: {exc}")
            return
        if len(msg.data) != 1:
            self.counters.drop(
                "wrong_size", f"command of {len(msg.data)} values; the cart takes 1 (force, N)"
            )
            return
        force = float(msg.data[0])
        if not math.isfinite(force):
            self.counters.drop("non_finite", f"command {force}")
            return
        releasing = self.robot.state == HOLDING
        arrival_s = max(0, arrived_ns - self.tick_ns) / 1e9 * self.time_scale
        if self.robot.command(force, arrival_s) and releasing:
            self.timer.reset()  # the first period starts now, with this command
            self.tick_ns = arrived_ns
            self.node.get_logger().info("released: the controller has the pole")
