"""The policy suite tests itself: every broken policy of broken_policies.py (the policy template
with one rule broken) must fail the check of its rule, naming that rule; the unbroken template
passes the whole suite in test_policy_conformance.py.

All broken policies run at once, each as its own process in a namespace of its own
(/broken_<name>) on one domain, behind a plant of batch_size 4, and each gets only the check
that targets its rule.
"""

import broken_policies
import policy_conformance
from conftest import REPO
from test_broken_plants import catch_every_break

CHECKS = {f.__name__: f for f in policy_conformance.CHECKS}
ORPHAN_TIMEOUT_S = 0.5  # every broken policy's: a held state is dropped after 0.5 s


def test_every_broken_policy_names_a_rule_and_a_check():
    n = len(broken_policies.BREAKS)
    assert n >= 10
    readme = " ".join((REPO / "README.md").read_text().split())
    assert f"catches {n} of {n} deliberately broken policies" in readme  # the figure it reports
    policies = " ".join((REPO / "docs" / "policies.md").read_text().split())
    assert f"{n} broken policies" in policies
    for name, (rule, check, what) in broken_policies.BREAKS.items():
        assert rule in policy_conformance.RULES, name
        assert rule in policy_conformance.CHECKS[CHECKS[check]], (name, rule, check)
    breakable = {rule for rule, _, _ in broken_policies.BREAKS.values()}
    assert breakable == set(policy_conformance.RULES)  # every rule is broken at least once


def test_the_suite_catches_every_broken_policy(tmp_path):
    catch_every_break(
        broken_policies.BREAKS,
        REPO / "tests" / "contract" / "broken_policies.py",
        {"orphan_timeout_s": ORPHAN_TIMEOUT_S},
        lambda probe, ns: policy_conformance.Client(
            probe, ns, batch_size=4, orphan_timeout_s=ORPHAN_TIMEOUT_S
        ),
        CHECKS,
        tmp_path,
        "policies",
    )
