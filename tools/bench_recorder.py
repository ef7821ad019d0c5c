#!/usr/bin/env python3
"""Recorder throughput benchmark (not a test): how many messages/s does recorder_node keep up with?

A publisher process sends state-sized messages (Float64MultiArray, 3 ids + 4 observations,
STEP_QOS) at a target rate for a few seconds; the recorder records them; the bag is read back
and every sequence number is checked.  Prints one line per rate and a JSON summary.

    .venv/bin/python tools/bench_recorder.py [--rates 1000,2000,4000,8000,0] [--seconds 4]

A rate of 0 means as fast as the publisher can go.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from snn_mh_launch import graph  # noqa: E402

PUBLISHER = r"""
import sys, time, rclpy
from std_msgs.msg import Float64MultiArray
from snn_mh_contract import contract as c
rate, seconds = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("bench_publisher")
pub = node.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
while pub.get_subscription_count() < 1:
    time.sleep(0.05)
time.sleep(0.5)
msg = c.encode_states([c.StateRow(1, 0, 0, [0.1, 0.2, 0.3, 0.4])])
t0 = time.monotonic(); i = 0
while time.monotonic() - t0 < seconds:
    msg.data[2] = float(i)
    pub.publish(msg)
    i += 1
    if rate > 0:
        delay = t0 + i / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
print(i, time.monotonic() - t0, flush=True)
time.sleep(1.0)
"""


def run(rate: float, seconds: float, storage: str, workdir: Path, domain: int) -> dict:
    env = graph.workspace_env(domain)
    bag = workdir / f"bag-{storage}-{int(rate)}"
    rec = graph.start_node(
        "snn_mh_bag",
        "recorder_node",
        env,
        graph.param_args({"output_dir": str(bag), "storage": storage}),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(1.0)
    pub = subprocess.run(
        [sys.executable, "-c", PUBLISHER, str(rate), str(seconds)],
        env=env,
        capture_output=True,
        text=True,
        timeout=seconds + 60,
    )
    sent, elapsed = pub.stdout.split()
    sent, elapsed = int(sent), float(elapsed)
    graph.stop([rec], signal.SIGINT, timeout=60)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    seqs = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [x for x in reader.connections if x.topic == "/plant/state"]
        for conn, _, raw in reader.messages(connections=conns):
            seqs.append(int(reader.deserialize(raw, conn.msgtype).data[2]))
    got = len(set(seqs))
    import yaml

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    detected = json.loads(meta["custom_data"]["snn_mh.recorder_counts"])["dropped"].get(
        "message_lost", 0
    )
    size = sum(f.stat().st_size for f in bag.iterdir())
    return {
        "target_rate": rate,
        "storage": storage,
        "sent": sent,
        "recorded": got,
        "lost": sent - got,
        "lost_detected_by_recorder": detected,
        "offered_msgs_per_s": sent / elapsed,
        "bytes_per_msg": size / max(got, 1),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rates", default="1000,2000,4000,8000,0")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, rate in enumerate(float(r) for r in args.rates.split(",")):
            res = run(rate, args.seconds, args.storage, Path(tmp), graph.pick_domain_id())
            results.append(res)
            print(
                f"target {res['target_rate']:>6.0f}/s  "
                f"offered {res['offered_msgs_per_s']:>7.0f}/s  "
                f"recorded {res['recorded']}/{res['sent']}  lost {res['lost']} "
                f"(detected {res['lost_detected_by_recorder']})  "
                f"{res['bytes_per_msg']:.0f} B/msg ({res['storage']})",
                flush=True,
            )
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
