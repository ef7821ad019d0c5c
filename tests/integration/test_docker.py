"""docker/ for real: a docker engine (installed with apt-get and started when missing), the
image built on the Debian base without any image registry (cached in the machine's image
store), and `make docker-train WORKERS=4 SEED=0`: sampler, 4 worker containers and recorder on
an internal compose network.  A worker container is killed mid-run and then the sampler's
container; the same command resumes the run, and the run is the in-process chain, its bags
pass bag_check, no packet of it crossed the host's own interfaces, and no container or network
is left.  Where docker cannot run here, the test fails with one line saying why."""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import REPO, assert_true_chain

from snn_mh_launch import graph

IMAGE_BUILD_TIMEOUT_S = 1800  # a first build on a loaded 2-core machine: base, wheels, colcon
RUN_TIMEOUT_S = 1200


def run_quiet(cmd, timeout, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, **kw)


def last_line(done: subprocess.CompletedProcess) -> str:
    lines = [x for x in (done.stdout + done.stderr).splitlines() if x.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


@pytest.fixture(scope="module")
def image():
    """The engine runs and the image is built (cached), or the test fails with one line."""
    engine = run_quiet(["docker/engine.sh"], 600)
    if engine.returncode != 0:
        pytest.fail(last_line(engine), pytrace=False)
    if not shutil.which("tcpdump"):
        apt = run_quiet(["apt-get", "install", "-y", "-qq", "tcpdump"], 600)
        if apt.returncode != 0:
            pytest.fail(f"docker test: cannot install tcpdump: {last_line(apt)}", pytrace=False)
    started = time.monotonic()
    build = run_quiet(["make", "docker-image"], IMAGE_BUILD_TIMEOUT_S)
    if build.returncode != 0:
        pytest.fail(f"make docker-image: {last_line(build)}", pytrace=False)
    print(f"make docker-image: {time.monotonic() - started:.0f} s; {last_line(build)}")
    return "snn-mh:latest"


def test_the_image_holds_exactly_the_packages_of_make_setup(image):
    """The same pins as the host's venv (requirements.txt + constraints.txt), and every
    package of ros_ws/src built into the image."""
    image_freeze = run_quiet(
        ["docker", "run", "--rm", "--network", "none", image, "pip", "freeze"], 300
    )
    assert image_freeze.returncode == 0, image_freeze.stderr
    ours = {p.name for p in (REPO / "ros_ws" / "src").iterdir() if (p / "package.xml").is_file()}
    inside = set(image_freeze.stdout.split())
    built = {line.split("==")[0] for line in inside} & ours
    assert built == ours  # the whole workspace, the launcher's package too
    host = run_quiet([str(REPO / ".venv" / "bin" / "pip"), "freeze"], 300).stdout.split()

    def pins(lines):
        return sorted(x for x in lines if x.split("==")[0] not in ours)

    assert pins(inside) == pins(host)


def host_interfaces() -> list[str]:
    """The host's own interfaces that are up: not loopback, not docker's bridges and veths."""
    out = []
    for name in sorted(os.listdir("/sys/class/net")):
        if name == "lo" or name.startswith(("docker", "br-", "veth")):
            continue
        state = Path(f"/sys/class/net/{name}/operstate").read_text().strip()
        if state != "down":
            out.append(name)
    return out


class Capture:
    """tcpdump on some interfaces: every packet matching `bpf`, one line each."""

    def __init__(self, interfaces: list[str], bpf: str):
        self.lines: list[str] = []
        self.procs = [
            subprocess.Popen(
                ["tcpdump", "-i", ifc, "-n", "-l", "-q", bpf],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
            for ifc in interfaces
        ]
        for proc in self.procs:
            threading.Thread(target=self._pump, args=(proc,), daemon=True).start()
        time.sleep(1.0)  # tcpdump listening

    def _pump(self, proc):
        for line in proc.stdout:
            if line.strip():
                self.lines.append(line.strip())

    def stop(self) -> list[str]:
        time.sleep(1.0)
        for proc in self.procs:
            proc.terminate()
            proc.wait(10)
        return self.lines


class Training:
    """`make docker-train ...` in the background, its output line by line."""

    def __init__(self, args: list[str]):
        self.proc = subprocess.Popen(
            ["make", "--no-print-directory", "docker-train", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.output: list[str] = []
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_for(self, pattern: str, predicate=lambda m: True, timeout: float = RUN_TIMEOUT_S):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                assert self.proc.poll() is None, self.text()[-3000:]
                continue
            match = re.search(pattern, line)
            if match and predicate(match):
                return match
        raise AssertionError(f"no {pattern!r} within {timeout} s:\n{self.text()[-3000:]}")

    def finish(self) -> int:
        code = self.proc.wait(RUN_TIMEOUT_S)
        time.sleep(0.2)  # the pump's last lines
        return code

    def text(self) -> str:
        return "".join(self.output)


def leftovers(project: str) -> list[str]:
    containers = run_quiet(
        ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"], 60
    ).stdout.split()
    networks = run_quiet(["docker", "network", "ls", "-q", "--filter", f"name={project}"], 60)
    return containers + networks.stdout.split()


def test_docker_train_is_the_inprocess_chain_through_a_killed_worker_and_sampler(
    image, tmp_path, domain_id
):
    out = tmp_path / "run"
    project, subnet = f"snnmh-d{domain_id}", f"10.232.{domain_id}.0/24"
    command = ["WORKERS=4", "SEED=0", f"OUT={out}", f"DOMAIN={domain_id}"]
    assert leftovers(project) == []
    # the run's packets: none may appear on the host's own interfaces (its subnet, the RTPS
    # ports of its domain: 7400 + 250 d + 0..249, DDS multicast)
    rtps = 7400 + 250 * domain_id
    outside = Capture(
        host_interfaces(),
        f"net {subnet} or udp portrange {rtps}-{rtps + 249} or dst net 239.255.0.0/16",
    )
    first = Training(command)
    first.wait_for(r"project \S+: network (\S+) \(internal\)", lambda m: m[1] == subnet)
    first.wait_for(r"training CartPole-v1 on plant gym_bridge")
    network = json.loads(run_quiet(["docker", "network", "inspect", f"{project}-graph"], 60).stdout)
    assert network[0]["Internal"] is True
    assert [c["Subnet"] for c in network[0]["IPAM"]["Config"]] == [subnet]
    # the compose bridge does carry the run (DDS over UDP): what the outside capture must not see
    inside = Capture([f"br-{network[0]['Id'][:12]}"], f"udp and net {subnet}")
    first.wait_for(r"\| (\d+)/400 episodes", lambda m: int(m[1]) >= 6)
    assert run_quiet(["docker", "kill", f"{project}-worker3"], 60).returncode == 0
    first.wait_for(r"worker3 exited \(137\); the sampler re-runs its episodes on the others")
    first.wait_for(r"worker /w3: lost;")  # the sampler saw it go (the DDS lease)
    at = int(first.wait_for(r"\| (\d+)/400 episodes")[1])
    first.wait_for(r"\| (\d+)/400 episodes", lambda m: int(m[1]) >= at + 4)
    assert (out / "checkpoint.json").is_file()
    assert run_quiet(["docker", "kill", f"{project}-sampler"], 60).returncode == 0
    assert first.finish() != 0
    assert "the sampler failed with exit code 137" in first.text(), first.text()[-3000:]
    assert "the same command resumes it" in first.text()
    assert leftovers(project) == []  # containers and network removed after a failure too

    second = Training(command)  # the same command resumes the run
    assert second.finish() == 0, second.text()[-3000:]
    inside_lines, outside_lines = inside.stop(), outside.stop()
    assert "removed the containers and network" in second.text()
    assert leftovers(project) == []

    summary = assert_true_chain(out)  # = make train TRANSPORT=inprocess SEED=0
    assert summary["solved"] and summary["env_id"] == "CartPole-v1"
    counters = summary["counters"]
    assert counters["workers_joined"] >= 4 and counters["workers_lost"] >= 1, counters
    assert summary["worker_namespaces"] == ["/w0", "/w1", "/w2", "/w3"]
    # the first bag ends with the killed sampler, the resumed run records bag.1: together
    # they hold every message the nodes published
    bags = [out / "bag", out / "bag.1"]
    assert all(b.is_dir() for b in bags)
    env = graph.workspace_env(domain_id)
    check = subprocess.run(
        [str(graph.resolve_executable("snn_mh_bag", "bag_check", env)), *map(str, bags)],
        env=env,
        capture_output=True,
        text=True,
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "; missing 0" in check.stdout
    assert len(inside_lines) > 100, "the capture on the compose bridge saw no DDS traffic"
    assert outside_lines == [], outside_lines[:5]
