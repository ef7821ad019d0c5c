"""Latched announcements (plant/info, policy/layout) taken only from their topic's one publisher.

A worker's plant is the one node that publishes its plant/info, and its policy the one that
publishes its policy/layout (docs/topics.md, "Drop reasons": `announcement_conflict`).  Anyone
on the ROS domain can publish on those topics too, and a latched message outlives a forger
that sent it and left at once, so neither an arriving message nor the graph at its arrival
says who sent it.  What the topic's publishers announce *now* can be asked, though: a fresh
transient-local subscription gets the last message of every publisher that is still there.
So:

* an announcement that arrives while more than one node publishes on its topic is dropped
  (`announcement_conflict`); once one publisher is left, its announcement is read again and
  taken if it is new (a plant restarted while its killed predecessor was still in the graph);
* an announcement that would end the run or change the network (another major contract
  version, another plant, other sizes: the node's handler says so) is read again first, and
  acted on only if the topic's one publisher announces exactly that; otherwise it is dropped
  (`announcement_conflict`): a forger's `{"contract_version": "1.0", ...}` ends nothing;
* every other announcement is taken as it arrives (what a malformed one is, the codec says:
  a `{}` is a `bad_field`).

The node hands each topic a handler `handle(msg, confirmed)` that returns TAKEN, DROPPED (it
counted why) or CONFIRM ("read it again first": it did nothing); with `confirmed` it may act.
"""

from __future__ import annotations

import time

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from snn_mh_contract import contract as c

TAKEN, DROPPED, CONFIRM = "taken", "dropped", "confirm"  # what a handler did with a message
CHECK_S = 0.1  # how often a pending read or re-read is looked at (no timer runs otherwise)
READ_TIMEOUT_S = 3.0  # a read that has not heard every publisher by then is taken as it is
# a reader of the latched topic that keeps one message of each of several publishers
READ_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=16,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


class LatchedRead:
    """What the publishers of a latched topic announce now: a fresh transient-local
    subscription, which gets the last message of every publisher still there."""

    def __init__(self, node, topic: str, expect: String | None):
        self.node, self.expect = node, expect
        self.got: list[String] = []
        self.started = time.monotonic()
        self.sub = node.create_subscription(String, topic, self.got.append, READ_QOS)

    def done(self) -> bool:
        matched = self.sub.get_publisher_count()
        heard = matched >= 1 and len(self.got) >= matched
        return heard or time.monotonic() - self.started > READ_TIMEOUT_S

    def close(self) -> None:
        self.node.destroy_subscription(self.sub)


class Announcements:
    """One latched announcement topic (relative name `topic`) of a node, taken only from its
    one publisher (see the module)."""

    def __init__(self, node, topic: str, counters, what: str, handle):
        self.node, self.counters, self.what, self.handle = node, counters, what, handle
        self.topic = topic
        self.resolved = node.resolve_topic_name(topic)
        self.read: LatchedRead | None = None
        self.reread = False  # read again once one publisher is left
        self.last: str | None = None  # the text of the last announcement taken
        self.last_from: tuple | None = None  # and the publisher (endpoint gid) it came from
        node.create_subscription(String, topic, self.on_message, c.LATCHED_QOS)
        # runs only while a read is pending or a re-read is due: an idle worker's topics cost
        # the executor no wake-ups (a sampler has two of them per worker pair)
        self.timer = node.create_timer(CHECK_S, self.check)
        self.timer.cancel()

    def arm(self) -> None:
        if self.timer.is_canceled():
            self.timer.reset()

    def publishers(self) -> int:
        return self.node.count_publishers(self.resolved)

    def publisher(self) -> tuple | None:
        """The endpoint gid of the topic's one publisher (None: not exactly one)."""
        found = self.node.get_publishers_info_by_topic(self.resolved)
        return tuple(found[0].endpoint_gid) if len(found) == 1 else None

    def taken(self, msg: String) -> None:
        self.last, self.last_from = msg.data, self.publisher()

    def on_message(self, msg: String) -> None:
        n = self.publishers()
        if n > 1:
            self.conflict(f"{n} nodes publish on {self.resolved}, where one may")
            self.reread = True
            self.arm()
            return
        # no publisher in the graph (yet, or any more): read what the topic holds instead
        verdict = self.handle(msg, False) if n == 1 else CONFIRM
        if verdict == TAKEN:
            self.taken(msg)
        elif verdict == CONFIRM:
            if self.read is None:
                self.read = LatchedRead(self.node, self.topic, msg)
                self.arm()
            else:  # a read runs: confirm the latest
                self.read.expect = msg

    def conflict(self, why: str) -> None:
        self.counters.drop("announcement_conflict", f"{self.what}: {why}; not used")

    def check(self) -> None:
        if self.read is None:
            if self.reread and self.publishers() == 1:
                self.reread = False
                self.read = LatchedRead(self.node, self.topic, None)
            elif not self.reread:
                self.timer.cancel()  # nothing pending
            return
        if not self.read.done():
            return
        read, self.read = self.read, None
        read.close()
        n = self.publishers()
        texts = {m.data for m in read.got}  # (two: a publisher that left during the read)
        now = read.got[-1] if n == 1 and len(texts) == 1 else None  # the one publisher's
        confirmed = read.expect is not None and now is not None and now.data == read.expect.data
        if read.expect is not None and not confirmed:
            self.conflict(
                f"an announcement that {self.resolved}'s "
                + ("one publisher does not make" if n == 1 else f"{n} publishers do not agree on")
                + " (a forger that has left?)"
            )
        if n > 1 or len(texts) > 1:
            self.reread = True
        # taken: what it was asked to confirm, or what is new -- another text, or the same from
        # another publisher (a plant restarted while its killed predecessor was in the graph)
        if now is not None and (
            confirmed or now.data != self.last or self.publisher() != self.last_from
        ):
            if self.handle(now, True) == TAKEN:
                self.taken(now)
