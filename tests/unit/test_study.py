"""The sample-efficiency study (tools/study.py): the protocol of `make train` (seed streams, plant
budget, validation check, untouched test) for every method, and its outputs end to end on a tiny
budget."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import study
import study_catalogue as catalogue
import study_methods as sm
import study_report as report
import study_run

from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import MHConfig
from snn_mh_core.seeds import (
    TEST_SEED_BASE,
    VALIDATION_SEED_BASE,
    seeds_for_test,
    stream_of,
    train_seed,
    validation_seed,
)
from snn_mh_core.validation import CheckConfig, SequentialCheck

# -- a toy plant with the Engine's interface ---------------------------------------------------


def toy_return(theta, seed):
    """A return in CartPole's bounds [0, 500]: high near theta = 0.3, a little seed noise."""
    noise = ((seed * 2654435761) % 1000) / 1000 - 0.5
    d2 = float(np.sum((np.asarray(theta) - 0.3) ** 2))
    return float(np.clip(500 - 60 * d2 + 20 * noise, 0, 500))


class ToyEngine:
    """Engine's interface (submit / run / info / n_params) on toy_return; `test_return` replaces
    the score of every test-stream episode; `log` records (stream, seeds) of every submit."""

    n_params = 2
    info = {"reward_threshold": 475.0, "return_bounds": [0.0, 500.0]}
    steps = 0

    def __init__(self, *args, test_return=None, score=toy_return, **kwargs):
        self.queue, self.log = [], []
        self.test_return, self.score = test_return, score

    def submit(self, jobs, callback):
        streams = {stream_of(s) for _, s in jobs}
        assert len(streams) <= 1, "a group mixes seed streams"
        self.log.append((streams.pop() if streams else None, [s for _, s in jobs]))
        self.queue.append((jobs, callback))

    def run(self):
        while self.queue:
            jobs, callback = self.queue.pop(0)
            returns = [
                self.test_return(t, s)
                if self.test_return and stream_of(s) == "test"
                else self.score(t, s)
                for t, s in jobs
            ]
            callback(returns, [1] * len(jobs))

    def close(self):
        pass


def toy_factory(**kw):
    return lambda *args, **kwargs: ToyEngine(**kw)


TOY_METHODS = {
    "mh_default": catalogue.project_default_config("CartPole-v1"),
    "mh_paper": sm.paper_config("CartPole-v1"),
    "random_search": {"kind": "random_search"},
    "hill_climber": {"kind": "hill_climber", "proposal_std": 0.3},
}
NOT_FROM_THE_TEST = ("test_mean", "test_std", "test_min", "solved", "env_steps_total")


# -- the protocol ----------------------------------------------------------------------------
class ScriptedMethod:
    """Then-best i after training step i (2 episodes each), training score 500 from step 2 on;
    only thetas >= 3 return 500 on validation episodes."""

    def __init__(self):
        self.i, self.best_key, self.best_theta, self.best_score = -1, None, None, None

    def cost(self):
        return 2

    def ask(self):
        self.i += 1
        return [(np.array([float(self.i)]), train_seed(0, 2 * self.i + j)) for j in range(2)]

    def tell(self, returns):
        self.best_key, self.best_theta = self.i, np.array([float(self.i)])
        self.best_score = 500.0 if self.i >= 2 else 10.0

    def extra(self):
        return {"steps_told": self.i + 1}


def scripted_score(theta, seed):
    if stream_of(seed) == "training":
        return 500.0
    return 500.0 if theta[0] >= 3 else 0.0


def test_protocol_checks_each_then_best_at_the_threshold_and_stops_at_the_first_pass():
    engine = ToyEngine(score=scripted_score)
    run = sm.ProtocolRun(engine, ScriptedMethod(), seed=0, budget=200, test_episodes=7)
    engine.run()
    res = run.result()
    checks = res["checks"]
    # bests 0, 1 score 10 (no check); best 2 fails, best 3 passes; then the run stops
    assert [(c["key"], c["verdict"]) for c in checks] == [(2, "fail"), (3, "pass")]
    assert [c["after_training_episodes"] for c in checks] == [6, 8]
    v_fail, v_pass = checks[0]["episodes"], checks[1]["episodes"]
    ref = SequentialCheck(CheckConfig(), 475.0, (0.0, 500.0))
    assert v_pass == ref.min_episodes_to_pass() == 24  # every validation return at the maximum
    assert res["training_episodes"] == 8 and res["validation_episodes"] == v_fail + v_pass
    assert res["plant_episodes_to_solve"] == 8 + v_fail + v_pass == res["plant_episodes"]
    assert res["training_episodes_to_solve"] == 8 and res["validated"]
    assert res["returned_best"] == 3 and res["test_mean"] == 500.0 and res["solved"]
    # the method is paused while a check runs; validation seeds are fresh, in one stream
    streams = [stream for stream, _ in engine.log]
    assert streams == ["training"] * 3 + ["validation"] * (v_fail // 2) + ["training"] + [
        "validation"
    ] * (v_pass // 2) + ["test"]
    val_seeds = [s for stream, seeds in engine.log if stream == "validation" for s in seeds]
    assert val_seeds == [validation_seed(j) for j in range(v_fail + v_pass)]
    assert engine.log[-1][1] == seeds_for_test(7)


def test_protocol_budget_counts_validation_and_cuts_a_check():
    engine = ToyEngine(score=lambda theta, seed: 500.0 if stream_of(seed) == "training" else 480)
    run = sm.ProtocolRun(engine, ScriptedMethod(), seed=0, budget=20, test_episodes=3)
    engine.run()
    res = run.result()
    assert res["plant_episodes"] == 20 and not res["validated"]
    assert res["checks"][-1]["verdict"] == "budget"
    assert res["training_episodes"] + res["validation_episodes"] == 20
    assert res["returned_best"] == res["checks"][-1]["key"]  # the final then-best
    assert res["plant_episodes_to_solve"] is None and res["training_episodes_to_solve"] is None


def test_seed_streams_are_the_cores():
    assert (VALIDATION_SEED_BASE, TEST_SEED_BASE) == (4_000_000_000, 4_100_000_000)
    assert sm.seeds_for_test is seeds_for_test and sm.validation_seed is validation_seed
    assert sm.train_seed is train_seed and not hasattr(sm, "heldout_seeds")


# -- MH: make train's ChainSet itself ----------------------------------------------------------
def test_the_studys_mh_config_is_make_trains_train_config():
    cfg = catalogue.project_default_config("CartPole-v1")
    assert sm.train_config(cfg, 400, 1000) == replace(
        TrainConfig(), episodes=400, test_episodes=1000
    )
    assert sm.train_config(cfg, 400, 1000).check == CheckConfig()  # the project default check
    paper = sm.train_config(sm.paper_config("Acrobot-v1"), 500, 1000)
    assert paper.validation and paper.stop_when_solved and paper.chains == 1
    assert not paper.common_random_numbers and paper.mh.reward_shift == 501.0


def test_mh_runs_are_train_inprocess():
    """The study's MH run (ChainSet jobs in the shared Engine) plays exactly the seeds, roles,
    returns and decisions of `make train` (train_inprocess) with the same config: seed 2 passes
    a check, seed 0 fails checks and runs out of budget."""
    from snn_mh_core.inprocess import train_inprocess

    cfg = catalogue.project_default_config("CartPole-v1")
    budget, test_n = 60, 4
    engine = sm.Engine("CartPole-v1", 16)
    try:
        runs = [sm.TrainerRun(engine, cfg, s, budget, test_n) for s in (0, 2)]
        engine.run()
    finally:
        engine.close()
    for run in runs:
        res, mine = run.result(), run.chains
        ref = train_inprocess(
            "CartPole-v1", run.seed, sm.train_config(cfg, budget, test_n), batch_size=8
        )
        assert mine.rows == ref.rows  # training seeds, roles, returns, accept decisions
        assert mine.validation_rows == ref.validation_rows  # validation seeds, returns, verdicts
        assert [d.record for d in mine.decisions] == [d.record for d in ref.decisions]
        assert mine.final_eval == ref.final_eval  # the same best, tested on the same seeds
        assert res["plant_episodes_to_solve"] == ref.plant_episodes_to_solve
        assert res["training_episodes_to_solve"] == ref.episodes_to_solve
        assert (res["training_episodes"], res["validation_episodes"]) == (
            ref.episodes_run,
            ref.validation_run,
        )
        rows = [v for _, v in ref.validation_rows]
        assert [(c["key"], c["episodes"]) for c in res["checks"]] == [
            (rows[[r.check for r in rows].index(n)].proposal_id, [r.check for r in rows].count(n))
            for n in dict.fromkeys(r.check for r in rows)
        ]
        assert all(stream_of(r.seed) == "validation" for r in rows)
        assert res["returned_best"] == ref.final_eval["proposal_id"]
        assert res["test_mean"] == ref.final_eval["mean"]
    by_seed = {run.seed: run.result() for run in runs}
    assert by_seed[2]["validated"] and by_seed[2]["checks"][-1]["verdict"] == "pass"
    assert not by_seed[0]["validated"] and by_seed[0]["checks"]
    assert by_seed[0]["plant_episodes"] == budget


# -- the test is read by no decision -------------------------------------------------------------
@pytest.mark.parametrize("name", list(TOY_METHODS))
def test_test_returns_decide_nothing(name):
    """The same runs with every test episode scored differently: the same checks, stop, plant
    episodes to solve and returned best; only the test figures change."""
    cfg = TOY_METHODS[name]
    plain = sm.run_snn_method(
        "CartPole-v1", cfg, range(4), 120, test_episodes=5, engine_factory=toy_factory()
    )
    flipped = sm.run_snn_method(
        "CartPole-v1",
        cfg,
        range(4),
        120,
        test_episodes=5,
        engine_factory=toy_factory(test_return=lambda theta, seed: 0.0),
    )
    assert any(r["validated"] for r in plain) and any(r["checks"] for r in plain)
    for a, b in zip(plain, flipped):
        assert {k: v for k, v in a.items() if k not in NOT_FROM_THE_TEST} == {
            k: v for k, v in b.items() if k not in NOT_FROM_THE_TEST
        }
        assert b["test_mean"] == 0.0 and not b["solved"] and a["test_mean"] > 0


def test_cmaes_method_runs_the_protocol():
    pytest.importorskip("cma", reason="cma (CMA-ES) is installed by `make study` in .venv-study")
    runs = sm.run_snn_method(
        "CartPole-v1", {"kind": "cmaes", "sigma0": 0.5}, [0], budget=30, test_episodes=3
    )
    r = runs[0]
    assert r["training_episodes"] % 12 == 0  # popsize 4 + 3 ln 16 = 12, all counted
    assert r["plant_episodes"] <= 30 and r["test_episodes"] == 3 and r["generations"] >= 2
    toy = sm.run_snn_method(
        "CartPole-v1",
        {"kind": "cmaes", "sigma0": 0.5},
        range(3),
        120,
        test_episodes=5,
        engine_factory=toy_factory(),
    )
    flipped = sm.run_snn_method(
        "CartPole-v1",
        {"kind": "cmaes", "sigma0": 0.5},
        range(3),
        120,
        test_episodes=5,
        engine_factory=toy_factory(test_return=lambda theta, seed: 0.0),
    )
    assert any(t["validated"] for t in toy)
    for a, b in zip(toy, flipped):
        assert a["plant_episodes_to_solve"] == b["plant_episodes_to_solve"]
        assert a["returned_best"] == b["returned_best"] and a["checks"] == b["checks"]


# -- aggregation and the outputs --------------------------------------------------------------
def test_order_stats_count_unsolved_seeds_beyond_the_budget():
    assert report.order_stats([10, 20, 30, None], 400) == (25.0, [17.5, None])
    assert report.order_stats([10, 20, None], 400) == (20.0, [15.0, None])
    assert report.order_stats([10, None, None], 400) == (None, [None, None])


def _row(md, env_id, name):
    section = md.split(f"## {env_id}")[1].split("\n## ")[0]
    return next(
        line for line in section.splitlines() if line.startswith("| ") and f"(`{name}`)" in line
    )


def test_study_end_to_end_on_a_tiny_budget(tmp_path):
    """tools/study.py on 2 seeds, 40 plant episodes, 6 test episodes, both envs: results.md, the
    json and the plots agree, and every figure follows from the per-seed runs."""
    methods = [
        m
        for m in (
            "mh_paper",
            "mh_default",
            "ablation_no_independence",
            "random_search",
            "hill_climber",
            "cmaes",
        )
        if catalogue.available(m)
    ]  # cmaes needs cma
    budget, test_n = 40, 6
    doc = study_run.run_study(
        tmp_path,
        ["CartPole-v1", "Acrobot-v1"],
        methods,
        seeds=2,
        dqn_seeds=1,
        budget=budget,
        test_episodes=test_n,
        log=lambda *a: None,
    )
    data = json.loads((tmp_path / "results.json").read_text())
    md = (tmp_path / "results.md").read_text()
    assert data == json.loads(json.dumps(doc))
    # the command's --render-only rebuilds the same results.md from results.json alone
    (tmp_path / "results.md").unlink()
    assert study.main(["--out", str(tmp_path), "--render-only"]) == 0
    assert (tmp_path / "results.md").read_text() == md
    meta = data["meta"]
    assert meta["seeds"] == 2 and meta["test_episodes"] == test_n
    assert meta["budget"] == {"CartPole-v1": budget, "Acrobot-v1": budget}
    assert meta["check"] == {
        "validation_alpha": 0.3,
        "validation_beta": 0.1,
        "validation_min_episodes": 1,
        "validation_max_episodes": 50,
        "validation_block": 2,
        "validation_futility_episodes": CheckConfig().validation_futility_episodes,
        "validation_futility_z": CheckConfig().validation_futility_z,
    }
    assert meta["env_protocol"]["CartPole-v1"]["return_bounds"] == [0.0, 500.0]
    assert meta["env_protocol"]["Acrobot-v1"]["threshold"] == -100.0
    for phrase in (
        "S·10⁶ + k",
        "4·10⁹ + j",
        "4.1·10⁹ + i",
        "training + validation",
        "α = 0.3",
        "β = 0.1",
        "1..50 episodes in blocks of 2",
        f"once on {test_n} test seeds; no decision reads a test return",
        "*validation precision*",
        "median validation share",
    ):
        assert phrase in md, phrase
    for env_id in ("CartPole-v1", "Acrobot-v1"):
        threshold = sm.ENVS[env_id]["threshold"]
        img = tmp_path / "img" / f"study_{env_id.split('-')[0].lower()}.png"
        assert img.stat().st_size > 1000 and f"## {env_id}" in md
        for name in methods:
            agg = data["results"][env_id][name]
            runs = agg["per_seed"]
            assert agg["seeds"] == len(runs) == 2
            for r in runs:
                assert r["plant_episodes"] == r["training_episodes"] + r["validation_episodes"]
                assert r["plant_episodes"] <= budget and r["test_episodes"] == test_n
                assert r["solved"] == (r["test_mean"] >= threshold)
                assert r["validated"] == (r["plant_episodes_to_solve"] is not None)
                assert r["validated"] == any(c["verdict"] == "pass" for c in r["checks"])
                if r["validated"]:  # the pass stopped the run
                    assert r["plant_episodes_to_solve"] == r["plant_episodes"]
                    assert r["checks"][-1]["verdict"] == "pass"
                    assert r["training_episodes_to_solve"] <= r["training_episodes"]
                assert r["validation_episodes"] == sum(c["episodes"] for c in r["checks"])
                # plant time: every training + validation step at the env's own step
                steps = r["plant_steps"]
                assert steps["training"] >= r["training_episodes"] > 0
                assert r["plant_time_s"] == pytest.approx(
                    (steps["training"] + steps["validation"])
                    * {"CartPole-v1": 0.02, "Acrobot-v1": 0.2}[env_id]
                )
            assert agg["solved"] == sum(r["solved"] for r in runs)
            assert agg["success_rate"] == pytest.approx(agg["solved"] / 2)
            assert agg["test_mean"] == pytest.approx(np.mean([r["test_mean"] for r in runs]))
            passed = [r for r in runs if r["validated"]]
            assert agg["precision"]["passed"] == agg["validated"] == len(passed)
            assert agg["precision"]["test_solved"] == sum(r["solved"] for r in passed)
            ets = sorted(r["plant_episodes_to_solve"] if r["validated"] else math.inf for r in runs)
            med = float(np.median(ets))
            assert agg["median_plant_episodes_to_solve"] == (med if math.isfinite(med) else None)
            tets = sorted(
                r["training_episodes_to_solve"] if r["validated"] else math.inf for r in runs
            )
            tmed = float(np.median(tets))
            assert agg["median_training_episodes_to_solve"] == (
                tmed if math.isfinite(tmed) else None
            )
            row = _row(md, env_id, name)
            assert f"| {agg['solved']}/{agg['seeds']} (" in row
            assert f"{agg['test_mean']:.1f} ({agg['test_min']:.1f} … {agg['test_max']:.1f})" in row
            assert f"| {report.precision_text(agg)} |" in row
            mi = report._median_iqr(
                agg["median_plant_episodes_to_solve"], *agg["iqr_plant_episodes_to_solve"], budget
            )
            assert f"| {mi} |" in row
            median_time = float(np.median([r["plant_time_s"] for r in runs]))
            assert agg["median_plant_time_s"] == pytest.approx(median_time)
            median_steps = float(
                np.median(
                    [r["plant_steps"]["training"] + r["plant_steps"]["validation"] for r in runs]
                )
            )
            assert agg["median_plant_steps"] == median_steps
            assert f"| {median_steps:,.0f} | {median_time / 60:.1f} min |" in row
            assert f"| {report._num(agg['median_training_episodes_to_solve'])} |" in row
    assert data["results"]["CartPole-v1"]["ablation_no_independence"]["validated"] >= 1  # seed 0
    if "mh_paper" in methods:
        assert "**Paper vs measured (MH, paper-faithful).**" in md


def test_precision_and_markdown_of_a_known_aggregate():
    def run(seed, validated, pte, test_mean):
        return {
            "seed": seed,
            "validated": validated,
            "plant_episodes_to_solve": pte,
            "training_episodes_to_solve": None if pte is None else pte // 2,
            "first_train_episode_at_threshold": 3,
            "test_mean": test_mean,
            "solved": test_mean >= 475,
            "best_train_episode": 500.0,
            "checks": [{}] * (1 if validated else 0),
            "plant_episodes": pte or 400,
            "validation_episodes": 24 if validated else 0,
            "train_returns": [1.0],
        }

    runs = [run(0, True, 50, 490.0), run(1, True, 80, 400.0), run(2, False, None, 480.0)]
    agg = report.aggregate(runs, 400)
    assert agg["solved"] == 2 and agg["validated"] == 2
    assert agg["precision"] == {"test_solved": 1, "passed": 2, "value": 0.5}
    assert report.precision_text(agg) == "1/2 (50%)"
    assert report._median_iqr(80.0, 65.0, None, 400) == "80 (65–>400)"
    assert report._median_iqr(None, None, None, 400) == "—"
    assert agg["median_plant_episodes_to_solve"] == 80.0
    assert agg["iqr_plant_episodes_to_solve"] == [65.0, None]
    assert agg["median_training_episodes_to_solve"] == 40.0
    assert "train_returns" not in agg["per_seed"][0]
    assert agg["median_plant_time_s"] is None  # runs that did not count their steps
    assert agg["median_plant_steps"] is None and report._steps_text(None) == "—"
    assert report._steps_text(12345.0) == "12,345"
    assert report._plant_time_text(None) == "—" and report._plant_time_text(750.0) == "12.5 min"


def test_dqn_study_path(tmp_path):
    pytest.importorskip(
        "stable_baselines3",
        reason="stable-baselines3 + torch are installed by `make study` "
        "in .venv-study only, never by make train / make test",
    )
    doc = study_run.run_study(
        tmp_path,
        ["CartPole-v1"],
        ["dqn_small"],
        seeds=1,
        dqn_seeds=1,
        budget=20,
        test_episodes=5,
        log=lambda *a: None,
    )
    agg = doc["results"]["CartPole-v1"]["dqn_small"]
    r = agg["per_seed"][0]
    assert agg["seeds"] == 1 and r["plant_episodes"] <= 20 and r["test_episodes"] == 5
    assert r["plant_episodes"] == r["training_episodes"] + r["validation_episodes"]
    # DQN's plant steps are counted too: its training steps are SB3's own timestep count
    steps = r["plant_steps"]
    assert steps["training"] == r["env_steps"] >= r["training_episodes"] > 0
    assert (steps["validation"] > 0) == (r["validation_episodes"] > 0)
    total = steps["training"] + steps["validation"]
    assert agg["median_plant_steps"] == total
    assert r["plant_time_s"] == pytest.approx(total * 0.02)
    row = _row((tmp_path / "results.md").read_text(), "CartPole-v1", "dqn_small")
    assert f"| {total:,} | {total * 0.02 / 60:.1f} min |" in row


def test_the_studys_project_default_is_what_make_train_runs():
    import yaml
    from conftest import REPO

    nodes = yaml.safe_load((REPO / "ros_ws/src/mh_sampler/config/mh_sampler.yaml").read_text())
    params = next(v for k, v in nodes.items() if k.endswith("mh_sampler"))["ros__parameters"]
    from mh_sampler.settings import configs

    # reward_shift nan = automatic (tempered ignores it); test_episodes -1 = what a lockstep
    # plant such as gym_bridge gets
    _, train, _ = configs({**params, "reward_shift": 0.0}, "lockstep")
    chosen = catalogue.project_default_config("CartPole-v1")
    assert train.mh == chosen["mh"]
    assert (train.evals_per_iteration, train.common_random_numbers) == (
        chosen["evals_per_iteration"],
        chosen["common_random_numbers"],
    )
    assert train.mh == MHConfig()  # and the core's defaults
    assert train.check == CheckConfig()  # the check every study method gets


def test_a_candidate_is_a_copy_of_the_then_best():
    """A candidate keeps the then-best it was made from even if the method changes it in place."""
    p = sm.Protocol(475.0, (0.0, 500.0), 100)
    theta = np.zeros(2)
    p.trained([500.0, 500.0], ("a", theta, 500.0))
    theta += 1.0
    assert np.array_equal(p.candidate.theta, np.zeros(2))
    assert p.checks == [
        {
            "check": 1,
            "key": "a",
            "after_training_episodes": 2,
            "episodes": 0,
            "mean": None,
            "verdict": None,
        }
    ]


def test_every_method_describes_its_config():
    """results.md lists each method's config; building it must work for every method (the
    2-chain one included), and the MH ones name their futility rule and candidate gate."""
    for env_id in sm.ENVS:
        for name, m in catalogue.METHODS.items():
            text = catalogue.method_config_text(name, env_id)
            assert text
            if m["kind"] == "snn" and "mh" in str(m["make"](env_id).get("kind")):
                assert "futility" in text and "candidate gate" in text, name


def test_network_sizes_beside_every_row(monkeypatch):
    assert catalogue.network_size("mh_default", "CartPole-v1") == (6, 16)
    assert catalogue.network_size("mh_default", "Acrobot-v1") == (9, 33)
    # a hidden layer of 8: 6 inputs + 8 + 3 outputs; W_in 8x6, W_out 3x8, W_lateral 3x3, and
    # alpha, mu of 8 + 3 neurons
    assert catalogue.network_size("hidden_8", "Acrobot-v1") == (17, 48 + 24 + 9 + 16 + 6)
    assert catalogue.network_size("dqn_zoo", "CartPole-v1") == (518, 1280 + 65792 + 514)
    # and its skip path (hidden_skip): W_skip 3x6 more, the same neurons; the engine runs it
    hidden_8 = catalogue.METHODS["hidden_8"]
    skip = {**hidden_8, "make": lambda env: {**hidden_8["make"](env), "hidden_skip": True}}
    monkeypatch.setitem(catalogue.METHODS, "hidden_8_skip", skip)
    assert catalogue.network_size("hidden_8_skip", "Acrobot-v1") == (17, 103 + 18)
    assert "hidden_neurons=8, hidden_skip=True" in catalogue.method_config_text(
        "hidden_8_skip", "Acrobot-v1"
    )
    engine = sm.Engine("Acrobot-v1", 2, hidden_neurons=8, hidden_skip=True)
    assert engine.shape.hidden_skip and engine.n_params == 103 + 18
    engine.close()
    assert report.size_text({"neurons": 10, "n_params": 40}) == "10 (40)"
    assert report.size_text({}) == "—"  # a row written before sizes were recorded


def test_add_runs_only_the_new_methods_on_the_files_protocol(tmp_path, capsys):
    """--add: new rows beside the old ones, on the file's seeds, budget and test; the header
    names the command that added them; another protocol is refused with one line."""
    study_run.run_study(
        tmp_path, ["CartPole-v1"], ["mh_default"], 2, 0, 30, test_episodes=4, log=lambda *a: None
    )
    before = json.loads((tmp_path / "results.json").read_text())
    argv = ["--out", str(tmp_path), "--add", "--envs", "CartPole-v1", "--methods", "hidden_4"]
    assert study.main(argv) == 0
    after = json.loads((tmp_path / "results.json").read_text())
    rows = after["results"]["CartPole-v1"]
    assert rows["mh_default"] == before["results"]["CartPole-v1"]["mh_default"]
    new = rows["hidden_4"]
    assert (
        new["seeds"] == 2 and new["budget"] == 30 and (new["neurons"], new["n_params"]) == (10, 40)
    )
    assert [r["test_episodes"] for r in new["per_seed"]] == [4, 4]
    assert [r["seed"] for r in new["per_seed"]] == [0, 1]
    (added,) = after["meta"]["added"]
    assert added["methods"] == ["hidden_4"] and added["envs"] == ["CartPole-v1"]
    md = (tmp_path / "results.md").read_text()
    assert "Rows added later on the same seeds, budgets and test" in md and "`hidden_4`" in md
    assert "| 10 (40) | 2 |" in _row(md, "CartPole-v1", "hidden_4")
    assert "| 6 (16) | 2 |" in _row(md, "CartPole-v1", "mh_default")
    capsys.readouterr()
    for extra, says in (
        (["--seeds", "3"], "--seeds 3: the file's runs had 2"),
        (["--budget", "40"], "--budget 40"),
        (["--envs", "Acrobot-v1"], "Acrobot-v1: not in the file's study"),
    ):
        assert study.main([*argv, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
    assert study.main(["--out", str(tmp_path / "none"), "--add"]) == 2
    assert "not found" in capsys.readouterr().err
