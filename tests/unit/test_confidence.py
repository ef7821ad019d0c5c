"""The test mean's confidence interval (snn_mh_core.confidence): inside the bounds, around the
mean, covering the true mean as often as it says, tighter than Hoeffding's when returns agree."""

import math

import numpy as np

from snn_mh_core.confidence import mean_interval


def test_no_bounds_or_no_returns_give_no_interval():
    assert mean_interval([1.0, 2.0], None) is None
    assert mean_interval([], (0.0, 500.0)) is None


def test_the_interval_holds_the_mean_and_stays_within_the_bounds():
    rng = np.random.default_rng(0)
    for bounds, returns in (
        ((0.0, 500.0), [500.0] * 20),
        ((0.0, 500.0), rng.uniform(300, 500, 50)),
        ((-500.0, 0.0), rng.normal(-85, 20, 100).clip(-500, 0)),
    ):
        low, high = mean_interval(returns, bounds)
        assert bounds[0] <= low <= np.mean(returns) <= high <= bounds[1]


def test_twenty_perfect_episodes_are_tighter_than_hoeffding_but_not_a_point():
    low, high = mean_interval([500.0] * 20, (0.0, 500.0))
    hoeffding = 500.0 * math.sqrt(math.log(2 / 0.05) / (2 * 20))
    assert high == 500.0 and 500.0 - hoeffding < low < 475.0  # 20 episodes cannot prove 475


def test_it_covers_the_true_mean_at_least_as_often_as_it_says():
    rng = np.random.default_rng(7)
    true, misses, trials = 0.8 * 500 + 0.2 * 250, 0, 300
    for _ in range(trials):  # 80 % of the episodes hold, the others fall anywhere
        returns = np.where(rng.uniform(size=20) < 0.8, 500.0, rng.uniform(0, 500, 20))
        low, high = mean_interval(returns, (0.0, 500.0))
        misses += not low <= true <= high
    assert misses / trials <= 0.05
