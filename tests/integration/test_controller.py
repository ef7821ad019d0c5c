"""A trained controller driving a robot over real DDS (docs/deploy.md): snn_controller_node on
the robot-mode rig emulator's /joint_states and /effort_controller/commands.

One graph (rig + controller + a probe) is shared by the first three tests, in order: it
drives, it drops malformed joint states, and its watchdog sends the safe command when the
rig is killed.  `make deploy` (tools/deploy_graph.py) gets a short run of its own, whose bag
is read back with rosbags and replayed through best_params.json and policy.nir."""

import json
import math
import os
import re
import shutil
import subprocess
import threading
import time

import pytest
from conftest import NodeProcs, Probe, launcher, new_domain_id
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from snn_mh_core.inprocess import main as train_inprocess
from snn_mh_core.nir_export import export_run
from snn_mh_launch import graph
from snn_policy.controller_core import Controller, JointStateReader, load_network, replay

STATE_TIMEOUT_S = 0.5  # a busy VM can stall a process for a good part of a second
LIMITS = {"obs_low": "[-2.4, -.inf, -0.2094, -.inf]", "obs_high": "[2.4, .inf, 0.2094, .inf]"}
RIG = {
    "mode": "robot",
    "rehome_s": 0.2,
    "publish_velocities": False,
}  # the controller differentiates
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A weak CartPole controller (a tiny in-process run: it falls, so e-stops and re-homing
    happen within seconds) and its policy.nir."""
    out = tmp_path_factory.mktemp("trained") / "run"
    args = ["--env", "CartPole-v1", "--seed", "1", "--episodes", "8", "--out", str(out)]
    assert train_inprocess(args + ["test_episodes:=2"]) == 0
    export_run(out)
    return out


class Robot:
    """The shared graph: the rig in robot mode, the controller, and a probe that keeps what
    it hears with its arrival time."""

    def __init__(self, trained, tmp_path):
        self.domain_id = new_domain_id()
        self.nodes = NodeProcs(self.domain_id, tmp_path)
        self.probe = Probe(self.domain_id)
        self.probe.watch_diagnostics()
        self.lock = threading.Lock()
        self.states, self.commands = [], []  # (monotonic arrival, message)
        for topic, kind, into in (
            ("/joint_states", JointState, self.states),
            ("/effort_controller/commands", Float64MultiArray, self.commands),
        ):
            self.probe.node.create_subscription(
                kind, topic, lambda m, into=into: self.keep(into, m), RELIABLE
            )
        self.controller_params = {
            "params_file": str(trained),
            "state_timeout_s": STATE_TIMEOUT_S,
            **LIMITS,
        }
        self.start_rig()
        self.nodes.start("snn_policy", "snn_controller_node", self.controller_params, "controller")

    def keep(self, into, msg):
        with self.lock:
            into.append((time.monotonic(), msg))

    def start_rig(self):
        self.nodes.start("rig_emulator", "cartpole_rig_node", RIG, "rig")

    def counter(self, node, key):
        return self.probe.counter(f"/{node}", key)

    def close(self):
        self.nodes.stop_all()
        self.probe.close()


@pytest.fixture(scope="module")
def robot(trained, tmp_path_factory):
    r = Robot(trained, tmp_path_factory.mktemp("robot"))
    yield r
    r.close()


def test_the_controller_drives_the_robot_mode_rig(robot):
    """Joint states in (cart and pole, positions only here: the controller differentiates),
    one command per state out, from the command table; both nodes report on /diagnostics."""
    robot.probe.wait_for(lambda: len(robot.commands) >= 100, 60, "100 commands")
    robot.probe.wait_for(lambda: robot.counter("snn_controller", "commands") >= 100, 10, "diag")
    with robot.lock:
        states, commands = list(robot.states), list(robot.commands)
    msg = states[-1][1]
    assert list(msg.name) == ["cart", "pole"] and len(msg.position) == 2
    assert len(msg.velocity) == 0 and len(msg.effort) == 2  # positions only: publish_velocities
    assert msg.header.stamp.sec > 0
    values = {tuple(m.data) for _, m in commands}
    assert {(-10.0,), (10.0,)} & values and values <= {(-10.0,), (10.0,), (0.0,)}
    diag = robot.probe.diagnostics
    ctl, rig = diag["/snn_controller"], diag["/cartpole_rig"]
    assert int(ctl["dropped.total"]) == 0 and "watchdog_events" not in ctl
    assert (
        0
        < float(ctl["latency_p50_us"])
        <= float(ctl["latency_p99_us"])
        <= float(ctl["latency_max_us"])
    )
    assert int(rig["commands_received"]) > 0 and float(rig["uptime_s"]) > 0
    # the weak controller lets the pole fall: the rig counts it, the controller sees an e-stop
    robot.probe.wait_for(lambda: robot.counter("cartpole_rig", "falls") >= 1, 30, "a fall")
    robot.probe.wait_for(lambda: robot.counter("snn_controller", "estop_events") >= 1, 10, "e-stop")
    robot.probe.wait_for(lambda: "back inside" in robot.nodes.log("controller"), 10, "re-homed")


def test_a_malformed_or_wrong_sized_joint_state_is_dropped_and_counted(robot):
    """Each bad message is dropped under its reason; the controller keeps driving."""
    robot.probe.wait_for(lambda: len(robot.commands) >= 20, 60, "the controller driving")
    pub = robot.probe.publisher(JointState, "/joint_states", RELIABLE)
    robot.probe.wait_for(lambda: pub.get_subscription_count() >= 2, 20, "the controller")

    def joint_state(names, positions, stamp_s=None):
        msg = JointState(name=names, position=positions)
        now = time.time() if stamp_s is None else stamp_s
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(now), int(now % 1 * 1e9)
        return msg

    bad = {
        "wrong_size": joint_state(["cart", "pole"], [0.1]),
        "bad_field": joint_state(["cart"], [0.1]),
        "non_finite": joint_state(["cart", "pole"], [0.1, math.nan]),
        "stale_state": joint_state(["cart", "pole"], [0.0, 0.0], stamp_s=1.0),
        "bad_layout": b"\x00\x01\x00\x00 these bytes are no JointState",
    }
    for reason, msg in bad.items():
        deadline = time.monotonic() + 20
        while robot.counter("snn_controller", f"dropped.{reason}") < 1:  # (best effort:
            pub.publish(msg)  # sent until counted)
            assert time.monotonic() < deadline, f"{reason} was not counted"
            time.sleep(0.1)
    assert robot.nodes.alive("controller")
    before = robot.counter("snn_controller", "commands")
    robot.probe.wait_for(
        lambda: robot.counter("snn_controller", "commands") > before + 20, 20, "more commands"
    )
    assert "Traceback" not in robot.nodes.log("controller")


def test_killing_the_rig_makes_the_watchdog_send_the_safe_command(robot):
    """No state for state_timeout_s: one safe command, one warning, one watchdog event; when
    states come again the network restarts and commands follow."""
    robot.probe.wait_for(lambda: len(robot.commands) >= 20, 60, "the controller driving")
    assert robot.counter("snn_controller", "watchdog_events") == 0
    robot.nodes.kill("rig")  # SIGKILL: it says nothing
    robot.probe.wait_for(
        lambda: robot.counter("snn_controller", "watchdog_events") >= 1, 10, "the watchdog"
    )
    with robot.lock:
        last_state = robot.states[-1][0]  # (when the probe heard the rig's last reading)

    def after():
        return [(t, list(m.data)) for t, m in robot.commands if t > last_state]

    # the probe may lag behind on a busy VM: wait for the safe command rather than a fixed time
    robot.probe.wait_for(lambda: [0.0] in [d for _, d in after()], 10, "the safe command")
    time.sleep(1.0)  # silence goes on: still one event, one warning
    with robot.lock:
        since = after()
    assert since[-1][1] == [0.0], since  # nothing but the safe command since
    # when it came, by the controller's own clock: state_timeout_s after the last state (its
    # watchdog looks every state_timeout_s / 4), never before. A VM that stalls the process
    # makes it later (1.005 s for 0.5 s seen once, on a quiet machine), so the upper bound only
    # catches a watchdog that waits for something else
    silent = float(
        re.search(r"watchdog: no state for ([0-9.]+) s", robot.nodes.log("controller"))[1]
    )
    assert STATE_TIMEOUT_S <= silent <= STATE_TIMEOUT_S + 2.0, silent
    assert robot.counter("snn_controller", "watchdog_events") == 1
    assert robot.nodes.log("controller").count("watchdog: no state for") == 1
    robot.start_rig()
    robot.probe.wait_for(
        lambda: "states again after" in robot.nodes.log("controller"), 30, "states"
    )
    before = robot.counter("snn_controller", "commands")
    robot.probe.wait_for(
        lambda: robot.counter("snn_controller", "commands") > before + 10, 20, "commands again"
    )


def test_a_controller_that_does_not_fit_is_refused_with_one_line(trained, tmp_path):
    env = graph.workspace_env(new_domain_id())
    exe = str(graph.resolve_executable("snn_policy", "snn_controller_node", env))
    rig = str(graph.resolve_executable("rig_emulator", "cartpole_rig_node", env))
    for cmd, text in (
        ([exe], "params_file is required"),
        (
            [exe, "-p", f"params_file:={trained}", "-p", "commands:=[1, 2, 3]"],
            "one command per action",
        ),
        (
            [
                exe,
                "-p",
                f"params_file:={trained}",
                "-p",
                "joints:=[a, b]",
                "-p",
                "fields:=[position, position]",
            ],
            "takes 4 observations",
        ),
        ([exe, "-p", f"params_file:={trained / 'nothing.nir'}"], "no such file"),
        ([rig, "-p", "mode:=robots"], "one of episodes, robot"),
    ):
        args = [cmd[0], "--ros-args", *cmd[1:]]
        proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.strip().count("\n") == 0 and text in proc.stderr, proc.stderr


def test_realtime_priority_is_applied_to_every_thread_or_refused_with_one_line(trained, tmp_path):
    """realtime_priority:=N puts every thread of the node (its loop and the middleware's) under
    SCHED_FIFO; where the OS refuses (here: without CAP_SYS_NICE, as a user without rights)
    the node says so in one line and runs on at normal priority."""
    env = graph.workspace_env(new_domain_id())
    exe = str(graph.resolve_executable("snn_policy", "snn_controller_node", env))
    cmd = [exe, "--ros-args", "-p", f"params_file:={trained}", "-p", "realtime_priority:=10"]
    refused = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]
    cases = []
    if os.geteuid() == 0:
        cases.append(("granted", cmd))
        if shutil.which("setpriv"):
            cases.append(("refused", refused + cmd))
    else:
        cases.append(("refused", cmd))  # no rtprio limit by default
    for case, args in cases:
        log = tmp_path / f"{case}.log"
        with open(log, "w") as out:
            proc = subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT)
        try:
            graph.wait_for_line(log, "controlling with", proc, timeout=30)
            text = log.read_text()
            if case == "granted":
                assert "SCHED_FIFO priority 10 on" in text, text
                tids = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
                assert len(tids) > 1 and all(
                    os.sched_getscheduler(t) == os.SCHED_FIFO for t in tids
                )
            else:
                assert text.count("the OS refused SCHED_FIFO") == 1, text
                assert os.sched_getscheduler(proc.pid) == os.SCHED_OTHER
            assert proc.poll() is None and "Traceback" not in text
        finally:
            proc.terminate()
            proc.wait(timeout=20)


# -- make deploy --------------------------------------------------------------------------------
def bag_states_and_commands(bag):
    """The bag's joint states [(names, positions, velocities, stamp_s)] and commands."""
    states, commands = [], []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic not in ("/joint_states", "/effort_controller/commands"):
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/joint_states":
                stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                states.append((list(msg.name), list(msg.position), list(msg.velocity), stamp))
            else:
                commands.append(msg.data.tolist())
    return states, commands


def controller_for(network_file, limits):
    """(network, reader, controller) as the deployed node has them: the cart-pole joints,
    commands [-10], [10], safe [0], the deployment's limits."""
    net = load_network(str(network_file))
    reader = JointStateReader(["cart", "cart", "pole", "pole"], ["position", "velocity"] * 2)
    return net, reader, Controller(net, [[-10.0], [10.0]], [0.0], *limits)


def test_make_deploy_writes_deploy_json_and_a_bag_that_replays_through_both_network_files(
    trained, tmp_path
):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("best_params.json", "policy.nir"):
        (run / name).write_bytes((trained / name).read_bytes())
    cmd = [*launcher("deploy"), "--run", str(run)]
    cmd += ["--duration", "4", "--domain-id", str(new_domain_id()), "--rig-param", "rehome_s:=0.2"]
    cmd += ["--controller-param", "state_timeout_s:=1.0"]  # a busy VM stalls for 0.1 s
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    report = json.loads((run / "deploy.json").read_text())
    rig, ctl = report["rig"], report["controller"]
    assert report["robot"] == "rig" and report["stopped_by"] == "duration"
    assert report["wall_s"] >= 4.0 and rig["plant_time_s"] > 3.0
    assert rig["uptime_s"] == pytest.approx(
        sum(rig["balances_s"]) + rig["balance_at_stop_s"], abs=1e-5
    )
    assert rig["falls"] == len(rig["balances_s"]) >= 1  # the weak controller falls
    assert ctl["estop_events"] >= 1 and ctl["watchdog_events"] == 0 and ctl["dropped"]["total"] == 0
    assert ctl["latency_us"]["p50"] <= ctl["latency_us"]["p99"] <= ctl["latency_us"]["max"]
    assert f"falls {rig['falls']};" in proc.stdout and "watchdog events 0," in proc.stdout
    assert "p99" in proc.stdout and "wrote" in proc.stdout
    # the MTBF over the run (snn_mh_core.hold), in deploy.json and in the last line; the run
    # folder holds no hold figure, so it was warned about in one line
    hold = report["hold"]
    assert hold["falls"] == rig["falls"] and hold["fall_times_s"] == rig["balances_s"]
    assert hold["mtbf_s"] == pytest.approx(rig["uptime_s"] / rig["falls"])
    last = proc.stdout.strip().splitlines()[-1]
    assert f"MTBF {hold['mtbf_s']:.1f} s" in last and "wrote" in last, last
    assert proc.stderr.count("has no hold figure") == 1, proc.stderr
    # both asked for SCHED_FIFO 50, as ros2_control's controller manager does
    realtime = report["host"]["realtime"]
    assert {r["priority"] for r in realtime.values()} == {50} and set(realtime) == {
        "rig",
        "controller",
    }
    assert all(r["applied"] == (os.geteuid() == 0) for r in realtime.values()), realtime
    # the bag reads back: every state the rig published and every command the controller sent
    states, commands = bag_states_and_commands(run / "deploy_bag")
    assert report["bag_messages"] == {
        "/joint_states": len(states),
        "/effort_controller/commands": len(commands),
    }
    assert len(states) == rig["joint_states"] and len(commands) == ctl["commands"]
    assert all(names == ["cart", "pole"] and len(v) == 2 for names, _p, v, _t in states)
    # replayed offline, best_params.json and policy.nir give the commands the live node sent
    limits = [
        [-math.inf if v is None and k == "obs_low" else math.inf if v is None else v for v in vs]
        for k, vs in report["controller_params"].items()
        if k in ("obs_low", "obs_high")
    ]
    replays = [
        replay(*controller_for(run / n, limits), states) for n in ("best_params.json", "policy.nir")
    ]
    assert replays[0] == replays[1]
    # ... and the live controller's: it heard the rig from one of the (identical) readings of
    # the held pole -- its first command released it -- and every state after that
    held = next(i for i, s in enumerate(states) if s[1:3] != states[0][1:3])
    assert any(
        replay(*controller_for(run / "best_params.json", limits), states[start:])[: len(commands)]
        == commands
        for start in range(held)
    ), (held, len(states), len(commands))
    assert 0 <= len(states) - len(commands) <= held + 2  # the rig's last ones: nobody listened
