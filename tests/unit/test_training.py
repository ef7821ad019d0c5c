"""Trainer and ChainSet: episode accounting, the three seed streams, result routing, validation
checks, the untouched test, several chains at once."""

import dataclasses
import math
import random

import numpy as np
import pytest
from tests_support import drive, fake_return

from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import MHConfig
from snn_mh_core.seeds import (
    MAX_CHAIN_SEED,
    STREAM_SIZE,
    TEST_SEED_BASE,
    TRAIN_SEED_STRIDE,
    VALIDATION_SEED_BASE,
    Role,
    seeds_for_test,
    stream_of,
    train_seed,
    validation_seed,
)
from snn_mh_core.trainer import Trainer, candidate_bar


def test_budget_is_counted_in_episodes_with_both_roles():
    t = drive(Trainer(TrainConfig(episodes=21, evals_per_iteration=2, test_episodes=5), 3, 1, None))
    assert (
        t.episodes_run == 20 and len(t.rows) == 20 and t.chain.iteration == 5
    )  # 21 // 4 iterations
    assert [r.episode for r in t.rows] == list(range(1, 21))
    assert {r.role for r in t.rows} == {"proposal", "current"}
    assert len(t.final_eval["returns"]) == 5


def test_common_random_numbers_and_the_three_disjoint_seed_streams():
    jobs = []
    t = drive(
        Trainer(TrainConfig(episodes=40, evals_per_iteration=2, test_episodes=10), 3, 4, 95.0),
        seen=jobs,
    )
    for it in range(1, t.chain.iteration + 1):
        rows = [r for r in t.rows if r.iteration == it]
        assert sorted(r.seed for r in rows if r.role == "proposal") == sorted(
            r.seed for r in rows if r.role == "current"
        )
    by_role = {role: [j.seed for j in jobs if j.role == role] for role in Role}
    assert all(4_000_000 <= s < 5_000_000 for s in by_role["proposal"] + by_role["current"])
    assert by_role["validation"], "the fake env reaches the threshold: a check must run"
    assert by_role["validation"] == [VALIDATION_SEED_BASE + j for j in range(t.validation_run)]
    assert by_role["test"] == list(range(TEST_SEED_BASE, TEST_SEED_BASE + 10))
    streams = {role: {stream_of(s) for s in seeds} for role, seeds in by_role.items()}
    assert streams == {
        "proposal": {"training"},
        "current": {"training"},
        "validation": {"validation"},
        "test": {"test"},
    }
    assert max(max(seeds) for seeds in by_role.values()) < 2**32
    t2 = drive(
        Trainer(TrainConfig(episodes=40, common_random_numbers=False, test_episodes=3), 3, 4, None)
    )
    assert len({r.seed for r in t2.rows}) == len(t2.rows)  # every episode its own seed


def test_seed_streams_are_disjoint_by_construction():
    """The largest seed of each stream is below the smallest of the next, all below 2^32."""
    last_training = train_seed(MAX_CHAIN_SEED - 1, TRAIN_SEED_STRIDE - 1)
    assert last_training < validation_seed(0)
    assert validation_seed(STREAM_SIZE - 1) < seeds_for_test(1)[0]
    assert seeds_for_test(1)[0] + STREAM_SIZE - 1 < 2**32  # the last test seed there can be
    for bad in (
        lambda: train_seed(MAX_CHAIN_SEED, 0),
        lambda: train_seed(0, TRAIN_SEED_STRIDE),
        lambda: validation_seed(STREAM_SIZE),
        lambda: seeds_for_test(STREAM_SIZE + 1),
    ):
        with pytest.raises(ValueError):
            bad()


def test_arrival_order_does_not_change_the_chain():
    cfg = TrainConfig(episodes=60, evals_per_iteration=3, test_episodes=4)
    a = drive(Trainer(cfg, 3, 9, None))
    b = drive(Trainer(cfg, 3, 9, None), shuffle=random.Random(0))
    assert [(r.episode, r.role, r.seed, r.episode_return, r.accepted) for r in a.rows] == [
        (r.episode, r.role, r.seed, r.episode_return, r.accepted) for r in b.rows
    ]
    np.testing.assert_array_equal(a.chain.best_theta, b.chain.best_theta)


def test_unknown_duplicate_and_nan_results_are_refused():
    t = Trainer(TrainConfig(episodes=10, test_episodes=2), 3, 0, None)
    jobs = t.next_jobs()
    assert not t.record_result(999, 1.0, 1)
    assert not t.record_result(jobs[0].episode_id, float("nan"), 1)
    assert t.record_result(jobs[0].episode_id, 1.0, 1)
    assert not t.record_result(jobs[0].episode_id, 1.0, 1)  # already used
    assert t.next_jobs() == []  # batch still outstanding


SOLVABLE = TrainConfig(
    episodes=400,
    test_episodes=5,
    stop_when_solved=True,
    mh=MHConfig(proposal_std=0.2, temperature=1.0, best_min_episodes=2),
)


def test_a_passing_check_stops_training_and_every_plant_episode_is_counted():
    # returns reach the threshold once theta is close to 0.5
    t = drive(Trainer(SOLVABLE, 3, 2, reward_threshold=95.0))
    assert t.validated is not None and t.episodes_to_solve is not None
    assert t.episodes_to_solve <= t.episodes_run and t.plant_episodes < 400  # stopped early
    assert t.solved_after == (t.episodes_run, t.validation_run)
    assert t.validation_run == len(t.validation_rows) > 0
    assert t.validation_rows[-1].verdict == "pass"
    issued = t.next_episode_id - 1
    assert issued == t.episodes_run + t.validation_run + 5  # training + validation + test
    assert t.chosen_best()[0] == t.validated.proposal_id == t.final_eval["proposal_id"]


def score_test_with(value):
    """The fake env, except that every test episode returns `value`."""

    def score(job):
        return value if job.role == "test" else fake_return(job)

    return score


def assert_same_run(a: ChainSet, b: ChainSet):
    """Two runs decided everything alike: the episodes, the checks, the decisions, the chain the
    chosen best comes from and when it was solved."""
    assert a.rows == b.rows and a.validation_rows == b.validation_rows
    assert [d.record for d in a.decisions] == [d.record for d in b.decisions]
    assert (a.final_chain, a.plant_episodes_to_solve, a.episodes_to_solve) == (
        b.final_chain,
        b.plant_episodes_to_solve,
        b.episodes_to_solve,
    )


@pytest.mark.parametrize("chains", [1, 3])
def test_no_decision_reads_a_test_result(chains):
    """Two runs that differ only in what the test episodes return decide everything alike: the
    chain, the checks, the stop, the chosen best and the chain it comes from."""
    config = dataclasses.replace(SOLVABLE, episodes=SOLVABLE.episodes * chains, chains=chains)
    seen_low, seen_high = [], []
    low = drive(ChainSet(config, 3, 2, 95.0), score=score_test_with(-1e6), seen=seen_low)
    high = drive(ChainSet(config, 3, 2, 95.0), score=score_test_with(1e6), seen=seen_high)
    assert [(j.episode_id, j.role, j.seed) for j in seen_low] == [
        (j.episode_id, j.role, j.seed) for j in seen_high
    ]
    roles = [j.role for j in seen_low]
    first_test = roles.index("test")
    assert set(roles[first_test:]) == {"test"}  # nothing is decided after the test starts
    assert_same_run(low, high)
    assert low.final_eval["proposal_id"] == high.final_eval["proposal_id"]
    assert low.final_eval["mean"] == -1e6 and high.final_eval["mean"] == 1e6


def test_the_budget_counts_validation_episodes():
    t = drive(
        Trainer(dataclasses.replace(SOLVABLE, episodes=60, stop_when_solved=False), 3, 2, 95.0)
    )
    assert t.plant_episodes <= 60 and t.validation_run > 0
    assert t.episodes_run < 60 - 2 + 1  # validation took part of the budget


@pytest.mark.parametrize("chains", [1, 3])
def test_a_larger_budget_leaves_a_run_that_validated_within_the_smaller_alone(chains):
    """The budget only ends a run (docs/randomization.md, the recipe's EPISODES=): a run that
    validates within N episodes is the same run with 2 N, episode for episode."""
    small_config = dataclasses.replace(SOLVABLE, episodes=SOLVABLE.episodes * chains, chains=chains)
    small = drive(ChainSet(small_config, 3, 2, 95.0))
    assert small.plant_episodes_to_solve is not None
    assert small.episodes_run + small.validation_run < small_config.episodes
    large_config = dataclasses.replace(small_config, episodes=2 * small_config.episodes)
    large = drive(ChainSet(large_config, 3, 2, 95.0))
    assert_same_run(large, small)
    assert (large.episodes_run, large.validation_run) == (small.episodes_run, small.validation_run)
    assert large.final_eval == small.final_eval


def test_config_validation():
    for bad in (
        dict(episodes=1),
        dict(episodes=3, evals_per_iteration=2),
        dict(evals_per_iteration=0),
        dict(test_episodes=-1),
        dict(chains=0),
        dict(episodes=10, chains=6),
    ):
        with pytest.raises(ValueError):
            TrainConfig(**bad)
    with pytest.raises(ValueError):
        Trainer(TrainConfig(), 3, -1, None)
    with pytest.raises(ValueError):
        ChainSet(TrainConfig(chains=3), 3, MAX_CHAIN_SEED // 3, None)  # chain 0 would need 4000


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_inprocess_batches_give_the_one_at_a_time_chain(env_id):
    """Episodes of one Trainer batch evaluated B at a time (ragged lengths, slots refilled as
    episodes end) give exactly the chain of B = 1, and every env step is counted."""
    from snn_mh_core.inprocess import train_inprocess

    config = TrainConfig(
        episodes=24, evals_per_iteration=3, test_episodes=10, stop_when_solved=False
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
    cfg = TrainConfig(episodes=60, evals_per_iteration=2, test_episodes=4)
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
        episodes=90, evals_per_iteration=2, test_episodes=3, chains=3, stop_when_solved=False
    )
    run = drive(ChainSet(cfg, 3, 7, None), shuffle=random.Random(1))
    for c in range(3):
        alone = drive(
            Trainer(
                TrainConfig(
                    episodes=30, evals_per_iteration=2, test_episodes=3, stop_when_solved=False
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
    cfg = dataclasses.replace(SOLVABLE, episodes=1200, chains=4)
    run = drive(ChainSet(cfg, 3, 2, reward_threshold=95.0))
    lead = run.leader()
    solved_at = [s["solved_at"] for s in run.chain_summaries()]
    assert solved_at[lead] == run.episodes_to_solve is not None
    assert run.plant_episodes_to_solve == run.episodes_run + run.validation_run < 1200
    best_rows = [r for r in run.rows if r.proposal_id == run.final_eval["proposal_id"]]
    assert best_rows and all(r.seed // TRAIN_SEED_STRIDE == 8 + lead for r in best_rows)
    assert [v.episode for _, v in run.validation_rows] == list(range(1, run.validation_run + 1))
    assert {c for c, v in run.validation_rows if v.verdict == "pass"} >= {lead}


def test_inprocess_chains_in_one_batch():
    """Four CartPole chains evaluated 8 episodes at a time: each is its own single-chain run."""
    from snn_mh_core.inprocess import train_inprocess

    cfg = dict(evals_per_iteration=1, test_episodes=5, stop_when_solved=False)
    run = train_inprocess("CartPole-v1", 3, TrainConfig(episodes=48, chains=4, **cfg), batch_size=8)
    for c in range(4):
        alone = train_inprocess("CartPole-v1", 12 + c, TrainConfig(episodes=12, **cfg))
        assert rows_of(run.rows, 12 + c) == rows_of(alone.rows, 12 + c)
    assert run.env_steps >= sum(r.steps for r in run.rows)


def test_the_candidate_bar_is_a_fraction_of_the_way_from_the_threshold_to_the_best_return():
    assert candidate_bar(475.0, (0.0, 500.0), 0.2) == 480.0  # CartPole-v1
    assert candidate_bar(-100.0, (-500.0, 0.0), 0.2) == -80.0  # Acrobot-v1
    assert candidate_bar(-100.0, (-500.0, 0.0), 0.0) == -100.0
    assert candidate_bar(95.0, None, 0.5) == 95.0  # no bounds: the threshold itself
    assert candidate_bar(95.0, (0.0, 90.0), 0.5) == 95.0  # bounds that do not hold it
    assert candidate_bar(None, (0.0, 1.0), 0.5) is None
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError):
            dataclasses.replace(SOLVABLE, candidate_margin=bad)


def test_a_best_is_checked_only_once_its_training_score_clears_the_candidate_bar():
    """Returns in [0, 110], threshold 95: with margin 0.5 every candidate's training score had
    reached 102.5 when its check was queued, and the check still tests 95; with margin 0 the
    first check comes earlier, on a best between the threshold and that bar."""
    queued = []

    class Spy(Trainer):
        def _new_candidate(self):
            found = super()._new_candidate()
            if found is not None:
                queued.append(self.chain.best_return)
            return found

    cfg = dataclasses.replace(SOLVABLE, candidate_margin=0.5)
    t = drive(Spy(cfg, 3, 2, reward_threshold=95.0, return_bounds=(0.0, 110.0)))
    assert t.candidate_bar == 102.5 and t.validated is not None
    assert len(queued) == t.checks_run > 0 and min(queued) >= 102.5
    assert t.validated.check.threshold == 95.0
    queued.clear()
    plain = drive(Spy(dataclasses.replace(cfg, candidate_margin=0.0), 3, 2, 95.0, (0.0, 110.0)))
    assert plain.candidate_bar == 95.0 and 95.0 <= queued[0] < 102.5
    first = plain.validation_rows[0].after_training_episodes
    assert first < t.validation_rows[0].after_training_episodes


GATED = dataclasses.replace(SOLVABLE, candidate_min_episodes=3, candidate_z=1.0)


def test_the_candidate_gate_checks_only_samples_whose_lower_bound_clears_the_threshold():
    """With a gate, every candidate is a held sample with >= 3 training episodes whose lower
    bound mean - z s / sqrt(n) (s^2 pooled over the held samples, by hand) had reached the
    threshold when its check was queued; without one, the first candidate is a 1-episode best."""
    queued = []

    class Spy(Trainer):
        def _new_candidate(self):
            found = super()._new_candidate()
            if found is not None:
                stats = self.chain.sample_stats
                spread = sum(sq - tot * tot / n for _, tot, n, sq in stats.values() if n >= 2)
                dof = sum(n - 1 for _, _, n, _ in stats.values() if n >= 2)
                _, total, n, _ = stats[found[0]]
                queued.append((total / n - math.sqrt(spread / dof) / math.sqrt(n), n))
            return found

    t = drive(Spy(GATED, 3, 2, reward_threshold=95.0))
    assert t.checks_run == len(queued) > 0 and t.validated is not None
    assert all(n >= 3 and lower >= 95.0 for lower, n in queued)
    assert t.validated.found_at <= t.episodes_run
    ungated = dataclasses.replace(
        SOLVABLE, mh=dataclasses.replace(SOLVABLE.mh, best_min_episodes=1)
    )
    plain = drive(Trainer(ungated, 3, 2, 95.0))
    first = plain.validation_rows[0].after_training_episodes
    assert first < t.validation_rows[0].after_training_episodes  # the gate waits for evidence


def test_the_gate_with_z_0_checks_the_best_held_sample_with_enough_episodes():
    cfg = dataclasses.replace(SOLVABLE, candidate_min_episodes=2, candidate_z=0.0)
    t = Trainer(cfg, 3, 2, reward_threshold=95.0)
    while t.checks_run == 0 and not t.done:
        for job in t.next_jobs():
            t.record_result(job.episode_id, fake_return(job), 10)
    cand = t.candidates[0]
    _, total, n, _ = t.chain.sample_stats[cand.proposal_id]
    assert n >= 2 and total / n >= 95.0
    means = [tot / k for _, tot, k, _ in t.chain.sample_stats.values() if k >= 2]
    assert total / n == max(means)
    np.testing.assert_array_equal(cand.theta, t.chain.sample_stats[cand.proposal_id][0])


def test_gate_settings_are_validated():
    for bad in (dict(candidate_min_episodes=0), dict(candidate_z=-1.0)):
        with pytest.raises(ValueError):
            TrainConfig(**bad)
