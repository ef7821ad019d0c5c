"""snn_controller node: a trained SNN as a robot controller on standard ROS 2 topics.

    sub  state_topic    /joint_states (sensor_msgs/JointState), or a Float64MultiArray state
    pub  command_topic  /effort_controller/commands (std_msgs/Float64MultiArray)
    pub  /diagnostics   commands, latency percentiles, watchdog and e-stop events, drops

Every state message is answered in its own callback: the observation is read from it, the
LIF network steps once (its membrane state carried over from the previous state), and the
command of the chosen action is published.  The rules -- observation, limits, watchdog,
membrane resets -- are in snn_policy.controller_core; this node wires them to topics, a
timer and parameters (snn_policy.controller_settings).  docs/deploy.md tells the whole story.

QoS: the state subscription is best effort, depth 10: it matches reliable and best-effort
publishers, and every state delivered is stepped, in order, as in training (one LIF step per
control period); a controller that fell behind catches up within its queue, and the robot
holds the last command it got.  Commands are reliable, depth 10 (ros2_control's forward
command controllers subscribe so).

Latency (on /diagnostics, in µs over the whole run): `latency` from the state's source
timestamp (when the robot's driver wrote it; the same host's clock) to the command's publish,
`compute` from its arrival at this process to the publish.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from snn_mh_contract.contract import ContractError, decode_joint_state
from snn_mh_contract.node_support import (
    ConfigError,
    DropCounters,
    declare_table,
    run_node,
    set_realtime_priority,
)
from snn_policy.controller_core import (
    Controller,
    JointStateReader,
    LatencyHistogram,
    NetworkError,
    StateRejected,
    load_network,
    read_array,
)
from snn_policy.controller_settings import PARAMETERS, ControllerSettings

STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT
)
WAITING_S = 5.0  # without any state for this long after the start, say so (once)
COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)


def declare_settings(node) -> ControllerSettings:
    """Declare the table's parameters (typed, read-only, described; arrays as ROS arrays) and
    validate them."""
    values = declare_table(node, PARAMETERS)
    try:
        return ControllerSettings(**values)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


class ControllerCounters(DropCounters):
    """The node's drop and progress counters, plus the latency percentiles."""

    def __init__(self, node, latency: LatencyHistogram, compute: LatencyHistogram):
        self.latency, self.compute = latency, compute
        self.commands = self.safe_commands = 0  # counted per state: plain attributes
        super().__init__(node, hardware_id="snn_controller")

    def snapshot(self) -> dict:
        for name in ("commands", "safe_commands"):  # as the other counters: once counted
            if getattr(self, name):
                self.stats[name] = getattr(self, name)
        out = super().snapshot()
        for name, hist in (("latency", self.latency), ("compute", self.compute)):
            for key, value in hist.summary().items():
                if key != "n" and value is not None:
                    out[f"{name}_{key}"] = round(value, 1)
        return out


class SnnController(Node):
    def __init__(self):
        super().__init__("snn_controller")
        cfg = self.settings = declare_settings(self)
        if not cfg.params_file:
            raise ConfigError(
                "params_file is required: a run folder, its best_params.json or a policy.nir"
            )
        try:
            self.network = load_network(cfg.params_file)
        except NetworkError as exc:
            raise ConfigError(f"params_file: {exc}") from exc
        net = self.network
        commands = np.array(cfg.command_table)
        if len(commands) != net.n_actions:
            raise ConfigError(
                f"the network has {net.n_actions} actions, commands has {len(commands)} "
                f"(command_size {cfg.command_size}): one command per action"
            )
        obs_dim = len(cfg.joints) if cfg.state_type == "joint_state" else net.obs_dim
        if obs_dim != net.obs_dim:
            raise ConfigError(
                f"the network takes {net.obs_dim} observations, joints/fields name {obs_dim}"
            )
        try:
            self.controller = Controller(
                net,
                commands,
                cfg.safe_command,
                cfg.obs_low or None,
                cfg.obs_high or None,
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.reader = (
            JointStateReader(cfg.joints, cfg.fields, cfg.differentiate)
            if cfg.state_type == "joint_state"
            else None
        )
        self.latency, self.compute = LatencyHistogram(), LatencyHistogram()
        self.counters = ControllerCounters(self, self.latency, self.compute)
        self.command_pub = self.create_publisher(Float64MultiArray, cfg.command_topic, COMMAND_QOS)
        # every command the controller can send (its table's rows and the safe command, which
        # live as long as it does), serialized once: id of the array -> its message's bytes
        self.serialized = {
            id(row): serialize_message(Float64MultiArray(data=row.tolist()))
            for row in (*self.controller.command_rows, self.controller.safe)
        }
        self.msg_type = JointState if self.reader is not None else Float64MultiArray
        set_realtime_priority(self, cfg.realtime_priority)  # before the first state
        # raw: the bytes are deserialized here, so bytes that are no such message are dropped
        self.create_subscription(self.msg_type, cfg.state_topic, self.on_state, STATE_QOS, raw=True)
        self.last_state = None  # monotonic time of the last usable state (None: none yet)
        self.started, self.waiting_said = time.monotonic(), False
        self.starved = False  # the watchdog has tripped and no state came since
        self.create_timer(cfg.state_timeout_s / 4, self.watchdog)
        topics = [self.resolve_topic_name(t) for t in (cfg.state_topic, cfg.command_topic)]
        self.get_logger().info(
            f"controlling with {net.describe()}; states on {topics[0]} ({cfg.state_type}), "
            f"commands on {topics[1]}, "
            f"{cfg.command_table} by action, safe {list(cfg.safe_command)}"
        )

    # -- states -> commands -----------------------------------------------------------------------
    def on_state(self, data: bytes, info: dict):
        received = time.time_ns()
        if self.reader is not None:
            try:  # the bytes read by hand (snn_mh_contract.cdr): no message object
                sec, nanosec, names, positions, velocities = decode_joint_state(data)
            except ContractError as exc:
                self.counters.drop(exc.reason, exc.detail)
                return
        else:
            try:
                msg = deserialize_message(data, Float64MultiArray)
            except Exception as exc:  # rclpy raises RMWError on bytes it cannot read
                self.counters.drop("bad_layout", f"not a serialized Float64MultiArray: {exc}")
                return
        try:
            if self.reader is not None:
                stamp = sec + nanosec * 1e-9
                obs = self.reader.read(names, positions, velocities, stamp or received * 1e-9)
            else:
                obs = read_array(msg.data, self.network.obs_dim)
        except StateRejected as exc:
            self.counters.drop(exc.reason, exc.detail)
            return
        now = time.monotonic()
        if self.starved:
            self.get_logger().info(
                f"states again after {now - self.last_state:.2f} s; the network restarts"
            )
            self.starved = False
        self.last_state = now
        decision = self.controller.step(obs)
        if decision.estop == "entered":
            self.counters.count("estop_events")
            self.get_logger().warning(
                f"e-stop: {self.controller.limits_problem(obs)} outside the limits; sending "
                f"the safe command until the robot is back inside"
            )
        elif decision.estop == "inside":
            self.reader_reset()
            self.get_logger().info("back inside the limits (re-homed); the network restarts")
        if decision.action is None:
            self.counters.count("states_outside_limits")
        self.publish(decision.command, safe=decision.action is None)
        sent = time.time_ns()
        self.latency.add((sent - info["source_timestamp"]) * 1e-9)
        self.compute.add((sent - received) * 1e-9)

    def publish(self, command: np.ndarray, safe: bool):
        data = self.serialized.get(id(command))  # the table's rows and the safe command
        if data is None:  # any other array (none today): serialized for this publish
            data = serialize_message(Float64MultiArray(data=command.tolist()))
        self.command_pub.publish(data)
        self.counters.commands += 1  # attributes, not a Counter: nothing to hash per state
        if safe:
            self.counters.safe_commands += 1

    def reader_reset(self):
        if self.reader is not None:
            self.reader.reset()

    # -- watchdog ---------------------------------------------------------------------------------
    def watchdog(self):
        if self.last_state is None and not self.waiting_said:
            if time.monotonic() - self.started > WAITING_S:  # say once why nothing happens
                self.waiting_said = True
                self.get_logger().warning(
                    f"no usable state on {self.resolve_topic_name(self.settings.state_topic)} "
                    f"after {WAITING_S:g} s: is the robot publishing, on this ROS_DOMAIN_ID?"
                )
        if self.last_state is None or self.starved:
            return  # armed by the first state; one event per silence
        silent = time.monotonic() - self.last_state
        if silent < self.settings.state_timeout_s:
            return
        self.starved = True
        self.counters.count("watchdog_events")
        self.controller.restart()
        self.reader_reset()
        self.publish(self.controller.safe, safe=True)
        self.get_logger().warning(
            f"watchdog: no state for {silent:.3f} s (state_timeout_s "
            f"{self.settings.state_timeout_s}); sent the safe command "
            f"{self.controller.safe.tolist()}"
        )

    def close(self):
        self.counters.publish_final()  # final counters, for recorders and monitors


def main(args=None):
    raise SystemExit(run_node(SnnController, args, lean=True))


if __name__ == "__main__":
    main()
