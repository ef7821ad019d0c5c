"""Plant conformance suite: checks a plant node against docs/topics.md (contract 1.1, "Plant
rules" P1..P20) from the outside.  The checks themselves are in conformance.py.

By default it runs against every plant of this repository: the plant template
(examples/plant_template.py), gym_bridge (B = 1 and B = 4) and the real-time cart-pole rig
emulator.  To check your own plant (a hardware node, an emulator), give the command that
starts it:

    PLANT_CMD="ros2 run my_rig rig_node --ros-args -p port:=/dev/ttyUSB0" \\
        .venv/bin/python -m pytest tests/contract/test_plant_conformance.py

PLANT_CMD is split like a shell would split words (shlex.split) but run without a shell: no
pipes, redirections, `VAR=value` prefixes or `~`; use `env VAR=value cmd ...` or a script.
The plant is started once, with ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
set, and must speak the contract on the root namespace; every check runs against that one
process, on episode ids of its own.  PLANT_ACTION_TIMEOUT_S (default 2) is the longest the
suite waits for an unanswered state to be re-sent (it waits 10 times as long for the abort).
A failing check names the rule (e.g. "P10") it found broken, what it sent and what came back.
"""

import os
import shlex
import signal
import subprocess
import sys

import conformance
import pytest
from conftest import REPO, Probe, new_domain_id

from snn_mh_launch import graph

PYTHON = sys.executable  # the plant template runs on the interpreter of the suite
TEMPLATE = REPO / "examples" / "plant_template.py"
QUICK = {"action_timeout_s": 0.3, "max_state_resends": 2}  # lockstep plants: abort in ~1 s

# The plants of this repository: (program: ("package", "executable") or a script, parameters).
OWN_PLANTS = {
    "plant_template": (TEMPLATE, QUICK),
    "gym_bridge": (("gym_bridge", "gym_bridge_node"), QUICK),
    "gym_bridge_batch4": (("gym_bridge", "gym_bridge_node"), {**QUICK, "batch_size": 4}),
    "cartpole_rig": (("rig_emulator", "cartpole_rig_node"), {"start_timeout_s": 1.0}),
}
PLANTS = ["PLANT_CMD"] if os.environ.get("PLANT_CMD") else list(OWN_PLANTS)


def node_command(program, env: dict, params: dict, ros_args: list[str] = ()) -> list[str]:
    """argv of a node: `program` is a command line of your own (a string: split without a
    shell), ("package", "executable") as `ros2 run` would start it, or a script of this
    repository; `params` (-p name:=value) and `ros_args` go after --ros-args."""
    if isinstance(program, str):
        cmd = shlex.split(program)
    elif isinstance(program, tuple):
        cmd = [str(graph.resolve_executable(*program, env))]
    else:
        cmd = [PYTHON, str(program)]
    ros_args = graph.param_args(params) + list(ros_args)
    if ros_args:
        cmd += ([] if "--ros-args" in cmd else ["--ros-args"]) + ros_args
    return cmd


def plant_command(name: str, env: dict, ros_args: list[str] = ()) -> list[str]:
    """argv of a plant: PLANT_CMD, or one of OWN_PLANTS with its quick-run parameters."""
    if name == "PLANT_CMD":
        return node_command(os.environ["PLANT_CMD"], env, {}, ros_args)
    program, params = OWN_PLANTS[name]
    return node_command(program, env, params, ros_args)


def start(cmd: list[str], env: dict, log_path) -> subprocess.Popen:
    """Start argv `cmd` as graph.start_node does: a session of its own, and SIGTERM when the
    suite dies (even by SIGKILL), so no node outlives an interrupted run."""
    log = open(log_path, "w")
    return graph.start_node("", "", env, stdout=log, stderr=subprocess.STDOUT, command=cmd)


@pytest.fixture(scope="module")
def clients(tmp_path_factory):
    """Every plant to check, each as one process shared by all checks: PLANT_CMD on the root
    namespace, or all of OWN_PLANTS at once, each in a namespace of its own (/<name>)."""
    domain = new_domain_id()
    tmp = tmp_path_factory.mktemp("plants")
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(tmp / "ros_logs")
    namespaces = {name: "" if name == "PLANT_CMD" else f"/{name}" for name in PLANTS}
    procs = {
        name: start(
            plant_command(name, env, ["-r", f"__ns:={ns}"] if ns else []), env, tmp / f"{name}.log"
        )
        for name, ns in namespaces.items()
    }
    probe = Probe(domain)
    made = {}
    try:
        failed = conformance.run_concurrently(
            {
                n: lambda n=n: made.__setitem__(n, conformance.Client(probe, namespaces[n]))
                for n in PLANTS
            }
        )
        errors = {n: e for n, e in failed.items() if e is not None}
        assert not errors, report(errors, tmp)
        yield made, procs, tmp
    finally:
        probe.close()
        graph.stop(list(procs.values()), signal.SIGINT)


def report(errors: dict, tmp, what: str = "plant") -> str:
    return "\n\n".join(
        f"{what} {name} (log {tmp / (name + '.log')}): {exc}" for name, exc in errors.items()
    )


@pytest.mark.parametrize("check", list(conformance.CHECKS), ids=lambda f: f.__name__)
def test_plant_rule(clients, check):
    """One check of conformance.CHECKS against every plant at once."""
    made, procs, tmp = clients
    outcome = conformance.run_concurrently({n: lambda n=n: check(made[n]) for n in made})
    errors = {n: e for n, e in outcome.items() if e is not None}
    for name, proc in procs.items():
        if proc.poll() is not None:
            errors.setdefault(name, AssertionError(f"P20: the plant exited with {proc.returncode}"))
    assert not errors, report(errors, tmp)
