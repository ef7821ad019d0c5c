"""What every node of the graph shares: validated parameters, drop counters published on
/diagnostics, and the start/spin/shutdown idiom with a clean exit code.
"""
from __future__ import annotations

import sys
import time
from collections import Counter

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from snn_mh_contract.contract import DIAGNOSTICS_QOS, TOPIC_DIAGNOSTICS, ContractError

EXIT_CONFIG_ERROR = 2

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING,
          list: ParameterType.PARAMETER_STRING_ARRAY}   # lists are lists of strings here


class ConfigError(ValueError):
    """A parameter value the node cannot run with; the node exits with EXIT_CONFIG_ERROR."""


def declare(node, name: str, default, description: str, check=None, explain: str = ""):
    """Declare a typed, read-only, described parameter and return its validated value.

    check(value) -> bool; a False raises ConfigError naming the parameter and `explain`.
    """
    descriptor = ParameterDescriptor(name=name, type=_TYPES[type(default)], description=description,
                                     read_only=True, additional_constraints=explain)
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except Exception as exc:   # rclpy raises InvalidParameterTypeException etc. on a wrong type
        raise ConfigError(f"parameter {name!r}: {exc}") from exc
    if check is not None and not check(value):
        raise ConfigError(f"parameter {name!r} = {value!r} is invalid: {explain}")
    return value


class DropCounters:
    """Counts dropped/abnormal inputs by reason, logs them (throttled) and reports them on
    /diagnostics together with the node's progress counters."""

    def __init__(self, node, hardware_id: str = "", period_s: float = 1.0):
        self.node = node
        self.hardware_id = hardware_id
        self.drops = Counter()
        self.stats = Counter()
        self._last_log = {}
        self._pub = node.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish)

    def drop(self, reason: str, detail: str = ""):
        self.drops[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -1e9) >= 1.0:   # at most one line per reason per second
            self._last_log[reason] = now
            self.node.get_logger().warning(
                f"dropped input ({reason}, total {self.drops[reason]}): {detail}")

    def decode(self, decoder, msg, what: str, *args, **kwargs):
        """decoder(msg, ...), or None after counting and logging a ContractError."""
        try:
            return decoder(msg, *args, **kwargs)
        except ContractError as exc:
            self.drop(exc.reason, f"{what}: {exc.detail}")
            return None

    def count(self, name: str, n: int = 1):
        self.stats[name] += n

    def snapshot(self) -> dict:
        out = {f"dropped.{k}": v for k, v in sorted(self.drops.items())}
        out.update({k: v for k, v in sorted(self.stats.items())})
        out["dropped.total"] = sum(self.drops.values())
        return out

    def publish(self):
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=self.node.get_fully_qualified_name(),
                                  hardware_id=self.hardware_id,
                                  message=f"{sum(self.drops.values())} inputs dropped")
        if self.drops:
            status.level = DiagnosticStatus.WARN
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.snapshot().items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)


def run_node(node_factory, args=None, until_finished: bool = False) -> int:
    """Create the node, spin one executor until SIGINT/SIGTERM (or node.finished), shut down.

    A ConfigError while constructing the node is reported on stderr and gives exit code 2.
    With until_finished, the node's `finished` Future ends the spin and its result (an int)
    is the exit code.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = node_factory()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        if until_finished:
            executor.spin_until_future_complete(node.finished)
            code = node.finished.result() if node.finished.done() else 1
        else:
            executor.spin()
    except ConfigError as exc:
        print(f"[ERROR] configuration error: {exc}", file=sys.stderr, flush=True)
        code = EXIT_CONFIG_ERROR
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0 if not until_finished else 130
    except Exception:
        # SIGTERM shuts the context down while a callback may still be publishing; the
        # resulting "context is invalid" error is part of a clean shutdown, anything else is not.
        if rclpy.ok():
            raise
        code = 0 if not until_finished else 130
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
