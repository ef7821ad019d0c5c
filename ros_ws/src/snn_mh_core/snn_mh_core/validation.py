"""The sequential validation check: does a candidate's mean return reach the threshold?

A check is fed the returns of a candidate's validation episodes, block by block (a batched
plant runs a block at once), and after each block answers PASS, FAIL or None (run the next
block).  It stops a failing candidate as soon as it cannot, or very likely will not, pass,
and passes a good one after as few episodes as the evidence allows.  Pure Python.

Returns r in [low, high] (an episode's bounds, announced by the plant) are rescaled to
x = (r - low) / (high - low) in [0, 1]; the threshold becomes m = (threshold - low) / span.
Two betting capitals (Waudby-Smith & Ramdas 2023, "Estimating means of bounded random
variables by betting"), each a nonnegative supermartingale under its null hypothesis, so by
Ville's inequality the test is valid at any stopping time, block boundaries included:

    pass capital  (null: mean <= m)   K+_n = prod_i (1 + l+_i (x_i - m)),    0 <= l+_i <= c / m
    fail capital  (null: mean >= m)   K-_n = mean over g in G of prod_i (1 - g (x_i - m))

    l+_i = clip((mu_{i-1} - m) / (v_{i-1} + (mu_{i-1} - m)^2), 0, c / m)        (aGRAPA bet)
    mu_{i-1} = (n0 * 1 + sum_{j<i} x_j) / (n0 + i - 1)     running mean, optimistic prior 1
    v_{i-1}  = (n0 * v0 + sum_{j<i} (x_j - mu_{j-1})^2) / (n0 + i - 1)
    G = {1/2, 1/4, 1/8, 1/16} * c / (1 - m)                  fixed fail bets, mixed

    after each block, in this order:
        PASS  if n >= min_episodes and K+_n >= 1 / alpha
        FAIL  if K-_n >= 1 / beta                               (confidently below m)
        FAIL  if K+_n * (1 + c (1 - m) / m)^(max_episodes - n) < 1 / alpha
              (cannot reach 1 / alpha within max_episodes even if every episode returns high)
        FAIL  if n >= futility_episodes and                                     (futility)
                 log K+_n + (max_episodes - n) g(mu_u) < log(1 / alpha)
              (not expected to reach 1 / alpha within max_episodes even if the mean were
              its upper confidence bound mu_u = xbar + z sqrt(s2 / n), z = futility_z):
                  xbar = sum_i x_i / n,  s2 = (n0 v0 + sum_i (x_i - xbar)^2) / (n0 + n - 1)
                  e = mu_u - m,  l = min(e / (s2 + e^2), c / m)          (the bet at mu_u)
                  g = log(1 + l e) - l^2 s2 / (2 (1 + l e)^2)   (E log(1 + l (x - m)), delta
                  g = 0 if e <= 0                                 method, floored at 0)
        else  run min(block, max_episodes - n) more episodes

Error rates, for independent episodes of one candidate with mean return mu:
    P(PASS | mu <= threshold) <= alpha          (any block sizes, any stopping)
    P(FAIL by K- | mu >= threshold) <= beta     (a wrong fail only costs more training)
The futility rule only adds FAIL decisions, so the pass bound alpha holds as it is; its wrong
fails (a good candidate dropped early) are not bounded, only measured (docs/results.md): they
cost training episodes, never a wrong pass.
Passing needs at least n_min = ceil(log(1/alpha) / log(1 + c (1 - m)/m)) episodes even if
every one returns `high` (CartPole, m = 0.95, c = 0.99: 24 at alpha = 0.3).  `alpha` bounds
the error of one check of one candidate; a run checks several candidates, and the measured
precision (docs/results.md: the fraction of passed candidates whose untouched test mean
reaches the threshold) is the figure that matters for the whole procedure.

Without bounds (a plant that does not announce them) the check is a plain fixed-size one:
`max_episodes` episodes, PASS iff their mean >= threshold, with no early decision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from snn_mh_core.params import in_range, param, validate


class Verdict(StrEnum):
    PASS = "pass"
    FAIL = "fail"


@dataclass(frozen=True)
class CheckConfig:
    """How a candidate is validated (every field is also an mh_sampler parameter)."""

    validation_alpha: float = param(
        0.3,
        "pass error bound of one check: P(pass | true mean below the threshold)",
        in_range(0.0, 1.0, lo_open=True, hi_open=True),
    )
    validation_beta: float = param(
        0.1,
        "early-fail error bound of one check: P(fail | true mean at the threshold)",
        in_range(0.0, 1.0, lo_open=True, hi_open=True),
    )
    validation_min_episodes: int = param(
        1, "validation episodes a check runs at least before it may pass", in_range(1, 100000)
    )
    validation_max_episodes: int = param(
        50, "validation episodes a check runs at most", in_range(1, 100000)
    )
    validation_block: int = param(
        2, "validation episodes run at once between two decisions of a check", in_range(1, 100000)
    )
    validation_futility_episodes: int = param(
        4,
        "validation episodes after which a check fails once the pass capital is not expected "
        "to reach 1 / alpha by validation_max_episodes even at the upper confidence bound of "
        "the mean (futility; 0 = never)",
        in_range(0, 100000),
    )
    validation_futility_z: float = param(
        1.0,
        "z of the futility rule's upper confidence bound mean + z * std / sqrt(n)",
        in_range(0.0, 100.0),
    )

    def __post_init__(self):
        validate(self)
        if self.validation_min_episodes > self.validation_max_episodes:
            raise ValueError("validation_min_episodes must be <= validation_max_episodes")


BET_CAP = 0.99  # c: a bet never stakes more than 99 % of the capital
PRIOR_EPISODES = 1.0  # n0
PRIOR_VARIANCE = 0.01  # v0 (in rescaled units)
FAIL_BETS = (0.5, 0.25, 0.125, 0.0625)


def usable_bounds(threshold, bounds) -> tuple[float, float] | None:
    """The return bounds as (low, high) if they hold the threshold strictly inside (what the
    betting test needs), else None: the check is then the fixed-size one."""
    if threshold is None or bounds is None:
        return None
    low, high = float(bounds[0]), float(bounds[1])
    return (low, high) if low < float(threshold) < high else None


class SequentialCheck:
    """One candidate's validation: add() each block's returns, read the verdict."""

    def __init__(self, config: CheckConfig, threshold: float, bounds=None):
        self.config = config
        self.threshold = float(threshold)
        self.bounds = usable_bounds(self.threshold, bounds)
        self.returns: list[float] = []
        self.blocks: list[int] = []  # sizes of the blocks added so far (for a checkpoint)
        self.verdict: Verdict | None = None
        if self.bounds is not None:
            low, high = self.bounds
            self.span = high - low
            self.m = (self.threshold - low) / self.span
            self.log_pass = math.log(1.0 / config.validation_alpha)
            self.log_fail = math.log(1.0 / config.validation_beta)
            self.max_bet = BET_CAP / self.m
            self.log_best_step = math.log1p(self.max_bet * (1.0 - self.m))
            self.fail_bets = [g * BET_CAP / (1.0 - self.m) for g in FAIL_BETS]
            self.log_k_pass = 0.0
            self.log_k_fail = [0.0] * len(FAIL_BETS)
            self.mean_x = 1.0  # optimistic prior: the bet starts by backing a pass
            self.sq_err = PRIOR_VARIANCE * PRIOR_EPISODES
            self.sum_x = 0.0  # of the rescaled returns (futility rule)
            self.sum_x2 = 0.0

    @property
    def n(self) -> int:
        return len(self.returns)

    @property
    def mean(self) -> float:
        return sum(self.returns) / self.n if self.returns else math.nan

    def next_block(self) -> int:
        """Episodes to run next (0 once decided)."""
        if self.verdict is not None:
            return 0
        left = self.config.validation_max_episodes - self.n
        return left if self.bounds is None else min(self.config.validation_block, left)

    def add(self, returns) -> Verdict | None:
        """Add one block of returns (in seed order); the verdict after it, or None."""
        if self.verdict is not None:
            return self.verdict
        block = [float(r) for r in returns][: self.config.validation_max_episodes - self.n]
        self.blocks.append(len(block))
        for r in block:
            if self.bounds is not None:
                self._bet(r)
            self.returns.append(r)
        self.verdict = self._decide()
        return self.verdict

    def _bet(self, r: float):
        x = min(max((r - self.bounds[0]) / self.span, 0.0), 1.0)
        n = self.n
        variance = self.sq_err / (PRIOR_EPISODES + n)
        edge = self.mean_x - self.m
        bet = 0.0 if edge <= 0 else min(edge / (variance + edge * edge), self.max_bet)
        self.log_k_pass += math.log1p(bet * (x - self.m))
        self.log_k_fail = [
            k + math.log1p(-g * (x - self.m)) for k, g in zip(self.log_k_fail, self.fail_bets)
        ]
        self.sq_err += (x - self.mean_x) ** 2
        self.sum_x += x
        self.sum_x2 += x * x
        self.mean_x = (self.mean_x * (PRIOR_EPISODES + n) + x) / (PRIOR_EPISODES + n + 1)

    def _decide(self) -> Verdict | None:
        cfg = self.config
        if self.bounds is None:  # fixed-size check
            if self.n < cfg.validation_max_episodes:
                return None
            return Verdict.PASS if self.mean >= self.threshold else Verdict.FAIL
        if self.n >= cfg.validation_min_episodes and self.log_k_pass >= self.log_pass:
            return Verdict.PASS
        top = max(self.log_k_fail)
        log_k_fail = top + math.log(
            sum(math.exp(k - top) for k in self.log_k_fail) / len(self.log_k_fail)
        )
        if log_k_fail >= self.log_fail:
            return Verdict.FAIL
        left = cfg.validation_max_episodes - self.n
        if self.log_k_pass + left * self.log_best_step < self.log_pass:
            return Verdict.FAIL  # cannot pass any more, even with every episode at `high`
        if self.futile():
            return Verdict.FAIL
        return None

    def futile(self) -> bool:
        """The futility rule: after validation_futility_episodes episodes, the pass capital is
        not expected to reach 1 / alpha by validation_max_episodes even if the mean were its
        upper confidence bound (the growth g per episode of the module docstring)."""
        n, first = self.n, self.config.validation_futility_episodes
        if self.bounds is None or first == 0 or n < first:
            return False
        mean = self.sum_x / n
        spread = max(self.sum_x2 - n * mean * mean, 0.0)  # sum of squared deviations
        s2 = (PRIOR_EPISODES * PRIOR_VARIANCE + spread) / (PRIOR_EPISODES + n - 1)
        edge = mean + self.config.validation_futility_z * math.sqrt(s2 / n) - self.m
        growth = 0.0
        if edge > 0:  # the aGRAPA bet at mu_u, and its expected log gain per episode
            bet = min(edge / (s2 + edge * edge), self.max_bet)
            gain = 1.0 + bet * edge
            growth = max(math.log(gain) - bet * bet * s2 / (2.0 * gain * gain), 0.0)
        left = self.config.validation_max_episodes - n
        return self.log_k_pass + left * growth < self.log_pass

    def min_episodes_to_pass(self) -> int:
        """Fewest episodes that can pass (every return at `high`)."""
        if self.bounds is None:
            return self.config.validation_max_episodes
        return max(
            self.config.validation_min_episodes, math.ceil(self.log_pass / self.log_best_step)
        )
