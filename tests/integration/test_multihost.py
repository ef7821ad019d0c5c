"""Three hosts on this machine: Linux network namespaces joined by veth links to a bridge in a
fourth ("the switch").  The sampler runs on h0, one policy + plant worker pair on each of h1
and h2, DDS discovering over that subnet only (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET inside the
namespaces, UDP transport so nothing takes the shared-memory shortcut between hosts).  h2's
cable is pulled mid-run: training still finishes, solved, with exactly the in-process chain.

Nothing leaves the namespaces the test creates (they have no other interface and no other
route), and they are deleted afterwards, also when the test fails.  Skipped where network
namespaces cannot be created (not root, no iproute2, or a sandbox that forbids them).
"""

import os
import shutil
import subprocess
import time
import uuid

import pytest
from conftest import assert_true_chain, new_domain_id

from snn_mh_launch import graph

SUBNET = "10.231.7"
HOSTS = {"h0": 10, "h1": 11, "h2": 12}


def ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    probe = f"snnprobe{uuid.uuid4().hex[:6]}"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """h0, h1, h2 with one interface each (eth0, 10.231.7.x/24) on a bridge in the switch
    namespace."""

    def __init__(self):
        tag = uuid.uuid4().hex[:6]
        self.switch = f"snn{tag}sw"
        self.names = {h: f"snn{tag}{h}" for h in HOSTS}
        self.created = []

    def build(self):
        ip("netns", "add", self.switch)
        self.created.append(self.switch)
        ip("-n", self.switch, "link", "set", "lo", "up")
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for h, octet in HOSTS.items():
            ns = self.names[h]
            ip("netns", "add", ns)
            self.created.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
            # both ends are made inside the namespaces: nothing ever appears in the root one
            ip(
                "-n",
                ns,
                "link",
                "add",
                "eth0",
                "type",
                "veth",
                "peer",
                "name",
                f"port_{h}",
                "netns",
                self.switch,
            )
            ip("-n", ns, "addr", "add", f"{SUBNET}.{octet}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")
            ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0")  # DDS discovery multicast
            ip("-n", self.switch, "link", "set", f"port_{h}", "master", "br0")
            ip("-n", self.switch, "link", "set", f"port_{h}", "up")

    def pull_cable(self, h):
        ip("-n", self.switch, "link", "set", f"port_{h}", "down")

    def prefix(self, h):
        return ["ip", "netns", "exec", self.names[h]]

    def destroy(self):
        for ns in reversed(self.created):  # deleting a namespace deletes its veth ends
            ip("netns", "del", ns, check=False)
        self.created.clear()


@pytest.fixture
def hosts():
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    h = Hosts()
    try:
        h.build()
        yield h
    finally:
        h.destroy()
        assert not any(n in ip("netns", "list").stdout for n in h.names.values())


def host_env(domain_id, tmp_path):
    env = graph.workspace_env(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # only inside the namespaces made above
    env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"  # hosts talk over the wire, not shared memory
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_logs")
    return env


def test_worker_host_loses_its_link_and_training_still_finishes(hosts, tmp_path):
    env = host_env(new_domain_id(), tmp_path)
    run = tmp_path / "run"
    procs, logs = [], {}

    def start(h, package, executable, params, ns=None):
        name = f"{h}-{executable}"
        logs[name] = tmp_path / f"{name}.log"
        remap = ["-r", f"__ns:={ns}"] if ns else []
        fh = open(logs[name], "w")
        procs.append(
            graph.start_node(
                package,
                executable,
                env,
                graph.param_args(params) + remap,
                stdout=fh,
                stderr=subprocess.STDOUT,
                prefix=hosts.prefix(h),
            )
        )
        return procs[-1]

    try:
        for h, ns in (("h1", "/w1"), ("h2", "/w2")):
            # 8 episodes per state message: the test phase takes seconds, the chain is the same
            start(
                h, "gym_bridge", "gym_bridge_node", {"action_timeout_s": 1.0, "batch_size": 8}, ns
            )
            start(h, "snn_policy", "snn_policy_node", {}, ns)
        sampler = start(
            "h0",
            "mh_sampler",
            "mh_sampler_node",
            {
                "workers": "auto",
                "min_workers": 2,
                "seed": 0,
                "episode_timeout_s": 5.0,
                "test_episodes": 20,
                "output_dir": str(run),
            },
        )
        log = logs["h0-mh_sampler_node"]
        graph.wait_for_line(log, "worker /w1: ready", sampler, 60)
        graph.wait_for_line(log, "worker /w2: ready", sampler, 60)
        graph.wait_for_line(log, "training CartPole-v1", sampler, 60)
        time.sleep(2.0)  # both hosts are running episodes now
        hosts.pull_cable("h2")
        assert sampler.wait(300) == 0, log.read_text()[-3000:]
    finally:
        graph.stop(procs)
    summary = assert_true_chain(run)  # nothing lost, nothing counted twice
    counters = summary["counters"]
    assert summary["solved"], summary
    assert counters["results./w1"] > 0 and counters["results./w2"] > 0, (
        counters
    )  # h2 worked before the cut
    assert counters.get("episodes_redispatched", 0) >= 1, counters  # its episodes ran on h1
    assert summary["worker_namespaces"] == ["/w1", "/w2"]
