"""Shared test fixtures: unique ROS domains, node processes started like `ros2 run`, and an
in-test rclpy probe node that talks to them over real DDS on loopback."""

from __future__ import annotations

import itertools
import os
import random
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Every DDS participant of the test process stays on loopback.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# ... and every node the tests start (they inherit this environment) leaves the graph 6 s
# after a SIGKILL instead of 20 s: the fault tests wait less for a killed node's ghost.
os.environ.setdefault(
    "FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "tests" / "fastdds_short_lease.xml")
)

from snn_mh_launch import graph  # noqa: E402  (the sourced workspace: make test)

# the installed front doors, as `make train / evaluate / deploy` run them
FRONT_DOORS = REPO / "ros_ws" / "install" / "snn_mh_launch" / "lib" / "snn_mh_launch"

# TEST_DOMAIN_START (0..199) fixes where the ids start: two suites run side by side on one
# machine then use disjoint ids if they start far enough apart
_domains = itertools.count(
    int(os.environ.get("TEST_DOMAIN_START", random.SystemRandom().randint(0, 199)))
)
# pytest-xdist's workers (make test runs two) take disjoint residues of the ids: worker i of n
# only ids = i (mod n), so two tests running at once never share a domain
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))

# Tests that run alone, after the others (make test's second pass, `-m solo`): real-time
# plants and the controller's latency and watchdog timing, the conformance suites' timeouts,
# the broken suites' 30-odd node processes, a 12 ms publisher whose discovery is timed, and
# the docker training (an image build and 6 containers).
# A folder, a file, or one test (file::name).
SOLO = {
    "tests/contract",
    "tests/integration/test_controller.py",
    "tests/integration/test_deploy.py",
    "tests/integration/test_docker.py",
    "tests/integration/test_emulator.py",
    "tests/integration/test_lean_loop.py",
    "tests/integration/test_requester.py"
    "::test_request_conflicts_reported_by_the_plant_rerun_what_is_in_flight",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = Path(item.path).relative_to(REPO).as_posix()
        test = f"{path}::{item.originalname}"
        if any(s in (path, test) or path.startswith(s + "/") for s in SOLO):
            item.add_marker(pytest.mark.solo)


def launcher(tool: str, *args, **options) -> list[str]:
    """The command line of a front door (train, evaluate or deploy: what make runs): args as
    given, then `--name value` per option (out=..., domain_id=... -> --out, --domain-id; a list
    or tuple repeats the option, so sampler_param=["a:=1", "b:=2"] gives two)."""
    cmd = [str(FRONT_DOORS / tool), *map(str, args)]
    for name, value in options.items():
        for item in value if isinstance(value, (list, tuple)) else [value]:
            cmd += [f"--{name.replace('_', '-')}", str(item)]
    return cmd


def new_domain_id() -> int:
    """A domain id per test, in 1..200, so tests never hear each other or a user's run (nor,
    under pytest-xdist, a test on another worker)."""
    return (next(_domains) * _WORKERS + _WORKER) % 200 + 1


def assert_true_chain(run: Path) -> dict:
    """The run folder's episode log is exactly the chain the in-process core computes for the
    same env, seed and config (nothing lost, mixed up or scored twice); returns its summary."""
    import csv
    import json

    from snn_mh_core.config import TrainConfig
    from snn_mh_core.inprocess import train_inprocess
    from snn_mh_core.randomization import parse_randomize
    from snn_mh_core.warm_start import from_run_config

    summary = json.loads((run / "summary.json").read_text())
    # a randomised plant: the same settings, rebuilt from the spec the plant announced
    recorded = summary["config"]["plant"]["details"].get("randomization")
    randomization = None if recorded is None else parse_randomize(recorded["randomize"])
    if randomization is not None:
        assert randomization.details(recorded["randomize"]) == recorded
    ref = train_inprocess(
        summary["env_id"],
        summary["seed"],
        TrainConfig.from_flat(summary["config"]),
        randomization=randomization,
        init=from_run_config(summary["config"]),
        hidden_neurons=summary.get("hidden_neurons", 0),
        hidden_skip=summary.get("hidden_skip", False),
    )
    with open(run / "episodes.csv") as fh:
        rows = [
            (int(r["episode"]), r["role"], int(r["seed"]), float(r["return"]))
            for r in csv.DictReader(fh)
        ]
    assert rows == [(r.episode, r.role, r.seed, r.episode_return) for r in ref.rows]
    assert summary["test_mean_return"] == pytest.approx(ref.final_eval["mean"])
    return summary


@pytest.fixture(autouse=True)
def unit_tests_start_no_dds(request, monkeypatch):
    """Unit tests run without DDS (`make check`): none may start an rclpy context or node; a
    test that needs one belongs in tests/integration."""
    if "unit" not in Path(str(request.node.fspath)).relative_to(REPO / "tests").parts[:1]:
        return
    import rclpy

    def refuse(*_args, **_kwargs):
        raise AssertionError(
            "a unit test started an rclpy context or node (a DDS participant): make check is "
            "DDS-free; put this test under tests/integration"
        )

    for name in ("init", "create_node"):
        monkeypatch.setattr(rclpy, name, refuse)
    monkeypatch.setattr(rclpy.Context, "init", refuse)


@pytest.fixture
def domain_id():
    return new_domain_id()


class NodeProcs:
    """Node processes of one test; all are stopped (and reaped) at teardown."""

    def __init__(self, domain_id: int, tmp_path: Path):
        self.domain_id = domain_id
        self.env = graph.workspace_env(domain_id)
        self.env["ROS_LOG_DIR"] = str(tmp_path / "ros_logs")
        self.tmp_path = tmp_path
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(
        self,
        package: str,
        executable: str,
        params: dict | None = None,
        name: str | None = None,
        extra_args: list[str] = (),
    ) -> subprocess.Popen:
        name = name or package
        log = self.tmp_path / f"{name}.log"
        fh = open(log, "w")
        proc = graph.start_node(
            package,
            executable,
            self.env,
            graph.param_args(params or {}) + list(extra_args),
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        self.procs[name], self.logs[name] = proc, log
        return proc

    def log(self, name: str) -> str:
        return self.logs[name].read_text()

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def kill(self, name: str, sig=signal.SIGKILL):
        proc = self.procs[name]
        proc.send_signal(sig)
        proc.wait(10)

    def stop_all(self):
        graph.stop(list(self.procs.values()), signal.SIGINT, timeout=10)


@pytest.fixture
def nodes(domain_id, tmp_path):
    procs = NodeProcs(domain_id, tmp_path)
    yield procs
    procs.stop_all()


class Probe(graph.InProcessNode):
    """An rclpy node inside the test process, on its own context and domain, spun by one
    executor in a background thread; it collects messages and /diagnostics counters."""

    def __init__(self, domain_id: int):
        super().__init__(domain_id, "test_probe", background=True)
        self.lock = threading.RLock()
        self.received: dict[str, list] = {}
        self.diagnostics: dict[str, dict] = {}

    def publisher(self, msg_type, topic, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type, topic, qos, raw=False):
        self.received.setdefault(topic, [])

        def cb(msg):
            with self.lock:
                self.received[topic].append(msg)

        self.node.create_subscription(msg_type, topic, cb, qos, raw=raw)
        return self.received[topic]

    def watch_diagnostics(self):
        from diagnostic_msgs.msg import DiagnosticArray

        from snn_mh_contract.contract import DIAGNOSTICS_QOS, TOPIC_DIAGNOSTICS

        def cb(msg):
            with self.lock:
                for status in msg.status:
                    self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

        self.node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, cb, DIAGNOSTICS_QOS)

    def counter(self, node_name: str, key: str) -> int:
        with self.lock:
            return int(self.diagnostics.get(node_name, {}).get(key, 0))

    def wait_for(self, predicate, timeout: float = 20.0, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            time.sleep(0.01)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def wait_for_subscribers(self, publisher, n: int = 1, timeout: float = 20.0):
        self.wait_for(
            lambda: publisher.get_subscription_count() >= n, timeout, f"{n} subscriber(s)"
        )


@pytest.fixture
def probe(domain_id):
    p = Probe(domain_id)
    yield p
    p.close()
