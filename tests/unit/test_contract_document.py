"""docs/topics.md and the code say the same: one table of drop reasons, the same plant and
policy rules as the conformance suites, the version, and links that land on a heading."""

import ast
import re
from pathlib import Path

import conformance
import policy_conformance

from snn_mh_contract import contract as c
from snn_mh_contract import dispatch

REPO = Path(__file__).resolve().parents[2]
TOPICS = (REPO / "docs" / "topics.md").read_text()


def section(text: str, heading: str) -> str:
    return text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


def reasons_counted_in_code() -> set[str]:
    """Every string literal passed as the reason to counters.drop(...), drop_request(...),
    refuse(...) or ContractError(...)
    anywhere in ros_ws/src (conditional expressions included), plus the sampler's verdicts."""
    found = set(dispatch.DROP_REASONS)
    for path in (REPO / "ros_ws" / "src").rglob("*.py"):
        if "/build/" in str(path) or "/install/" in str(path):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name == "action_problem":
                found |= {  # the plant's action rule returns the reason it is dropped under
                    n.value.value
                    for n in ast.walk(node)
                    if isinstance(n, ast.Return)
                    and isinstance(n.value, ast.Constant)
                    and n.value.value
                }
                found |= {
                    n.value
                    for r in ast.walk(node)
                    if isinstance(r, ast.Return) and isinstance(r.value, ast.IfExp)
                    for n in ast.walk(r.value)
                    if isinstance(n, ast.Constant) and isinstance(n.value, str)
                }
            if isinstance(node, ast.Assign) and any(
                getattr(t, "id", "") == "reason" for t in node.targets
            ):  # reason = "a" if ... else "b"; counters.drop(reason, ...)
                found |= {
                    n.value
                    for n in ast.walk(node.value)
                    if isinstance(n, ast.Constant) and isinstance(n.value, str)
                }
            if not isinstance(node, ast.Call) or not node.args:
                continue
            name = getattr(node.func, "attr", getattr(node.func, "id", ""))
            if name in ("drop", "drop_request", "refuse", "ContractError"):
                found |= {
                    n.value
                    for n in ast.walk(node.args[0])
                    if isinstance(n, ast.Constant) and isinstance(n.value, str)
                }
    return found


def test_the_drop_reason_table_is_the_code():
    rows = re.findall(r"^\| `([a-z_]+)` \| ([^|]+) \|", section(TOPICS, "Drop reasons"), re.M)
    documented = {reason: who.strip() for reason, who in rows}
    assert set(documented) == set(c.DROP_REASONS)
    assert documented == {r: who for r, (who, _) in c.DROP_REASONS.items()}
    assert reasons_counted_in_code() == set(c.DROP_REASONS)


def test_every_plant_rule_has_a_check_and_the_same_title():
    rules = dict(re.findall(r"^- \*\*(P\d+)\*\* ([^:\n]+)", section(TOPICS, "Plant rules"), re.M))
    assert rules == conformance.RULES
    checked = {rule for rules_of in conformance.CHECKS.values() for rule in rules_of}
    assert checked == set(conformance.RULES)


def test_what_changed_names_every_rule_that_changed_and_the_refusal_says_it():
    changed = {rule for rule, version in conformance.RULE_VERSIONS.items() if version != "1.0"}
    assert set(re.findall(r"\bP\d+\b", section(TOPICS, "What changed from 1.x"))) == changed
    assert set(re.findall(r"\bP\d+\b", " ".join(c.CHANGES_FROM_1))) == changed
    assert set(conformance.RULE_VERSIONS) == set(conformance.RULES)


def test_every_policy_rule_has_a_check_and_the_same_title():
    rules = dict(re.findall(r"^- \*\*(Q\d+)\*\* ([^:\n]+)", section(TOPICS, "Policy rules"), re.M))
    assert rules == policy_conformance.RULES
    checked = {rule for rules_of in policy_conformance.CHECKS.values() for rule in rules_of}
    assert checked == set(policy_conformance.RULES)
    # the first check is the one that sees a policy before plant/info (Q3)
    assert list(policy_conformance.CHECKS)[0] is policy_conformance.check_announcement


def test_the_document_is_its_version_and_never_defers_to_the_code():
    assert TOPICS.startswith(f"# Topic contract (version {c.CONTRACT_VERSION})")
    assert "see the code" not in TOPICS.lower()
    assert f'"contract_version": "{c.CONTRACT_VERSION}"' in TOPICS


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def test_every_anchor_link_lands_on_a_heading():
    docs = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    anchors = {
        doc.resolve(): {slug(h) for h in re.findall(r"^#+ (.+)$", doc.read_text(), re.M)}
        for doc in docs
    }
    broken = []
    for doc in docs:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target) or "#" not in target:
                continue
            path, anchor = target.split("#", 1)
            where = (doc.parent / path).resolve() if path else doc.resolve()
            if where in anchors and anchor not in anchors[where]:
                broken.append(f"{doc.relative_to(REPO)} -> {target}")
    assert broken == []
