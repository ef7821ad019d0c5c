"""docker/ without a container engine (none runs on these machines): the compose file parses
and describes the documented deployment, every command it runs is an executable our packages
install, and the Dockerfile builds the workspace the way the Makefile does."""

import re
import shlex
from pathlib import Path

import yaml
from conftest import REPO

from snn_mh_launch import graph

DOCKER = REPO / "docker"


def compose():
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def command_text(service) -> str:
    cmd = service["command"]
    return cmd if isinstance(cmd, str) else " ".join(cmd)


def test_compose_has_sampler_workers_recorder_and_a_shared_run_volume():
    c = compose()
    services = c["services"]
    assert set(services) == {"sampler", "worker", "recorder"}
    for name, s in services.items():
        env = s["environment"]
        assert "ROS_DOMAIN_ID" in env and "ROS_AUTOMATIC_DISCOVERY_RANGE" in env, name
        assert s["image"] == "snn-mh:jazzy", name
    assert services["sampler"]["build"]["dockerfile"] == "docker/Dockerfile"
    assert (
        DOCKER / services["sampler"]["build"]["context"] / "docker" / "Dockerfile"
    ).resolve() == (DOCKER / "Dockerfile").resolve()
    mounts = {name: s.get("volumes", []) for name, s in services.items()}
    assert (
        "runs:/runs" in mounts["sampler"]
        and "runs:/runs" in mounts["recorder"]
        and "runs" in c["volumes"]
    )
    assert "workers:=auto" in command_text(services["sampler"])  # finds every worker pair
    assert "/runs/" in command_text(services["sampler"]) and "/runs/" in command_text(
        services["recorder"]
    )
    assert services["worker"]["deploy"]["replicas"] >= 2
    worker = command_text(services["worker"])
    assert worker.count("-r __ns:=$$ns") == 2  # bridge and policy share a namespace


def test_every_command_in_compose_is_an_installed_executable_with_its_params_file():
    env = graph.workspace_env(0)
    found = []
    for name, service in compose()["services"].items():
        text = command_text(service)
        for package, executable in re.findall(r"ros2 run (\S+) (\S+)", text):
            assert graph.resolve_executable(package, executable, env).is_file(), (
                name,
                package,
                executable,
            )
            found.append(executable)
        for path in re.findall(r"--params-file (\S+)", text):
            # /ws/install/<pkg>/share/<pkg>/config/<pkg>.yaml in the image = our colcon install tree
            local = REPO / "ros_ws" / Path(path).relative_to("/ws")
            assert local.is_file(), (name, path)
    assert sorted(found) == [
        "gym_bridge_node",
        "mh_sampler_node",
        "recorder_node",
        "snn_policy_node",
    ]


def makefile_colcon_options() -> list[str]:
    text = (REPO / "Makefile").read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if "colcon" in ln and " build " in ln)
    words = shlex.split(line[line.index("colcon") :])
    return [w for w in words[1:] if not w.startswith("$")]


def test_dockerfile_builds_like_the_makefile():
    text = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^FROM ros:jazzy", text, re.M)  # the official Jazzy image
    assert "COPY ros_ws/src src" in text
    assert "rosdep install --from-paths src --ignore-src" in text
    build = next(
        ln
        for ln in text.replace("\\\n", " ").splitlines()
        if "colcon " in ln and " build " in ln and not ln.lstrip().startswith("#")
    )
    assert shlex.split(build[build.index("colcon") :])[1:] == makefile_colcon_options()
    assert "source /ws/install/setup.bash" in (DOCKER / "entrypoint.sh").read_text()

    # PyPI packages of the image: exactly the Makefile venv's pins
    def pins(path):
        return dict(
            ln.split("==")
            for ln in path.read_text().splitlines()
            if ln.strip() and not ln.startswith("#")
        )

    image, venv = pins(DOCKER / "requirements-image.txt"), pins(REPO / "requirements.txt")
    assert image and all(venv.get(name) == version for name, version in image.items()), (
        image,
        venv,
    )


def test_pip_only_rosdep_keys_are_skipped_and_installed_from_pypi():
    text = (DOCKER / "Dockerfile").read_text()
    skipped = set(re.search(r'--skip-keys "([^"]*)"', text).group(1).split())
    image = (DOCKER / "requirements-image.txt").read_text()
    keys = set()
    for xml in (REPO / "ros_ws" / "src").glob("*/package.xml"):
        keys |= set(re.findall(r"<exec_depend>(python3-[\w-]+-pip)</exec_depend>", xml.read_text()))
    assert keys and keys == skipped
    for key in keys:  # python3-gymnasium-pip -> gymnasium==...
        assert re.search(rf"^{key[len('python3-') : -len('-pip')]}==", image, re.M), key
