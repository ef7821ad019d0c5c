"""docker/ without a container engine (the real builds and runs: test_docker.py): the
Dockerfile builds the workspace the way the Makefile does from the same pinned requirements,
the build context holds what it copies, and the compose project `make docker-train` generates
keeps the run on an internal network of its own, with unicast discovery to its containers
only, and runs only executables and parameter files our packages install."""

import re
import shlex
from pathlib import Path

from conftest import REPO

from snn_mh_launch import docker_train

DOCKER = REPO / "docker"


def makefile_colcon_options() -> list[str]:
    text = (REPO / "Makefile").read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if "colcon" in ln and " build " in ln)
    words = shlex.split(line[line.index("colcon") :])
    return [w for w in words[1:] if not w.startswith("$")]


def dockerfile_lines() -> list[str]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    return [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def test_dockerfile_builds_like_make_setup_on_a_base_given_as_argument():
    lines = dockerfile_lines()
    assert lines[0] == "ARG BASE=snn-mh-base:bookworm"
    assert [ln for ln in lines if ln.startswith("FROM")] == ["FROM ${BASE}"]
    build = next(ln for ln in lines if "colcon " in ln and " build " in ln)
    colcon = build[build.index("colcon") :].split("&&")[0]
    assert shlex.split(colcon)[1:] == makefile_colcon_options()
    assert "COPY ros_ws/src src" in lines  # all of ros_ws/src: every package, the launcher's too
    # the same pins as make setup, offline from the wheelhouse: no index, no network
    install = next(ln for ln in lines if "pip install" in ln and "-r " in ln)
    assert "--no-index --find-links /tmp/wheels" in install
    assert "-r /tmp/req/requirements.txt -c /tmp/req/constraints.txt" in install
    assert "COPY requirements.txt constraints.txt /tmp/req/" in lines
    make_setup = (REPO / "Makefile").read_text()
    assert (
        "pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt"
        in make_setup
    )


def test_the_build_context_holds_what_the_dockerfile_copies():
    allowed = [
        ln[1:] for ln in (REPO / ".dockerignore").read_text().splitlines() if ln.startswith("!")
    ]
    copied = []
    for ln in dockerfile_lines():
        if ln.startswith("COPY ") and "--from=" not in ln:
            copied += ln.split()[1:-1]
    for path in copied:
        path = "docker/wheels" if path == "${WHEELS}" else path
        assert any(path == a or path.startswith(a + "/") for a in allowed), path
        assert path == "docker/wheels" or (REPO / path).exists(), path
    image_sh = (DOCKER / "image.sh").read_text()
    assert "--network none" in image_sh and "WHEELS=$wheels" in image_sh


def compose(workers=4, record=1, domain=37):
    """The compose project docker_train writes for these options (no docker needed)."""
    args = docker_train.build_parser().parse_args(
        ["--out", "/tmp/run", "--workers", str(workers), "--record", str(record)]
    )
    plan = docker_train.plan_of(args, Path("/tmp/run"))
    if plan.recorder:
        plan.recorder.params["output_dir"] = "/tmp/run/bag"
    args.subnet, args.project = docker_train.subnet_of(domain), f"snnmh-d{domain}"
    return docker_train.compose_file(args, plan, Path("/tmp/run"), domain)


def test_compose_keeps_the_run_on_an_internal_network_with_unicast_discovery():
    c = compose()
    assert set(c["services"]) == {"recorder", "sampler", *(f"worker{i}" for i in range(4))}
    (network,) = c["networks"].values()
    assert network["internal"] is True and network["driver"] == "bridge"
    assert network["ipam"]["config"] == [{"subnet": "10.232.37.0/24"}]
    addresses = sorted(s["networks"]["graph"]["ipv4_address"] for s in c["services"].values())
    assert len(set(addresses)) == 6 and all(a.startswith("10.232.37.") for a in addresses)
    for name, s in c["services"].items():
        env = s["environment"]
        assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST", name  # no multicast
        assert sorted(env["ROS_STATIC_PEERS"].split(";")) == addresses, name
        assert env["ROS_DOMAIN_ID"] == "37"
        assert s["volumes"][0] == "/tmp/run:/tmp/run" and s["init"] is True
        assert "network_mode" not in s and "ports" not in s
    assert "recorder" not in compose(record=0)["services"]


def test_every_compose_command_is_the_launchers_node_with_its_parameters():
    from test_docs_commands import check_ros_args

    found = []
    for name, s in compose()["services"].items():
        cmd = s["command"]
        if cmd[0] == "worker-pair.sh":  # PLANT_COMMAND -- POLICY_COMMAND
            split = cmd.index("--")
            commands = [cmd[1:split], cmd[split + 1 :]]
        else:
            commands = [cmd]
        for argv in commands:
            match = re.fullmatch(r"/ws/install/(\w+)/lib/\1/(\w+)", argv[0])
            assert match and argv[1:3] == ["--ros-args", "--params-file"], (name, argv[:3])
            package, executable = match.groups()
            # the image's install tree is our colcon install tree
            params = argv[3].replace("/ws/install/", str(REPO / "ros_ws" / "install") + "/")
            assert Path(params).is_file(), (name, argv[3])
            check_ros_args(package, executable, argv[4:], name)
            found.append(executable)
    assert sorted(set(found)) == [
        "gym_bridge_node",
        "mh_sampler_node",
        "recorder_node",
        "snn_policy_node",
    ]
    worker = compose()["services"]["worker3"]["command"]
    assert worker.count("__ns:=/w3") == 2  # plant and policy in the container's namespace
    sampler = compose()["services"]["sampler"]["command"]
    for value in ("workers:=auto", "min_workers:=4", "min_request_subscribers:=3"):
        assert value in sampler  # the launcher's plan for 4 workers with a recorder
    run_node = (DOCKER / "run-node.sh").read_text()
    assert '"/ws/install/$pkg/lib/$pkg/$exe" --ros-args --params-file' in run_node
