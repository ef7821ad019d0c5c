"""Reward-driven Metropolis-Hastings (paper, Algorithm 1), as a plain numpy ask/tell object.

No ROS and no environment in here: `next_iteration()` hands out the two parameter vectors
to score (the proposal W' and the current sample W_{n-1}, re-evaluated every iteration),
`complete_iteration()` takes their episode returns and applies the acceptance rule.

Parameters are an unconstrained vector theta (the policy maps it to its constrained form).

    proposal      W' ~ N(W_{n-1}, proposal_std^2 I)                       (Q, symmetric)
    prior         P(W) = N(W; 0, prior_std^2 I)
    acceptance    u ~ U(0,1);  accept iff u < min(1, p)

Two likelihood ratios p are offered:

    "tempered" (default)  p = exp((R' - R) / T) · P(W') / P(W)
        Defined for any sign of the returns and invariant to adding a constant to every
        reward; T (in return units) sets how sharply better returns are preferred.
    "shifted"             p = ((R' + c) / (R + c)) · P(W') / P(W)
        The paper's ratio L1/L2 = R(W')/R(W_{n-1}) on returns shifted by c so that they are
        positive.  With c = 0 this is exactly the paper (valid when returns are > 0, e.g.
        CartPole).  For Acrobot (-1 per step, return in [-500, 0]) c = 501 makes every
        likelihood >= 1.  A shifted return <= 0 is clamped to a tiny positive value and
        counted in `clamped_likelihoods`.

Best tracking ("best" config):
    "proposal_return"  Algorithm 1: if R(W') > R_best the proposal becomes the best.  (The
        listing writes W_best <- W_n; we keep W', the parameters that actually earned R(W')
        -- the two coincide whenever the proposal is accepted.)  On CartPole many proposals
        reach the 500 cap on their single episode, and the first one keeps the title.
    "sample_mean" (default)  every sample the chain has held is scored by the mean of all
        episodes it was run on: its own proposal episodes plus every re-evaluation while it
        was the current sample (Algorithm 1 re-runs W_{n-1} each iteration anyway).  Among
        samples with >= best_min_episodes episodes the highest mean wins, more episodes
        breaking ties.  This uses only training episodes -- no held-out data.

Proposal options (all off by default, which is the proposal above):

    independence_prob = p_ind   with probability p_ind the proposal is instead an independent
        draw from the prior, W' ~ P(W).  That kernel is accepted with the likelihood ratio
        alone (its proposal density cancels the prior ratio: p = L1/L2, e.g. exp((R' - R)/T)).
        Choosing the kernel before drawing, independently of the state, keeps the chain a
        mixture of two Metropolis-Hastings kernels with the same target.  One extra uniform
        draw per iteration decides the kernel.
    adaptation = "scale"    the random-walk std adapts towards a target acceptance rate
        a* = target_acceptance (0.234) by Robbins-Monro on its logarithm:
            log s_{n+1} = log s_n + eta_n (a_n - a*),  a_n = min(1, p_n),
            eta_n = min(1, d n^(-g)),  g = adaptation_exponent (2/3), d = len(theta)
        (scalar version of Vihola 2012); s_0 = proposal_std.
    adaptation = "ram"      Vihola's robust adaptive Metropolis: W' = W + S_n U, U ~ N(0, I),
            S_{n+1} S_{n+1}^T = S_n (I + eta_n (a_n - a*) U U^T / |U|^2) S_n^T   (Cholesky),
        S_0 = proposal_std I, same eta_n.  Neither adaptation step is taken on iterations that
        used the independence kernel.  (Adaptation makes the chain inhomogeneous; eta_n -> 0
        is Vihola's diminishing-adaptation condition.)

Per-block scales (`prior_scales`, `proposal_scales`, both empty by default): entries
"BLOCK=FACTOR" naming blocks of the policy's layout (policy/layout `blocks`; e.g. a hidden
layer's W_in and W_out), or "BLOCK=F1/F2/.../Fk" with one factor per column of the block (its
last axis, broadcast over the rows: for W_in, one per input, as if that input's reading came
in at F_j times its gain).  Coordinate i of a named block has the prior std prior_std * f_i
(the prior, its independence draws and W_0) and the random-walk step s_n * g_i (RAM: S_0 =
proposal_std diag(g)); every other coordinate has f_i = g_i = 1, the chain above to the bit.
BlockScales.of(config, layout) resolves them; the chain only sees the two vectors.

Warm start (`MHChain.warm_start`, snn_mh_core.warm_start): W_0 is another run's best instead
of a prior draw, and s_0 (S_0) the proposal that run ended with if it adapted one; the chain is
otherwise the same (W_0 is scored as the current sample of iteration 1, n counts from 1 again).

Everything random comes from one numpy Generator seeded with `seed`: the same seed and the
same returns give the same chain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from snn_mh_core.params import in_range, one_of, param, positive_finite, validate

ACCEPTANCE_RULES = ("tempered", "shifted")


BLOCK_SCALE = "BLOCK=FACTOR (or F1/F2/..., one per column; 0 < F < inf)"


def parse_block_scales(entries) -> dict[str, float | tuple[float, ...]]:
    """["BLOCK=FACTOR", ...] -> {block: factor}; FACTOR is one number for the whole block or
    F1/F2/.../Fk, one per column of the block (its last axis: for W_in, one per input);
    ValueError naming a bad entry."""
    out: dict[str, float | tuple[float, ...]] = {}
    for entry in entries:
        name, sep, factor = str(entry).partition("=")
        try:
            values = tuple(float(f) for f in factor.split("/"))
        except ValueError:
            values = (math.nan,)
        if not sep or not name or name in out or not all(0.0 < v < math.inf for v in values):
            raise ValueError(f"{entry!r} is not {BLOCK_SCALE} with a new block")
        out[name] = values[0] if len(values) == 1 else values
    return out


def _block_scales_rule():
    def check(entries):
        try:
            parse_block_scales(entries)
        except ValueError:
            return False
        return True

    return check, f"a list of {BLOCK_SCALE}, each layout block once"


BEST_RULES = ("sample_mean", "proposal_return")
ADAPTATIONS = ("none", "scale", "ram")
TINY_LIKELIHOOD = 1e-300


@dataclass(frozen=True)
class MHConfig:
    """The Metropolis-Hastings chain's settings (defaults chosen by the study, docs/results.md)."""

    proposal_std: float = param(
        0.6, "std of the Gaussian random-walk proposal in theta space", positive_finite()
    )
    prior_std: float = param(1.0, "std of the zero-mean Gaussian prior on theta", positive_finite())
    acceptance: str = param(
        "tempered",
        "likelihood ratio: tempered exp((R'-R)/T) or shifted (R'+c)/(R+c)",
        one_of(ACCEPTANCE_RULES),
    )
    temperature: float = param(10.0, "T of the tempered rule, in return units", positive_finite())
    reward_shift: float = param(
        0.0,
        "c of the shifted rule (the node's nan = max_episode_steps + 1)",
        (math.isfinite, "finite"),
    )
    best: str = param("sample_mean", "best-parameter rule", one_of(BEST_RULES))
    best_min_episodes: int = param(
        1, "episodes a sample needs before it can be best (sample_mean)", in_range(1, 10000)
    )
    independence_prob: float = param(
        0.2,
        "probability that a proposal is a fresh draw from the prior "
        "(accepted on the likelihood ratio alone) instead of a "
        "random-walk step",
        in_range(0.0, 1.0),
    )
    adaptation: str = param(
        "none",
        "random-walk step adaptation: none, scale (Robbins-Monro on "
        "log sigma) or ram (Vihola's robust adaptive Metropolis)",
        one_of(ADAPTATIONS),
    )
    target_acceptance: float = param(
        0.234,
        "acceptance rate the adaptation aims at",
        in_range(0.0, 1.0, lo_open=True, hi_open=True),
    )
    adaptation_exponent: float = param(
        2.0 / 3.0, "g of the adaptation step size min(1, d n^-g)", in_range(0.5, 1.0, lo_open=True)
    )
    prior_scales: tuple = param(
        (),
        "per-block prior: BLOCK=FACTOR multiplies prior_std for that block of the policy's "
        "layout (its independence draws and W_0 too), BLOCK=F1/F2/... per column (for W_in, "
        "per input); other blocks 1",
        _block_scales_rule(),
    )
    proposal_scales: tuple = param(
        (),
        "per-block random-walk step: BLOCK=FACTOR multiplies proposal_std (the adapted scale) "
        "for that block of the policy's layout, BLOCK=F1/F2/... per column (for W_in, per "
        "input); other blocks 1",
        _block_scales_rule(),
    )

    def __post_init__(self):
        for name in ("prior_scales", "proposal_scales"):  # a JSON list (summary.json) as well
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        validate(self)


@dataclass(frozen=True)
class BlockScales:
    """Per-coordinate factors of the prior std and of the random-walk step (None: all 1)."""

    prior: np.ndarray | None = None
    proposal: np.ndarray | None = None

    @classmethod
    def of(cls, config: MHConfig, layout: dict | None) -> "BlockScales":
        """The factors config.prior_scales / proposal_scales give over `layout`'s blocks
        (name, offset, size); ValueError (one line) for a block the layout does not have."""
        out = {}
        for kind in ("prior_scales", "proposal_scales"):
            named = parse_block_scales(getattr(config, kind))
            if not named:
                out[kind] = None
                continue
            blocks = {b["name"]: b for b in (layout or {}).get("blocks", [])}
            unknown = sorted(set(named) - set(blocks))
            if unknown:
                raise ValueError(
                    f"{kind} names {', '.join(unknown)}; the policy's layout has the blocks "
                    f"{', '.join(blocks) or '(none)'}"
                )
            vector = np.ones(int(layout["n_params"]))
            for name, factor in named.items():
                b = blocks[name]
                shape = tuple(b["shape"])  # a layout block's shape: contract rule of policy/layout
                if isinstance(factor, tuple) and len(factor) != shape[-1]:
                    raise ValueError(
                        f"{kind} gives {name} {len(factor)} factors; the block's shape "
                        f"{list(shape)} has {shape[-1]} columns"
                    )
                # one per column: broadcast over the rows as numpy does (row-major, as theta)
                vector[b["offset"] : b["offset"] + b["size"]] = np.broadcast_to(
                    factor, shape
                ).ravel()
            out[kind] = vector
        return cls(out["prior_scales"], out["proposal_scales"])


def log_prior(theta, prior_std: float, scale=None) -> float:
    """log N(theta; 0, prior_std^2 diag(scale^2)) up to a constant (constants cancel in the
    ratio); scale None: I."""
    theta = np.asarray(theta, dtype=np.float64)
    if scale is not None:
        theta = theta / scale
    return float(-0.5 * np.dot(theta, theta) / prior_std**2)


def log_acceptance_ratio(
    config: MHConfig,
    r_proposal: float,
    r_current: float,
    log_prior_proposal: float,
    log_prior_current: float,
) -> tuple[float, bool]:
    """log p of the chosen rule, and whether a shifted likelihood had to be clamped.
    (For a proposal from the prior pass equal log priors: its ratio is the likelihood ratio.)"""
    log_prior_ratio = log_prior_proposal - log_prior_current
    if config.acceptance == "tempered":
        return (r_proposal - r_current) / config.temperature + log_prior_ratio, False
    l1 = r_proposal + config.reward_shift
    l2 = r_current + config.reward_shift
    clamped = l1 <= 0 or l2 <= 0
    l1, l2 = max(l1, TINY_LIKELIHOOD), max(l2, TINY_LIKELIHOOD)
    return math.log(l1) - math.log(l2) + log_prior_ratio, clamped


def accept(log_p: float, u: float) -> bool:
    """Bernoulli(min(1, p)) with p = exp(log_p), decided by u ~ U(0, 1): accept iff
    u < min(1, p)."""
    return u < math.exp(min(0.0, log_p))


@dataclass
class IterationRecord:
    iteration: int
    proposal_id: int
    r_proposal: float
    r_current: float
    log_p: float
    u: float
    accepted: bool
    new_best: bool


@dataclass
class MHChain:
    """One Metropolis-Hastings chain over theta."""

    config: MHConfig
    theta0: np.ndarray
    seed: int
    iteration: int = 0
    proposals_made: int = 0
    accepted_count: int = 0
    clamped_likelihoods: int = 0
    best_return: float = -math.inf
    best_theta: np.ndarray | None = None
    best_proposal_id: int | None = None
    best_episodes: int = 0
    history: list = field(default_factory=list)
    scales: BlockScales = field(default_factory=BlockScales)

    def __post_init__(self):
        self.theta = np.array(self.theta0, dtype=np.float64)
        if self.theta.ndim != 1 or not np.all(np.isfinite(self.theta)):
            raise ValueError("theta0 must be a finite 1-D vector")
        self.best_theta = self.theta.copy()
        self.current_proposal_id = 0  # id 0 names the initial sample W_0
        self.rng = np.random.default_rng(self.seed)
        self._pending = None
        self.proposal_scale = float(self.config.proposal_std)  # s_n ("scale" adaptation)
        for v in (self.scales.prior, self.scales.proposal):
            if v is not None and v.shape != self.theta.shape:
                raise ValueError(f"block scales of {v.size} values for {self.theta.size}")
        self.proposal_chol = (
            self._diagonal(self.config.proposal_std) if self.config.adaptation == "ram" else None
        )  # S_n ("ram")
        self.independent_proposals = 0
        # per held sample: proposal_id -> [theta, sum of returns, number of episodes,
        # sum of squared returns]
        self.sample_stats: dict[int, list] = {0: [self.theta.copy(), 0.0, 0, 0.0]}

    def _diagonal(self, std: float) -> np.ndarray:
        """std I, or std diag(proposal factors)."""
        if self.scales.proposal is None:
            return np.eye(self.theta.size) * std
        return np.diag(std * self.scales.proposal)

    def _scaled(self, draw: np.ndarray, factors) -> np.ndarray:
        return draw if factors is None else draw * factors

    @classmethod
    def from_prior(
        cls, config: MHConfig, n_params: int, seed: int, scales: BlockScales | None = None
    ) -> "MHChain":
        """W_0 drawn from the prior with its own stream, so the chain's stream is unaffected."""
        scales = scales or BlockScales()
        init_rng = np.random.default_rng([seed, 0x5EED])
        theta0 = init_rng.normal(0.0, config.prior_std, n_params)
        if scales.prior is not None:
            theta0 = theta0 * scales.prior
        return cls(config, theta0, seed, scales=scales)

    @classmethod
    def warm_start(
        cls,
        config: MHConfig,
        theta0,
        seed: int,
        proposal_scale: float | None = None,
        proposal_chol=None,
        scales: BlockScales | None = None,
    ) -> "MHChain":
        """W_0 = theta0 (another run's best) and, if given, the proposal that run ended with:
        s_0 = proposal_scale (with adaptation "none" the fixed std), S_0 = proposal_chol, else
        s_0 I ("ram").  Without them it is the config's proposal_std, as from the prior."""
        chain = cls(config, theta0, seed, scales=scales or BlockScales())
        if proposal_scale is not None:
            chain.proposal_scale = float(proposal_scale)
        if config.adaptation == "ram":
            chain.proposal_chol = (
                chain._diagonal(chain.proposal_scale)
                if proposal_chol is None
                else np.array(proposal_chol, dtype=np.float64)
            )
            if chain.proposal_chol.shape != (chain.theta.size,) * 2:
                raise ValueError(f"proposal_chol must be {chain.theta.size} x {chain.theta.size}")
        return chain

    def proposal_state(self) -> dict:
        """The proposal the chain would draw from now, as a run folder keeps it for a warm
        start: its adaptation, the scale s (for "ram" the RMS step per coordinate,
        sqrt(tr(S S^T) / d)) and S ("ram" only)."""
        if self.config.adaptation == "ram":
            scale = float(np.linalg.norm(self.proposal_chol) / math.sqrt(self.theta.size))
            chol = self.proposal_chol.tolist()
        else:
            scale, chol = float(self.proposal_scale), None
        return {"adaptation": self.config.adaptation, "scale": scale, "chol": chol}

    def next_iteration(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Start iteration n: (proposal_id, W', W_{n-1}).  Call complete_iteration next."""
        if self._pending is not None:
            raise RuntimeError("previous iteration not completed")
        self.proposals_made += 1
        proposal_id = self.proposals_made
        cfg = self.config
        independent = (
            cfg.independence_prob > 0 and float(self.rng.uniform()) < cfg.independence_prob
        )
        U = None
        prior, step = self.scales.prior, self.scales.proposal
        if independent:
            proposal = self._scaled(self.rng.normal(0.0, cfg.prior_std, self.theta.shape), prior)
        elif cfg.adaptation == "ram":
            U = self.rng.standard_normal(self.theta.shape)
            proposal = self.theta + self.proposal_chol @ U
        elif cfg.adaptation == "scale":
            step_draw = self.rng.normal(0.0, self.proposal_scale, self.theta.shape)
            proposal = self.theta + self._scaled(step_draw, step)
        else:  # s_n = s_0: proposal_std, or the scale a warm start brought along
            step_draw = self.rng.normal(0.0, self.proposal_scale, self.theta.shape)
            proposal = self.theta + self._scaled(step_draw, step)
        self._pending = (proposal_id, proposal, independent, U)
        return proposal_id, proposal.copy(), self.theta.copy()

    def _adapt(self, log_p: float, U):
        """One Robbins-Monro step of the proposal towards the target acceptance rate."""
        cfg = self.config
        d = self.theta.size
        eta = min(1.0, d * self.iteration ** (-cfg.adaptation_exponent))
        a = math.exp(min(0.0, log_p))
        if cfg.adaptation == "scale":
            self.proposal_scale = float(
                math.exp(math.log(self.proposal_scale) + eta * (a - cfg.target_acceptance))
            )
            self.proposal_scale = min(max(self.proposal_scale, 1e-6), 1e6)
        else:
            S = self.proposal_chol
            v = U / np.linalg.norm(U)
            M = S @ (np.eye(d) + eta * (a - cfg.target_acceptance) * np.outer(v, v)) @ S.T
            try:
                self.proposal_chol = np.linalg.cholesky(0.5 * (M + M.T))
            except np.linalg.LinAlgError:  # keep S_n if rounding broke positive definiteness
                pass

    def complete_iteration(self, proposal_returns, current_returns) -> IterationRecord:
        """Apply Algorithm 1 lines 6-18 to the episode returns of the pending iteration.

        R(W') and R(W_{n-1}) are the means of the given episode returns (one each in the paper).
        """
        if self._pending is None:
            raise RuntimeError("no iteration pending")
        proposal_returns = np.atleast_1d(np.asarray(proposal_returns, dtype=np.float64))
        current_returns = np.atleast_1d(np.asarray(current_returns, dtype=np.float64))
        if not (np.all(np.isfinite(proposal_returns)) and np.all(np.isfinite(current_returns))):
            raise ValueError("returns must be finite")
        r_proposal, r_current = float(proposal_returns.mean()), float(current_returns.mean())
        proposal_id, proposal, independent, U = self._pending
        self._pending = None
        self.iteration += 1
        stats = self.sample_stats[self.current_proposal_id]
        stats[1] += float(current_returns.sum())
        stats[2] += current_returns.size
        stats[3] += float(np.square(current_returns).sum())
        if independent:  # q(W') = P(W'): the prior ratio cancels against the proposal ratio
            lp_proposal = lp_current = 0.0
            self.independent_proposals += 1
        else:
            lp_proposal = log_prior(proposal, self.config.prior_std, self.scales.prior)
            lp_current = log_prior(self.theta, self.config.prior_std, self.scales.prior)
        log_p, clamped = log_acceptance_ratio(
            self.config, r_proposal, r_current, lp_proposal, lp_current
        )
        self.clamped_likelihoods += int(clamped)
        u = float(self.rng.uniform())
        accepted = accept(log_p, u)
        if self.config.adaptation != "none" and not independent:
            self._adapt(log_p, U)
        if accepted:
            self.theta = proposal
            self.current_proposal_id = proposal_id
            self.accepted_count += 1
            self.sample_stats[proposal_id] = [
                proposal.copy(),
                float(proposal_returns.sum()),
                proposal_returns.size,
                float(np.square(proposal_returns).sum()),
            ]
        if self.config.best == "proposal_return":
            new_best = r_proposal > self.best_return
            if new_best:
                self._set_best(proposal_id, proposal, r_proposal, proposal_returns.size)
        else:
            new_best = self._update_sample_mean_best(proposal_id, proposal, proposal_returns)
        record = IterationRecord(
            self.iteration,
            proposal_id,
            float(r_proposal),
            float(r_current),
            float(log_p),
            u,
            accepted,
            new_best,
        )
        self.history.append(record)
        return record

    def _set_best(self, proposal_id, theta, score, episodes):
        self.best_return = float(score)
        self.best_theta = np.array(theta, dtype=np.float64)
        self.best_proposal_id = proposal_id
        self.best_episodes = int(episodes)

    def _update_sample_mean_best(self, proposal_id, proposal, proposal_returns) -> bool:
        """Best = held sample with the highest mean return over >= best_min_episodes episodes.

        A rejected proposal is never re-run, so it competes only if its own episodes suffice.
        """
        candidates = [
            (s[1] / s[2], s[2], pid, s[0])
            for pid, s in self.sample_stats.items()
            if s[2] >= self.config.best_min_episodes
        ]
        if (
            proposal_id not in self.sample_stats
            and proposal_returns.size >= self.config.best_min_episodes
        ):
            candidates.append(
                (float(proposal_returns.mean()), proposal_returns.size, proposal_id, proposal)
            )
        if not candidates:
            return False
        mean, count, pid, theta = max(candidates, key=lambda c: (c[0], c[1], -c[2]))
        changed = pid != self.best_proposal_id
        if changed or mean != self.best_return or count != self.best_episodes:
            self._set_best(pid, theta, mean, count)
        return changed

    def pooled_variance(self) -> float:
        """Within-sample variance of the training returns, pooled over every held sample with
        >= 2 episodes (0 before there is one):
            s^2 = sum_k sum_i (R_ki - mean_k)^2 / sum_k (n_k - 1)"""
        spread, dof = 0.0, 0
        for _, total, n, squares in self.sample_stats.values():
            if n >= 2:
                spread += max(squares - total * total / n, 0.0)
                dof += n - 1
        return spread / dof if dof else 0.0

    def lower_bounds(self, min_episodes: int, z: float) -> list[tuple[float, int, int]]:
        """(mean - z s / sqrt(n), n, proposal_id) of every held sample with >= min_episodes
        training episodes, s^2 = pooled_variance(): the chain's evidence for each in one number."""
        s = math.sqrt(self.pooled_variance()) if z > 0 else 0.0
        return [
            (total / n - z * s / math.sqrt(n), n, pid)
            for pid, (_, total, n, _) in self.sample_stats.items()
            if n >= max(min_episodes, 1)
        ]

    @property
    def acceptance_rate(self) -> float:
        return self.accepted_count / self.iteration if self.iteration else 0.0
