"""tools/rig_study.py: what it trains is the core's in-process training, what it writes is
what it measured, and docs/rig.md is the rendering of docs/rig.json."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

import rig_study  # noqa: E402

from rig_emulator.cartpole_rig import RigConfig  # noqa: E402
from snn_mh_core.config import TrainConfig  # noqa: E402
from snn_mh_core.inprocess import train_inprocess  # noqa: E402
from snn_mh_core.lif import LifNetwork, LifShape  # noqa: E402
from snn_mh_core.randomization import parse_randomize  # noqa: E402
from snn_mh_core.task_defaults import input_scale_for  # noqa: E402


def test_the_second_rig_differs_as_the_issue_says():
    base, second = RigConfig(), rig_study.RIG_2
    assert second.pole_mass_kg > base.pole_mass_kg
    assert second.pole_half_length_m > base.pole_half_length_m
    assert second.cart_mass_kg > base.cart_mass_kg
    assert second.position_noise_std_m == 2 * base.position_noise_std_m
    assert second.angle_noise_std_rad == 2 * base.angle_noise_std_rad
    assert second.actuation_delay_s == 0.010
    assert second.force_mag_n == pytest.approx(0.9 * base.force_mag_n)


@pytest.mark.parametrize("rule", [rig_study.REFERENCE_RULE, (-0.3, 0.0, 2.0, 0.25)])
def test_the_reference_network_acts_as_its_linear_rule(rule):
    rng = np.random.default_rng(4)
    obs = rng.uniform(-1, 1, (2000, 4)) * [2.4, 5.0, 0.21, 5.0]  # inside a cart-pole's readings
    obs[:10] = 0.0  # the rule at 0: left, as "push right when > 0" says
    theta = np.tile(rig_study.rule_theta(rule), (len(obs), 1))  # one network per observation
    net = LifNetwork(LifShape(4, 2), theta, input_scale=input_scale_for("CartPole-v1"))
    expected = (obs @ np.asarray(rule) > 0).astype(int)
    for _ in range(3):  # membranes carry over between steps, and change nothing
        actions, counts = net.step(obs)
        assert counts.sum() == 0
        assert np.array_equal(actions, expected)


@pytest.mark.parametrize("spec", ["", "rig", "rig_hold"])
def test_a_rows_training_is_train_inprocess(spec):
    recipe = rig_study.Recipe("r", spec)
    ours = rig_study.train(recipe, 3, 12, test_episodes=5)
    core = train_inprocess(
        "CartPole-v1",
        3,
        TrainConfig(episodes=12, test_episodes=5),
        randomization=parse_randomize(spec),
    )
    assert [(r.seed, r.episode_return) for r in ours.rows] == [
        (r.seed, r.episode_return) for r in core.rows
    ]
    assert ours.final_eval["returns"] == core.final_eval["returns"]


@pytest.mark.parametrize(
    "items, values",
    [
        (["proposal_std:=0.35", "independence_prob:=0"], [0.35, 0]),
        (  # the per-block factors reach the chain too (rig_study builds its own ChainSet)
            ["prior_scales:=[W_in=1/0.5/1/0.5]", "proposal_scales:=[mu=0.5]"],
            [["W_in=1/0.5/1/0.5"], ["mu=0.5"]],
        ),
    ],
)
def test_a_sampler_parameter_reaches_a_rows_training_as_train_inprocess_takes_it(items, values):
    params = rig_study.sampler_params(items)
    assert [v for _, v in params] == values
    recipe = rig_study.Recipe("r", "rig", sampler_params=params)
    ours = rig_study.train(recipe, 3, 12, test_episodes=5)
    core = train_inprocess(
        "CartPole-v1",
        3,
        TrainConfig.from_flat({**dict(params), "episodes": 12, "test_episodes": 5}),
        randomization=parse_randomize("rig"),
    )
    plain = rig_study.train(rig_study.Recipe("r", "rig"), 3, 12, test_episodes=5)
    rows = [(r.seed, r.episode_return) for r in ours.rows]
    assert rows == [(r.seed, r.episode_return) for r in core.rows]
    assert rows != [(r.seed, r.episode_return) for r in plain.rows]  # the parameter acts


@pytest.mark.parametrize(
    "item, says",
    [
        ("proposal_sdt:=0.3", "'proposal_sdt:=0.3' is not NAME:=VALUE with a sampler parameter"),
        ("proposal_std=0.3", "'proposal_std=0.3' is not NAME:=VALUE"),
        ("episodes:=8", "the budget and the test: --episodes, --test-episodes"),
        ("proposal_std:=-1", "proposal_std"),
    ],
)
def test_a_bad_sampler_parameter_is_refused_in_one_line(item, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as stop:
        rig_study.main(["--out", str(tmp_path), "--sampler-param", item])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and says in err and "Traceback" not in err
    assert not (tmp_path / "rig.json").exists()


def test_a_lever_row_on_its_own_spec_and_parameters(tmp_path):
    args = ["--out", str(tmp_path), "--seeds", "1", "--first-seed", "100", "--episodes", "6"]
    args += ["--recipes", "hold", "--hold-randomize", "rig_hold:angle_penalty=0"]
    args += ["--sampler-param", "proposal_std:=0.35", "--rig-episodes", "2"]
    args += ["--sampler-param", "proposal_scales:=[W_in=2]"]  # replaces the recipe's own
    args += ["--hold-episodes", "1", "--hold-s", "0.2", "--fleet-episodes", "0"]
    args += ["--gym-episodes", "2", "--test-episodes", "2", "--chip-seeds", ""]
    args += ["--substep-episodes", "0", "--jobs", "1"]
    assert rig_study.main(args) == 0
    doc = json.loads((tmp_path / "rig.json").read_text())
    md = (tmp_path / "rig.md").read_text()
    recipe = doc["recipes"]["hold"]
    assert recipe["randomize"] == "rig_hold:angle_penalty=0"
    half = "W_in=1/0.3/1/0.3"  # the recipe's velocity inputs (rig_study.HOLD_SAMPLER_PARAMS)
    params = [["prior_scales", [half]], ["proposal_scales", ["W_in=2"]], ["proposal_std", 0.35]]
    assert recipe["sampler_params"] == params
    assert recipe["episodes"] == 6 and recipe["description"].endswith("budget 6")  # --episodes
    assert "`TrainConfig` defaults but `proposal_std:=0.35`, `proposal_scales:=[W_in=2]`" in md
    assert (
        "make train RANDOMIZE=rig_hold:angle_penalty=0 EPISODES=6 SAMPLER_PARAMS="
        f'"prior_scales:=[{half}] proposal_scales:=[W_in=2] proposal_std:=0.35"' in md
    )
    (row,) = doc["rows"]
    again = rig_study.train(
        rig_study.Recipe("hold", recipe["randomize"], sampler_params=tuple(map(tuple, params))),
        100,
        6,
        test_episodes=2,
    )
    assert list(again.chosen_best()[1]) == row["theta"]
    assert rig_study.main(["--out", str(tmp_path), "--render-only"]) == 0
    assert (tmp_path / "rig.md").read_text() == md


def test_rig_study_end_to_end_on_a_tiny_budget(tmp_path):
    args = ["--out", str(tmp_path), "--seeds", "2", "--first-seed", "5", "--episodes", "6"]
    args += ["--rig-episodes", "3", "--hold-episodes", "2", "--hold-s", "1.6"]
    args += ["--fleet-episodes", "1", "--fleet-draws", "1"]
    args += ["--gym-episodes", "5", "--test-episodes", "3"]
    args += ["--chip-seeds", "", "--substep-episodes", "2", "--jobs", "2"]
    assert rig_study.main(args) == 0
    doc = json.loads((tmp_path / "rig.json").read_text())
    md = (tmp_path / "rig.md").read_text()
    assert md.startswith("# From simulator to rig") and "do not edit by hand" in md
    assert (tmp_path / "img" / "rig_study.png").stat().st_size > 1000
    recipes = ("gym", "randomized", "rig", "warm", "hold", "hold_warm")
    assert [(r["recipe"], r["seed"]) for r in doc["rows"]] == [
        (n, s) for n in recipes for s in (5, 6)
    ]
    rows = {(r["recipe"], r["seed"]): r for r in doc["rows"]}
    for seed in (5, 6):  # a warm row trained on the rig from its seed's source controller
        for name, source_name in (("warm", "randomized"), ("hold_warm", "hold")):
            warm, source = rows[(name, seed)], rows[(source_name, seed)]
            again = rig_study.train(
                rig_study.recipes("rig")[name], seed, 6, test_episodes=3, init_theta=source["theta"]
            )
            assert list(again.chosen_best()[1]) == warm["theta"] and warm["plant"] == "rig"
            assert again.init.theta == tuple(source["theta"])  # every chain started there
    for row in doc["rows"]:  # the figures are the controller's on the rig model, re-measured
        theta = np.array(row["theta"])
        returns, _ = rig_study.run_episodes(
            theta, rig_study.RigLockstepBatch(4, RigConfig()), rig_study.seeds_for_test(3)
        )
        assert row["rig"]["mean"] == returns.mean()
        assert f"| {row['recipe']} | {row['seed']} | {row['gym_test']['mean']:.1f} |" in md
        assert row["rig"]["hold"]["episodes"] == 2 and row["rig"]["hold"]["hold_steps"] == 80
        assert [f["rig"] for f in row["fleet"]] == [r["name"] for r in doc["meta"]["fleet"]["rigs"]]
        assert len(row["fleet"]) == 10  # all low, all high, 7 more corners, 1 draw
        steps = row["plant_steps"]
        assert row["plant_time_s"]["training_validation"] == pytest.approx(
            (steps["training"] + steps["validation"]) * 0.02
        )
    for name, s in doc["summary"].items():  # the fleet's worst rig is one that fewest seeds hold
        fleet = s["fleet"]
        held = {f["rig"]: 0 for f in doc["rows"][0]["fleet"]}
        for r in (r for r in doc["rows"] if r["recipe"] == name):
            for f in r["fleet"]:
                held[f["rig"]] += f["falls"] == 0
        assert fleet["worst_rig"]["seeds_held"] == min(held.values())
        assert held[fleet["worst_rig"]["rig"]] == min(held.values())
        assert f"| {fleet['seeds_at_share']} of 2 |" in md
    ref = doc["reference"]  # the hand-written rule, on the same episodes as the rows
    assert ref["rule"] == list(rig_study.REFERENCE_RULE)
    returns, _ = rig_study.run_episodes(
        rig_study.rule_theta(),
        rig_study.RigLockstepBatch(4, RigConfig()),
        rig_study.seeds_for_test(3),
    )
    assert ref["rig"]["mean"] == returns.mean() and ref["rig"]["hold"]["episodes"] == 2
    assert [f["rig"] for f in ref["fleet"]] == [r["name"] for r in doc["meta"]["fleet"]["rigs"]]
    held = sum(f["falls"] == 0 for f in ref["fleet"])
    assert f"{held} of {len(ref['fleet'])} profile rigs held" in md
    assert [r["substeps"] for r in doc["substeps"]["rows"]] == list(rig_study.SUBSTEPS)
    assert rig_study.main(["--out", str(tmp_path), "--render-only"]) == 0
    assert (tmp_path / "rig.md").read_text() == md


def test_docs_rig_md_is_the_rendering_of_docs_rig_json():
    docs = REPO / "docs"
    if not (docs / "rig.json").exists():
        pytest.skip("docs/rig.json not generated yet (make rig-study)")
    doc = json.loads((docs / "rig.json").read_text())
    assert (docs / "rig.md").read_text() == rig_study.render(
        doc, str(docs / "img" / "rig_study.png")
    ), "docs/rig.md is stale: run tools/rig_study.py --out docs --render-only"
