"""Parameter validation, clean exit on SIGINT/SIGTERM, no orphans after the launcher ends."""

import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from conftest import launcher

NODES = [
    ("gym_bridge", "gym_bridge_node", 0),
    ("rig_emulator", "cartpole_rig_node", 0),
    ("snn_policy", "snn_policy_node", 0),
    ("mh_sampler", "mh_sampler_node", 130),
]  # the sampler reports an unfinished run


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_nodes_exit_cleanly_on_signal(nodes, sig):
    for pkg, exe, _ in NODES:  # the sampler writes into the test's folder, not runs/
        nodes.start(
            pkg,
            exe,
            {"output_dir": str(nodes.tmp_path / "run")} if pkg == "mh_sampler" else None,
            # the rig in a namespace of its own: a second plant on the sampler's topics would
            # end the run (a different plant announced itself) before the signal comes
            extra_args=["-r", "__ns:=/rig"] if pkg == "rig_emulator" else [],
        )
    time.sleep(2.0)
    for pkg, exe, expected in NODES:
        proc = nodes.procs[pkg]
        assert proc.poll() is None, nodes.log(pkg)
        proc.send_signal(sig)
        assert proc.wait(10) == expected, nodes.log(pkg)
        assert "Traceback" not in nodes.log(pkg)


@pytest.mark.parametrize(
    "pkg,exe,params,message",
    [
        (
            "gym_bridge",
            "gym_bridge_node",
            {"env_id": "NoSuchEnv-v9"},
            "cannot create Gymnasium environment",
        ),
        (
            "gym_bridge",
            "gym_bridge_node",
            {"env_id": "Pendulum-v1"},
            "action space must be Discrete",
        ),
        ("gym_bridge", "gym_bridge_node", {"action_timeout_s": -1.0}, "action_timeout_s"),
        ("rig_emulator", "cartpole_rig_node", {"time_scale": 0.0}, "time_scale"),
        (
            "rig_emulator",
            "cartpole_rig_node",
            {"time_scale": 50.0},
            "wall-clock period must be at least 1 ms",
        ),
        (
            "rig_emulator",
            "cartpole_rig_node",
            {"physics_dt_s": 0.003},
            "whole number of physics_dt_s",
        ),
        ("rig_emulator", "cartpole_rig_node", {"angle_noise_std_rad": -0.1}, "angle_noise_std_rad"),
        ("snn_policy", "snn_policy_node", {"sim_steps": 0}, "sim_steps"),
        ("snn_policy", "snn_policy_node", {"input_scale": -1.0}, "input_scale"),
        ("snn_policy", "snn_policy_node", {"weight_bits": 1}, "weight_bits"),
        (
            "snn_policy",
            "snn_policy_node",
            {"hidden_skip": True},
            "hidden_skip must be false unless hidden_neurons > 0",
        ),
        ("mh_sampler", "mh_sampler_node", {"acceptance": "raw"}, "acceptance"),
        ("mh_sampler", "mh_sampler_node", {"proposal_std": 0.0}, "proposal_std"),
        ("mh_sampler", "mh_sampler_node", {"seed": "abc"}, "seed"),
        ("mh_sampler", "mh_sampler_node", {"episodes": 1}, "episodes"),
    ],
)
def test_bad_parameter_gives_clear_error_and_exit_2(nodes, pkg, exe, params, message):
    proc = nodes.start(pkg, exe, params)
    assert proc.wait(30) == 2
    log = nodes.log(pkg)
    assert "configuration error" in log and message in log and "Traceback" not in log


def test_sampler_without_a_graph_fails_clearly(nodes, tmp_path):
    # max_in_flight:=0 is the old spelling of its auto (-1): taken, with one deprecation line
    proc = nodes.start(
        "mh_sampler",
        "mh_sampler_node",
        {"startup_timeout_s": 1.5, "output_dir": str(tmp_path / "run"), "max_in_flight": 0},
    )
    assert proc.wait(30) == 3
    log = nodes.log("mh_sampler")
    assert "no plant/info and policy/layout" in log
    assert log.count("max_in_flight:=0 is deprecated: write max_in_flight:=-1") == 1, log


def test_the_policy_takes_the_old_auto_input_scale_with_one_deprecation_line(nodes):
    proc = nodes.start("snn_policy", "snn_policy_node", {"input_scale": 0.0})
    deadline = time.monotonic() + 20
    while "deprecated" not in nodes.log("snn_policy") and time.monotonic() < deadline:
        assert proc.poll() is None, nodes.log("snn_policy")
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(10) == 0, nodes.log("snn_policy")
    log = nodes.log("snn_policy")
    assert log.count("input_scale:=0.0 is deprecated: write input_scale:=.nan") == 1, log


def processes_with_marker(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if f"MH_TEST_MARKER={marker}".encode() in (entry / "environ").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def start_launcher(tmp_path, domain_id, marker):
    env = dict(os.environ, MH_TEST_MARKER=marker)
    return subprocess.Popen(
        [
            *launcher("train"),
            "--episodes",
            "2000",
            "--out",
            str(tmp_path / "run"),
            "--domain-id",
            str(domain_id),
            "--sampler-param",
            "stop_when_solved:=false",
            "--sampler-param",
            "validation:=false",  # no checks: this test is not about them
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def wait_for_training(tmp_path, timeout=30):
    deadline = time.monotonic() + timeout
    log = tmp_path / "run" / "logs" / "gym_bridge.log"
    while time.monotonic() < deadline:
        if log.is_file() and "plant CartPole-v1" in log.read_text():
            time.sleep(1.0)
            return
        time.sleep(0.1)
    raise AssertionError("graph did not start")


def wait_gone(marker, timeout=15):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and processes_with_marker(marker):
        time.sleep(0.1)
    return processes_with_marker(marker)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_training_leaves_no_processes(tmp_path, domain_id, sig):
    marker = uuid.uuid4().hex
    launcher = start_launcher(tmp_path, domain_id, marker)
    wait_for_training(tmp_path)
    assert len(processes_with_marker(marker)) >= 4  # launcher + three nodes
    launcher.send_signal(sig)
    out, _ = launcher.communicate(timeout=30)
    assert launcher.returncode == 130, out.decode()
    assert wait_gone(marker) == []


def test_killed_launcher_leaves_no_processes(tmp_path, domain_id):
    marker = uuid.uuid4().hex
    launcher = start_launcher(tmp_path, domain_id, marker)
    wait_for_training(tmp_path)
    launcher.kill()
    launcher.wait(10)
    assert wait_gone(marker) == []  # the kernel's parent-death signal
