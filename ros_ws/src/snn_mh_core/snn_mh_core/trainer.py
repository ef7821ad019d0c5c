"""The training procedure around one MH chain, as a transport-free job queue.

`Trainer` decides *what* to evaluate (episode jobs: parameters + seed + role) and digests
the returns; it never runs an environment.  The ROS sampler node publishes its jobs as
episode requests; the in-process path runs them directly.  Both therefore produce the same
chain for the same seed, config and returns.

Every episode the plant runs is counted, by role (snn_mh_core.seeds has the seed streams):

  training    each iteration of Algorithm 1 scores the proposal W' and the current sample
              W_{n-1} on `evals_per_iteration` episodes each (1 = the paper); with common
              random numbers both use the same seeds;
  validation  when a new best appears whose training score reaches the candidate bar
                  bar = threshold + candidate_margin * (high - threshold)
              (threshold: the env's reward_threshold; high: the best return its
              return_bounds allow; no bounds: bar = threshold), it becomes a candidate and a
              sequential check (snn_mh_core.validation) runs it on fresh validation seeds
              against the threshold, block by block between training batches.  One lucky
              episode just over the threshold rarely belongs to a sample that passes; the
              margin keeps the checks for samples whose training score makes a pass
              likely.  The first candidate that passes is the chain's validated best;
              with stop_when_solved it ends training.  Training and
              validation share the budget `episodes` (plant episodes).  With the candidate
              gate (candidate_min_episodes > 1 or candidate_z > 0) the candidate is instead
              the held sample, never checked before, with the highest lower bound
                  LB = mean - candidate_z * s / sqrt(n)      (n >= candidate_min_episodes)
              of its training returns (s^2: the chain's pooled within-sample variance,
              MHChain.pooled_variance), once LB reaches the bar: a check is spent
              only where the training evidence makes a pass likely;
  test        at the end, the chosen best (the validated one, else the best by training
              score) runs `test_episodes` episodes on the test seeds, once, for the report.
              No decision reads a test return: the chain, the checks, the stop and the
              choice of the best are all fixed before the first test episode is issued.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import BlockScales, MHChain
from snn_mh_core.seeds import MAX_CHAIN_SEED, Role, seeds_for_test, train_seed, validation_seed
from snn_mh_core.validation import SequentialCheck, Verdict, usable_bounds

if TYPE_CHECKING:  # only the type: warm_start reads run folders, which import chains
    from snn_mh_core.warm_start import WarmStart


class Phase(StrEnum):
    """Where a Trainer is: training (with validation checks between batches), the final
    test of its chosen best, or done."""

    TRAIN = "train"
    TEST = "test"
    DONE = "done"


class Next(StrEnum):
    """What Trainer.next_jobs() would hand out now."""

    VALIDATE = "validate"  # the next block of a candidate's check
    TRAIN = "train"  # a training iteration
    TEST = "test"  # the final test (report only)
    BUSY = "busy"  # nothing: a batch is outstanding
    DONE = "done"  # nothing: finished


@dataclass
class EpisodeJob:
    episode_id: int
    proposal_id: int
    role: Role
    seed: int
    theta: np.ndarray
    iteration: int  # training iteration scored; validation and test: iterations completed


@dataclass
class EpisodeRow:
    """One line of episodes.csv (training episodes)."""

    episode: int
    iteration: int
    proposal_id: int
    role: str
    seed: int
    episode_return: float
    steps: int
    accepted: bool


@dataclass
class ValidationRow:
    """One line of validation.csv: a validation episode and where its check stood after it."""

    episode: int  # validation episodes of the chain so far (the seed stream's index + 1)
    check: int  # which check of the chain (1, 2, ...)
    proposal_id: int
    seed: int
    episode_return: float
    steps: int
    after_training_episodes: int  # training episodes run when this block was issued
    verdict: str  # the check's verdict after this episode's block: pass, fail or ""


@dataclass
class Candidate:
    """A best under validation."""

    number: int  # 1, 2, ... in the chain
    proposal_id: int
    theta: np.ndarray
    found_at: int  # training episodes run when it became best
    check: SequentialCheck


def candidate_bar(threshold: float | None, bounds, margin: float) -> float | None:
    """The training score a sample needs to become a candidate for a check:
    threshold + margin * (high - threshold), or the threshold where the plant announces no
    bounds that hold it strictly inside (the check's own rule, validation.usable_bounds)."""
    usable = usable_bounds(threshold, bounds)
    return threshold if usable is None else threshold + margin * (usable[1] - threshold)


class Trainer:
    def __init__(
        self,
        config: TrainConfig,
        n_params: int,
        seed: int,
        reward_threshold: float | None,
        return_bounds=None,
        init: WarmStart | None = None,
        scales: BlockScales | None = None,
    ):
        """`init`: start the chain at another run's best (snn_mh_core.warm_start), not at a
        draw from the prior; `scales`: the per-block prior and step factors of the chain
        (BlockScales.of(config.mh, the policy's layout); None: all 1)."""
        if not 0 <= seed < MAX_CHAIN_SEED:
            raise ValueError(f"seed must be in [0, {MAX_CHAIN_SEED}), got {seed}")
        if init is not None and init.n_params != n_params:
            raise ValueError(f"the warm start has {init.n_params} parameters, not {n_params}")
        self.config = config
        self.seed = seed
        self.n_params = n_params
        self.scales = scales or BlockScales()
        self.reward_threshold = reward_threshold
        self.return_bounds = None if return_bounds is None else tuple(return_bounds)
        self.candidate_bar = candidate_bar(
            reward_threshold, self.return_bounds, config.candidate_margin
        )
        self.chain = (
            MHChain.from_prior(config.mh, n_params, seed, self.scales)
            if init is None
            else init.chain(config.mh, seed, self.scales)
        )
        self.rows: list[EpisodeRow] = []
        self.validation_rows: list[ValidationRow] = []
        self.episodes_run = 0  # training episodes
        self.validation_run = 0  # validation episodes
        self.steps = {"training": 0, "validation": 0, "test": 0}
        self.train_seeds_used = 0
        self.next_episode_id = 1
        self.outstanding: dict[int, EpisodeJob] = {}
        self.results: dict[int, tuple[float, int]] = {}
        self.phase = Phase.TRAIN
        self.best_found_at = 0  # training episodes run when the current best became best
        self.candidates: list[Candidate] = []  # queued or running checks, oldest first
        self.checked: set[int] = set()  # proposal ids ever queued for a check
        self.checks_run = 0
        self.validated: Candidate | None = None  # the first candidate that passed
        self.episodes_to_solve: int | None = None  # training episodes when it became best
        self.solved_after: tuple[int, int] | None = None  # (training, validation) at the pass
        self.final_eval: dict | None = None  # the test of the chosen best (report only)
        self._batch: list[EpisodeJob] = []
        self._batch_kind: Next | None = None

    # -- budget ------------------------------------------------------------------------------
    @property
    def plant_episodes(self) -> int:
        """Training + validation episodes run so far (what the budget counts)."""
        return self.episodes_run + self.validation_run

    def _budget_left(self) -> int:
        return self.config.episodes - self.plant_episodes

    # -- job generation ------------------------------------------------------------------
    def _job(self, proposal_id, role, seed, theta, iteration) -> EpisodeJob:
        job = EpisodeJob(
            self.next_episode_id, proposal_id, role, int(seed), np.array(theta), iteration
        )
        self.next_episode_id += 1
        self.outstanding[job.episode_id] = job
        return job

    def _training_batch(self) -> list[EpisodeJob]:
        K = self.config.evals_per_iteration
        proposal_id, proposal, current = self.chain.next_iteration()
        n = self.chain.iteration + 1
        base = self.train_seeds_used
        seeds_p = [train_seed(self.seed, base + k) for k in range(K)]
        if self.config.common_random_numbers:
            seeds_c = seeds_p
            self.train_seeds_used += K
        else:
            seeds_c = [train_seed(self.seed, base + K + k) for k in range(K)]
            self.train_seeds_used += 2 * K
        jobs = [self._job(proposal_id, Role.PROPOSAL, s, proposal, n) for s in seeds_p]
        jobs += [
            self._job(self.chain.current_proposal_id, Role.CURRENT, s, current, n) for s in seeds_c
        ]
        return jobs

    def _validation_batch(self, size: int) -> list[EpisodeJob]:
        cand = self.candidates[0]
        first = self.validation_run  # one batch is outstanding at a time
        return [
            self._job(
                cand.proposal_id,
                Role.VALIDATION,
                validation_seed(first + i),
                cand.theta,
                self.chain.iteration,
            )
            for i in range(size)
        ]

    def _stopped(self) -> bool:
        return self.config.stop_when_solved and self.validated is not None

    def next_kind(self) -> Next:
        """What next_jobs() would hand out now."""
        if self.phase == Phase.DONE:
            return Next.DONE
        if self._batch:
            return Next.BUSY
        if self.phase == Phase.TRAIN and not self._stopped():
            while (
                self.candidates
                and min(self.candidates[0].check.next_block(), self._budget_left()) == 0
            ):
                self.candidates.pop(0)  # out of budget mid-check: not validated
            if self.candidates:
                return Next.VALIDATE
            if self._budget_left() >= 2 * self.config.evals_per_iteration:
                return Next.TRAIN
        return Next.TEST

    def next_jobs(self) -> list[EpisodeJob]:
        """Jobs to run now ([] while a batch is outstanding or when finished)."""
        kind = self.next_kind()
        if kind in (Next.BUSY, Next.DONE):
            return []
        if kind == Next.VALIDATE:
            size = min(self.candidates[0].check.next_block(), self._budget_left())
            self._batch = self._validation_batch(size)
        elif kind == Next.TRAIN:
            self._batch = self._training_batch()
        else:
            self.phase = Phase.TEST
            proposal_id, theta = self.chosen_best()
            seeds = seeds_for_test(self.config.test_episodes)
            self._batch = [
                self._job(proposal_id, Role.TEST, s, theta, self.chain.iteration) for s in seeds
            ]
            if not self._batch:  # test_episodes = 0
                self._finish(proposal_id, [])
                return []
        self._batch_kind = kind
        return list(self._batch)

    def chosen_best(self) -> tuple[int, np.ndarray]:
        """(proposal_id, theta) of the parameters this chain returns: the validated candidate,
        else the best by training score (W_0 before any iteration)."""
        if self.validated is not None:
            return self.validated.proposal_id, self.validated.theta
        best_id = self.chain.best_proposal_id
        return (0 if best_id is None else best_id), self.chain.best_theta

    # -- results -------------------------------------------------------------------------
    def record_result(self, episode_id: int, episode_return: float, steps: int) -> bool:
        """Store one episode's return; False if the id is not outstanding (caller counts it)."""
        if episode_id not in self.outstanding or not math.isfinite(episode_return):
            return False
        del self.outstanding[episode_id]
        self.results[episode_id] = (float(episode_return), int(steps))
        if all(j.episode_id in self.results for j in self._batch):
            self._complete_batch()
        return True

    def _complete_batch(self):
        batch, self._batch = self._batch, []
        returns = {j.episode_id: self.results.pop(j.episode_id) for j in batch}
        if self._batch_kind == Next.TRAIN:
            self._complete_training(batch, returns)
        elif self._batch_kind == Next.VALIDATE:
            self._complete_validation(batch, returns)
        else:
            self.steps["test"] += sum(steps for _, steps in returns.values())
            self._finish(batch[0].proposal_id, [returns[j.episode_id][0] for j in batch])

    def _complete_training(self, batch, returns):
        def of_role(role):
            return [returns[j.episode_id][0] for j in batch if j.role == role]

        record = self.chain.complete_iteration(of_role(Role.PROPOSAL), of_role(Role.CURRENT))
        for job in batch:  # proposal rows first, then current, in seed order
            self.episodes_run += 1
            r, steps = returns[job.episode_id]
            self.steps["training"] += steps
            self.rows.append(
                EpisodeRow(
                    self.episodes_run,
                    record.iteration,
                    job.proposal_id,
                    job.role,
                    job.seed,
                    r,
                    steps,
                    record.accepted,
                )
            )
        if record.new_best:
            self.best_found_at = self.episodes_run
        if not self.config.validation or self.validated is not None:
            return
        if self.reward_threshold is None:
            return
        found = self._new_candidate()
        if found is not None:
            proposal_id, theta, found_at = found
            self.checked.add(proposal_id)
            self.checks_run += 1
            check = SequentialCheck(self.config.check, self.reward_threshold, self.return_bounds)
            self.candidates.append(
                Candidate(self.checks_run, proposal_id, theta.copy(), found_at, check)
            )

    @property
    def gated(self) -> bool:
        """Whether candidates come from the lower-bound gate rather than the chain's best."""
        return self.config.candidate_min_episodes > 1 or self.config.candidate_z > 0

    def _new_candidate(self) -> tuple[int, np.ndarray, int] | None:
        """(proposal_id, theta, found_at) of a sample to check now, or None.  Without the
        gate: the chain's best once its training score reaches the candidate bar (found_at: when
        it became best); with it: the unchecked held sample with the highest lower bound once
        that reaches the bar (found_at: now; ties: more episodes, then the older)."""
        chain = self.chain
        if not self.gated:
            best_id = chain.best_proposal_id
            if best_id is None or chain.best_return < self.candidate_bar or best_id in self.checked:
                return None
            return best_id, chain.best_theta, self.best_found_at
        cfg = self.config
        bounds = [
            b
            for b in chain.lower_bounds(cfg.candidate_min_episodes, cfg.candidate_z)
            if b[2] not in self.checked
        ]
        if not bounds:
            return None
        lower, _, pid = max(bounds, key=lambda b: (b[0], b[1], -b[2]))
        if lower < self.candidate_bar:
            return None
        return pid, chain.sample_stats[pid][0], self.episodes_run

    def _complete_validation(self, batch, returns):
        cand = self.candidates[0]
        values = [returns[j.episode_id][0] for j in batch]
        verdict = cand.check.add(values)
        for i, job in enumerate(batch):
            self.validation_run += 1
            r, steps = returns[job.episode_id]
            self.steps["validation"] += steps
            last = i == len(batch) - 1
            self.validation_rows.append(
                ValidationRow(
                    self.validation_run,
                    cand.number,
                    cand.proposal_id,
                    job.seed,
                    r,
                    steps,
                    self.episodes_run,
                    str(verdict) if (last and verdict) else "",
                )
            )
        if verdict is None:
            return
        self.candidates.pop(0)
        if verdict == Verdict.PASS and self.validated is None:
            self.validated = cand
            self.episodes_to_solve = cand.found_at
            self.solved_after = (self.episodes_run, self.validation_run)
            if self.config.stop_when_solved:
                self.candidates.clear()

    def _finish(self, proposal_id, values):
        values = np.asarray(values, dtype=np.float64)
        has = values.size > 0
        threshold = self.reward_threshold
        self.final_eval = {
            "proposal_id": proposal_id,
            "returns": values.tolist(),
            "mean": float(values.mean()) if has else None,
            "std": float(values.std()) if has else None,
            "min": float(values.min()) if has else None,
            "solved": bool(values.mean() >= threshold) if has and threshold is not None else None,
        }
        self.phase = Phase.DONE

    @property
    def done(self) -> bool:
        return self.phase == Phase.DONE

    # -- checkpoints (snn_mh_core.checkpoint writes and reads the state) ---------------------
    @property
    def between_batches(self) -> bool:
        """No episode outstanding: the whole state is in this object (chain, RNG, log)."""
        return not self._batch
