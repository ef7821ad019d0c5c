"""The sequential validation check (snn_mh_core.validation): its futility rule."""

import math

import numpy as np
import pytest

from snn_mh_core.validation import CheckConfig, SequentialCheck, Verdict

ACROBOT = (-100.0, (-500.0, 0.0))  # threshold, return bounds
PLAIN = CheckConfig(validation_futility_episodes=0)  # the check without the futility rule


def run_check(config, returns, block=2):
    """Feed `returns` block by block until a verdict; (check, verdict or None)."""
    check = SequentialCheck(config, *ACROBOT)
    for i in range(0, len(returns), block):
        verdict = check.add(returns[i : i + block])
        if verdict is not None:
            return check, verdict
    return check, None


def futility_by_hand(returns, z, alpha=0.3, max_episodes=50, log_k_pass=0.0):
    """The module docstring's rule written out: log K+ + left * g(mu_u) < log(1 / alpha)."""
    m = (ACROBOT[0] + 500.0) / 500.0
    x = (np.asarray(returns) + 500.0) / 500.0
    n = x.size
    s2 = (0.01 + np.sum((x - x.mean()) ** 2)) / n  # (n0 v0 + sum (x - xbar)^2) / (n0 + n - 1)
    edge = x.mean() + z * math.sqrt(s2 / n) - m
    growth = 0.0
    if edge > 0:
        bet = min(edge / (s2 + edge**2), 0.99 / m)
        growth = max(math.log1p(bet * edge) - bet**2 * s2 / (2 * (1 + bet * edge) ** 2), 0.0)
    return log_k_pass + (max_episodes - n) * growth < math.log(1 / alpha)


def test_futility_fails_a_hopeless_candidate_at_its_first_decision():
    hopeless = [-150.0, -170.0, -140.0, -160.0] * 10
    plain, verdict = run_check(PLAIN, hopeless)
    assert verdict == Verdict.FAIL and plain.n > 10  # K- alone needs many episodes
    fut, verdict = run_check(CheckConfig(validation_futility_episodes=4), hopeless)
    assert verdict == Verdict.FAIL and fut.n == 4
    # even the upper confidence bound is below m = 0.8: no growth expected, so futile
    assert futility_by_hand(hopeless[:4], z=1.0) and fut.futile()


def test_futility_bound_matches_the_rule_by_hand():
    """A candidate just above the threshold (-95) passes too slowly to make it within 50
    episodes: futility drops it long before the plain check ends, at the first block where the
    rule written out by hand says so."""
    cfg = CheckConfig(validation_futility_episodes=4, validation_futility_z=2.0)
    rng = np.random.default_rng(1)
    slow = list(np.clip(rng.normal(-95.0, 25.0, 50), -500.0, 0.0))
    plain, _ = run_check(PLAIN, slow)
    fut, verdict = run_check(cfg, slow)
    assert verdict == Verdict.FAIL and fut.n < plain.n / 2
    assert futility_by_hand(slow[: fut.n], z=2.0, log_k_pass=fut.log_k_pass)
    # before the deciding block the rule did not fire (same pass capital as the plain check)
    earlier, _ = run_check(PLAIN, slow[: fut.n - 2])
    assert fut.n - 2 < 4 or not futility_by_hand(
        slow[: fut.n - 2], z=2.0, log_k_pass=earlier.log_k_pass
    )


def test_no_early_fail_while_the_candidate_can_still_pass():
    """A good candidate is decided exactly as without the rule; one just below the threshold
    may be failed earlier, never passed where the plain check would not pass it."""
    cfg = CheckConfig(validation_futility_episodes=2, validation_futility_z=1.0)
    good = [-60.0, -70.0, -65.0, -75.0, -62.0, -68.0] * 8
    with_rule, verdict = run_check(cfg, good)
    without, plain_verdict = run_check(PLAIN, good)
    assert verdict == plain_verdict == Verdict.PASS and with_rule.n == without.n
    rng = np.random.default_rng(1)
    better = list(np.clip(rng.normal(-70.0, 25.0, 50), -500.0, 0.0))
    a, va = run_check(
        CheckConfig(validation_futility_episodes=4, validation_futility_z=2.0), better
    )
    b, vb = run_check(PLAIN, better)
    assert va == vb == Verdict.PASS and a.n == b.n
    for seed in range(20):
        rng = np.random.default_rng(seed)
        near = list(np.clip(rng.normal(-105.0, 30.0, 50), -500.0, 0.0))
        a, va = run_check(cfg, near)
        b, vb = run_check(PLAIN, near)
        assert va != Verdict.PASS or vb == Verdict.PASS
        assert a.n <= b.n


def test_futility_waits_for_its_episodes_and_is_validated():
    cfg = CheckConfig(validation_futility_episodes=6)
    check, verdict = run_check(cfg, [-130.0] * 4)  # hopeless, but only 4 episodes in
    assert verdict is None and not check.futile()
    assert check.add([-130.0, -130.0]) == Verdict.FAIL and check.n == 6
    assert run_check(PLAIN, [-130.0] * 6)[1] is None  # the plain check was still undecided
    unbounded = SequentialCheck(cfg, -100.0, None)  # fixed-size check: no early decision
    assert unbounded.add([-400.0] * 6) is None and not unbounded.futile()
    for bad in (dict(validation_futility_episodes=-1), dict(validation_futility_z=-0.5)):
        with pytest.raises(ValueError):
            CheckConfig(**bad)
