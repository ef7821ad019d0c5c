"""A confidence interval for the mean return of a fixed number of episodes, from the return
bounds a plant announces (plant/info `return_bounds`), with no assumption on the shape of the
distribution.  Plain numpy; the run folder reports it beside the test mean.

Returns r in [low, high] are rescaled to x = (r - low) / (high - low) in [0, 1].  The interval is
the hedged betting confidence set of Waudby-Smith & Ramdas (2023, "Estimating means of bounded
random variables by betting", Theorem 3, predictable plug-in bets), evaluated on a grid of
candidate means m:

    K+_n(m) = prod_i (1 + l+_i (x_i - m)),     K-_n(m) = prod_i (1 - l-_i (x_i - m))
    K_n(m)  = max(K+_n(m), K-_n(m)) / 2                      (theta = 1/2)
    CI      = { m : K_n(m) < 1 / delta }                      (coverage >= 1 - delta)

    l_i     = sqrt(2 log(2 / delta) / (v_{i-1} i log(1 + i)))          (predictable plug-in)
    l+_i    = min(l_i, c / m),   l-_i = min(l_i, c / (1 - m)),   c = 3/4
    mu_i    = (1/2 + sum_{j<=i} x_j) / (i + 1)
    v_i     = (1/4 + sum_{j<=i} (x_j - mu_j)^2) / (i + 1)

It holds for every n (it is even valid at a stopping time), is never wider than the bounds, and
is much tighter than Hoeffding's when the returns vary little -- the usual case of a controller
that holds (every CartPole episode at 500).  The episodes are taken in their seed order.
"""

from __future__ import annotations

import math

import numpy as np

LEVEL = 0.95  # the reported interval's coverage
GRID = 2001  # candidate means between the bounds
BET_CAP = 0.75  # c (one of the two caps the paper recommends)


def mean_interval(returns, bounds, level: float = LEVEL) -> tuple[float, float] | None:
    """(low, high) of the mean return at `level` coverage, or None without bounds or returns."""
    if bounds is None or len(returns) == 0:
        return None
    low, high = float(bounds[0]), float(bounds[1])
    if not high > low:
        return None
    x = np.clip((np.asarray(returns, dtype=np.float64) - low) / (high - low), 0.0, 1.0)
    delta = 1.0 - level
    n = x.size
    i = np.arange(1, n + 1)
    mu = (0.5 + np.cumsum(x)) / (i + 1)
    v = (0.25 + np.cumsum((x - mu) ** 2)) / (i + 1)
    v_before = np.concatenate([[0.25], v[:-1]])  # predictable: from the episodes before i
    bet = np.sqrt(2.0 * math.log(2.0 / delta) / (v_before * i * np.log1p(i)))
    m = np.linspace(0.0, 1.0, GRID)[:, None]  # (GRID, 1)
    with np.errstate(divide="ignore"):
        up = np.minimum(bet, BET_CAP / m)
        down = np.minimum(bet, BET_CAP / (1.0 - m))
    log_up = np.log1p(up * (x - m)).sum(axis=1)
    log_down = np.log1p(-down * (x - m)).sum(axis=1)
    capital = np.maximum(log_up, log_down) - math.log(2.0)
    inside = np.flatnonzero(capital < math.log(1.0 / delta))
    if inside.size == 0:  # (cannot happen: the true mean is in the set with prob. >= level)
        mean = float(x.mean())
        return low + mean * (high - low), low + mean * (high - low)
    lo_m, hi_m = m[inside[0], 0], m[inside[-1], 0]
    return low + lo_m * (high - low), low + hi_m * (high - low)


def describe(level: float = LEVEL) -> str:
    return (
        f"{level:.0%} betting confidence interval of the mean from the announced return bounds "
        "(Waudby-Smith & Ramdas 2023, hedged capital, predictable plug-in bets)"
    )


def test_interval(returns, return_bounds) -> dict | None:
    """The test mean's confidence interval as summary.json and evaluation.json record it, from
    the announced return bounds; None without bounds or test episodes."""
    interval = mean_interval(returns, return_bounds)
    if interval is None:
        return None
    return {"level": LEVEL, "low": interval[0], "high": interval[1], "rule": describe()}
