"""The sampler's episode bookkeeping (snn_mh_contract.dispatch), without ROS: who runs what under
which attempt, and which results count.  The same rules run in the node; the integration tests
(test_workers, test_faults, test_bad_input) drive them through real processes."""

import numpy as np
import pytest

from snn_mh_contract import contract as c
from snn_mh_contract.dispatch import DROP_REASONS, EpisodeLedger, Verdict, timeout_line
from snn_mh_contract.workers import PeerWatch
from snn_mh_core.trainer import EpisodeJob

USE, ABORTED = Verdict.USE, Verdict.ABORTED


def jobs(n, start=1):
    return [
        EpisodeJob(
            start + i, proposal_id=7, role="proposal", seed=100 + i, theta=np.zeros(3), iteration=4
        )
        for i in range(n)
    ]


def result(job, attempt=0, status="completed", **override):
    fields = dict(
        episode_id=job.episode_id,
        attempt=attempt,
        proposal_id=job.proposal_id,
        role=job.role,
        seed=job.seed,
        status=status,
        episode_return=12.0,
        steps=12,
        reason="" if status == "completed" else "action_timeout",
    )
    fields.update(override)
    return c.EpisodeResult(**fields)


def test_workers_are_filled_most_room_first_up_to_capacity():
    ledger = EpisodeLedger()
    ledger.queue(jobs(7))
    sent = ledger.assign({"/w0": 2, "/w1": 4})
    assert sent == [1, 2, 3, 4, 5, 6]  # 6 places for 7 episodes
    where = {e: ledger.in_flight[e].worker for e in sent}
    assert sorted(where.values()).count("/w1") == 4 and sorted(where.values()).count("/w0") == 2
    assert where[1] == "/w1" and where[2] == "/w1"  # /w1 had most room until it had 2 left
    assert [j.episode_id for j in ledger.queued] == [7] and not ledger.idle
    assert ledger.assign({"/w0": 2, "/w1": 4}) == []  # full: nothing more goes out


def test_a_lost_workers_episodes_move_under_the_next_attempt_and_its_late_results_are_stale():
    ledger = EpisodeLedger()
    batch = jobs(3)
    ledger.queue(batch)
    ledger.assign({"/w0": 3})
    moved = ledger.release_worker("/w0")
    assert moved == [1, 2, 3] and all(ledger.in_flight[e].attempt == 1 for e in moved)
    assert ledger.assign({"/w1": 2}) == [1, 2]  # the ones that lost their worker go first
    assert ledger.judge(result(batch[0]), "/w0")[0] == "stale_attempt"  # the old attempt
    assert (
        ledger.judge(result(batch[0], attempt=1), "/w0")[0] == "stale_attempt"
    )  # not its worker now
    assert ledger.judge(result(batch[0], attempt=1), "/w1") == (USE, "")
    ledger.complete(1)
    assert ledger.judge(result(batch[0], attempt=1), "/w1")[0] == "duplicate_result"  # never twice
    assert ledger.assign({"/w1": 2}) == [3]


def test_results_that_do_not_match_the_request_are_dropped_with_their_reason():
    ledger = EpisodeLedger()
    job = jobs(1)[0]
    ledger.queue([job])
    ledger.assign({"": 1})
    assert ledger.judge(result(jobs(1, 99)[0]), "")[0] == "unknown_episode"
    for wrong in ({"seed": 5}, {"role": "current"}, {"proposal_id": 8}):
        verdict, why = ledger.judge(result(job, **wrong), "")
        assert verdict == "mismatched_result" and f"episode {job.episode_id}" in why
    assert ledger.judge(result(job), "", worker_in_conflict=True)[0] == "graph_conflict"
    assert set(DROP_REASONS) >= {
        "unknown_episode",
        "mismatched_result",
        "graph_conflict",
        "stale_attempt",
    }


def test_an_aborted_attempt_is_retried_and_only_the_retry_counts():
    ledger = EpisodeLedger()
    job = jobs(1)[0]
    ledger.queue([job])
    ledger.assign({"": 1})
    verdict, why = ledger.judge(result(job, status="aborted"), "")
    assert verdict == ABORTED and "action_timeout" in why
    assert ledger.retry(job.episode_id) == 1
    assert (
        ledger.judge(result(job, status="completed"), "")[0] == "stale_attempt"
    )  # the aborted run's
    assert ledger.judge(result(job, attempt=1), "") == (USE, "")
    assert ledger.complete(job.episode_id) is job and ledger.idle


def test_episodes_run_during_a_graph_conflict_are_rerun_after_it():
    ledger = EpisodeLedger()
    batch = jobs(2)
    ledger.queue(batch)
    ledger.assign({"/w0": 1, "/w1": 1})
    on_w0 = ledger.on_worker("/w0")
    ledger.taint_worker("/w0")
    assert ledger.judge(result(batch[on_w0[0] - 1]), "/w0")[0] == "graph_conflict"
    assert ledger.retry_tainted("/w1") == []  # the other worker was not affected
    assert ledger.retry_tainted("/w0") == on_w0
    ledger.sent(on_w0[0], now=5.0)  # re-sent: clean again, new attempt
    assert ledger.judge(result(batch[on_w0[0] - 1], attempt=1), "/w0") == (USE, "")


def test_an_episode_re_sent_during_a_conflict_is_still_rerun_after_it():
    """A restarted plant announces itself while its killed predecessor is still in the graph:
    whatever was sent meanwhile and answered during the conflict is re-run once it is over
    (it used to wait for episode_timeout_s)."""
    ledger = EpisodeLedger()
    batch = jobs(1)
    ledger.queue(batch)
    ledger.assign({"/w0": 1})
    (episode,) = ledger.on_worker("/w0")
    ledger.taint_worker("/w0")
    ledger.sent(episode, now=1.0)  # re-sent during the conflict: the taint is cleared ...
    verdict, _ = ledger.judge(result(batch[0]), "/w0", worker_in_conflict=True)
    assert verdict == "graph_conflict"  # ... but its answer came during the conflict
    assert ledger.retry_tainted("/w0") == [episode]
    assert ledger.in_flight[episode].attempt == 1


def test_overdue_episodes_are_those_sent_longer_ago_than_the_timeout():
    ledger = EpisodeLedger()
    ledger.queue(jobs(3))
    for e in ledger.assign({"/w0": 3}):
        ledger.sent(e, now=10.0 + e)  # sent at 11, 12, 13
    assert ledger.overdue(now=72.5, timeout_s=60.0) == [1, 2]
    ledger.release(1)  # waiting for a worker: not overdue
    assert ledger.overdue(now=72.5, timeout_s=60.0) == [2]
    with pytest.raises(KeyError):
        ledger.release(99)


def test_a_worker_that_let_an_episode_time_out_gets_no_new_work_until_it_answers():
    ledger = EpisodeLedger()
    batch = jobs(6)
    ledger.queue(batch[:2])
    assert ledger.assign({"/w0": 1, "/w1": 1}) == [1, 2]
    silent = ledger.in_flight[1].worker
    other = "/w0" if silent == "/w1" else "/w1"
    ledger.release(1, timed_out=True)  # no result from it in time
    ledger.queue(batch[2:4])
    capacity = {"/w0": 3, "/w1": 3}
    sent = ledger.assign(capacity)
    assert sent == [1, 3] and {ledger.in_flight[e].worker for e in sent} == {other}
    # a late (stale) result shows it is answering again: it gets work once more
    assert ledger.judge(result(batch[0]), silent)[0] == "stale_attempt"
    assert ledger.assign(capacity) == [4] and ledger.in_flight[4].worker == silent
    # with only silent workers left, they are used anyway
    ledger.release(4, timed_out=True)
    assert ledger.assign({silent: 3}) == [4]


def test_a_time_out_is_one_occurrence_per_worker_naming_its_episodes():
    ledger = EpisodeLedger()
    ledger.queue(jobs(6))
    for e in ledger.assign({"/w0": 5, "/w1": 1}):
        ledger.sent(e, now=10.0)
    late = ledger.overdue_by_worker(now=80.0, timeout_s=60.0)
    assert sorted(late) == ["/w0", "/w1"] and sum(map(len, late.values())) == 6
    assert sorted(late["/w0"]) == late["/w0"] and len(late["/w0"]) == 5
    # the one worker of a graph: its episodes stay on it and are sent again
    assert ledger.time_out("/w0", late["/w0"], move=False) is True  # a new occurrence
    f = ledger.in_flight[late["/w0"][0]]
    assert (f.worker, f.attempt, f.timeouts) == ("/w0", 0, 1)
    line = timeout_line(
        "worker /w0 (gym_bridge)",
        [(e, ledger.in_flight[e]) for e in late["/w0"]],
        60.0,
        move=False,
        newly=True,
    )
    first = late["/w0"][0]
    assert line.startswith(f"worker /w0 (gym_bridge): no result for 5 episodes: {first} (proposal")
    assert f"seed {f.job.seed}, attempt 0)" in line and "and 2 more after 60 s" in line
    assert line.endswith("for each, requesting it again -- is its plant or policy hung?")
    for e in late["/w0"]:
        ledger.sent(e, now=80.0)  # sent again: the same occurrence if it stays silent
    again = ledger.overdue_by_worker(now=141.0, timeout_s=60.0)["/w0"]
    assert ledger.time_out("/w0", again, move=False) is False
    line = timeout_line(
        "worker /w0", [(e, ledger.in_flight[e]) for e in again[:1]], 60.0, move=False, newly=False
    )
    assert line == (
        f"worker /w0: no result for episode {first} (proposal, seed {f.job.seed}, attempt 0) "
        f"after 60 s (2nd time-out in a row); requesting it again"
    )
    # another worker is ready: the silent one's episode moves under the next attempt
    (lone,) = late["/w1"]
    assert ledger.time_out("/w1", [lone], move=True) is True
    g = ledger.in_flight[lone]
    assert (g.worker, g.attempt, g.timeouts) == (None, 1, 1)
    line = timeout_line("worker /w1", [(lone, g)], 60.0, move=True, newly=True)
    assert f"episode {lone} (proposal, seed {g.job.seed}, attempt 0)" in line  # the one that hung
    assert "; running it on another worker (and no new episodes for it until it answers)" in line
    # any result from a silent worker ends the occurrence, once
    assert ledger.heard_from("/w0") is True and ledger.heard_from("/w0") is False


def test_a_forged_run_under_an_outstanding_attempt_is_rerun_under_the_next_one():
    """A mismatched result for the outstanding (episode, attempt) from its own worker: that
    plant ran someone else's request under these ids and caches it, so only a new attempt
    gets the episode run as asked."""
    ledger = EpisodeLedger()
    job = jobs(1)[0]
    ledger.queue([job])
    ledger.assign({"/w0": 1})
    forged = result(job, proposal_id=1)
    assert ledger.judge(forged, "/w0")[0] == "mismatched_result"
    assert ledger.ran_forged(forged, "/w0")
    assert not ledger.ran_forged(forged, "/w1")  # not the worker it runs on
    assert not ledger.ran_forged(result(job, attempt=1, proposal_id=1), "/w0")  # not its attempt
    assert ledger.retry(job.episode_id) == 1
    assert not ledger.ran_forged(forged, "/w0")  # the old attempt's: stale now
    assert ledger.judge(result(job, attempt=1), "/w0") == (USE, "")


def test_request_conflicts_a_node_counted_before_its_first_report_are_not_lost():
    """A node's first report is its baseline only if no request was sent to its worker yet;
    after that, a first report's request_conflict drops may be this run's."""
    peers = PeerWatch()
    report = {"dropped.request_conflict": "2", "requests_dropped": "2", "steps": "10"}
    assert peers.report("/w0", "plant", "/w0/gym_bridge", report, 0.0) == 0  # before any request
    peers.first_request("/w1")
    assert peers.report("/w1", "policy", "/w1/snn_policy", report, 0.0) == 2
    report = dict(report, **{"dropped.request_conflict": "3", "requests_dropped": "3"})
    assert peers.report("/w1", "policy", "/w1/snn_policy", report, 1.0) == 1
