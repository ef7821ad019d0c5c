"""The training procedure around one MH chain, as a transport-free job queue.

`Trainer` decides *what* to evaluate (episode jobs: parameters + seed + role) and digests
the returns; it never runs an environment.  The ROS sampler node publishes its jobs as
episode requests; the in-process path runs them directly.  Both therefore produce the same
chain for the same seed, config and returns.

Phases:
  1. training iterations of Algorithm 1 until the episode budget is spent.  Each iteration
     scores the proposal W' and the current sample W_{n-1} on `evals_per_iteration` episodes
     each (1 = the paper); with common random numbers both use the same seeds;
  2. held-out checks: when a new best appears whose training return reaches the env's
     reward_threshold, it is scored on the held-out seeds; the first pass fixes
     episodes_to_solve (training episodes run when that best was found);
  3. final evaluation of the best parameters on the held-out seeds (re-used from phase 2
     when that exact best was already checked).

Seed rules: snn_mh_core.seeds.  Several chains at once: snn_mh_core.chains.ChainSet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import MHChain
from snn_mh_core.seeds import TRAIN_SEED_STRIDE, Role, heldout_seeds, train_seed


class Phase(StrEnum):
    """Where a Trainer is: training (with held-out checks between batches), the final
    held-out evaluation of its best, or done."""

    TRAIN = "train"
    FINAL = "final"
    DONE = "done"


class Next(StrEnum):
    """What Trainer.next_jobs() would hand out now."""

    CHECK = "check"  # a held-out check of a new best
    TRAIN = "train"  # a training iteration
    FINAL = "final"  # the final held-out evaluation
    BUSY = "busy"  # nothing: a batch is outstanding
    DONE = "done"  # nothing: finished


@dataclass
class EpisodeJob:
    episode_id: int
    proposal_id: int
    role: Role
    seed: int
    theta: np.ndarray
    iteration: int  # training iteration scored; held-out: iterations completed when queued


@dataclass
class EpisodeRow:
    """One line of episodes.csv."""

    episode: int
    iteration: int
    proposal_id: int
    role: str
    seed: int
    episode_return: float
    steps: int
    accepted: bool


class Trainer:
    def __init__(
        self, config: TrainConfig, n_params: int, seed: int, reward_threshold: float | None
    ):
        if not 0 <= seed < TRAIN_SEED_STRIDE:
            raise ValueError(f"seed must be in [0, {TRAIN_SEED_STRIDE}), got {seed}")
        self.config = config
        self.seed = seed
        self.n_params = n_params
        self.reward_threshold = reward_threshold
        self.chain = MHChain.from_prior(config.mh, n_params, seed)
        self.rows: list[EpisodeRow] = []
        self.episodes_run = 0
        self.train_seeds_used = 0
        self.next_episode_id = 1
        self.outstanding: dict[int, EpisodeJob] = {}
        self.results: dict[int, tuple[float, int]] = {}
        self.phase = Phase.TRAIN
        self.episodes_to_solve: int | None = None
        self.heldout_cache: dict[int, list[float]] = {}  # proposal_id -> held-out returns
        self.heldout_queue: list[
            tuple[int, np.ndarray, int]
        ] = []  # (proposal_id, theta, episodes_run)
        self.best_found_at = 0  # training episodes run when the current best became best
        self._queued_checks: set[int] = set()
        self.final_eval: dict | None = None
        self._batch: list[EpisodeJob] = []
        self._batch_context = None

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
        if self.config.common_random_numbers:
            seeds_p = [train_seed(self.seed, base + k) for k in range(K)]
            seeds_c = seeds_p
            self.train_seeds_used += K
        else:
            seeds_p = [train_seed(self.seed, base + k) for k in range(K)]
            seeds_c = [train_seed(self.seed, base + K + k) for k in range(K)]
            self.train_seeds_used += 2 * K
        jobs = [self._job(proposal_id, Role.PROPOSAL, s, proposal, n) for s in seeds_p]
        jobs += [
            self._job(self.chain.current_proposal_id, Role.CURRENT, s, current, n) for s in seeds_c
        ]
        self._batch_context = (Next.TRAIN, proposal_id, None)
        return jobs

    def _heldout_batch(self, proposal_id, theta, purpose, found_at=None) -> list[EpisodeJob]:
        self._batch_context = (purpose, proposal_id, found_at)
        return [
            self._job(proposal_id, Role.HELDOUT, s, theta, self.chain.iteration)
            for s in heldout_seeds(self.config.heldout_episodes)
        ]

    def next_kind(self) -> str:
        """What next_jobs() would hand out now."""
        if self.phase == Phase.DONE:
            return Next.DONE
        if self._batch:
            return Next.BUSY
        if self.heldout_queue:
            return Next.CHECK
        if (
            self.phase == Phase.TRAIN
            and self._budget_left()
            and not (self.config.stop_when_solved and self.episodes_to_solve is not None)
        ):
            return Next.TRAIN
        return Next.FINAL

    def next_jobs(self) -> list[EpisodeJob]:
        """Jobs to run now ([] while a batch is outstanding or when finished)."""
        kind = self.next_kind()
        if kind in (Next.BUSY, Next.DONE):
            return []
        if kind == Next.CHECK:
            proposal_id, theta, found_at = self.heldout_queue.pop(0)
            self._batch = self._heldout_batch(proposal_id, theta, Next.CHECK, found_at)
        elif kind == Next.TRAIN:
            self._batch = self._training_batch()
        else:
            self.phase = Phase.FINAL
            best_id = self.chain.best_proposal_id if self.chain.best_proposal_id is not None else 0
            if best_id in self.heldout_cache:
                self._finish(best_id, self.heldout_cache[best_id])
                return []
            self._batch = self._heldout_batch(best_id, self.chain.best_theta, Next.FINAL)
        return list(self._batch)

    def _budget_left(self) -> bool:
        return self.episodes_run + 2 * self.config.evals_per_iteration <= self.config.episodes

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
        purpose, proposal_id, found_at = self._batch_context
        returns = {j.episode_id: self.results.pop(j.episode_id) for j in batch}
        if purpose == Next.TRAIN:
            self._complete_training(batch, returns)
        else:
            values = [returns[j.episode_id][0] for j in batch]
            self.heldout_cache[proposal_id] = values
            if purpose == Next.CHECK:
                if self._passes(values) and self.episodes_to_solve is None:
                    self.episodes_to_solve = found_at
            else:
                self._finish(proposal_id, values)

    def _complete_training(self, batch, returns):
        def of_role(role):
            return [returns[j.episode_id][0] for j in batch if j.role == role]

        record = self.chain.complete_iteration(of_role(Role.PROPOSAL), of_role(Role.CURRENT))
        for job in batch:  # proposal rows first, then current, in seed order
            self.episodes_run += 1
            r, steps = returns[job.episode_id]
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
        best_id = self.chain.best_proposal_id
        if (
            self.config.heldout_checks
            and self.episodes_to_solve is None
            and best_id is not None
            and self.reward_threshold is not None
            and self.chain.best_return >= self.reward_threshold
            and best_id not in self.heldout_cache
            and best_id not in self._queued_checks
        ):
            self._queued_checks.add(best_id)
            self.heldout_queue.append((best_id, self.chain.best_theta.copy(), self.best_found_at))

    def _passes(self, values) -> bool:
        return self.reward_threshold is not None and float(np.mean(values)) >= self.reward_threshold

    def _finish(self, proposal_id, values):
        values = np.asarray(values, dtype=np.float64)
        self.final_eval = {
            "proposal_id": proposal_id,
            "returns": values.tolist(),
            "mean": float(values.mean()),
            "std": float(values.std()),
            "solved": bool(self._passes(values)),
        }
        if (
            self.final_eval["solved"]
            and self.episodes_to_solve is None
            and self.config.heldout_checks
        ):
            # the final best passed although its training return was below the screen
            self.episodes_to_solve = self.best_found_at
        self.phase = Phase.DONE

    @property
    def done(self) -> bool:
        return self.phase == Phase.DONE

    # -- checkpoints (snn_mh_core.checkpoint writes and reads the state) ---------------------
    @property
    def between_batches(self) -> bool:
        """No episode outstanding: the whole state is in this object (chain, RNG, log)."""
        return not self._batch
