"""The sample-efficiency study (tools/study.py): its code path end to end on a tiny budget, the
protocol's bookkeeping."""

import json
import math

import numpy as np
import pytest
import study
import study_methods as sm

from snn_mh_core.mh import MHConfig


def test_heldout_check_rejects_early_only_when_the_threshold_is_out_of_reach():
    env = sm.ENVS["CartPole-v1"]
    check = sm.HeldoutCheck(env, full=False)
    assert not check.add([500.0] * 25)  # could still pass
    check2 = sm.HeldoutCheck(env, full=False)
    assert check2.add([0.0] * 25) and check2.verdict is False  # (0 + 500 * 75) / 100 = 375 < 475
    full = sm.HeldoutCheck(env, full=True)
    assert not full.add([0.0] * 25)  # a final evaluation always runs all 100
    for _ in range(3):
        full.add([500.0] * 25)
    assert full.verdict is False and full.mean == 375.0


def test_mh_method_is_the_trainers_chain():
    """The study's MH loop plays exactly the seeds and roles of mh_sampler.training.Trainer."""
    from snn_mh_core.config import TrainConfig
    from snn_mh_core.trainer import Trainer

    def score(theta, seed):
        return float(100 - 10 * np.sum((theta - 0.5) ** 2) + seed % 7)

    cfg = TrainConfig(
        episodes=30,
        heldout_episodes=2,
        heldout_checks=False,
        stop_when_solved=False,
        mh=MHConfig(independence_prob=0.2, adaptation="scale"),
    )
    trainer = Trainer(cfg, 4, 3, None)
    while not trainer.done:
        for job in trainer.next_jobs():
            trainer.record_result(job.episode_id, score(job.theta, job.seed), 1)
    state = sm.RunState()
    gen = sm.mh_method({"kind": "mh", "mh": cfg.mh})(state, 4, 3, 30)
    rows, returns = [], None
    while True:
        try:
            jobs = gen.send(returns) if returns is not None else next(gen)
        except StopIteration:
            break
        returns = [score(t, s) for t, s in jobs]
        rows += [(s, r) for (_, s), r in zip(jobs, returns)]
    assert rows == [(r.seed, r.episode_return) for r in trainer.rows]
    np.testing.assert_array_equal(state.best_theta, trainer.chain.best_theta)


def test_episodes_to_solve_is_the_first_passing_then_best(monkeypatch):
    """A fake method whose then-best changes at known episode counts; only the third best passes."""

    class Engine:
        n_params = 1

        def __init__(self):
            self.queue = []

        def submit(self, jobs, cb):
            self.queue.append((jobs, cb))

        def run(self):
            while self.queue:
                jobs, cb = self.queue.pop(0)
                cb([500.0 if theta[0] >= 3 else 10.0 for theta, _ in jobs])

    def method(state, n_params, seed, budget):
        for i in range(5):
            returns = yield [(np.array([float(i)]), sm.train_seed(seed, i))] * 2
            state.episodes += 2
            state.train_returns.extend(returns)
            state.best_key, state.best_theta = i, np.array([float(i)])

    eng = Engine()
    run = sm.ProtocolRun(eng, "CartPole-v1", method, 0, 10)
    eng.run()
    res = run.result()
    assert res["episodes"] == 10 and res["episodes_to_solve"] == 8 and res["solved"]
    assert res["heldout_mean"] == 500.0 and res["best_train_episode"] == 500.0
    assert res["first_train_episode_at_threshold"] == 7


def test_study_end_to_end_on_a_tiny_budget(tmp_path, monkeypatch):
    """tools/study.py on 2 seeds, 20 episodes, 5 held-out episodes: results.md/json/plots agree."""
    monkeypatch.setattr(sm, "HELDOUT_EPISODES", 5)
    monkeypatch.setattr(sm, "CHECK_CHUNK", 5)
    monkeypatch.setattr(sm, "DQN_EVAL_EVERY", 5)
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
        if study.available(m)
    ]  # cmaes needs cma
    doc = study.run_study(
        tmp_path,
        ["CartPole-v1", "Acrobot-v1"],
        methods,
        seeds=2,
        dqn_seeds=1,
        budget=20,
        log=lambda *a: None,
    )
    data = json.loads((tmp_path / "results.json").read_text())
    md = (tmp_path / "results.md").read_text()
    assert data == json.loads(json.dumps(doc))
    for env_id in ("CartPole-v1", "Acrobot-v1"):
        assert (
            tmp_path / "img" / f"study_{env_id.split('-')[0].lower()}.png"
        ).stat().st_size > 1000
        assert f"## {env_id}" in md
        for name in methods:
            agg = data["results"][env_id][name]
            runs = agg["per_seed"]
            assert agg["seeds"] == len(runs) == 2
            assert all(r["episodes"] <= 20 for r in runs)
            ets = [r["episodes_to_solve"] for r in runs]
            assert agg["solved"] == sum(e is not None for e in ets)
            assert agg["success_rate"] == pytest.approx(agg["solved"] / agg["seeds"])
            assert agg["heldout_mean"] == pytest.approx(np.mean([r["heldout_mean"] for r in runs]))
            finite = sorted(e if e is not None else math.inf for e in ets)
            med = float(np.median(finite))
            assert agg["median_episodes_to_solve"] == (med if math.isfinite(med) else None)
            row = next(
                line
                for line in md.splitlines()
                if f"(`{name}`)" in line
                and line.startswith("|")
                and line in md.split(f"## {env_id}")[1].split("## ")[0]
            )
            assert f"{agg['solved']}/{agg['seeds']}" in row and f"{agg['heldout_mean']:.1f}" in row
    assert data["meta"]["seeds"] == 2 and data["meta"]["budget"] == {
        "CartPole-v1": 20,
        "Acrobot-v1": 20,
    }


def test_cmaes_method_runs_the_protocol():
    pytest.importorskip("cma", reason="cma (CMA-ES) is installed by `make study` in .venv-study")
    runs = sm.run_snn_method("CartPole-v1", {"kind": "cmaes", "sigma0": 0.5}, [0], budget=30)
    assert runs[0]["episodes"] <= 30 and runs[0]["episodes"] % 12 == 0  # popsize 4 + 3 ln 16 = 12
    assert runs[0]["best_changes"] >= 2


def test_dqn_study_path(tmp_path, monkeypatch):
    pytest.importorskip(
        "stable_baselines3",
        reason="stable-baselines3 + torch are installed by `make study` "
        "in .venv-study only, never by make train / make test",
    )
    monkeypatch.setattr(sm, "DQN_EVAL_EVERY", 5)
    doc = study.run_study(
        tmp_path,
        ["CartPole-v1"],
        ["dqn_small"],
        seeds=1,
        dqn_seeds=1,
        budget=10,
        heldout_n=5,
        log=lambda *a: None,
    )
    agg = doc["results"]["CartPole-v1"]["dqn_small"]
    assert agg["seeds"] == 1 and agg["per_seed"][0]["episodes"] == 10
    assert "dqn_small" in (tmp_path / "results.md").read_text()


def test_the_studys_project_default_is_what_make_train_runs():
    import yaml
    from conftest import REPO

    from snn_mh_core.config import TrainConfig

    nodes = yaml.safe_load((REPO / "ros_ws/src/mh_sampler/config/mh_sampler.yaml").read_text())
    params = next(v for k, v in nodes.items() if k.endswith("mh_sampler"))["ros__parameters"]
    train = TrainConfig.from_flat(
        {**params, "reward_shift": 0.0}
    )  # nan = automatic; tempered ignores it
    chosen = study.project_default_config("CartPole-v1")
    assert train.mh == chosen["mh"]
    assert (train.evals_per_iteration, train.common_random_numbers) == (
        chosen["evals_per_iteration"],
        chosen["common_random_numbers"],
    )
    assert train.mh == MHConfig()  # and the core's defaults
