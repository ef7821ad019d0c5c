"""What every node of the graph shares: validated parameters, drop counters published on
/diagnostics, and the start/spin/shutdown idiom with a clean exit code.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections import Counter

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from snn_mh_contract.contract import (
    DIAGNOSTICS_QOS,
    TOPIC_DIAGNOSTICS,
    TOPIC_EPISODE_REQUEST,
    ContractError,
    EpisodeRequest,
    decode_request,
)

EXIT_OK = 0
EXIT_CONFIG_ERROR = 2
EXIT_NO_PROGRESS = 3  # the run cannot go on (an episode that always aborts, no graph)
EXIT_WRITE_FAILED = 4  # the node could not write its files (full disk, read-only folder)
EXIT_INTERRUPTED = 130
# what each exit code of a node or a front door means (docs/faults.md)
EXIT_CODES = {
    EXIT_OK: "done",
    1: "failed (see the lines above)",
    EXIT_CONFIG_ERROR: "configuration error (a bad argument or parameter)",
    EXIT_NO_PROGRESS: "no progress (the run cannot go on; its checkpoint is kept)",
    EXIT_WRITE_FAILED: "cannot write its files (a full disk or a read-only folder)",
    EXIT_INTERRUPTED: "interrupted",
}
ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}  # every rclpy node has these

_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_STRING_ARRAY,
}  # lists are lists of strings here


class ConfigError(ValueError):
    """A parameter value the node cannot run with; the node exits with EXIT_CONFIG_ERROR."""


def declare_table(node, specs, check_unknown: bool = True) -> dict:
    """Declare one typed, read-only, described parameter per row of a parameter table
    (snn_mh_core.params.ParamSpec) and return {name: validated value}.

    A float parameter also takes an integer literal (`proposal_std:=1` means 1.0), so a value
    out of range is refused for its range, whatever its literal looks like.  A ConfigError
    names the parameter, the value and the rule.
    """
    values = {}
    for spec in specs:
        if spec.type is tuple:
            values[spec.name] = _declare_array(node, spec)
            continue
        dynamic = spec.type is float  # accept 1 as well as 1.0; checked below
        descriptor = ParameterDescriptor(
            name=spec.name,
            type=ParameterType.PARAMETER_NOT_SET if dynamic else _TYPES[spec.type],
            description=spec.description,
            read_only=True,
            additional_constraints=spec.constraint,
            dynamic_typing=dynamic,
        )
        try:
            value = node.declare_parameter(spec.name, spec.default, descriptor).value
        except Exception as exc:  # rclpy raises InvalidParameterTypeException etc. on a wrong type
            raise ConfigError(f"parameter {spec.name!r}: {exc}") from exc
        value, deprecated = spec.canonical(value)
        if deprecated:
            node.get_logger().warning(deprecated)
        problem = spec.problem(value)
        if problem:
            raise ConfigError(f"parameter {problem}")
        values[spec.name] = float(value) if dynamic else value
    if check_unknown:  # a typo, or a parameter of another node: refuse it, never ignore it
        reject_unknown_parameters(node)
    return values


def _declare_array(node, spec) -> tuple:
    """A tuple row of a table is a ROS array, declared with dynamic typing so that `[1, 2]`
    means `[1.0, 2.0]` and `[]` (which ROS passes as "no value") means an empty tuple.  A
    tuple of names is a string array; any other a double array."""
    names = bool(spec.default) and all(isinstance(x, str) for x in spec.default)
    descriptor = ParameterDescriptor(
        name=spec.name,
        type=ParameterType.PARAMETER_NOT_SET,
        description=spec.description,
        read_only=True,
        additional_constraints=spec.constraint,
        dynamic_typing=True,
    )
    value = node.declare_parameter(spec.name, list(spec.default), descriptor).value
    value = () if value is None else value
    if isinstance(value, (str, bytes, bool, int, float)):
        raise ConfigError(f"parameter {spec.name} must be an array, got {value!r}")
    value = tuple(value)
    if not names and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        value = tuple(float(x) for x in value)
    problem = spec.problem(value)
    if problem:
        raise ConfigError(f"parameter {problem}")
    return value


def reject_unknown_parameters(node) -> None:
    """ConfigError if the node was given a parameter it did not declare (call after the last
    declaration)."""
    declared = set(node._parameters)
    unknown = sorted(set(getattr(node, "_parameter_overrides", {})) - declared - ROS_PARAMETERS)
    if unknown:
        raise ConfigError(
            f"unknown parameter(s) {', '.join(map(repr, unknown))} for node "
            f"{node.get_name()!r}; it has: "
            f"{', '.join(sorted(declared - ROS_PARAMETERS))}"
        )


def set_realtime_priority(node, priority: int) -> bool:
    """Run every thread of this process (the node's wait loop and the middleware's receive
    threads, which hand it the messages) under SCHED_FIFO at `priority` (1..99; 0: leave the
    scheduling alone), as ros2_control's controller_manager does with its `thread_priority`:
    a ready real-time thread runs before any normal one, so other work on the machine cannot
    delay a state's delivery or its answer.  Threads started later inherit it.  If the OS
    refuses (no root, CAP_SYS_NICE or RLIMIT_RTPRIO; not Linux) the node logs one line and
    runs at normal priority; True if it was applied."""
    if priority <= 0:
        return False
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
        for tid in threads:  # the policy is per thread on Linux
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # EPERM; no /proc or no sched_setscheduler
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        node.get_logger().warning(
            f"realtime_priority {priority}: the OS refused SCHED_FIFO ({why}; it needs root, "
            f"CAP_SYS_NICE or an rtprio limit); running at normal priority"
        )
        return False
    node.get_logger().info(f"SCHED_FIFO priority {priority} on {len(threads)} threads")
    return True


class DropCounters:
    """Counts dropped/abnormal inputs by reason, logs them (throttled) and reports them on
    /diagnostics together with the node's progress counters.

    Dropped episode requests are also counted apart (`requests_dropped`) and the last one's
    reason and detail reported (`last_request_drop`): a requester reads them to tell a plant
    that refuses its requests from one that is merely slow (docs/topics.md, "Diagnostics")."""

    def __init__(self, node, hardware_id: str = "", period_s: float = 1.0):
        self.node = node
        self.hardware_id = hardware_id
        self.drops = Counter()
        self.stats = Counter()
        self.last_request_drop = ""
        self.frozen: dict | None = None  # what snapshot() and publish() give from freeze() on
        self._last_log = {}
        self._pub = node.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish)

    def drop(self, reason: str, detail: str = ""):
        self.drops[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -1e9) >= 1.0:  # at most one line per reason per second
            self._last_log[reason] = now
            self.node.get_logger().warning(
                f"dropped input ({reason}, total {self.drops[reason]}): {detail}"
            )

    def drop_request(self, reason: str, detail: str = ""):
        """drop() for an episode request, also counted as `requests_dropped`."""
        self.drop(reason, detail)
        self.stats["requests_dropped"] += 1
        self.last_request_drop = f"{reason}: {detail}"[:MAX_DETAIL]

    def decode(self, decoder, msg, what: str, *args, **kwargs):
        """decoder(msg, ...), or None after counting and logging a ContractError."""
        try:
            return decoder(msg, *args, **kwargs)
        except ContractError as exc:
            self.drop(exc.reason, f"{what}: {exc.detail}")
            return None

    def count(self, name: str, n: int = 1):
        self.stats[name] += n

    def state(self) -> dict:
        """The counts, to carry over a restart (restore())."""
        return {"drops": dict(self.drops), "stats": dict(self.stats)}

    def restore(self, state: dict | None) -> None:
        """Add counts saved by state() (a resumed run continues its counters)."""
        for key, counter in (("drops", self.drops), ("stats", self.stats)):
            for name, n in (state or {}).get(key, {}).items():
                counter[name] += int(n)

    def freeze(self) -> dict:
        """Fix the counts reported from now on (a finished sampler: its last /diagnostics report
        is its summary.json's counters, whatever still arrives); returns them."""
        self.frozen = self.snapshot()
        return self.frozen

    def snapshot(self) -> dict:
        if self.frozen is not None:
            return dict(self.frozen)
        out = {f"dropped.{k}": v for k, v in sorted(self.drops.items())}
        out.update({k: v for k, v in sorted(self.stats.items())})
        out["dropped.total"] = sum(self.drops.values())
        return out

    def publish(self):
        values = self.snapshot()
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if values["dropped.total"] else DiagnosticStatus.OK,
            name=self.node.get_fully_qualified_name(),
            hardware_id=self.hardware_id,
            message=f"{values['dropped.total']} inputs dropped",
        )
        if self.last_request_drop:
            values["last_request_drop"] = self.last_request_drop
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)

    def publish_final(self, timeout_s: float = 1.0):
        """The counters at the stop, delivered: a node that exits right after a publish can
        take unsent data with it (the recorder then holds an older report), so wait -- at most
        timeout_s -- until every subscriber has acknowledged them."""
        self.publish()
        self._pub.wait_for_all_acked(Duration(seconds=timeout_s))


MAX_DETAIL = 300  # characters of a drop's detail on /diagnostics


class RequestIntake:
    """How a plant or a policy takes an episode request (docs/topics.md P17, P18): from the one
    sampler of the run only -- while more than one node publishes on mh/episode_request (a
    forger, a sampler started twice) every request is dropped as `request_conflict`, and the
    sampler, which sees the same conflict, re-sends what is in flight under a higher attempt
    once it is alone again -- and decoded and checked; every drop is also counted as a dropped
    request (DropCounters.drop_request)."""

    def __init__(self, node, counters: DropCounters):
        self.node, self.counters = node, counters
        self.topic = node.resolve_topic_name(TOPIC_EPISODE_REQUEST)

    def take(self, msg, n_params: int | None = None) -> EpisodeRequest | None:
        senders = self.node.count_publishers(self.topic)
        if senders > 1:
            self.refuse(
                "request_conflict",
                f"{senders} nodes publish on {self.topic}; ignoring requests until one is left",
            )
            return None
        try:
            return decode_request(msg, n_params)
        except ContractError as exc:
            self.refuse(exc.reason, f"episode request: {exc.detail}")
            return None

    def refuse(self, reason: str, detail: str) -> None:
        """Drop a request (after the node's own checks, e.g. theta_mismatch)."""
        self.counters.drop_request(reason, detail)


class LeanLoop:
    """One node's wait loop without rclpy's per-wake executor work (the wait lever of
    docs/performance.md).  It waits on the node's subscriptions and timers only, in one wait
    set made once (entities entered once, re-added each wake: rcl_wait needs that, and it is a
    C call each), and calls a ready timer or subscription itself (call_timer / take_message,
    then its callback): timers first, then one message per ready subscription, in the node's
    order, as SingleThreadedExecutor does.  Everything else a node has -- the parameter and
    type-description services, QoS event handlers, clients, guard conditions -- is served by
    the executor's own spin_once(0) every `housekeeping_s`, which also picks up entities
    created later (the lists are compared then).

    For nodes whose callbacks are plain functions (not coroutines).
    """

    def __init__(self, node, executor, housekeeping_s: float = 0.2):
        from rclpy.impl.implementation_singleton import rclpy_implementation

        self._rclpy = rclpy_implementation
        self.node, self.executor = node, executor
        self.context = node.context
        self.housekeeping_s = housekeeping_s
        self._stack = None
        self._entities = None
        self._next_housekeeping = 0.0

    def _build(self, subs, timers):
        from contextlib import ExitStack

        from rclpy.subscription import Subscription

        self.close()
        self._stack = ExitStack()
        for entity in (*subs, *timers):
            self._stack.enter_context(entity.handle)  # in use: not destroyed while we wait on it
        self._stack.enter_context(self.context.handle)
        self._wait_set = self._rclpy.WaitSet(
            len(subs), 0, len(timers), 0, 0, 0, self.context.handle
        )
        message_only = Subscription.CallbackType.MessageOnly
        self._subs = [(s, s.handle, s._callback_type is message_only) for s in subs]
        self._timers = [(t, t.handle) for t in timers]
        self._entities = (subs, timers)

    def spin_once(self, timeout_sec: float) -> None:
        now = time.monotonic()
        if self._entities is None or now >= self._next_housekeeping:
            self._next_housekeeping = now + self.housekeeping_s
            self.executor.spin_once(timeout_sec=0)  # services, QoS events, ...
            entities = (list(self.node.subscriptions), list(self.node.timers))
            if entities != self._entities:
                self._build(*entities)
        ws = self._wait_set
        ws.clear_entities()
        for _, handle in self._timers:
            ws.add_timer(handle)
        for _, handle, _ in self._subs:
            ws.add_subscription(handle)
        ws.wait(int(min(timeout_sec, self.housekeeping_s) * 1e9))
        if not self.context.ok():
            return
        ready = ws.get_ready_entities("timer")
        for timer, handle in self._timers:
            if handle.pointer in ready and handle.is_timer_ready():
                handle.call_timer()
                timer.callback()
        ready = ws.get_ready_entities("subscription")
        for sub, handle, message_only in self._subs:
            if handle.pointer in ready:
                taken = handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    continue
                if message_only:
                    sub.callback(taken[0])
                else:
                    sub.callback(*taken)

    def close(self):
        if self._stack is not None:
            self._stack.close()
            self._stack, self._entities = None, None


def run_node(node_factory, args=None, until_finished: bool = False, lean: bool = False) -> int:
    """Create the node, spin one executor until SIGINT/SIGTERM (or node.finished), shut down.

    lean=True waits with LeanLoop instead of SingleThreadedExecutor.spin_once (the step-path
    nodes; SNN_MH_SPIN=executor in the environment turns it off).

    A ConfigError while constructing the node is reported on stderr and gives exit code 2.
    A node's `finished` Future (if it has one) ends the spin and its result (an int)
    is the exit code; a signal before that gives 130.

    Signals are handled here rather than by rclpy's handler, which raises KeyboardInterrupt at
    an arbitrary point (even inside a half-built executor).  Ours only records the signal --
    it takes no lock, so it cannot deadlock with the interrupted code -- and the spin loop
    below, whose wait is bounded, shuts down between two callbacks.
    """
    received = []

    def on_signal(signum, _frame):
        received.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl could not parse the command line, e.g. `-p name:=` (empty)
        why = str(exc).split(", at ")[0].replace("failed to initialize rcl: ", "")
        print(
            f"[ERROR] configuration error: {why} (a parameter needs a value: -p name:=value; "
            f"an empty string is -p \"name:=''\")",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_CONFIG_ERROR
    node = loop = None
    interrupted = 130 if until_finished else 0
    code = 0
    try:
        node = node_factory()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        if lean and os.environ.get("SNN_MH_SPIN", "") != "executor":
            loop = LeanLoop(node, executor)
        finished = getattr(node, "finished", None)  # a node may end itself (exit code)
        # executor.spin() is this same loop; the timeout bounds how long a signal can wait
        while not received and rclpy.ok() and not (finished is not None and finished.done()):
            (loop or executor).spin_once(timeout_sec=0.2)
        code = finished.result() if finished is not None and finished.done() else interrupted
    except ConfigError as exc:
        print(f"[ERROR] configuration error: {exc}", file=sys.stderr, flush=True)
        code = EXIT_CONFIG_ERROR
    except ExternalShutdownException:  # the context was shut down from elsewhere
        code = interrupted
    except Exception:
        if not received:
            raise
        code = interrupted  # e.g. a wait interrupted by the signal
    finally:
        try:
            if loop is not None:
                loop.close()  # let go of the entities before they are destroyed
            if node is not None:
                close = getattr(node, "close", None)
                if close is not None:
                    close()
                node.destroy_node()
        finally:
            rclpy.try_shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    return code
