"""One hostile message no longer stops a run (issue #34), with real processes over DDS on
loopback and the real bags of the runs (`make train`'s launcher, snn_mh_launch train):

1. deep JSON, bytes that are not UTF-8, a text over the size limit and an inf return on
   mh/episode_result, deep JSON on mh/episode_request: each is a counted drop and the chain is
   the true one (a `"[" * 100000` result killed the sampler with a RecursionError);
2. `{}` and forged contract-1.0 announcements on plant/info (and `{}` on policy/layout) from a
   process that leaves at once: counted drops, the run goes on (`{}` ended it with exit 2);
3. bag_check, bag_report and bag_recover on the bag of run 1: the junk is skipped and counted,
   the exit codes are the documented ones (a traceback and exit 1 before, which the launcher
   read as "the bags lack messages");
4. bag_check on the bags of two different runs refuses them naming both run ids, as bag_report
   does (it said "missing 0"; a resumed run's later bag alone: tests/integration/test_bags.py);
5. bag_report's summary.json is the run's, key for key but the wall time, and it prints the
   budget line the live run printed (plant time and 95 % CI included).

The two runs are made once per test session, whichever pytest-xdist workers run the tests.
"""

import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import assert_true_chain, launcher, new_domain_id
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from snn_mh_core.run_folder import budget_line
from snn_mh_launch import graph

INTRUDER = r"""
import struct, sys, time, rclpy
from rclpy.duration import Duration
from std_msgs.msg import String
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("intruder")
# a second publisher of results from the start: once training has begun, the sampler pauses
# (a graph conflict) until it is gone, so the attack lands mid-run however slow this machine
hold = node.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
started = []  # mh/run_info is latched: it comes however late this node hears the sampler
node.create_subscription(String, c.TOPIC_RUN_INFO, started.append, c.LATCHED_QOS)
while not started:                                    # training has begun
    rclpy.spin_once(node, timeout_sec=0.05)
print(f"{time.monotonic():.3f} attacking", flush=True)

def raw(text: bytes) -> bytes:                        # a std_msgs/String holding any bytes
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(text) + 1) + text + b"\x00"

def send(topic, qos, msgs, listeners, stay=True):
    pub = hold if topic == c.TOPIC_EPISODE_RESULT else node.create_publisher(String, topic, qos)
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() < listeners and time.monotonic() < deadline:
        time.sleep(0.01)
    for m in msgs:
        pub.publish(m)                                # (bytes: published as they are)
    if stay:
        pub.wait_for_all_acked(Duration(seconds=10))
    node.destroy_publisher(pub)                       # and gone
    print(f"{time.monotonic():.3f} sent {len(msgs)} on {topic}", flush=True)

if sys.argv[1] == "junk":  # a deep request first (the plant and policy drop it unread)
    send(c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS, [String(data="[" * 100000)], listeners=3)
    res = c.EpisodeResult(1, 0, 0, "current", 0, 1.0, 1)
    send(c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS, [
        String(data="[" * 100000),                                      # too_deep
        raw(b'{"episode_id": \xff\xfe 1}'),                             # not UTF-8
        String(data="x" * (2**22 + 1)),                                 # too_large
        String(data=c.encode_result(res).data.replace("1.0", "1e999", 1)),  # non_finite
    ], listeners=2)                                   # the sampler and the recorder
else:
    forged = c.encode_plant_info(
        c.PlantInfo("CartPole-v1", 4, 2, 500, 475.0, contract_version="1.0"))
    for _ in range(5):                                # announce and leave at once
        send(c.TOPIC_PLANT_INFO, c.LATCHED_QOS, [forged], listeners=3, stay=False)
    send(c.TOPIC_PLANT_INFO, c.LATCHED_QOS, [String(data="{}"), forged], listeners=3)
    send(c.TOPIC_POLICY_LAYOUT, c.LATCHED_QOS, [String(data="{}")], listeners=2)
    node.destroy_publisher(hold)                      # the run goes on
node.destroy_node()
rclpy.shutdown()
"""


def attacked_run(folder: Path, attack: str, seed: int) -> dict:
    """A recorded training run (the launcher, every node a process) while the intruder
    attacks it: the launcher's exit code and output, the intruder's, the run folder."""
    folder.mkdir(parents=True, exist_ok=True)
    domain = new_domain_id()
    out = folder / "run"
    cmd = [
        *launcher("train"),
        *("--seed", str(seed), "--episodes", "40", "--out", str(out)),
        *("--domain-id", str(domain), "--record-steps", "0"),
        *("--sampler-param", "test_episodes:=4", "--sampler-param", "stop_when_solved:=false"),
        *("--sampler-param", "validation:=false"),  # no checks: this is not about them
    ]
    env = graph.workspace_env(domain)
    with open(folder / "launcher.out", "w") as so, open(folder / "launcher.err", "w") as se:
        front = subprocess.Popen(cmd, stdout=so, stderr=se)
        try:
            intruder = subprocess.run(
                [sys.executable, "-c", INTRUDER, attack],
                env=env,
                capture_output=True,
                text=True,
                timeout=240,
            )
            front.wait(300)
        finally:
            if front.poll() is None:
                front.kill()
                front.wait()
    (folder / "intruder.log").write_text(intruder.stdout + intruder.stderr)
    return {
        "code": front.returncode,
        "stdout": (folder / "launcher.out").read_text(),
        "stderr": (folder / "launcher.err").read_text(),
        "intruder_code": intruder.returncode,
        "intruder_output": intruder.stdout + intruder.stderr,
        "out": str(out),
        "domain": domain,
    }


def shared_run(tmp_path_factory, attack: str, seed: int) -> dict:
    """attacked_run once per test session: pytest-xdist's workers share it (a file lock in
    their common temporary folder), however they split this module's tests."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above each worker's own
    done = root / f"hostile-{attack}.json"
    with open(root / f"hostile-{attack}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker waits for the run, then reads it
        if not done.exists():
            done.write_text(json.dumps(attacked_run(root / f"hostile-{attack}", attack, seed)))
    run = json.loads(done.read_text())
    run["out"] = Path(run["out"])
    run["env"] = graph.workspace_env(run["domain"])
    return run


@pytest.fixture(scope="session")
def junk_run(tmp_path_factory):
    return shared_run(tmp_path_factory, "junk", seed=3)


@pytest.fixture(scope="session")
def forged_run(tmp_path_factory):
    return shared_run(tmp_path_factory, "forged", seed=4)


def logs(run) -> str:
    return "".join(p.read_text(errors="replace") for p in (run["out"] / "logs").glob("*.log"))


def assert_finished_unharmed(run) -> dict:
    """The launcher exited 0 with no node restarted and no traceback anywhere; the chain is
    exactly the in-process one.  Returns summary.json."""
    assert run["intruder_code"] == 0, run["intruder_output"][-3000:]
    assert run["code"] == 0, run["stdout"][-3000:] + run["stderr"][-3000:]
    assert "exited with code" not in run["stdout"] + run["stderr"]  # no node died
    assert "Traceback" not in logs(run) + run["stderr"]
    return assert_true_chain(run["out"])


def tool(run, name, *args, timeout=180):
    return subprocess.run(
        [str(graph.resolve_executable("snn_mh_bag", name, run["env"])), *map(str, args)],
        env=run["env"],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_junk_results_are_counted_drops_not_a_dead_sampler(junk_run):
    counters = assert_finished_unharmed(junk_run)["counters"]
    for reason in ("too_deep", "malformed_json", "too_large", "non_finite"):
        assert counters.get(f"dropped.{reason}", 0) >= 1, (reason, counters)
    # the deep request is the plant's and the policy's to drop (request_conflict or too_deep)
    assert "dropped input (" in logs(junk_run)


def test_a_forged_or_empty_plant_info_is_a_counted_drop_not_the_end_of_the_run(forged_run):
    counters = assert_finished_unharmed(forged_run)["counters"]
    dropped = {k: v for k, v in counters.items() if k.startswith("dropped.") and v}
    assert set(dropped) <= {
        "dropped.announcement_conflict",
        "dropped.bad_field",
        "dropped.graph_conflict",  # results in flight while the intruder held the run,
        "dropped.stale_attempt",  # and the late ones of the attempts re-run after it
        "dropped.total",
    }, dropped
    assert (
        dropped.get("dropped.announcement_conflict", 0) + dropped.get("dropped.bad_field", 0) >= 2
    ), dropped  # the forged 1.0 and the {} at least: neither ended the run
    assert "announces '1.0'" not in logs(forged_run)  # never taken for the plant's


def test_bag_tools_skip_and_count_junk_with_their_documented_exit_codes(junk_run, tmp_path):
    bag = junk_run["out"] / "bag"  # (its run's own outcome: the test above)
    check = tool(
        junk_run, "bag_check", bag, "--exclude", "plant/state", "--exclude", "policy/action"
    )
    assert check.returncode == 0 and "missing 0" in check.stdout, check.stdout + check.stderr
    assert "mh/episode_request: too_deep" in check.stderr and "Traceback" not in check.stderr
    report = tool(junk_run, "bag_report", bag, "--out", tmp_path / "report")
    assert report.returncode == 0 and "Traceback" not in report.stderr, report.stderr
    skipped = json.loads((tmp_path / "report" / "summary.json").read_text())["skipped_messages"]
    for reason in ("too_deep", "malformed_json", "too_large", "non_finite"):
        assert skipped.get(f"mh/episode_result: {reason}", 0) >= 1, skipped
        assert f"on mh/episode_result: {reason}" in report.stderr
    # a killed recorder's copy of the same bag: repaired, then reported alike
    copy = tmp_path / "bag"
    shutil.copytree(bag, copy)
    (copy / "metadata.yaml").unlink()
    killed = tool(junk_run, "bag_check", copy)
    assert killed.returncode == 2 and "make recover" in killed.stderr, killed.stderr
    assert tool(junk_run, "bag_recover", copy).returncode == 0
    again = tool(junk_run, "bag_report", copy, "--out", tmp_path / "again")
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "again" / "episodes.csv").read_bytes() == (
        junk_run["out"] / "episodes.csv"
    ).read_bytes()


def run_id_of(bag: Path) -> str:
    """The run_id of a bag's mh/run_info, read with rosbags alone."""
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [x for x in reader.connections if x.topic == "/mh/run_info"]
        for conn, _, raw in reader.messages(connections=conns):
            return json.loads(reader.deserialize(raw, conn.msgtype).data)["run_id"]


def test_bag_check_refuses_bags_of_two_runs_naming_both(junk_run, forged_run):
    bags = [forged_run["out"] / "bag", junk_run["out"] / "bag"]
    run_ids = [run_id_of(bag) for bag in bags]
    assert run_ids[0] != run_ids[1]
    for name in ("bag_check", "bag_report"):
        refused = tool(junk_run, name, *bags)
        assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
        assert "2 different runs" in refused.stderr, refused.stderr
        assert all(run_id in refused.stderr for run_id in run_ids), refused.stderr


def test_the_report_is_the_runs_summary_key_for_key_and_prints_its_budget_line(junk_run, tmp_path):
    live = assert_finished_unharmed(junk_run)
    report = tool(junk_run, "bag_report", junk_run["out"] / "bag", "--out", tmp_path)
    assert report.returncode == 0, report.stderr
    rebuilt = json.loads((tmp_path / "summary.json").read_text())
    assert set(rebuilt) == set(live) | {"skipped_messages", "source"}
    different = {k: (live[k], rebuilt[k]) for k in live if rebuilt[k] != live[k]}
    assert set(different) <= {"wall_time_s"}, different
    for key in ("plant_time_s", "test_mean_interval", "chains", "counters"):
        assert live[key], key  # really there (and equal, above)
    assert rebuilt["wall_time_s"] == pytest.approx(live["wall_time_s"], abs=0.01)
    line = budget_line(live)
    assert "of plant time" in line and "95 % CI" in line
    assert report.stdout.splitlines()[-1] == line
    assert f"[train] {line}" in junk_run["stdout"]
