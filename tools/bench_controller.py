#!/usr/bin/env python3
"""Where the time of one state goes in snn_controller_node: each part of its state path timed
alone, in one process, the hand-made paths beside the general ones they replace (compare them
as ratios measured in one run: the VM's speed drifts).

    . ros_ws/install/setup.sh && nice -n 19 .venv/bin/python tools/bench_controller.py \\
        --run runs/<run> [--n 3000] [--json out.json]

Parts: decoding a JointState's bytes (rclpy's deserialize_message against
snn_mh_contract.cdr.decode_joint_state), the JointStateReader, the network (LifNetwork.step,
the general batched path, against LifSingle.act), the limits, the whole Controller.step,
publishing the command's pre-serialized bytes to a matched reliable subscriber, the latency
histogram, a clock read; then the whole path of one state as the node runs it (decode, read,
step, publish, histograms).  Microseconds per call, the median of --repeat rounds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from snn_mh_contract.cdr import decode_joint_state
from snn_mh_launch import graph
from snn_policy.controller_core import Controller, JointStateReader, LatencyHistogram, load_network

CARTPOLE = (["cart", "cart", "pole", "pole"], ["position", "velocity"] * 2)
LIMITS = ([-2.4, -math.inf, -0.2094, -math.inf], [2.4, math.inf, 0.2094, math.inf])


def timed(fn, n: int, repeat: int) -> float:
    """Median over `repeat` rounds of the mean µs per call of fn() over n calls."""
    fn()
    rounds = []
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        rounds.append((time.perf_counter_ns() - t0) / n / 1e3)
    return statistics.median(rounds)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="run folder or best_params.json")
    ap.add_argument("--n", type=int, default=3000, help="calls per round")
    ap.add_argument("--repeat", type=int, default=5, help="rounds (the median is reported)")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)

    net = load_network(args.run)
    if net.single is None:
        print(f"{net.describe()}: runs through the general path (no LifSingle)")
    ctl = Controller(net, [[-10.0], [10.0]], [0.0], *LIMITS)
    msg = JointState(name=["cart", "pole"], position=[0.01, 0.02], velocity=[0.1, -0.2])
    msg.effort = [10.0, 0.0]
    msg.header.stamp.sec = 1000
    data = serialize_message(msg)
    stamp = [1000.0]

    def read(reader, names, pos, vel):
        stamp[0] += 0.02
        return reader.read(names, pos, vel, stamp[0])

    reader = JointStateReader(*CARTPOLE)
    obs = read(reader, msg.name, msg.position, msg.velocity)
    obs_array = np.asarray(obs)[None]
    hist = LatencyHistogram()
    out: dict[str, float] = {}
    n, rep = args.n, args.repeat
    out["deserialize_message"] = timed(lambda: deserialize_message(data, JointState), n, rep)
    out["cdr.decode_joint_state"] = timed(lambda: decode_joint_state(data), n, rep)
    fields = decode_joint_state(data)
    out["JointStateReader.read"] = timed(lambda: read(reader, *fields[2:]), n, rep)
    out["LifNetwork.step (general)"] = timed(lambda: net.engine.step(obs_array), n, rep)
    if net.single is not None:
        out["LifSingle.act"] = timed(lambda: net.single.act(obs), n, rep)
    out["Controller.inside (limits)"] = timed(lambda: ctl.inside(obs), n, rep)
    out["Controller.step"] = timed(lambda: ctl.step(obs), n, rep)
    out["LatencyHistogram.add"] = timed(lambda: hist.add(0.0012), n, rep)
    out["time.time_ns"] = timed(time.time_ns, n, rep)

    domain = graph.pick_domain_id()
    os.environ.update(graph.workspace_env(domain))  # loopback, a domain of its own
    rclpy.init()
    try:
        node = rclpy.create_node("bench_controller")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Float64MultiArray, "/bench/commands", qos)
        sub_node = rclpy.create_node("bench_listener")
        sub_node.create_subscription(Float64MultiArray, "/bench/commands", lambda m: None, qos)
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        command = serialize_message(Float64MultiArray(data=[10.0]))
        out["publish (bytes, 1 reliable reader)"] = timed(lambda: pub.publish(command), n, rep)

        def whole():  # what on_state does for one good state
            received = time.time_ns()
            sec, nanosec, names, positions, velocities = decode_joint_state(data)
            stamp[0] += 0.02
            ob = reader.read(names, positions, velocities, stamp[0])
            decision = ctl.step(ob)
            pub.publish(command if decision.action is not None else command)
            sent = time.time_ns()
            hist.add((sent - received) * 1e-9)
            hist.add((sent - received) * 1e-9)

        out["the whole state path"] = timed(whole, n, rep)
        node.destroy_node()
        sub_node.destroy_node()
    finally:
        rclpy.try_shutdown()
    width = max(map(len, out))
    print(f"{net.describe()}\nµs per call (median of {rep} rounds of {n}):")
    for name, us in out.items():
        print(f"  {name:<{width}}  {us:8.2f}")
    ratios = {
        "decode: deserialize_message / cdr": out["deserialize_message"]
        / out["cdr.decode_joint_state"],
    }
    if "LifSingle.act" in out:
        ratios["network: LifNetwork.step / LifSingle.act"] = (
            out["LifNetwork.step (general)"] / out["LifSingle.act"]
        )
    for name, r in ratios.items():
        print(f"  {name}: {r:.1f}x")
    if args.json:
        with open(args.json, "w") as f:
            report = {"network": net.describe(), "us_per_call": out, "ratios": ratios}
            json.dump(report, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
