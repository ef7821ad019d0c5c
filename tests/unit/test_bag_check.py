"""bag_check's count of what a node published, from its /diagnostics reports in time order
(snn_mh_bag.bag_run.published_by), against hand-computed sums: a node's counts start again
with each of its processes, a resumed sampler carries the run's counts on, and bags that
start in the middle of their run count from the first report they hold."""

from snn_mh_bag.bag_run import published_by


def report(requests=None, decisions=None, resumed=None):
    """A sampler's /diagnostics values (strings, as DiagnosticStatus carries them)."""
    values = {"dropped.total": "0"}
    if requests is not None:
        values["published.mh/episode_request"] = str(requests)
    if decisions is not None:
        values["published.mh/decision"] = str(decisions)
    if resumed is not None:
        values["resumed"] = str(resumed)
    return values


def test_one_process_counts_up_to_its_last_report():
    reports = [report(4, 1), report(12, 5), report(20, 9)]
    assert published_by(reports, True) == {"mh/episode_request": 20, "mh/decision": 9}


def test_a_restarted_process_adds_what_the_earlier_one_published():
    # a plant killed at 500 and restarted: its counts start again (first report: nothing yet)
    reports = [{"published.plant/state": "300"}, {"published.plant/state": "500"}, {}]
    reports += [{"published.plant/state": "40"}, {"published.plant/state": "90"}]
    assert published_by(reports, True) == {"plant/state": 500 + 90}


def test_a_resumed_sampler_carries_the_runs_counts_on():
    # killed at 12 requests; resumed from a checkpoint of 10, its own first report empty: the
    # last report (10 + 30) stands for the run, never 12 + 40 (issue #23: false "missing")
    reports = [report(4, 1), report(12, 5), report(), report(18, 8, resumed=1)]
    reports += [report(40, 20, resumed=1)]
    assert published_by(reports, True) == {"mh/episode_request": 40, "mh/decision": 20}
    # resumed twice
    reports += [report(), report(44, 22, resumed=2), report(60, 30, resumed=2)]
    assert published_by(reports, True) == {"mh/episode_request": 60, "mh/decision": 30}


def test_bags_from_the_middle_of_a_run_count_from_the_first_report_they_hold():
    reports = [report(50, 25, resumed=1), report(70, 35, resumed=1)]
    assert published_by(reports, False) == {"mh/episode_request": 20, "mh/decision": 10}
    assert published_by([], False) == {}


def test_a_resumed_runs_later_bag_alone_does_not_count_what_was_carried_over():
    # bag.1 alone (issue #34: "missing 81"): the resumed sampler's first report says nothing
    # yet, then (at once, before any request) the 81 requests its checkpoint carried over
    reports = [report(), report(81, 40, resumed=1), report(90, 44, resumed=1)]
    reports += [report(130, 64, resumed=1)]
    assert published_by(reports, False) == {"mh/episode_request": 49, "mh/decision": 24}
    # all bags together: the last report stands for the whole run, as before
    assert published_by([report(12, 5), *reports], True) == {
        "mh/episode_request": 130,
        "mh/decision": 64,
    }
