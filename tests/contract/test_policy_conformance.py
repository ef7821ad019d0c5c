"""Policy conformance suite: checks a policy node against docs/topics.md (contract 1.1,
"Policy rules" Q1..Q15) from the outside.  The checks themselves are in policy_conformance.py.

By default it runs against the policies of this repository: the policy template
(examples/policy_template.py, behind a plant of batch_size 4) and snn_policy (behind a plant of
batch_size 1 and one of batch_size 4, and with a hidden layer of 8 neurons, without and with
the skip path, behind one of batch_size 4).  To check your own policy (a network on a chip, a
simulator), give the command that starts it:

    POLICY_CMD="ros2 run my_chip chip_policy_node --ros-args -p device:=/dev/chip0" \\
        .venv/bin/python -m pytest tests/contract/test_policy_conformance.py

POLICY_CMD is split like a shell would split words (shlex.split) but run without a shell: no
pipes, redirections, `VAR=value` prefixes or `~`; use `env VAR=value cmd ...` or a script.
The policy is started once, with ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
set, and must speak the contract on the root namespace; every check runs against that one
process, on episode ids of its own.  POLICY_BATCH_SIZE (default 4) is the batch_size the
suite's plant announces (1: one row per state message, as a rig sends);
POLICY_ORPHAN_TIMEOUT_S (default 2) is the longest the policy holds a state whose request has
not arrived.  A failing check names the rule (e.g. "Q10") it found broken, what it sent and
what came back.
"""

import os
import signal

import policy_conformance
import pytest
from conftest import REPO, Probe, new_domain_id
from test_plant_conformance import node_command, report, start

from snn_mh_launch import graph

TEMPLATE = REPO / "examples" / "policy_template.py"
QUICK = {"orphan_timeout_s": 1.0}  # a held state is dropped after 1 s (default 2 s)

# The policies of this repository: (program, parameters, the batch_size of the suite's plant).
OWN_POLICIES = {
    "policy_template": (TEMPLATE, QUICK, 4),
    "snn_policy": (("snn_policy", "snn_policy_node"), QUICK, 1),
    "snn_policy_batch4": (("snn_policy", "snn_policy_node"), QUICK, 4),
    # a hidden LIF layer between the inputs and the outputs (hidden_neurons)
    "snn_policy_hidden": (("snn_policy", "snn_policy_node"), {**QUICK, "hidden_neurons": 8}, 4),
    # and its direct input -> output path (hidden_skip)
    "snn_policy_skip": (
        ("snn_policy", "snn_policy_node"),
        {**QUICK, "hidden_neurons": 8, "hidden_skip": True},
        4,
    ),
}
POLICIES = ["POLICY_CMD"] if os.environ.get("POLICY_CMD") else list(OWN_POLICIES)


@pytest.fixture(scope="module")
def clients(tmp_path_factory):
    """Every policy to check, each as one process shared by all checks: POLICY_CMD on the root
    namespace, or all of OWN_POLICIES at once, each in a namespace of its own (/<name>)."""
    domain = new_domain_id()
    tmp = tmp_path_factory.mktemp("policies")
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(tmp / "ros_logs")
    procs, setup = {}, {}
    for name in POLICIES:
        if name == "POLICY_CMD":
            ns, batch = "", int(os.environ.get("POLICY_BATCH_SIZE", "4"))
            cmd = node_command(os.environ["POLICY_CMD"], env, {})
            setup[name] = dict(ns=ns, batch_size=batch)
        else:
            program, params, batch = OWN_POLICIES[name]
            ns = f"/{name}"
            cmd = node_command(program, env, params, ["-r", f"__ns:={ns}"])
            setup[name] = dict(ns=ns, batch_size=batch, orphan_timeout_s=QUICK["orphan_timeout_s"])
        procs[name] = start(cmd, env, tmp / f"{name}.log")
    probe = Probe(domain)
    made = {}
    try:
        failed = policy_conformance.run_concurrently(
            {
                n: lambda n=n: made.__setitem__(n, policy_conformance.Client(probe, **setup[n]))
                for n in POLICIES
            }
        )
        errors = {n: e for n, e in failed.items() if e is not None}
        assert not errors, report(errors, tmp, "policy")
        yield made, procs, tmp
    finally:
        probe.close()
        graph.stop(list(procs.values()), signal.SIGINT)


@pytest.mark.parametrize("check", list(policy_conformance.CHECKS), ids=lambda f: f.__name__)
def test_policy_rule(clients, check):
    """One check of policy_conformance.CHECKS against every policy at once."""
    made, procs, tmp = clients
    outcome = policy_conformance.run_concurrently({n: lambda n=n: check(made[n]) for n in made})
    errors = {n: e for n, e in outcome.items() if e is not None}
    for name, proc in procs.items():
        if proc.poll() is not None:
            errors.setdefault(
                name, AssertionError(f"Q15: the policy exited with {proc.returncode}")
            )
    assert not errors, report(errors, tmp, "policy")
