"""The sampler's progress figures (mh_sampler.progress), without ROS: counts that move within a
generation and equal the chain set's own at its end, the phases, the rate, the test ETA, the
report cadence (2 s <= gap <= 10 s) and the mh/progress JSON."""

import json
import random

import pytest
from tests_support import fake_return

from mh_sampler import progress as pr
from mh_sampler.progress import Phase, ProgressTracker
from snn_mh_contract import contract as c
from snn_mh_core import checkpoint
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import MHConfig

# fake_return reaches 95 once theta is near 0.5: the run trains, validates, passes, tests
SOLVABLE = TrainConfig(
    episodes=400,
    test_episodes=7,
    chains=2,
    stop_when_solved=True,
    mh=MHConfig(proposal_std=0.2, temperature=1.0, best_min_episodes=2),
)


def run_with_tracker(chains, tracker, clock, step_s=0.5, until=None):
    """Drive the chain set as the sampler node does (one result every step_s); after each
    generation check the tracker against the chain set.  Returns the snapshots taken."""
    snaps = []
    while not chains.done and (until is None or not until(chains)):
        jobs = chains.next_jobs()
        tracker.observe(chains, clock[0])
        for n, job in enumerate(jobs, 1):
            before = tracker.snapshot(chains, clock[0], len(jobs) - n + 1)
            clock[0] += step_s
            assert chains.record_result(job.episode_id, fake_return(job), 10)
            tracker.record(job.role, clock[0], 10)
            after = tracker.snapshot(chains, clock[0], len(jobs) - n)
            moved = (after.plant_episodes + after.test_episodes) - (
                before.plant_episodes + before.test_episodes
            )
            assert moved == 1  # every result counts at once, not only at the generation's end
            snaps.append(after)
        # a generation's end: the tracker's counts are the chain set's, its steps too
        assert (tracker.training, tracker.validation) == (
            chains.episodes_run,
            chains.validation_run,
        )
        assert tracker.steps == chains.plant_steps()["total"]
    return snaps


def test_counts_phases_and_figures_follow_the_chain_set():
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    clock = [100.0]
    tracker = ProgressTracker(chains, clock[0])
    snaps = run_with_tracker(chains, tracker, clock)
    phases = [s.phase for s in snaps]
    # training, then a check (between iterations), then the test, then done, in this order
    firsts = [phases.index(p) for p in (Phase.TRAINING, Phase.VALIDATION, Phase.TEST, Phase.DONE)]
    assert firsts == sorted(firsts)
    assert phases[-1] == Phase.DONE and phases.count(Phase.DONE) == 1
    last = snaps[-1]
    assert (last.training_episodes, last.validation_episodes) == (
        chains.episodes_run,
        chains.validation_run,
    )
    assert last.plant_episodes == last.training_episodes + last.validation_episodes
    assert last.test_episodes == last.test_budget == 7 and last.budget == 400
    assert last.validated and last.checks == chains.checks_run >= 1
    assert last.iterations == chains.iterations and last.acceptance_rate == chains.acceptance_rate
    assert last.best_score == pytest.approx(chains.best_chain.best_return)
    assert last.elapsed_s == pytest.approx(clock[0] - 100.0) and last.since_result_s == 0.0
    assert last.episodes_per_s == pytest.approx(2.0)  # one result every 0.5 s
    # no ETA outside the test; in it: remaining test episodes at the test's pace (0.5 s each)
    assert all(s.eta_s is None for s in snaps if s.phase != Phase.TEST)
    in_test = [s for s in snaps if s.phase == Phase.TEST]
    assert [s.eta_s for s in in_test] == pytest.approx(
        [0.5 * (7 - s.test_episodes) for s in in_test]
    )


def test_a_resumed_run_counts_on_from_its_checkpointed_chain_set(tmp_path):
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    clock = [0.0]
    run_with_tracker(chains, ProgressTracker(chains, 0.0), clock, until=lambda c: c.iterations >= 6)
    checkpoint.save(tmp_path / "checkpoint.json", chains)  # killed here, then restarted:
    chains = checkpoint.load(tmp_path / "checkpoint.json", SOLVABLE, 3, 2)
    resumed = ProgressTracker(chains, clock[0])  # what the restarted sampler starts from
    assert (resumed.training, resumed.validation) == (chains.episodes_run, chains.validation_run)
    assert resumed.training > 0
    snaps = run_with_tracker(chains, resumed, clock)
    assert snaps[-1].phase == Phase.DONE and snaps[-1].training_episodes == chains.episodes_run


def test_the_rate_is_over_the_recent_window():
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    tracker = ProgressTracker(chains, 0.0)
    assert tracker.snapshot(chains, 0.0, 0).episodes_per_s == 0.0
    for t in range(1, 11):  # 10 results in the first 10 s: 1 / s
        tracker.record("proposal", float(t))
    assert tracker.episodes_per_s(10.0) == pytest.approx(1.0)
    # then nothing: the window empties and the line says how long nothing came
    assert tracker.episodes_per_s(10.0 + pr.RATE_WINDOW_S + 1) == 0.0
    hung = tracker.snapshot(chains, 10.0 + 25.0, in_flight=2)
    assert hung.since_result_s == 25.0
    assert "no result for 25 s (2 episode(s) in flight)" in hung.line()
    assert "no result" not in tracker.snapshot(chains, 12.0, in_flight=2).line()


def test_reports_come_at_most_every_2_s_and_at_least_every_10_s():
    """The node's timer ticks every 0.25 s; whatever changes when, the gaps stay in bounds, a
    notable change is reported as soon as MIN_PERIOD_S allows, and nothing is early."""
    rng = random.Random(3)
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    tracker = ProgressTracker(chains, 0.0)
    reports, pending_since = [0.0], None
    now = 0.0
    while now < 300.0:
        now += 0.25
        if rng.random() < 0.05:  # a new best, a check started, ... at random moments
            chains.trainers[0].chain.best_return = rng.uniform(0, 500)
            pending_since = pending_since or now
        p = tracker.snapshot(chains, now, 0)
        if tracker.due(p, now):
            tracker.mark(p, now)
            reports.append(now)
            pending_since = None
        assert pending_since is None or now - max(reports[-1], pending_since) < pr.MIN_PERIOD_S
    gaps = [b - a for a, b in zip(reports, reports[1:], strict=False)]
    assert min(gaps) >= pr.MIN_PERIOD_S and max(gaps) <= pr.MAX_PERIOD_S
    assert pr.PERIOD_S in gaps and any(g < pr.PERIOD_S for g in gaps)  # both kinds happened


def test_plant_time_is_every_step_so_far_times_the_control_period(tmp_path):
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    clock = [0.0]
    run_with_tracker(
        chains, ProgressTracker(chains, 0.0, 0.02), clock, until=lambda c: c.iterations >= 3
    )
    checkpoint.save(tmp_path / "checkpoint.json", chains)  # a resumed run counts on
    chains = checkpoint.load(tmp_path / "checkpoint.json", SOLVABLE, 3, 2)
    tracker = ProgressTracker(chains, clock[0], 0.02)
    before = chains.plant_steps()["total"]
    assert before > 0 and tracker.snapshot(chains, clock[0], 0).plant_time_s == pytest.approx(
        before * 0.02
    )
    snaps = run_with_tracker(chains, tracker, clock)
    last = snaps[-1]
    assert last.plant_time_s == pytest.approx(chains.plant_steps()["total"] * 0.02)
    assert [s.plant_time_s for s in snaps] == sorted(s.plant_time_s for s in snaps)
    assert f"{last.plant_time_s:.0f} s of plant time" in last.line()
    assert ProgressTracker(chains, 0.0).snapshot(chains, 0.0, 0).plant_time_s is None


def test_the_message_is_one_json_object_and_the_line_names_the_figures():
    chains = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    clock = [0.0]
    tracker = ProgressTracker(chains, 0.0)
    run_with_tracker(chains, tracker, clock, until=lambda c: c.checks_passed > 0)
    assert len(chains.next_jobs()) == 7  # the check passed: the test batch goes out
    tracker.observe(chains, clock[0])
    clock[0] += 3.0
    tracker.record("test", clock[0])
    p = tracker.snapshot(chains, clock[0], in_flight=6, run_id="abc")
    msg = c.encode_json(p.to_json())
    back = c.decode_json(msg)
    assert back == json.loads(msg.data) and back["run_id"] == "abc"
    assert back["phase"] == "test" and back["test_episodes"] == 1 and back["test_budget"] == 7
    assert back["eta_s"] == pytest.approx(18.0)  # 6 left at 3 s each
    assert set(back) == {
        "run_id",
        "phase",
        "training_episodes",
        "validation_episodes",
        "plant_episodes",
        "budget",
        "test_episodes",
        "test_budget",
        "iterations",
        "acceptance_rate",
        "best_score",
        "checks",
        "validated",
        "in_flight",
        "episodes_per_s",
        "elapsed_s",
        "since_result_s",
        "eta_s",
        "plant_time_s",
    }
    assert back["plant_time_s"] is None  # the plant announced no control period
    line = p.line()
    assert line.startswith("progress: test | ")
    for part in (
        f"{p.plant_episodes}/400 episodes",
        f"({p.training_episodes} training + {p.validation_episodes} validation",
        "validated",
        "test 1/7",
        f"best {p.best_score:.1f}",
        f"acceptance {p.acceptance_rate:.2f} over {p.iterations} iterations",
        "episodes/s",
        "s elapsed",
        "ETA 18 s",
    ):
        assert part in line, part
    # before any iteration: no best yet (JSON null, not NaN)
    fresh = ChainSet(SOLVABLE, 3, 2, reward_threshold=95.0)
    start = ProgressTracker(fresh, 0.0).snapshot(fresh, 1.0, 0)
    assert start.phase == Phase.TRAINING and start.best_score is None
    assert c.decode_json(c.encode_json(start.to_json()))["best_score"] is None
    assert "best none yet" in start.line()
