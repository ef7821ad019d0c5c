"""Every node executable is where `ros2 run` looks for it, and starts from there."""

import re
import select
import signal
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import REPO

from snn_mh_launch import graph

PACKAGES = (
    "snn_mh_core",
    "mh_sampler",
    "snn_policy",
    "gym_bridge",
    "rig_emulator",
    "snn_mh_contract",
    "snn_mh_bag",
)


def console_scripts(package):
    text = (REPO / "ros_ws" / "src" / package / "setup.py").read_text()
    return re.findall(r"['\"](\w+) = [\w.]+:\w+['\"]", text)


def first_lines(proc, timeout):
    """Lines the process prints until it has printed an [INFO] line (or timeout / exit)."""
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline and not any(x.startswith("[INFO]") for x in lines):
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            line = proc.stdout.readline().decode()
            if not line:
                break
            lines.append(line)
    return lines


EXECUTABLES = [(pkg, exe) for pkg in PACKAGES for exe in console_scripts(pkg)]


def a_best_params_file(folder: Path) -> Path:
    """A best_params.json of a CartPole network (theta all zeros), as a run folder has it."""
    import json

    from snn_mh_core.lif import DeviceModel, LifShape, policy_settings

    shape = LifShape(4, 2)
    path = folder / "best_params.json"
    settings = policy_settings(8, 1.0, DeviceModel())
    payload = {"layout": shape.layout(), "theta": [0.0] * shape.n_params, "settings": settings}
    path.write_text(json.dumps({**payload, "env_id": "CartPole-v1"}))
    return path


def test_every_package_is_ament_python_format_3():
    for pkg in PACKAGES:
        root = ET.parse(REPO / "ros_ws" / "src" / pkg / "package.xml").getroot()
        assert root.get("format") == "3" and root.findtext("name") == pkg
        assert root.find("export").findtext("build_type") == "ament_python"
        assert (REPO / "ros_ws" / "src" / pkg / "resource" / pkg).is_file()
    assert {pkg for pkg, _ in EXECUTABLES} == {
        "snn_mh_core",
        "mh_sampler",
        "snn_policy",
        "gym_bridge",
        "rig_emulator",
        "snn_mh_bag",
    }


@pytest.mark.parametrize("package,executable", EXECUTABLES)
def test_ament_index_resolution_finds_lib_package_executable(
    package, executable, domain_id, tmp_path
):
    env = graph.workspace_env(domain_id)
    path = graph.resolve_executable(package, executable, env)
    prefix = next(
        Path(p)
        for p in env["AMENT_PREFIX_PATH"].split(":")
        if (Path(p) / "share/ament_index/resource_index/packages" / package).is_file()
    )
    assert path == prefix / "lib" / package / executable
    if package != "snn_mh_core":  # the core has no node, so no parameter file
        assert graph.default_params_file(package, env).is_file()
    if not executable.endswith("_node"):  # a command-line tool
        proc = subprocess.run(
            [str(path), "--help"], env=env, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0 and "usage:" in proc.stdout, proc.stderr
        return
    # start it exactly that way; it must come up (log its first line) and stop cleanly on SIGINT
    # (a node refuses parameters it does not have, so only the writers get output_dir)
    writes = package in ("mh_sampler", "snn_mh_bag")
    extra = ["-p", f"output_dir:={tmp_path / 'out'}"] if writes else []
    if executable == "snn_controller_node":  # a controller needs its network
        extra = ["-p", f"params_file:={a_best_params_file(tmp_path)}"]
    proc = subprocess.Popen(
        [
            str(path),
            "--ros-args",
            "--params-file",
            str(graph.default_params_file(package, env)),
            *extra,
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=tmp_path,
    )
    try:
        lines = first_lines(proc, timeout=15)
        assert any(line.startswith("[INFO]") for line in lines), lines  # the node is up and logging
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()  # never leave a hung node behind
            out, _ = proc.communicate()
            raise AssertionError(f"{executable} ignored SIGINT: {out.decode()[-2000:]}")
    assert proc.returncode in (0, 130), out.decode()


def test_unknown_package_is_reported(domain_id):
    env = graph.workspace_env(domain_id)
    with pytest.raises(FileNotFoundError, match="not found on AMENT_PREFIX_PATH"):
        graph.resolve_executable("no_such_pkg", "x", env)
    with pytest.raises(FileNotFoundError, match="no executable"):
        graph.resolve_executable("mh_sampler", "no_such_exe", env)
