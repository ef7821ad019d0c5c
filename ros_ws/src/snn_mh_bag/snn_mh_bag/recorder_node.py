"""recorder node: records topics of the graph into a rosbag2 bag (MCAP or sqlite3, version 9).

It subscribes with raw=True and writes the CDR bytes exactly as they arrived (rclpy's
serialize_message would re-pad some types), stamped with the receive time, under the real
type name, the type hash and the QoS the publishers offer.  Topics are found by polling the
graph, so topics that appear later are picked up; the contract's topics are subscribed at
start so nothing of a run is missed while discovery settles.

Every message the middleware reports lost (QoS "message lost" event) is counted in
`dropped.message_lost` on /diagnostics, and the per-topic counts are written on close.

The high-rate step topics (plant/state, policy/action, in any namespace) are not handed to
the executor one message at a time: the recorder gets two messages per lockstep round where
the plant and the policy get one each, and rclpy's per-callback cost would make it the
slowest process of the graph, falling behind until the history overflows.  Their
subscriptions live on a helper node that no executor spins; a timer takes everything queued
every `drain_period_s` (stamped with the middleware's receive time), so each message costs a
take, not an executor round.
"""

from __future__ import annotations

import fnmatch
import importlib
import json
import sqlite3

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from snn_mh_bag.bag_writer import BagWriter
from snn_mh_bag.settings import PARAMETERS, RecorderSettings
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    EXIT_WRITE_FAILED,
    ConfigError,
    DropCounters,
    declare_table,
    run_node,
)

STEP_TOPICS = [c.TOPIC_STATE, c.TOPIC_ACTION]
CONTRACT_TYPES = {
    c.TOPIC_PLANT_INFO: "std_msgs/msg/String",
    c.TOPIC_POLICY_LAYOUT: "std_msgs/msg/String",
    c.TOPIC_EPISODE_REQUEST: "std_msgs/msg/String",
    c.TOPIC_EPISODE_RESULT: "std_msgs/msg/String",
    c.TOPIC_DECISION: "std_msgs/msg/String",
    c.TOPIC_RUN_INFO: "std_msgs/msg/String",
    c.TOPIC_PROGRESS: "std_msgs/msg/String",
    c.TOPIC_STATE: "std_msgs/msg/Float64MultiArray",
    c.TOPIC_ACTION: "std_msgs/msg/Int64MultiArray",
    c.TOPIC_DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
}
ALWAYS = [c.TOPIC_EPISODE_REQUEST, c.TOPIC_EPISODE_RESULT, c.TOPIC_DECISION]  # never excluded


def is_topic(name: str, contract_topic: str) -> bool:
    """A contract topic in any namespace (worker pairs live in /<ns>/plant/..., /<ns>/mh/...)."""
    return name.endswith("/" + contract_topic)


def message_class(msgtype: str):
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def to_bag_qos(profile) -> Qos:
    t = lambda d: QosTime(int(d.nanoseconds // 10**9), int(d.nanoseconds % 10**9))  # noqa: E731
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=t(profile.deadline),
        lifespan=t(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=t(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


class Recorder(Node):
    def __init__(self):
        super().__init__("recorder")
        self.finished = Future()  # set (exit code) if the bag cannot be written
        self.failed = False
        try:
            settings = RecorderSettings(**declare_table(self, PARAMETERS))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.output, storage = settings.output_dir, settings.storage
        self.topics, self.exclude = list(settings.topics), list(settings.exclude_topics)
        self.include_steps = settings.record_steps
        self.flush_period_s, self.queue_depth = settings.flush_period_s, settings.queue_depth
        self.drain_period_s = settings.drain_period_s
        self.topics = [t for t in self.topics if t]
        # never added to an executor: its subscriptions are drained by self.drain()
        self.bulk = rclpy.create_node(
            f"{self.get_name()}_steps", namespace=self.get_namespace(), context=self.context
        )
        self.bulk_subs: dict[str, object] = {}
        self.counters = DropCounters(self, hardware_id="recorder")
        try:
            self.bag = BagWriter(self.output, storage)
        except Exception as exc:
            raise ConfigError(f"cannot create bag {self.output}: {exc}") from exc
        self.subs = {}
        for topic in CONTRACT_TYPES:
            name = self.resolve_topic_name(topic)
            if self.wanted(name):
                self.subscribe(name, CONTRACT_TYPES[topic])
        self.create_timer(0.2, self.discover)
        self.create_timer(self.flush_period_s, self.flush)
        self.create_timer(self.drain_period_s, self.drain)
        self.get_logger().info(f"recording into {self.output} ({storage}); ready")

    def wanted(self, name: str) -> bool:
        if any(is_topic(name, t) for t in ALWAYS):
            return True
        if not self.include_steps and any(is_topic(name, t) for t in STEP_TOPICS):
            return False
        if any(fnmatch.fnmatch(name, pat) for pat in self.exclude):
            return False
        return not self.topics or any(fnmatch.fnmatch(name, pat) for pat in self.topics)

    def discover(self):
        for name, types in self.get_topic_names_and_types():
            if name in self.subs or not self.wanted(name):
                continue
            if len(types) != 1:
                self.counters.drop("ambiguous_type", f"{name} has types {types}; not recorded")
                continue
            self.subscribe(name, types[0])
        self.update_offered_qos()
        for name, sub in self.subs.items():  # launchers wait for these lines before starting
            if sub is not None and not sub["matched"] and sub["sub"].get_publisher_count() > 0:
                sub["matched"] = True
                self.get_logger().info(f"matched {name}")

    def publishers_of(self, name):
        return [
            p for p in self.get_publishers_info_by_topic(name) if p.node_name != self.get_name()
        ]

    def subscribe(self, name: str, msgtype: str):
        try:
            cls = message_class(msgtype)
        except (ImportError, AttributeError, ValueError):
            self.counters.drop("unknown_type", f"{name}: cannot import {msgtype}")
            self.subs[name] = None
            return
        # Ask for the weakest QoS every publisher can serve, but latched data if offered.
        offered = self.publishers_of(name)
        durable = bool(offered) and all(
            p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
        )
        if any(
            is_topic(name, t) for t in (c.TOPIC_PLANT_INFO, c.TOPIC_POLICY_LAYOUT, c.TOPIC_RUN_INFO)
        ):
            durable = True
        reliable = not offered or all(
            p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in offered
        )
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.queue_depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE,
        )
        events = SubscriptionEventCallbacks(message_lost=lambda info, n=name: self.on_lost(n, info))
        self.subs[name] = {"type": msgtype, "registered": False, "pending": [], "matched": False}
        if any(is_topic(name, t) for t in STEP_TOPICS):
            self.subs[name]["sub"] = self.bulk_subs[name] = self.bulk.create_subscription(
                cls, name, lambda _data: None, qos, raw=True
            )
        else:
            self.subs[name]["sub"] = self.create_subscription(
                cls,
                name,
                lambda data, n=name: self.on_message(n, data),
                qos,
                raw=True,
                event_callbacks=events,
            )
        self.get_logger().info(f"recording {name} [{msgtype}]")

    def update_offered_qos(self):
        """Register a topic in the bag once its publishers (and their QoS, type hash) are known."""
        for name, sub in self.subs.items():
            if sub is None or sub["registered"]:
                continue
            offered = self.publishers_of(name)
            if not offered and not sub["pending"]:
                continue
            self.register(name, sub, offered)

    def register(self, name, sub, offered):
        type_hash = None
        for p in offered:
            h = p.topic_type_hash
            if getattr(h, "version", 0) == 1:
                type_hash = "RIHS01_" + bytes(h.value).hex()
                break
        if not self.guarded(
            self.bag.add_topic,
            name,
            sub["type"],
            type_hash,
            [to_bag_qos(p.qos_profile) for p in offered],
        ):
            return
        sub["registered"] = True
        for stamp, data in sub["pending"]:
            self.write(name, stamp, data)
        sub["pending"] = []

    def drain(self):
        """Take every queued message of the step topics (see the module docstring)."""
        for name, sub in self.bulk_subs.items():
            with sub.handle:
                while (taken := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                    data, info = taken
                    self.on_message(name, data, info["received_timestamp"])

    def on_message(self, name: str, data: bytes, stamp: int | None = None):
        if stamp is None:
            stamp = self.get_clock().now().nanoseconds
        sub = self.subs[name]
        if not sub["registered"]:
            offered = self.publishers_of(name)
            if not offered:
                sub["pending"].append((stamp, bytes(data)))
                return
            self.register(name, sub, offered)
        self.write(name, stamp, data)
        self.counters.count("messages")

    def write(self, name: str, stamp: int, data) -> None:
        """Write one message; a write error (full disk) stops the recorder with one line."""
        self.guarded(self.bag.write, name, stamp, data)

    def flush(self) -> None:
        """Make the bag durable (timer); a write error stops the recorder as in write()."""
        self.guarded(self.bag.flush)

    def guarded(self, operation, *args) -> bool:
        """Run one operation on the bag's files; False once they cannot be written (full disk,
        read-only folder): then the recorder stops with one line and exit code 4, and leaves
        the files as they are, for bag_recover.  Every write to the bag goes through here."""
        if self.failed:
            return False
        try:
            operation(*args)
            return True
        except (OSError, sqlite3.Error) as exc:  # sqlite3 storage: "database or disk is full"
            why = getattr(exc, "strerror", None) or exc
            self.get_logger().error(
                f"cannot write the bag {self.output}: {why}; stopping the "
                f"recorder (the bag up to here can be repaired with bag_recover on a disk with "
                f"space)"
            )
            self.failed = True
            if not self.finished.done():
                self.finished.set_result(EXIT_WRITE_FAILED)
            return False

    def on_lost(self, name, info):
        self.counters.drop("message_lost", f"{name}: {info.total_count_change} lost")
        self.counters.drops["message_lost"] += max(0, int(info.total_count_change) - 1)

    def close(self):
        if self.failed:  # the disk is full: leave the files as they are, for bag_recover
            self.bulk.destroy_node()
            return
        self.drain()  # what arrived since the last drain
        for name, sub in self.subs.items():
            if sub is not None and not sub["registered"] and sub["pending"]:
                self.register(name, sub, [])
        counts = {"per_topic": self.bag.counts, "dropped": dict(self.counters.drops)}
        self.bag.writer.set_custom_data("snn_mh.recorder_counts", json.dumps(counts))
        closed = self.guarded(self.bag.close)  # its summary and metadata.yaml: writes too
        self.bulk.destroy_node()
        if closed:
            self.get_logger().info(
                f"bag closed: {sum(self.bag.counts.values())} messages in {self.output}"
            )


def main(args=None):
    made = []

    def recorder():
        made.append(Recorder())
        return made[-1]

    code = run_node(recorder, args)
    # a bag that could not be written, even while closing it at shutdown: exit code 4
    raise SystemExit(EXIT_WRITE_FAILED if made and made[-1].failed else code)


if __name__ == "__main__":
    main()
