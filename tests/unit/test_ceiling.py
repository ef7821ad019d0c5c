"""tools/ceiling.py: the rows it writes are what it measured, on the study's seed streams, and
docs/ceiling.md is the rendering of docs/ceiling.json."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

import ceiling  # noqa: E402
import study_methods as sm  # noqa: E402

from snn_mh_core.seeds import seeds_for_test  # noqa: E402

TINY = ceiling.Probe("tiny", popsize=4, episodes_per_candidate=2, checkpoints=(8, 16))


def test_a_checkpoint_is_its_distribution_mean_run_on_the_test_seeds():
    run = ceiling.run_probe("Acrobot-v1", TINY, 100, test_episodes=6)
    rows = run["checkpoints"]
    assert [(r["training_episodes"], r["generations"]) for r in rows] == [(8, 1), (16, 2)]
    engine = sm.Engine("Acrobot-v1", 64)
    for row in rows:  # replayed on a fresh engine: the same returns, so the same mean
        returns = ceiling._evaluate(
            engine, [(np.array(row["theta"]), s) for s in seeds_for_test(6)]
        )
        assert row["test_mean"] == pytest.approx(float(np.mean(returns)))
        assert row["test_min"] == min(returns)
        assert -500.0 <= row["generation_mean"] <= 0.0
    engine.close()
    assert rows[0]["theta"] != rows[1]["theta"]  # the second generation moved the mean
    again = ceiling.run_probe("Acrobot-v1", TINY, 100, test_episodes=6)
    assert again == run  # seeded: the same seed gives the same run
    other = ceiling.run_probe("Acrobot-v1", TINY, 101, test_episodes=6)
    assert other["checkpoints"][0]["theta"] != rows[0]["theta"]


def test_checkpoints_must_be_whole_generations():
    with pytest.raises(ValueError, match="whole number of generations"):
        ceiling.run_probe("Acrobot-v1", ceiling.Probe("bad", 4, 2, (10,)), 100, 1)


def test_main_writes_the_json_and_its_rendering(tmp_path):
    shutil.copy(REPO / "docs" / "results.json", tmp_path / "results.json")
    argv = ["--out", str(tmp_path), "--probes", "budget", "--max-episodes", "400"]
    argv += ["--seeds", "1", "--test-episodes", "5", "--jobs", "1"]
    assert ceiling.main(argv) == 0
    doc = json.loads((tmp_path / "ceiling.json").read_text())
    (summary,) = doc["summary"]
    (run,) = doc["runs"]
    assert summary["training_episodes"] == 400 and summary["seeds"] == 1
    assert summary["test_mean"] == run["checkpoints"][0]["test_mean"]
    study = json.loads((REPO / "docs" / "results.json").read_text())["results"]
    assert (
        doc["reference"]["Acrobot-v1"]["test_mean"]
        == study["Acrobot-v1"]["mh_default"]["test_mean"]
    )
    md = (tmp_path / "ceiling.md").read_text()
    assert md == ceiling.render(doc)
    assert f"{summary['test_mean']:.1f}" in md and "mh_default" in md
    (tmp_path / "ceiling.md").unlink()
    assert ceiling.main(["--out", str(tmp_path), "--render-only"]) == 0
    assert (tmp_path / "ceiling.md").read_text() == md


def test_render_only_without_a_json_says_so(tmp_path, capsys):
    assert ceiling.main(["--out", str(tmp_path), "--render-only"]) == 2
    assert "no " in capsys.readouterr().err


def test_docs_ceiling_md_is_the_rendering_of_docs_ceiling_json():
    docs = REPO / "docs"
    assert (docs / "ceiling.md").read_text() == ceiling.render(
        json.loads((docs / "ceiling.json").read_text())
    ), "docs/ceiling.md is stale: run tools/ceiling.py --out docs --render-only"


def test_a_hidden_layer_is_a_network_of_its_own_in_the_table(tmp_path, capsys):
    run = ceiling.run_probe("Acrobot-v1", TINY, 100, test_episodes=3, hidden_neurons=4)
    assert (run["hidden_neurons"], run["neurons"]) == (4, 6 + 4 + 3)
    assert run["n_params"] == len(run["checkpoints"][0]["theta"]) == 4 * 6 + 3 * 4 + 9 + 8 + 6
    plain = ceiling.run_probe("Acrobot-v1", TINY, 100, test_episodes=3)
    rows = ceiling.summarize([run, plain])
    assert [(r["hidden_neurons"], r["neurons"]) for r in rows] == [(0, 9)] * 2 + [(4, 13)] * 2
    assert "| Acrobot-v1 | 4 | 13 (59) |" in ceiling.render(
        {"meta": {**META, "seeds": 1}, "summary": rows}
    )
    assert ceiling.main(["--out", str(tmp_path), "--hidden-neurons", "-1"]) == 2
    assert "hidden_neurons must be in" in capsys.readouterr().err


META = {"when": "now", "machine": "here", "wall_s": 1.0, "test_episodes": 3, "first_seed": 100}


def test_add_puts_new_networks_beside_the_runs_there(tmp_path, monkeypatch):
    tiny = {"tiny": TINY}
    monkeypatch.setattr(ceiling, "PROBES", tiny)
    argv = ["--out", str(tmp_path), "--probes", "tiny", "--seeds", "1", "--jobs", "1"]
    assert ceiling.main([*argv, "--test-episodes", "3"]) == 0
    before = json.loads((tmp_path / "ceiling.json").read_text())
    assert ceiling.main([*argv, "--add", "--hidden-neurons", "4", "--test-episodes", "9"]) == 0
    doc = json.loads((tmp_path / "ceiling.json").read_text())
    assert doc["runs"][0] == before["runs"][0]  # the one-layer run is kept as it was
    assert [
        (r["hidden_neurons"], r["checkpoints"][0]["training_episodes"]) for r in doc["runs"]
    ] == [
        (0, 8),
        (4, 8),
    ]
    assert doc["meta"]["test_episodes"] == 3  # the file's test, for every row
    assert [s["hidden_neurons"] for s in doc["summary"]] == [0, 0, 4, 4]
    md = (tmp_path / "ceiling.md").read_text()
    assert md == ceiling.render(doc) and "Added later" in md and "hidden neurons 4" in md
    assert ceiling.main(["--out", str(tmp_path / "none"), "--add"]) == 2
