"""One table per node: the installed YAML files, docs/parameters.md and the docs' links agree."""

import math
import re
from pathlib import Path

import param_table
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("package, node, table", [(p, n, t) for p, _e, n, t in param_table.NODES])
def test_the_yaml_file_gives_every_parameter_its_table_default(package, node, table):
    path = REPO / "ros_ws/src" / package / "config" / param_table.yaml_name(package, node)
    doc = yaml.safe_load(path.read_text())
    values = doc[f"/**/{node}"]["ros__parameters"]
    assert list(values) == [spec.name for spec in table]
    for spec in table:
        value = values[spec.name]
        if isinstance(spec.default, float) and math.isnan(spec.default):
            assert isinstance(value, float) and math.isnan(value), spec.name
        elif spec.type in (list, tuple):  # an array parameter (a tuple as the dataclass default)
            assert value == list(spec.default), spec.name
        else:
            assert value == spec.default and type(value) is type(spec.default), spec.name
        assert spec.problem(spec.default) is None, spec.name


@pytest.mark.parametrize("package, executable, node, table", param_table.NODES)
def test_the_yaml_file_is_generated_from_the_table(package, executable, node, table):
    path = REPO / "ros_ws/src" / package / "config" / param_table.yaml_name(package, node)
    text = path.read_text()
    assert text == param_table.render_yaml(package, executable, node, table), (
        "run `make params-doc`"
    )


def test_parameters_doc_is_generated_from_the_tables():
    assert (REPO / "docs" / "parameters.md").read_text() == param_table.render(), (
        "docs/parameters.md is stale: run `make params-doc`"
    )


def test_every_relative_link_in_the_docs_resolves():
    broken = []
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (doc.parent / target.split("#")[0]).resolve()
            if not path.exists():
                broken.append(f"{doc.relative_to(REPO)} -> {target}")
    assert broken == []


def test_readme_is_short_and_cites_the_paper_inside_the_repo():
    text = (REPO / "README.md").read_text()
    assert len(text.encode()) <= 12 * 1024
    assert "../shared" not in text
    assert (
        text.lstrip().startswith("#") and "make train" in text[:1500] and "make test" in text[:1500]
    )


def test_the_readme_quotes_the_generated_results():
    """Figures in the README are quoted, never kept by hand: every table row of its Results
    section is a row of docs/results.md."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Results", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "---" not in line]
    generated = (REPO / "docs" / "results.md").read_text().splitlines()
    assert len(rows) >= 3 and all(row in generated for row in rows), rows


def test_an_auto_is_spelled_one_way_per_kind_and_old_spellings_map_to_it():
    """Every default that asks for an auto uses its kind's spelling (params.AUTO_*); a
    parameter's earlier spelling is taken by the node as that auto, with one deprecation line,
    and refused by the rule itself (so no code path sees two spellings)."""
    from snn_mh_core.params import AUTO_COUNT, AUTO_REAL, AUTO_RULE, AUTO_TEXT, is_auto

    assert is_auto(AUTO_TEXT) and is_auto(AUTO_COUNT) and is_auto(AUTO_REAL)
    assert not any(is_auto(v) for v in ("auto", 0, 0.0, False, -1.0))
    renamed = {}
    for _package, _exe, node, table in param_table.NODES:
        for spec in table:
            for old in spec.old_auto:
                value, note = spec.canonical(old)
                assert is_auto(value) and spec.problem(value) is None, spec.name
                assert spec.problem(old) is not None, spec.name  # the rule knows one spelling
                assert len(note.splitlines()) == 1 and "deprecated" in note, note
                renamed[(node, spec.name)] = old
            assert spec.canonical(spec.default) == (spec.default, None)
    assert renamed == {
        ("mh_sampler", "max_in_flight"): 0,
        ("evaluator", "max_in_flight"): 0,
        ("snn_policy", "input_scale"): 0.0,
    }
    assert AUTO_RULE in param_table.render()


def test_the_readme_and_deploy_md_recommend_the_rig_studys_hold_recipe():
    """The recipe README's "From simulator to rig" and docs/deploy.md's "Which controller"
    recommend is the one whose figures docs/rig.md has (tools/rig_study.py's `hold` row: its
    profile, budget and sampler parameters), and send the reader to rig.md for the figures."""
    import rig_study

    recipe = f"make train RANDOMIZE={rig_study.HOLD_RANDOMIZE} EPISODES={rig_study.HOLD_EPISODES}"
    pairs = rig_study.sampler_params_text(rig_study.HOLD_SAMPLER_PARAMS)
    for doc, heading, link in (
        ("README.md", "## From simulator to rig", "(docs/rig.md)"),
        ("docs/deploy.md", "**Which controller.**", "(rig.md)"),
        ("docs/randomization.md", "**The recipe's chain", "(rig.md)"),
    ):
        text = (REPO / doc).read_text()
        section = text.split(heading, 1)[1].split("\n## ", 1)[0].split("\n### ", 1)[0]
        flat = " ".join(section.replace("`", "").split())
        assert recipe in flat and f'SAMPLER_PARAMS="{pairs}"' in flat and link in section, doc
