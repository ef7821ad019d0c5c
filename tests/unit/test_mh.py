"""Acceptance rule (negative and equal returns, both forms), prior, seeding, best tracking."""

import math

import numpy as np
import pytest

from snn_mh_core.mh import MHChain, MHConfig, accept, log_acceptance_ratio, log_prior


def ratio(config, r1, r2, lp1=0.0, lp2=0.0):
    return math.exp(log_acceptance_ratio(config, r1, r2, lp1, lp2)[0])


def test_tempered_ratio_negative_and_equal_returns():
    cfg = MHConfig(acceptance="tempered", temperature=10.0)
    assert ratio(cfg, -110.0, -100.0) == pytest.approx(math.exp(-1.0))  # worse by 10 -> e^-1
    assert ratio(cfg, -90.0, -100.0) == pytest.approx(math.e)  # better -> p > 1
    assert ratio(cfg, -500.0, -500.0) == pytest.approx(1.0)  # equal -> always accepted
    assert ratio(cfg, 30.0, 20.0) == pytest.approx(ratio(cfg, 1030.0, 1020.0))  # shift invariant


def test_shifted_ratio_is_the_papers_ratio_on_shifted_returns():
    paper = MHConfig(acceptance="shifted", reward_shift=0.0)
    assert ratio(paper, 50.0, 200.0) == pytest.approx(0.25)  # R'/R exactly
    acrobot = MHConfig(acceptance="shifted", reward_shift=501.0)
    assert ratio(acrobot, -300.0, -200.0) == pytest.approx(201.0 / 301.0)
    assert ratio(acrobot, -500.0, -500.0) == pytest.approx(1.0)
    # a non-positive shifted likelihood is clamped and reported, never a crash or a NaN
    log_p, clamped = log_acceptance_ratio(paper, -5.0, 10.0, 0.0, 0.0)
    assert clamped and math.isfinite(log_p) and log_p < -600


def test_prior_ratio_enters_the_acceptance():
    cfg = MHConfig(prior_std=2.0, temperature=10.0)
    a, b = np.array([2.0, 0.0]), np.zeros(2)
    assert log_prior(a, 2.0) - log_prior(b, 2.0) == pytest.approx(-0.5)  # -|a|^2 / (2 * 4)
    assert ratio(cfg, 0.0, 0.0, log_prior(a, 2.0), log_prior(b, 2.0)) == pytest.approx(
        math.exp(-0.5)
    )


def test_bernoulli_min_one_p():
    assert accept(0.0, 0.999999)  # p = 1: every u in [0, 1) accepts
    assert accept(5.0, 0.999999)  # p > 1 is capped at 1
    assert accept(math.log(0.3), 0.29) and not accept(math.log(0.3), 0.31)
    assert not accept(-math.inf, 0.0)


def test_config_validation():
    for bad in (
        dict(proposal_std=0),
        dict(prior_std=-1),
        dict(acceptance="raw"),
        dict(temperature=0),
        dict(temperature=float("nan")),
        dict(best="last"),
        dict(best_min_episodes=0),
        dict(reward_shift=float("inf")),
    ):
        with pytest.raises(ValueError):
            MHConfig(**bad)


def run_chain(seed, objective, iterations=200, **cfg):
    chain = MHChain.from_prior(MHConfig(**cfg), 3, seed)
    for _ in range(iterations):
        _, proposal, current = chain.next_iteration()
        chain.complete_iteration([objective(proposal)], [objective(current)])
    return chain


def quadratic(theta):
    return -float(np.sum((theta - 1.5) ** 2)) * 10


def test_same_seed_same_chain_and_different_seed_differs():
    a, b, c = (run_chain(s, quadratic) for s in (7, 7, 8))
    assert [r.accepted for r in a.history] == [r.accepted for r in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)
    assert not np.array_equal(a.theta, c.theta)


def test_chain_climbs_a_smooth_objective():
    chain = run_chain(0, quadratic, iterations=400, temperature=1.0, proposal_std=0.2)
    assert quadratic(chain.theta) > quadratic(chain.theta0) + 10
    assert 0.05 < chain.acceptance_rate < 0.95


def test_current_sample_is_rescored_every_iteration():
    chain = MHChain.from_prior(MHConfig(), 2, 0)
    _, proposal, current = chain.next_iteration()
    np.testing.assert_array_equal(current, chain.theta)
    with pytest.raises(RuntimeError):
        chain.next_iteration()  # must complete before the next proposal
    chain.complete_iteration([1.0], [1.0])
    with pytest.raises(RuntimeError):
        chain.complete_iteration([1.0], [1.0])
    chain.next_iteration()
    with pytest.raises(ValueError):
        chain.complete_iteration([float("nan")], [1.0])


def test_best_proposal_return_is_algorithm_1():
    chain = MHChain.from_prior(MHConfig(best="proposal_return"), 2, 0)
    returns = [(5.0, 1.0), (3.0, 5.0), (5.0, 5.0), (9.0, 5.0)]
    best_ids = []
    for rp, rc in returns:
        pid, proposal, _ = chain.next_iteration()
        chain.complete_iteration([rp], [rc])
        best_ids.append(chain.best_proposal_id)
    assert best_ids == [1, 1, 1, 4]  # strictly greater replaces; ties do not
    assert chain.best_return == 9.0


def test_best_sample_mean_uses_reevaluations():
    chain = MHChain.from_prior(
        MHConfig(best="sample_mean", best_min_episodes=3, temperature=1e-3), 2, 0
    )
    # proposal 1 scores 500 once and is accepted; as the current sample it then scores 100, 100
    chain.next_iteration()
    chain.complete_iteration([500.0], [10.0])
    assert chain.current_proposal_id == 1
    chain.next_iteration()
    chain.complete_iteration([0.0], [100.0])  # rejected, 1 re-scored
    assert chain.best_proposal_id is None  # nobody has 3 episodes yet
    chain.next_iteration()
    chain.complete_iteration([0.0], [100.0])
    assert chain.best_proposal_id == 1 and chain.best_return == pytest.approx(700.0 / 3)


# -- proposal options: independence proposals from the prior, adaptive scale, RAM -----------------
def test_new_option_validation_and_defaults_keep_the_papers_proposal():
    for bad in (
        dict(independence_prob=-0.1),
        dict(independence_prob=1.5),
        dict(adaptation="cma"),
        dict(target_acceptance=0.0),
        dict(target_acceptance=1.0),
        dict(adaptation_exponent=0.5),
        dict(adaptation_exponent=1.1),
    ):
        with pytest.raises(ValueError):
            MHConfig(**bad)
    assert (MHConfig().independence_prob, MHConfig().adaptation) == (
        0.2,
        "none",
    )  # the project default
    cfg = MHConfig(independence_prob=0.0)
    # the paper's kernel: W' = W + N(0, sigma^2 I), then one u -- no extra draws for the options
    chain = MHChain(cfg, np.zeros(3), seed=11)
    rng = np.random.default_rng(11)
    for _ in range(5):
        _, proposal, current = chain.next_iteration()
        np.testing.assert_array_equal(proposal, current + rng.normal(0.0, cfg.proposal_std, 3))
        rec = chain.complete_iteration([1.0], [1.0])
        assert rec.u == rng.uniform()


def test_independence_proposal_is_a_prior_draw_accepted_on_the_likelihood_ratio():
    cfg = MHConfig(independence_prob=1.0, prior_std=2.0, temperature=10.0)
    chain = MHChain(cfg, np.full(4, 50.0), seed=5)  # far from the prior's mass
    rng = np.random.default_rng(5)
    _, proposal, _ = chain.next_iteration()
    assert rng.uniform() < 1.0  # the kernel choice draws one uniform
    np.testing.assert_array_equal(proposal, rng.normal(0.0, 2.0, 4))
    rec = chain.complete_iteration([-20.0], [-10.0])
    assert rec.log_p == pytest.approx(-1.0)  # (R' - R) / T, no prior ratio
    assert chain.independent_proposals == 1
    mixed = run_chain(3, quadratic, iterations=300, independence_prob=0.3)
    assert 40 < mixed.independent_proposals < 140


def test_scale_adaptation_moves_towards_the_target_acceptance():
    grow = MHChain(MHConfig(adaptation="scale", proposal_std=0.3), np.zeros(2), seed=1)
    shrink = MHChain(MHConfig(adaptation="scale", proposal_std=0.3), np.zeros(2), seed=1)
    for _ in range(30):
        grow.next_iteration()
        grow.complete_iteration([0.0], [0.0])  # p = prior ratio ~ 1: acceptance above a*
        shrink.next_iteration()
        shrink.complete_iteration([-1e6], [0.0])  # p ~ 0: acceptance below a*
    assert grow.proposal_scale > 0.3 > shrink.proposal_scale
    # eta_1 = min(1, d * 1^-g) = 1 -> log s_1 = log s_0 + (a_1 - a*) exactly
    one = MHChain(MHConfig(adaptation="scale", proposal_std=0.3), np.zeros(2), seed=1)
    one.next_iteration()
    one.complete_iteration([-1e6], [0.0])
    assert one.proposal_scale == pytest.approx(0.3 * math.exp(-0.234))


def test_ram_adapts_a_cholesky_factor_along_the_proposed_directions():
    chain = MHChain(
        MHConfig(adaptation="ram", proposal_std=0.5, independence_prob=0.0), np.zeros(3), seed=2
    )
    np.testing.assert_array_equal(chain.proposal_chol, 0.5 * np.eye(3))
    _, proposal, current = chain.next_iteration()
    U = np.random.default_rng(2).standard_normal(3)
    np.testing.assert_allclose(proposal, 0.5 * U)
    chain.complete_iteration([-1e6], [0.0])  # a = 0 < a*: shrink along U
    S = chain.proposal_chol
    v = U / np.linalg.norm(U)
    expected = 0.25 * (np.eye(3) - 0.234 * np.outer(v, v))
    np.testing.assert_allclose(S @ S.T, expected, atol=1e-12)
    assert np.allclose(S, np.tril(S))
    climbed = run_chain(
        0, quadratic, iterations=400, temperature=1.0, proposal_std=0.2, adaptation="ram"
    )
    assert quadratic(climbed.theta) > quadratic(climbed.theta0) + 10


# -- per-block prior and step (prior_scales, proposal_scales) ----------------------------------
LAYOUT = {  # three blocks of 2, 3 and 1 values
    "n_params": 6,
    "blocks": [
        {"name": "W_in", "offset": 0, "size": 2, "shape": [2]},
        {"name": "W_out", "offset": 2, "size": 3, "shape": [3]},
        {"name": "mu", "offset": 5, "size": 1, "shape": [1]},
    ],
}


def test_block_scales_resolve_over_the_layout_and_refuse_what_it_lacks():
    from snn_mh_core.mh import BlockScales, parse_block_scales

    cfg = MHConfig(prior_scales=["W_out=0.5"], proposal_scales=("W_in=2", "mu=0.1"))
    assert cfg.prior_scales == ("W_out=0.5",)  # kept as a tuple
    s = BlockScales.of(cfg, LAYOUT)
    np.testing.assert_array_equal(s.prior, [1, 1, 0.5, 0.5, 0.5, 1])
    np.testing.assert_array_equal(s.proposal, [2, 2, 1, 1, 1, 0.1])
    none = BlockScales.of(MHConfig(), None)
    assert none.prior is None and none.proposal is None
    with pytest.raises(ValueError, match="names W_hidden; the policy's layout has the blocks"):
        BlockScales.of(MHConfig(proposal_scales=["W_hidden=0.5"]), LAYOUT)
    for bad in (["W_in"], ["W_in=0"], ["W_in=x"], ["W_in=1", "W_in=2"], ["=1"]):
        with pytest.raises(ValueError, match="proposal_scales must be a list of BLOCK=FACTOR"):
            MHConfig(proposal_scales=bad)
    assert parse_block_scales(["a=1.5"]) == {"a": 1.5}


def test_column_factors_broadcast_over_a_blocks_rows_and_must_fit_its_columns():
    from snn_mh_core.mh import BlockScales, parse_block_scales

    layout = {  # a network's W_in (2 outputs x 4 inputs, row-major as theta) and mu
        "n_params": 10,
        "blocks": [
            {"name": "W_in", "offset": 0, "size": 8, "shape": [2, 4]},
            {"name": "mu", "offset": 8, "size": 2, "shape": [2]},
        ],
    }
    s = BlockScales.of(
        MHConfig(prior_scales=["W_in=1/0.5/1/0.25"], proposal_scales=["mu=3"]), layout
    )
    np.testing.assert_array_equal(s.prior, [1, 0.5, 1, 0.25, 1, 0.5, 1, 0.25, 1, 1])
    np.testing.assert_array_equal(s.proposal, [1] * 8 + [3, 3])
    with pytest.raises(ValueError, match=r"gives W_in 3 factors; the block's shape \[2, 4\] has 4"):
        BlockScales.of(MHConfig(prior_scales=["W_in=1/2/3"]), layout)
    for bad in (["W_in=1/0"], ["W_in=1//2"], ["W_in=1/x"], ["W_in=/1"]):
        with pytest.raises(ValueError, match="prior_scales must be a list of BLOCK=FACTOR"):
            MHConfig(prior_scales=bad)
    assert parse_block_scales(["a=1/0.5"]) == {"a": (1.0, 0.5)}


def test_input_column_factors_train_as_if_those_inputs_came_in_at_that_gain():
    """W_in=1/0.5/1/0.5 on the prior and the step is the chain of input_scale (s, s/2, s, s/2)
    (factors of 2: bit for bit), its theta the other's with those columns halved."""
    from snn_mh_core.config import TrainConfig
    from snn_mh_core.inprocess import train_inprocess
    from snn_mh_core.randomization import parse_randomize
    from snn_mh_core.task_defaults import input_scale_for

    half = ["W_in=1/0.5/1/0.5"]
    budget = {"episodes": 24, "test_episodes": 4}
    cfg = TrainConfig.from_flat({**budget, "prior_scales": half, "proposal_scales": half})
    rig = parse_randomize("rig")
    ours = train_inprocess("CartPole-v1", 5, cfg, randomization=rig)
    s = input_scale_for("CartPole-v1")
    gain = train_inprocess(
        "CartPole-v1",
        5,
        TrainConfig.from_flat(budget),
        input_scale=(s, s / 2, s, s / 2),
        randomization=rig,
    )
    returns = [r.episode_return for r in ours.rows]
    assert returns == [r.episode_return for r in gain.rows] and len(set(returns)) > 1
    theirs = np.array(gain.chosen_best()[1])
    theirs[:8] *= np.tile([1, 0.5, 1, 0.5], 2)
    assert np.array(ours.chosen_best()[1]).tobytes() == theirs.tobytes()


def test_block_scales_scale_the_step_the_prior_and_w0_and_nothing_else():
    from snn_mh_core.mh import BlockScales

    base = MHConfig(independence_prob=0.0)
    scaled = MHConfig(
        independence_prob=0.0, prior_scales=["W_out=0.5"], proposal_scales=["W_in=2", "mu=0.1"]
    )
    plain = MHChain.from_prior(base, 6, seed=3)
    chain = MHChain.from_prior(scaled, 6, seed=3, scales=BlockScales.of(scaled, LAYOUT))
    np.testing.assert_array_equal(chain.theta, plain.theta * [1, 1, 0.5, 0.5, 0.5, 1])  # W_0
    _, p_plain, cur_plain = plain.next_iteration()
    _, p_chain, cur_chain = chain.next_iteration()
    np.testing.assert_allclose(p_chain - cur_chain, (p_plain - cur_plain) * [2, 2, 1, 1, 1, 0.1])
    # the prior of the scaled blocks: N(0, (prior_std * 0.5)^2)
    theta = np.array([1.0, 1, 1, 1, 1, 1])
    assert log_prior(theta, 1.0, chain.scales.prior) == pytest.approx(-0.5 * (3 + 3 * 4))
    # no factors: the chain of before, bit for bit
    same = MHChain.from_prior(base, 6, seed=3, scales=BlockScales.of(base, LAYOUT))
    assert same.theta.tobytes() == MHChain.from_prior(base, 6, seed=3).theta.tobytes()
    # ram starts at S_0 = proposal_std diag(factors); independence draws use the prior's
    ram = MHConfig(adaptation="ram", proposal_scales=["W_out=0.5"])
    r = MHChain.from_prior(ram, 6, seed=1, scales=BlockScales.of(ram, LAYOUT))
    np.testing.assert_allclose(np.diag(r.proposal_chol), 0.6 * np.array([1, 1, 0.5, 0.5, 0.5, 1]))
    ind = MHConfig(independence_prob=1.0, prior_scales=["mu=0.001"])
    i = MHChain.from_prior(ind, 6, seed=2, scales=BlockScales.of(ind, LAYOUT))
    _, proposal, _ = i.next_iteration()
    assert abs(proposal[5]) < 0.01 and np.abs(proposal[:5]).max() > 0.05
