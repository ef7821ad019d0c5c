"""The suite tests itself: every broken plant of broken_plants.py (the plant template with one
rule broken) must fail the check of its rule, naming that rule; the unbroken template passes
the whole suite in test_plant_conformance.py.

All broken plants run at once, each as its own process in a namespace of its own
(/broken_<name>) on one domain, and each gets only the check that targets its rule.
"""

import signal
import sys

import broken_plants
import conformance
from conftest import REPO, Probe, new_domain_id
from test_plant_conformance import start

from snn_mh_launch import graph

CHECKS = {f.__name__: f for f in conformance.CHECKS}


def test_every_broken_plant_names_a_rule_and_a_check():
    n = len(broken_plants.BREAKS)
    assert n >= 20
    readme = " ".join((REPO / "README.md").read_text().split())
    assert f"catches {n} of {n} deliberately broken plants" in readme  # the figure it reports
    plants = " ".join((REPO / "docs" / "plants.md").read_text().split())
    assert f"{n} broken plants" in plants
    for name, (rule, check, what) in broken_plants.BREAKS.items():
        assert rule in conformance.RULES, name
        assert rule in conformance.CHECKS[CHECKS[check]], (name, rule, check)


def test_the_suite_catches_every_broken_plant(tmp_path, monkeypatch):
    # every broken plant runs with action_timeout_s 0.3 and 2 re-sends: abort after ~0.9 s
    monkeypatch.setattr(conformance, "ACTION_TIMEOUT_S", 0.6)
    monkeypatch.setattr(conformance, "STATE_TIMEOUT_S", 4.0)
    catch_every_break(
        broken_plants.BREAKS,
        REPO / "tests" / "contract" / "broken_plants.py",
        {"action_timeout_s": 0.3, "max_state_resends": 2},
        lambda probe, ns: conformance.Client(probe, ns, info_timeout=15),
        CHECKS,
        tmp_path,
        "plants",
    )


def catch_every_break(breaks, script, params, make_client, checks, tmp_path, what):
    """Start every broken node of `breaks` (script --break NAME, with `params`) at once, each in
    a namespace of its own (/broken_<name>) on one domain, run each against the check of its
    rule (checks[name of the check](make_client(probe, ns))) and require each to fail under
    that rule."""
    domain = new_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_logs")
    env["PYTHONPATH"] = f"{REPO / 'examples'}:{env.get('PYTHONPATH', '')}"
    procs = {
        name: start(
            [
                sys.executable,
                str(script),
                "--break",
                name,
                "--ros-args",
                "-r",
                f"__ns:=/broken_{name}",
                *graph.param_args(params),
            ],
            env,
            tmp_path / f"{name}.log",
        )
        for name in breaks
    }
    probe = Probe(domain)
    clients = {}
    try:
        # 2 cores start them all: wait until every node is up and spinning (in the graph, and
        # its report has reached the suite's /diagnostics subscription, unless it is the one
        # that never reports) before any check's clock starts
        expected = {f"/broken_{name}" for name in breaks}
        peers = [conformance.Peer(probe, ns) for ns in expected - {"/broken_no_diagnostics"}]
        probe.wait_for(
            lambda: expected <= {ns for _, ns in probe.node.get_node_names_and_namespaces()},
            timeout=180,
            what="every broken node in the graph",
        )
        probe.wait_for(
            lambda: all(peer.status for peer in peers),
            timeout=180,
            what="a /diagnostics report of every broken node",
        )
        # every client first (a client that cannot be made is that node's verdict), so that
        # the discovery of their endpoints is over before any check's clock starts
        outcome = conformance.run_concurrently(
            {
                n: lambda n=n: clients.__setitem__(n, make_client(probe, f"/broken_{n}"))
                for n in breaks
            }
        )
        outcome.update(
            conformance.run_concurrently(
                {n: lambda n=n: checks[breaks[n][1]](clients[n]) for n in clients}
            )
        )
    finally:
        probe.close()
        graph.stop(list(procs.values()), signal.SIGINT, timeout=3.0)  # some ignore SIGINT
    missed, wrong = [], []
    for name, exc in outcome.items():
        rule = breaks[name][0]
        if not isinstance(exc, conformance.Violation):
            missed.append(f"{name} ({rule}): {'passed' if exc is None else repr(exc)}")
        elif exc.rule != rule:
            wrong.append(f"{name}: expected {rule}, caught as {exc}")
    caught = len(outcome) - len(missed)
    print(f"broken {what} caught: {caught} / {len(outcome)}")
    assert not missed, f"{len(missed)} broken {what} not caught:\n" + "\n".join(missed)
    assert not wrong, "caught under another rule:\n" + "\n".join(wrong)
