"""Bags of real training runs: readable by rosbags and by the mcap library, complete, and the
report rebuilt from them equals what the live run wrote; SIGKILLed recorders are recovered."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import assert_true_chain, launcher
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from snn_mh_bag import bag_run
from snn_mh_bag.report import reeval, write_report
from snn_mh_contract import contract as c
from snn_mh_core.run_folder import read_episodes_csv
from snn_mh_core.seeds import seeds_for_test
from snn_mh_launch import graph

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def train(tmp_path, domain_id, *extra, seed=0, episodes=30, test=6, env="CartPole-v1"):
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--env",
        env,
        "--seed",
        str(seed),
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--sampler-param",
        f"test_episodes:={test}",
        *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def bag_counts(bag: Path):
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        types = {x.topic: x.msgtype for x in reader.connections}
        hashes = {x.topic: x.digest for x in reader.connections}
        counts = Counter(conn.topic for conn, _, _ in reader.messages())
        results = [
            c.decode_result(reader.deserialize(raw, conn.msgtype))
            for conn, _, raw in reader.messages(
                connections=[x for x in reader.connections if x.topic == "/mh/episode_result"]
            )
        ]
    return types, hashes, counts, results


def assert_report_equals_live(out: Path):
    report = out / "report"
    write_report(out / "bag", report)
    for name in ("episodes.csv", "validation.csv"):
        assert (report / name).read_bytes() == (out / name).read_bytes(), name
    assert (report / "reward_curve.png").read_bytes() == (out / "reward_curve.png").read_bytes()
    live, rebuilt = (json.loads((d / "summary.json").read_text()) for d in (out, report))
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == live[key], key
    for name in ("acceptance.png", "chain_trace.png", "test_returns.png"):
        assert (report / name).stat().st_size > 10_000
    assert (
        json.loads((report / "best_params.json").read_text())["theta"]
        == json.loads((out / "best_params.json").read_text())["theta"]
    )
    return live


def test_mcap_bag_of_a_training_run(tmp_path, domain_id):
    # one state message per step; seed 2 passes its check at 48 plant episodes, so the bag
    # holds a run that validated
    out = train(tmp_path, domain_id, "--batch", "1", seed=2, episodes=48)
    bag = out / "bag"
    assert (bag / "metadata.yaml").is_file() and (bag / "bag.mcap").is_file()
    types, hashes, counts, results = bag_counts(bag)
    assert types["/mh/episode_request"] == "std_msgs/msg/String"
    assert types["/plant/state"] == "std_msgs/msg/Float64MultiArray"
    assert types["/policy/action"] == "std_msgs/msg/Int64MultiArray"
    assert types["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert "/rosout" not in types and "/parameter_events" not in types
    for topic, msgtype in types.items():  # the hash the publishers offered
        assert hashes[topic] == TYPESTORE.hash_rihs01(msgtype), topic
    live = json.loads((out / "summary.json").read_text())
    assert live["validated"], live["plant_episodes"]
    # counts against what the nodes published: requests and decisions by the sampler's own
    # counters; every request got one result; one state and one action per step run
    assert counts["/mh/episode_request"] == live["counters"]["published.mh/episode_request"]
    assert counts["/mh/decision"] == live["counters"]["published.mh/decision"] == live["iterations"]
    check = bag_run.completeness(bag)  # each node's own final counts
    assert check["missing"] == 0 and set(check["topics"]) == {
        "/plant/state",
        "/policy/action",
        "/mh/episode_request",
        "/mh/episode_result",
        "/mh/decision",
        "/mh/progress",
    }
    assert all(v["published"] == v["recorded"] == counts[t] for t, v in check["topics"].items()), (
        check["topics"]
    )  # the nodes' last reports reached the bag: no lower bounds
    assert types["/mh/progress"] == "std_msgs/msg/String"  # the last one: the finished run
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        conns = [x for x in reader.connections if x.topic == "/mh/progress"]
        progress = [
            c.decode_json(reader.deserialize(m, x.msgtype)) for x, _, m in reader.messages(conns)
        ]
    assert progress[-1]["phase"] == "done" and progress[-1]["test_episodes"] == 6
    assert progress[-1]["training_episodes"] == live["episodes"]
    assert counts["/mh/episode_result"] == counts["/mh/episode_request"] == len(results)
    steps = sum(r.steps for r in results)
    assert counts["/plant/state"] == counts["/policy/action"] == steps
    assert counts["/plant/info"] == counts["/policy/layout"] == counts["/mh/run_info"] == 1
    meta = json.loads(
        __import__("yaml").safe_load((bag / "metadata.yaml").read_text())[
            "rosbag2_bagfile_information"
        ]["custom_data"]["snn_mh.recorder_counts"]
    )
    assert meta["dropped"] == {}
    # every training episode result in the bag is a row of episodes.csv, and vice versa
    rows = read_episodes_csv(out / "episodes.csv")
    training = {
        (r.episode_id, r.seed, r.role, r.episode_return, r.steps)
        for r in results
        if r.role in ("proposal", "current")
    }
    by_id = {r.episode_id: r for r in results}
    assert len(rows) == len(training) == live["episodes"]
    for row in rows:
        match = [
            r
            for r in training
            if r[1] == int(row["seed"])
            and r[2] == row["role"]
            and r[3] == float(row["return"])
            and r[4] == int(row["steps"])
        ]
        assert match, row
    assert all(by_id[e].status == "completed" for e in by_id)
    # the mcap library reads the same file
    from mcap.reader import make_reader

    with open(bag / "bag.mcap", "rb") as fh:
        reader = make_reader(fh)
        mcap_counts = Counter(channel.topic for _, channel, _ in reader.iter_messages())
        schemas = {channel.topic: schema.name for schema, channel, _ in reader.iter_messages()}
    assert mcap_counts == counts
    assert schemas["/mh/episode_result"] == "std_msgs/msg/String"
    # the report rebuilt from the bag alone is the live run's
    live = assert_report_equals_live(out)
    # and re-evaluation from the bag reproduces the test figure
    figures = reeval(bag, seeds_for_test(live["test_episodes"]))
    assert figures["mean"] == pytest.approx(live["test_mean_return"])
    # the run's NIR export (make export), run by the project's NIR interpreter on the recorded
    # plant/state rows of the best parameters' episodes, gives the recorded policy/action
    assert assert_nir_export_reproduces_bag(out) > 0


def test_sqlite3_bag_without_step_topics(tmp_path, domain_id):
    out = train(
        tmp_path,
        domain_id,
        "--storage",
        "sqlite3",
        "--record-steps",
        "0",
        "--batch",
        "4",
        env="Acrobot-v1",
        episodes=24,
        test=4,
        seed=1,
    )
    bag = out / "bag"
    assert (bag / "bag.db3").is_file()
    types, hashes, counts, results = bag_counts(bag)
    assert "/plant/state" not in types and "/policy/action" not in types
    assert counts["/mh/episode_request"] == counts["/mh/episode_result"] > 0
    assert_report_equals_live(out)
    env = graph.workspace_env(domain_id)
    compare = tmp_path / "compare.png"
    proc = subprocess.run(
        [
            str(graph.resolve_executable("snn_mh_bag", "bag_compare", env)),
            str(bag),
            str(bag),
            "--out",
            str(compare),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and compare.stat().st_size > 10_000, proc.stderr
    proc = subprocess.run(
        [
            str(graph.resolve_executable("snn_mh_bag", "bag_reeval", env)),
            str(bag),
            "--seeds",
            "5:8",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    figures = json.loads(proc.stdout)
    assert (
        figures["episodes"] == 3
        and figures["env_id"] == "Acrobot-v1"
        and -500 <= figures["mean"] <= 0
    )


PUBLISHER = r"""
import json, sys, time, rclpy
from std_msgs.msg import String, Int32
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("flood")
pub = node.create_publisher(String, c.TOPIC_DECISION, c.CONTROL_QOS)
junk = node.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
time.sleep(float(sys.argv[1]))
late = node.create_publisher(Int32, "late_topic", 10)       # appears after the recorder started
time.sleep(1.0)
while pub.get_subscription_count() < 1:                     # the recorder hears the decisions
    time.sleep(0.05)
i = 0
while True:
    pub.publish(c.encode_json({"iteration": i + 1, "proposal_id": i, "accepted": True}))
    late.publish(Int32(data=i))
    if i % 100 == 0:
        junk.publish(String(data="][ not a result"))           # junk on a contract topic
    print(i, time.monotonic(), flush=True)
    i += 1
    time.sleep(0.005)
"""


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkilled_recorder_bag_is_recovered(tmp_path, domain_id, nodes, storage):
    bag = tmp_path / "bag"
    recorder = nodes.start(
        "snn_mh_bag", "recorder_node", {"output_dir": str(bag), "storage": storage}
    )
    publisher = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, "1.0"], env=nodes.env, stdout=subprocess.PIPE, text=True
    )
    try:
        lines = []
        deadline = time.monotonic() + 60
        while len(lines) < 600 and time.monotonic() < deadline:  # ~3 s of messages
            words = publisher.stdout.readline().split()
            if len(words) == 2 and words[0].isdigit():  # not a line Fast DDS prints itself
                lines.append(words)
        assert len(lines) == 600
        recorder.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        recorder.wait(10)
    finally:
        publisher.kill()
        publisher.wait()
    assert not (bag / "metadata.yaml").exists()
    # never repaired: the bag tools refuse it with the reason and the repair, no traceback
    for tool in ("bag_check", "bag_report"):
        refused = subprocess.run(
            [str(graph.resolve_executable("snn_mh_bag", tool, nodes.env)), str(bag)],
            env=nodes.env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
        assert f"{tool}: {bag} was never closed" in refused.stderr, refused.stderr
        assert f"make recover BAG={bag}" in refused.stderr and ": :" not in refused.stderr
    proc = subprocess.run(
        [str(graph.resolve_executable("snn_mh_bag", "bag_recover", nodes.env)), str(bag)],
        env=nodes.env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert (bag / "metadata.yaml").is_file()
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        topics = {x.topic for x in reader.connections}
        got = [
            c.decode_json(reader.deserialize(raw, conn.msgtype))["iteration"]
            for conn, _, raw in reader.messages(
                connections=[x for x in reader.connections if x.topic == "/mh/decision"]
            )
        ]
    assert "/late_topic" in topics
    assert got == list(range(1, len(got) + 1))  # a gap-free prefix of what was sent
    sent_before_last_second = sum(1 for _, t in lines if float(t) < killed_at - 1.0)
    assert len(got) >= sent_before_last_second > 300  # at most the last second is lost
    # the bag tools skip and count the junk, and refuse to present this bag as a run
    skipped = bag_run.load(bag).skipped
    assert (
        set(skipped) == {"mh/episode_result: malformed_json"}
        and skipped["mh/episode_result: malformed_json"] >= 3
    )
    report = subprocess.run(
        [
            str(graph.resolve_executable("snn_mh_bag", "bag_report", nodes.env)),
            str(bag),
            "--out",
            str(tmp_path / "report"),
        ],
        env=nodes.env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert report.returncode == 2 and "Traceback" not in report.stderr, report.stderr
    assert "does not start with its run" in report.stderr and "skipped " in report.stderr


BIG_MESSAGES = r"""
import sys, time, rclpy
from std_msgs.msg import String
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("big_messages")
pub = node.create_publisher(String, c.TOPIC_DECISION, c.CONTROL_QOS)
while pub.get_subscription_count() < 1:
    time.sleep(0.05)
payload = "x" * 2000
while True:  # ~400 kB/s: the recorder's 0.5 s flushes write the chunks, not write()
    pub.publish(String(data=payload))
    time.sleep(0.005)
"""


def test_a_full_disk_stops_the_recorder_with_one_line_and_exit_4(tmp_path, nodes):
    """The bag on a 1 MB filesystem that fills up: the flush (a timer, issue #23) fails first.
    The recorder stops with one error line and exit code 4, no traceback; bag_recover on the
    full disk refuses in one line and leaves no scratch folder; on a disk with space it
    repairs the bag."""
    small = tmp_path / "small"
    small.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(small)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    publisher = None
    try:
        bag = small / "bag"
        recorder = nodes.start("snn_mh_bag", "recorder_node", {"output_dir": str(bag)})
        publisher = subprocess.Popen([sys.executable, "-c", BIG_MESSAGES], env=nodes.env)
        assert recorder.wait(120) == 4, nodes.log("snn_mh_bag")
        log = nodes.log("snn_mh_bag")
        errors = [line for line in log.splitlines() if "[ERROR]" in line]
        assert "Traceback" not in log and len(errors) == 1, log
        assert "No space left on device" in errors[0] and "bag_recover" in errors[0], errors
        tool = str(graph.resolve_executable("snn_mh_bag", "bag_recover", nodes.env))
        in_place = subprocess.run(
            [tool, str(bag)], env=nodes.env, capture_output=True, text=True, timeout=60
        )
        assert in_place.returncode == 2 and "Traceback" not in in_place.stderr, in_place.stderr
        assert "No space left on device" in in_place.stderr, in_place.stderr
        assert [p.name for p in small.iterdir()] == ["bag"]  # no .recover-* scratch folder
        assert [p.name for p in bag.iterdir()] == ["bag.mcap"]  # left as it was
        copy = tmp_path / "bag_copy"
        shutil.copytree(bag, copy)
        elsewhere = subprocess.run(
            [tool, str(copy)], env=nodes.env, capture_output=True, text=True, timeout=60
        )
        assert elsewhere.returncode == 0, elsewhere.stderr
        with AnyReader([copy], default_typestore=TYPESTORE) as reader:
            assert sum(x.msgcount for x in reader.connections if x.topic == "/mh/decision") > 100
    finally:
        if publisher is not None:
            publisher.kill()
            publisher.wait()
        subprocess.run(["umount", "-l", str(small)], capture_output=True)


FORGER = r"""
import sys, time, rclpy
from std_msgs.msg import String
from snn_mh_contract import contract as c
rclpy.init()
node = rclpy.create_node("forger")
pub = node.create_publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
while pub.get_subscription_count() < 3:  # the plant, the policy and the recorder hear it
    time.sleep(0.05)
forged = [  # well-formed requests the sampler never sent: ids of the run, and one beyond it
    c.EpisodeRequest(episode_id=e, attempt=99, proposal_id=e, role="proposal", seed=7 + e,
                     theta=[0.5] * 16, iteration=1)
    for e in (1, 2, 3)
] + [c.EpisodeRequest(episode_id=100000, attempt=0, proposal_id=9, role="current", seed=1,
                      theta=[0.0] * 16, iteration=2)]
for req in forged:
    pub.publish(c.encode_request(req))
print(len(forged), flush=True)
time.sleep(0.5)
node.destroy_publisher(pub)
node.destroy_node()
rclpy.shutdown()
"""


def test_forged_requests_in_an_honest_bag_are_skipped_and_counted(tmp_path, domain_id):
    """A second process sends well-formed forged requests on mh/episode_request mid-run
    (issue #23): the sampler pauses and the chain stays the true one; the bag then holds
    requests the sampler never sent, and its report skips them, says how many, and equals
    the run folder (it used to refuse the bag as "of another run, or altered")."""
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--seed",
        "2",
        "--episodes",
        "40",
        "--batch",
        "4",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--record-steps",
        "0",
        "--sampler-param",
        "test_episodes:=4",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
    ]
    log = tmp_path / "train.log"
    with open(log, "w") as fh:
        train = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out / "checkpoint.json").exists():
            assert train.poll() is None, log.read_text()[-3000:]
            time.sleep(0.05)
        env = graph.workspace_env(domain_id)
        forger = subprocess.run(
            [sys.executable, "-c", FORGER], env=env, capture_output=True, text=True, timeout=60
        )
        assert forger.returncode == 0, forger.stderr[-3000:]
        train.wait(300)
    finally:
        if train.poll() is None:
            train.kill()
            train.wait()
    assert train.returncode == 0, log.read_text()[-3000:]
    assert_true_chain(out)  # the forger changed nothing in the chain
    report = tmp_path / "report"
    proc = subprocess.run(
        [
            str(graph.resolve_executable("snn_mh_bag", "bag_report", env)),
            str(out / "bag"),
            "--out",
            str(report),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "skipped 4 message(s)" in proc.stderr, proc.stderr
    assert "4 on mh/episode_request: not_sent_by_the_sampler" in proc.stderr, proc.stderr
    for name in ("episodes.csv", "validation.csv"):
        assert (report / name).read_bytes() == (out / name).read_bytes(), name
    live, rebuilt = (json.loads((d / "summary.json").read_text()) for d in (out, report))
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == live[key], key
    assert rebuilt["skipped_messages"] == {"mh/episode_request: not_sent_by_the_sampler": 4}


def sampler_pid(out: Path) -> int | None:
    """The mh_sampler process writing into `out` (train_graph starts it with -p output_dir:=out)."""
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if (
            any(a.endswith(b"/mh_sampler_node") for a in args)
            and f"output_dir:={out}".encode() in args
        ):
            return int(proc.name)
    return None


def children(pid: int) -> dict[str, int]:
    """{executable name: pid} of the processes `pid` started (its main thread's children)."""
    found = {}
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return found
    for kid in kids:
        try:
            argv = Path(f"/proc/{kid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        # a node is `python <prefix>/lib/<package>/<executable>` once it runs (not yet: forked)
        name = next((Path(a.decode()).name for a in argv[:2] if a.endswith(b"_node")), None)
        if name:
            found[name] = int(kid)
    return found


NODES = ("recorder_node", "gym_bridge_node", "snn_policy_node", "mh_sampler_node")


def start_order(launcher: subprocess.Popen, log: Path, since: int, timeout: float) -> dict:
    """Watch a launcher start its nodes: for each node, which of the recorder's lines (in `log`
    from byte `since` on: what this launcher's recorder printed) were there when the node's
    process first appeared.  Polls every 10 ms until all NODES ran (or the launcher exits)."""
    seen = {}
    deadline = time.monotonic() + timeout
    while launcher.poll() is None and time.monotonic() < deadline and not set(NODES) <= set(seen):
        for name in children(launcher.pid):  # the process first, then what the log held
            if name not in seen:
                with open(log, "rb") as fh:
                    fh.seek(since)
                    seen[name] = fh.read().decode(errors="replace")
        time.sleep(0.01)
    return seen


def test_a_resumed_run_is_rebuilt_from_all_of_its_bags(tmp_path, domain_id):
    """A sampler SIGKILLed mid-run and the same command again (issue #23: the second launcher
    took the first recorder's "ready" and "matched" lines in the appended recorder.log for its
    own, started the plant and the sampler before its recorder listened, and the bags lost
    results).  The second launcher starts a plant or policy only after its own recorder says
    ready and the sampler only after that recorder matched every contract topic; bag_check on
    both bags finds nothing missing, and the report from both equals the run folder."""
    out = tmp_path / "run"
    cmd = [
        *launcher("train"),
        "--seed",
        "5",
        "--episodes",
        "60",
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--record-steps",
        "0",
        "--sampler-param",
        "test_episodes:=4",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
    ]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (out / "checkpoint.json").exists():
        time.sleep(0.1)
    time.sleep(1.0)  # a few more generations
    pid = sampler_pid(out)
    assert pid is not None and not (out / "summary.json").exists(), (
        "the run ended before it could be killed"
    )
    os.kill(pid, signal.SIGKILL)  # no chance to write anything
    assert first.wait(120) != 0
    recorder_log = out / "logs" / "recorder.log"
    assert "; ready" in recorder_log.read_text()  # the first run's lines, which must not count
    since = recorder_log.stat().st_size
    with open(tmp_path / "second.out", "w") as out_fh, open(tmp_path / "second.err", "w") as err_fh:
        second = subprocess.Popen(cmd, stdout=out_fh, stderr=err_fh)  # same --out: resumes
        try:
            order = start_order(second, recorder_log, since, timeout=120)
            assert set(order) >= set(NODES), order.keys()
            for node in ("gym_bridge_node", "snn_policy_node"):
                assert "; ready" in order[node], f"{node} started before the recorder was ready"
            for topic in ("plant/info", "policy/layout", "mh/episode_result"):
                assert f"matched /{topic}\n" in order["mh_sampler_node"], (
                    f"the sampler started before the recorder matched {topic}"
                )
            second.wait(420)
        finally:
            if second.poll() is None:
                second.kill()
                second.wait(30)
    stdout, stderr = (tmp_path / "second.out").read_text(), (tmp_path / "second.err").read_text()
    assert second.returncode == 0, stdout[-3000:] + stderr[-3000:]
    live = json.loads((out / "summary.json").read_text())
    assert live["counters"]["resumed"] == 1 and (out / "bag.1" / "metadata.yaml").is_file()
    # the launcher checked both bags together: complete, no warning
    assert f'make report BAG="{out / "bag"} {out / "bag.1"}"' in stdout, stdout[-3000:]
    assert "missing 0" in stdout and "warning" not in stderr, stdout[-3000:] + stderr[-3000:]
    # the later bag alone is not the run: refused with the reason
    env = graph.workspace_env(domain_id)
    # ... but bag_check on it alone counts what the resumed sampler carried over from its
    # checkpoint as published before the bag began, not as missing (issue #34: "missing 81")
    bag_check = str(graph.resolve_executable("snn_mh_bag", "bag_check", env))
    steps = ["--exclude", "/plant/state", "--exclude", "/policy/action"]  # not recorded
    later = subprocess.run(
        [bag_check, str(out / "bag.1"), *steps], env=env, capture_output=True, text=True
    )
    assert later.returncode == 0 and "missing 0" in later.stdout, later.stdout + later.stderr
    assert "middle of their run" in later.stdout and "/mh/decision" in later.stdout
    bag_report = str(graph.resolve_executable("snn_mh_bag", "bag_report", env))
    alone = subprocess.run(
        [bag_report, str(out / "bag.1"), "--out", str(tmp_path / "alone")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        alone.returncode == 2
        and "middle of its run" in alone.stderr
        and "Traceback" not in alone.stderr
    )
    # and the first bag alone ends before its run: refused too, not reported as a short run
    first = subprocess.run(
        [bag_report, str(out / "bag"), "--out", str(tmp_path / "first")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert first.returncode == 2 and "ends before its run" in first.stderr, first.stderr
    # both bags together are: the report equals the live run folder
    report = tmp_path / "report"
    both = subprocess.run(
        [bag_report, str(out / "bag"), str(out / "bag.1"), "--out", str(report)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert both.returncode == 0, both.stderr
    for name in ("episodes.csv", "validation.csv"):
        assert (report / name).read_bytes() == (out / name).read_bytes(), name
    rebuilt = json.loads((report / "summary.json").read_text())
    for key in bag_run.SUMMARY_KEYS:
        assert rebuilt[key] == live[key], key


def assert_nir_export_reproduces_bag(out: Path, max_episodes: int = 3) -> int:
    """Export <out>/policy.nir; replay the bag's plant/state rows of (up to max_episodes)
    episodes run with the best theta through snn_mh_core.nir_sim; every action must be the
    bag's policy/action of that step.  Returns the number of steps compared."""
    import nir

    from snn_mh_core.nir_export import export_run
    from snn_mh_core.nir_sim import NirPolicy

    best = json.loads((out / "best_params.json").read_text())
    run = bag_run.load(out / "bag")
    ids = sorted(e for e, r in run.scored.items() if run.requests[e].theta == best["theta"])
    chosen = {(e, run.scored[e].attempt) for e in ids[:max_episodes]}
    assert chosen, "no episode of the best parameters in the bag"
    obs_dim, states, actions, stamps = best["layout"]["obs_dim"], {}, {}, []
    with AnyReader([out / "bag"], default_typestore=TYPESTORE) as reader:
        topics = ("/mh/episode_request", "/mh/episode_result")
        control = [x for x in reader.connections if x.topic in topics]
        for conn, stamp, raw in reader.messages(connections=control):
            msg = json.loads(reader.deserialize(raw, conn.msgtype).data)
            if (msg["episode_id"], msg["attempt"]) in chosen:
                stamps.append(stamp)
        steps = [x for x in reader.connections if x.topic in ("/plant/state", "/policy/action")]
        window = {"start": min(stamps) - 2 * 10**9, "stop": max(stamps) + 2 * 10**9}
        for conn, _, raw in reader.messages(connections=steps, **window):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/plant/state":
                for r in c.decode_states(msg, obs_dim):
                    states[(r.episode_id, r.attempt, r.step)] = r.obs
            else:
                for r in c.decode_actions(msg):
                    actions[(r.episode_id, r.attempt, r.step)] = r.action
    policy = NirPolicy(nir.read(str(export_run(out))))
    compared = 0
    for key in sorted(chosen):
        episode = sorted(s for (e, a, s) in states if (e, a) == key)
        assert episode == list(range(run.scored[key[0]].steps)), key
        policy.reset()
        for s in episode:
            action = int(policy.act(states[(*key, s)][None])[0][0])
            assert action == actions[(*key, s)], (key, s)
        compared += len(episode)
    return compared
