"""Trainer and ChainSet: episode accounting, seeds, result routing, held-out checks, several chains
at once; and the no-ROS rule."""

import random

import numpy as np
import pytest
from tests_support import drive

from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import MHConfig
from snn_mh_core.seeds import HELDOUT_SEED_BASE, TRAIN_SEED_STRIDE
from snn_mh_core.trainer import Trainer


def test_budget_is_counted_in_episodes_with_both_roles():
    t = drive(
        Trainer(TrainConfig(episodes=21, evals_per_iteration=2, heldout_episodes=5), 3, 1, None)
    )
    assert (
        t.episodes_run == 20 and len(t.rows) == 20 and t.chain.iteration == 5
    )  # 21 // 4 iterations
    assert [r.episode for r in t.rows] == list(range(1, 21))
    assert {r.role for r in t.rows} == {"proposal", "current"}
    assert len(t.final_eval["returns"]) == 5


def test_common_random_numbers_and_disjoint_heldout_seeds():
    jobs = []
    t = drive(
        Trainer(TrainConfig(episodes=40, evals_per_iteration=2, heldout_episodes=10), 3, 4, None),
        seen=jobs,
    )
    for it in range(1, t.chain.iteration + 1):
        rows = [r for r in t.rows if r.iteration == it]
        assert sorted(r.seed for r in rows if r.role == "proposal") == sorted(
            r.seed for r in rows if r.role == "current"
        )
    train_seeds = {r.seed for r in t.rows}
    assert all(4_000_000 <= s < 5_000_000 for s in train_seeds)
    heldout = [j.seed for j in jobs if j.role == "heldout"]
    assert heldout == list(range(HELDOUT_SEED_BASE, HELDOUT_SEED_BASE + 10))
    assert not train_seeds & set(heldout)
    t2 = drive(
        Trainer(
            TrainConfig(episodes=40, common_random_numbers=False, heldout_episodes=3), 3, 4, None
        )
    )
    assert len({r.seed for r in t2.rows}) == len(t2.rows)  # every episode its own seed


def test_arrival_order_does_not_change_the_chain():
    cfg = TrainConfig(episodes=60, evals_per_iteration=3, heldout_episodes=4)
    a = drive(Trainer(cfg, 3, 9, None))
    b = drive(Trainer(cfg, 3, 9, None), shuffle=random.Random(0))
    assert [(r.episode, r.role, r.seed, r.episode_return, r.accepted) for r in a.rows] == [
        (r.episode, r.role, r.seed, r.episode_return, r.accepted) for r in b.rows
    ]
    np.testing.assert_array_equal(a.chain.best_theta, b.chain.best_theta)


def test_unknown_duplicate_and_nan_results_are_refused():
    t = Trainer(TrainConfig(episodes=10, heldout_episodes=2), 3, 0, None)
    jobs = t.next_jobs()
    assert not t.record_result(999, 1.0, 1)
    assert not t.record_result(jobs[0].episode_id, float("nan"), 1)
    assert t.record_result(jobs[0].episode_id, 1.0, 1)
    assert not t.record_result(jobs[0].episode_id, 1.0, 1)  # already used
    assert t.next_jobs() == []  # batch still outstanding


def test_episodes_to_solve_and_final_eval_reuse():
    # returns reach the threshold once theta is close to 0.5: the held-out check fixes the episode
    cfg = TrainConfig(
        episodes=400,
        heldout_episodes=5,
        stop_when_solved=True,
        mh=MHConfig(proposal_std=0.2, temperature=1.0, best_min_episodes=2),
    )
    t = drive(Trainer(cfg, 3, 2, reward_threshold=95.0))
    assert t.final_eval["solved"] and t.episodes_to_solve is not None
    assert t.episodes_to_solve <= t.episodes_run < 400  # stopped early
    heldout_jobs = t.next_episode_id - 1 - t.episodes_run
    assert heldout_jobs % 5 == 0 and heldout_jobs >= 5  # final eval re-used a check


def test_config_validation():
    for bad in (
        dict(episodes=1),
        dict(episodes=3, evals_per_iteration=2),
        dict(evals_per_iteration=0),
        dict(heldout_episodes=0),
        dict(chains=0),
        dict(episodes=10, chains=6),
    ):
        with pytest.raises(ValueError):
            TrainConfig(**bad)
    with pytest.raises(ValueError):
        Trainer(TrainConfig(), 3, -1, None)
    with pytest.raises(ValueError):
        ChainSet(
            TrainConfig(chains=3), 3, TRAIN_SEED_STRIDE // 3, None
        )  # chain 0 would need seed 10^6


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_inprocess_batches_give_the_one_at_a_time_chain(env_id):
    """Episodes of one Trainer batch evaluated B at a time (ragged lengths, slots refilled as
    episodes end) give exactly the chain of B = 1, and every env step is counted."""
    from snn_mh_core.inprocess import train_inprocess

    config = TrainConfig(
        episodes=24, evals_per_iteration=3, heldout_episodes=10, stop_when_solved=False
    )
    one = train_inprocess(env_id, 4, config, batch_size=1)
    many = train_inprocess(env_id, 4, config, batch_size=16)
    assert [(r.episode, r.seed, r.episode_return, r.steps) for r in one.rows] == [
        (r.episode, r.seed, r.episode_return, r.steps) for r in many.rows
    ]
    assert one.final_eval == many.final_eval
    assert one.env_steps == many.env_steps >= sum(r.steps for r in one.rows)


def rows_of(trainer_rows, seed):
    """(role, seed, return, steps, accepted) of the rows whose training seeds belong to `seed`."""
    return [
        (r.role, r.seed, r.episode_return, r.steps, r.accepted)
        for r in trainer_rows
        if r.seed // TRAIN_SEED_STRIDE == seed
    ]


def test_one_chain_set_is_the_trainer():
    cfg = TrainConfig(episodes=60, evals_per_iteration=2, heldout_episodes=4)
    alone = drive(Trainer(cfg, 3, 5, 95.0))
    chained = drive(ChainSet(cfg, 3, 5, 95.0))

    def as_tuple(rows):
        return [
            (
                r.episode,
                r.iteration,
                r.proposal_id,
                r.role,
                r.seed,
                r.episode_return,
                r.accepted,
            )
            for r in rows
        ]

    assert as_tuple(chained.rows) == as_tuple(alone.rows)
    assert (
        chained.final_eval == alone.final_eval
        and chained.episodes_to_solve == alone.episodes_to_solve
    )
    assert [(d.iteration, d.proposal_id, d.record) for d in chained.decisions] == [
        (h.iteration, h.proposal_id, h) for h in alone.chain.history
    ]


def test_each_chain_is_the_single_chain_run_of_its_seed():
    cfg = TrainConfig(
        episodes=90, evals_per_iteration=2, heldout_episodes=3, chains=3, stop_when_solved=False
    )
    run = drive(ChainSet(cfg, 3, 7, None), shuffle=random.Random(1))
    for c in range(3):
        alone = drive(
            Trainer(
                TrainConfig(
                    episodes=30, evals_per_iteration=2, heldout_episodes=3, stop_when_solved=False
                ),
                3,
                21 + c,
                None,
            )
        )
        assert rows_of(run.rows, 21 + c) == rows_of(alone.rows, 21 + c)
    assert run.episodes_run == len(run.rows) == 84 <= cfg.episodes  # 3 chains x 7 iterations x 4
    assert [r.episode for r in run.rows] == list(range(1, 85))
    assert len({(r.iteration, r.role, r.seed) for r in run.rows}) == 84
    assert [d.iteration for d in run.decisions] == list(range(1, 22))  # one numbering for the run
    assert len({d.proposal_id for d in run.decisions}) == 21  # run-wide proposal ids
    assert len(run.final_eval["returns"]) == 3  # only the leading chain's best


def test_first_chain_to_pass_stops_the_run_and_is_its_best():
    cfg = TrainConfig(
        episodes=1200,
        heldout_episodes=5,
        chains=4,
        mh=MHConfig(proposal_std=0.2, temperature=1.0, best_min_episodes=2),
    )
    run = drive(ChainSet(cfg, 3, 2, reward_threshold=95.0))
    assert run.final_eval["solved"]
    lead = run.leader()
    solved_at = [s["solved_at"] for s in run.chain_summaries()]
    assert solved_at[lead] == run.episodes_to_solve == min(x for x in solved_at if x is not None)
    assert run.episodes_to_solve <= run.episodes_run < 1200
    best_rows = [r for r in run.rows if r.proposal_id == run.final_eval["proposal_id"]]
    assert best_rows and all(r.seed // TRAIN_SEED_STRIDE == 8 + lead for r in best_rows)
    # the other chains trained only during the generation of the passing check
    assert run.episodes_run - run.episodes_to_solve <= 2 * 3


def test_inprocess_chains_in_one_batch():
    """Four CartPole chains evaluated 8 episodes at a time: each is its own single-chain run."""
    from snn_mh_core.inprocess import train_inprocess

    cfg = dict(evals_per_iteration=1, heldout_episodes=5, stop_when_solved=False)
    run = train_inprocess("CartPole-v1", 3, TrainConfig(episodes=48, chains=4, **cfg), batch_size=8)
    for c in range(4):
        alone = train_inprocess("CartPole-v1", 12 + c, TrainConfig(episodes=12, **cfg))
        assert rows_of(run.rows, 12 + c) == rows_of(alone.rows, 12 + c)
    assert run.env_steps >= sum(r.steps for r in run.rows)
