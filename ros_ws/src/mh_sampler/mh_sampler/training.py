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

Seeds (documented in the README): training episode seeds are seed * 1_000_000 + k, k < 10^6;
held-out seeds are 10^12 + i, i < heldout_episodes -- disjoint for every seed < 10^6.

`ChainSet` runs `chains` independent Trainers at once (chain c has seed `seed * chains + c`
and `episodes // chains` of the budget, so runs of different seeds share no chain), so a batched plant gets 2 * chains episodes per
generation instead of 2.  It is what every front end drives; with chains = 1 it is exactly
the single Trainer.  See the ChainSet docstring for numbering and the run-level best.
"""
from __future__ import annotations

import math
import os
import pickle
from dataclasses import dataclass, field, replace

import numpy as np

from mh_sampler.mh import IterationRecord, MHChain, MHConfig

TRAIN_SEED_STRIDE = 1_000_000
HELDOUT_SEED_BASE = 10 ** 12
CHECKPOINT_VERSION = 3


@dataclass(frozen=True)
class TrainConfig:
    episodes: int = 400                 # training budget in environment episodes
    evals_per_iteration: int = 1        # episodes per role per iteration (1 = paper)
    common_random_numbers: bool = True  # proposal and current scored on the same seeds
    heldout_episodes: int = 100
    heldout_checks: bool = True         # needed for episodes_to_solve
    stop_when_solved: bool = True
    chains: int = 1                     # independent chains run at once (ChainSet)
    mh: MHConfig = field(default_factory=MHConfig)

    def __post_init__(self):
        if not 2 <= self.episodes < TRAIN_SEED_STRIDE:
            raise ValueError(f"episodes must be in [2, {TRAIN_SEED_STRIDE}), got {self.episodes}")
        if self.evals_per_iteration < 1:
            raise ValueError(f"evals_per_iteration must be >= 1, got {self.evals_per_iteration}")
        if 2 * self.evals_per_iteration > self.episodes:
            raise ValueError("episodes budget smaller than one iteration (2 * evals_per_iteration)")
        if self.heldout_episodes < 1:
            raise ValueError(f"heldout_episodes must be >= 1, got {self.heldout_episodes}")
        if self.chains < 1:
            raise ValueError(f"chains must be >= 1, got {self.chains}")
        if 2 * self.evals_per_iteration > self.episodes // self.chains:
            raise ValueError(f"episodes budget per chain ({self.episodes} // {self.chains} chains) smaller "
                             f"than one iteration (2 * evals_per_iteration)")

    @classmethod
    def from_flat(cls, params: dict) -> "TrainConfig":
        """Build from flat parameter names (as the node declares them and summary.json records
        them); names that are not config fields are ignored, missing ones take the defaults."""
        mh_fields = set(MHConfig.__dataclass_fields__)
        own_fields = set(cls.__dataclass_fields__) - {"mh"}
        mh = MHConfig(**{k: v for k, v in params.items() if k in mh_fields})
        return cls(mh=mh, **{k: v for k, v in params.items() if k in own_fields})


@dataclass
class EpisodeJob:
    episode_id: int
    proposal_id: int
    role: str
    seed: int
    theta: np.ndarray
    iteration: int          # training iteration scored; held-out: iterations completed when queued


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


def train_seed(run_seed: int, k: int) -> int:
    return run_seed * TRAIN_SEED_STRIDE + k


def chain_seed(run_seed: int, chains: int, c: int) -> int:
    """Seed of chain c of a run: chains of different run seeds never coincide."""
    return run_seed * chains + c


def heldout_seeds(n: int) -> list[int]:
    return [HELDOUT_SEED_BASE + i for i in range(n)]


class Trainer:
    def __init__(self, config: TrainConfig, n_params: int, seed: int, reward_threshold: float | None):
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
        self.phase = "train"
        self.episodes_to_solve: int | None = None
        self.heldout_cache: dict[int, list[float]] = {}   # proposal_id -> held-out returns
        self.heldout_queue: list[tuple[int, np.ndarray, int]] = []   # (proposal_id, theta, episodes_run)
        self.best_found_at = 0          # training episodes run when the current best became best
        self._queued_checks: set[int] = set()
        self.final_eval: dict | None = None
        self._batch: list[EpisodeJob] = []
        self._batch_context = None

    # -- job generation ------------------------------------------------------------------
    def _job(self, proposal_id, role, seed, theta, iteration) -> EpisodeJob:
        job = EpisodeJob(self.next_episode_id, proposal_id, role, int(seed), np.array(theta), iteration)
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
        jobs = [self._job(proposal_id, "proposal", s, proposal, n) for s in seeds_p]
        jobs += [self._job(self.chain.current_proposal_id, "current", s, current, n) for s in seeds_c]
        self._batch_context = ("train", proposal_id, None)
        return jobs

    def _heldout_batch(self, proposal_id, theta, purpose, found_at=None) -> list[EpisodeJob]:
        self._batch_context = (purpose, proposal_id, found_at)
        return [self._job(proposal_id, "heldout", s, theta, self.chain.iteration)
                for s in heldout_seeds(self.config.heldout_episodes)]

    def next_kind(self) -> str:
        """What next_jobs() would hand out: "check", "train", "final" or "done" (or "busy")."""
        if self.phase == "done":
            return "done"
        if self._batch:
            return "busy"
        if self.heldout_queue:
            return "check"
        if self.phase == "train" and self._budget_left() and not (
                self.config.stop_when_solved and self.episodes_to_solve is not None):
            return "train"
        return "final"

    def next_jobs(self) -> list[EpisodeJob]:
        """Jobs to run now ([] while a batch is outstanding or when finished)."""
        kind = self.next_kind()
        if kind in ("busy", "done"):
            return []
        if kind == "check":
            proposal_id, theta, found_at = self.heldout_queue.pop(0)
            self._batch = self._heldout_batch(proposal_id, theta, "check", found_at)
        elif kind == "train":
            self._batch = self._training_batch()
        else:
            self.phase = "final"
            best_id = self.chain.best_proposal_id if self.chain.best_proposal_id is not None else 0
            if best_id in self.heldout_cache:
                self._finish(best_id, self.heldout_cache[best_id])
                return []
            self._batch = self._heldout_batch(best_id, self.chain.best_theta, "final")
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
        if purpose == "train":
            self._complete_training(batch, returns)
        else:
            values = [returns[j.episode_id][0] for j in batch]
            self.heldout_cache[proposal_id] = values
            if purpose == "check":
                if self._passes(values) and self.episodes_to_solve is None:
                    self.episodes_to_solve = found_at
            else:
                self._finish(proposal_id, values)

    def _complete_training(self, batch, returns):
        of_role = lambda role: [returns[j.episode_id][0] for j in batch if j.role == role]
        record = self.chain.complete_iteration(of_role("proposal"), of_role("current"))
        for job in batch:       # proposal rows first, then current, in seed order
            self.episodes_run += 1
            r, steps = returns[job.episode_id]
            self.rows.append(EpisodeRow(self.episodes_run, record.iteration, job.proposal_id, job.role,
                                        job.seed, r, steps, record.accepted))
        if record.new_best:
            self.best_found_at = self.episodes_run
        best_id = self.chain.best_proposal_id
        if (self.config.heldout_checks and self.episodes_to_solve is None and best_id is not None
                and self.reward_threshold is not None and self.chain.best_return >= self.reward_threshold
                and best_id not in self.heldout_cache and best_id not in self._queued_checks):
            self._queued_checks.add(best_id)
            self.heldout_queue.append((best_id, self.chain.best_theta.copy(), self.best_found_at))

    def _passes(self, values) -> bool:
        return self.reward_threshold is not None and float(np.mean(values)) >= self.reward_threshold

    def _finish(self, proposal_id, values):
        values = np.asarray(values, dtype=np.float64)
        self.final_eval = {"proposal_id": proposal_id, "returns": values.tolist(),
                           "mean": float(values.mean()), "std": float(values.std()),
                           "solved": bool(self._passes(values))}
        if self.final_eval["solved"] and self.episodes_to_solve is None and self.config.heldout_checks:
            # the final best passed although its training return was below the screen
            self.episodes_to_solve = self.best_found_at
        self.phase = "done"

    @property
    def done(self) -> bool:
        return self.phase == "done"

    # -- checkpoints -------------------------------------------------------------------------
    @property
    def between_batches(self) -> bool:
        """No episode outstanding: the whole state is in this object (chain, RNG, log)."""
        return not self._batch

    def save_checkpoint(self, path: str) -> None:
        """Write the complete state atomically; only between batches, so a resumed run
        re-issues exactly the batch that was in flight (same ids, seeds and parameters)."""
        if not self.between_batches:
            raise RuntimeError("checkpoint only between batches")
        _save(path, self)

    @classmethod
    def load_checkpoint(cls, path: str, config: "TrainConfig", n_params: int, seed: int) -> "Trainer":
        """The saved trainer, after checking it belongs to this run (same config, size, seed)."""
        return _load(path, cls, config, n_params, seed)


def _save(path: str, state) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as fh:
        pickle.dump({"version": CHECKPOINT_VERSION, "state": state}, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _load(path: str, kind, config: TrainConfig, n_params: int, seed: int):
    with open(path, "rb") as fh:
        saved = pickle.load(fh)
    if not isinstance(saved, dict) or saved.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a checkpoint of version {CHECKPOINT_VERSION}")
    state = saved["state"]
    if not isinstance(state, kind):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a {kind.__name__}")
    if (state.config, state.seed, state.n_params) != (config, seed, n_params):
        raise ValueError(f"{path} was written by a run with another config, seed or parameter count")
    return state


@dataclass
class Decision:
    """One accept/reject as mh/decision publishes it: ids and counts are the run's (global)."""
    iteration: int
    chain: int
    proposal_id: int
    record: IterationRecord
    best_proposal_id: int | None      # the run's best so far (its leading chain's best)
    best_score: float
    best_found_at: int                # training episodes of the run when that best was found
    episodes: int                     # training episodes of the run after this generation


class ChainSet:
    """`chains` independent Trainers run at once, with one numbering for the whole run.

    Generations: next_jobs() hands out the next batch of every chain that still trains (or
    has a held-out check queued) and nothing more until all of them are back, so the run is
    deterministic whatever order the results arrive in.  Chain c is the single-chain run
    of seed `seed * chains + c` with `episodes // chains` episodes: its chain, seeds and returns are
    exactly that run's, up to where the run stops.

    Numbering: episode ids, proposal ids and iterations are handed out in the order the jobs
    are issued (chain 0's batch first, then chain 1's, ...); the W_0 of chain c is proposal
    c.  Training episodes are counted over all chains (episodes.csv, budget, episodes to
    solve), a generation's episodes all counted at its end.  With chains = 1 every number is
    the Trainer's own.

    The run's best is the best of its leading chain: the one whose held-out check passed at
    the fewest run episodes (ties: lower index), else the one with the highest training score
    (Trainer best rule; ties: lower index).  With stop_when_solved the first pass ends
    training for every chain.  Only the leading chain's best gets the final held-out
    evaluation, so the held-out seeds never choose between chains.
    """

    def __init__(self, config: TrainConfig, n_params: int, seed: int, reward_threshold: float | None):
        if not 0 <= seed < TRAIN_SEED_STRIDE // config.chains:
            raise ValueError(f"seed must be in [0, {TRAIN_SEED_STRIDE // config.chains}) with {config.chains} "
                             f"chains (chain c uses seed * chains + c < {TRAIN_SEED_STRIDE}), got {seed}")
        self.config, self.seed, self.n_params = config, seed, n_params
        per_chain = replace(config, episodes=config.episodes // config.chains, chains=1)
        self.trainers = [Trainer(per_chain, n_params, chain_seed(seed, config.chains, c), reward_threshold) for c in range(config.chains)]
        self._proposal_ids = {(c, 0): c for c in range(config.chains)}    # (chain, own id) -> run id
        self._iterations: dict[tuple[int, int], int] = {}
        self._episodes_at = [{0: 0} for _ in self.trainers]   # chain's episodes_run -> run's, per generation
        self._rows_seen = [0] * len(self.trainers)
        self._history_seen = [0] * len(self.trainers)
        self.outstanding: dict[int, tuple[int, int]] = {}    # run episode id -> (chain, own episode id)
        self.next_episode_id = 1
        self.rows: list[EpisodeRow] = []
        self.decisions: list[Decision] = []
        self.episodes_run = 0
        self.final_chain: int | None = None
        self.final_eval: dict | None = None
        self.episodes_to_solve: int | None = None

    # -- numbering -------------------------------------------------------------------------
    def _run_proposal_id(self, c: int, own: int) -> int:
        if (c, own) not in self._proposal_ids:
            self._proposal_ids[(c, own)] = len(self._proposal_ids)
        return self._proposal_ids[(c, own)]

    def _run_iteration(self, c: int, own: int, role: str) -> int:
        if role == "heldout":        # iterations completed when queued: the chain's last one
            return self._iterations.get((c, own), 0)
        if (c, own) not in self._iterations:
            self._iterations[(c, own)] = len(self._iterations) + 1
        return self._iterations[(c, own)]

    def _issue(self, c: int, job: EpisodeJob) -> EpisodeJob:
        run_job = EpisodeJob(self.next_episode_id, self._run_proposal_id(c, job.proposal_id), job.role, job.seed,
                             job.theta, self._run_iteration(c, job.iteration, job.role))
        self.outstanding[run_job.episode_id] = (c, job.episode_id)
        self.next_episode_id += 1
        return run_job

    # -- jobs and results ------------------------------------------------------------------
    def next_jobs(self) -> list[EpisodeJob]:
        """The next generation's jobs ([] while one is outstanding or when finished)."""
        if self.outstanding or self.done:
            return []
        if self.final_chain is None:
            stopped = self.config.stop_when_solved and any(t.episodes_to_solve is not None for t in self.trainers)
            running = [] if stopped else [c for c, t in enumerate(self.trainers)
                                          if t.next_kind() in ("train", "check")]
            if running:
                return [self._issue(c, job) for c in running for job in self.trainers[c].next_jobs()]
            self.final_chain = self.leader()
        trainer = self.trainers[self.final_chain]
        jobs = [self._issue(self.final_chain, job) for job in trainer.next_jobs()]
        self._maybe_finish()
        return jobs

    def record_result(self, episode_id: int, episode_return: float, steps: int) -> bool:
        """Store one episode's return; False if the id is not outstanding (caller counts it)."""
        if episode_id not in self.outstanding or not math.isfinite(episode_return):
            return False
        c, own_id = self.outstanding.pop(episode_id)
        self.trainers[c].record_result(own_id, episode_return, steps)
        if not self.outstanding:
            self._end_generation()
        return True

    def _end_generation(self):
        fresh = []
        for c, trainer in enumerate(self.trainers):
            new_rows = trainer.rows[self._rows_seen[c]:]
            self._rows_seen[c] = len(trainer.rows)
            for r in new_rows:
                self.episodes_run += 1
                self.rows.append(EpisodeRow(self.episodes_run, self._iterations[(c, r.iteration)],
                                            self._proposal_ids[(c, r.proposal_id)], r.role, r.seed,
                                            r.episode_return, r.steps, r.accepted))
            fresh += [(c, rec) for rec in trainer.chain.history[self._history_seen[c]:]]
            self._history_seen[c] = len(trainer.chain.history)
        for c, trainer in enumerate(self.trainers):
            if trainer.episodes_run not in self._episodes_at[c]:
                self._episodes_at[c][trainer.episodes_run] = self.episodes_run
        lead = self.trainers[self.leader()]
        best_id = self.best_proposal_id
        for c, rec in fresh:
            self.decisions.append(Decision(self._iterations[(c, rec.iteration)], c,
                                           self._proposal_ids[(c, rec.proposal_id)], rec, best_id,
                                           lead.chain.best_return, self.best_found_at, self.episodes_run))
        self._maybe_finish()

    def _maybe_finish(self):
        if self.final_chain is None or not self.trainers[self.final_chain].done or self.final_eval is not None:
            return
        trainer = self.trainers[self.final_chain]
        self.final_eval = dict(trainer.final_eval, proposal_id=self._proposal_ids[(self.final_chain,
                                                                                   trainer.final_eval["proposal_id"])])
        if trainer.episodes_to_solve is not None:
            self.episodes_to_solve = self._episodes_at[self.final_chain][trainer.episodes_to_solve]

    # -- the run's best ----------------------------------------------------------------------
    def leader(self) -> int:
        if self.final_chain is not None:
            return self.final_chain
        solved = [(self._episodes_at[c][t.episodes_to_solve], c) for c, t in enumerate(self.trainers)
                  if t.episodes_to_solve is not None]
        if solved:
            return min(solved)[1]
        return max(range(len(self.trainers)), key=lambda c: (self.trainers[c].chain.best_return, -c))

    @property
    def best_chain(self) -> MHChain:
        return self.trainers[self.leader()].chain

    @property
    def best_proposal_id(self) -> int | None:
        c = self.leader()
        own = self.trainers[c].chain.best_proposal_id
        return None if own is None else self._proposal_ids[(c, own)]

    @property
    def best_found_at(self) -> int:
        c = self.leader()
        return self._episodes_at[c][self.trainers[c].best_found_at]

    @property
    def iterations(self) -> int:
        return sum(t.chain.iteration for t in self.trainers)

    @property
    def acceptance_rate(self) -> float:
        return sum(t.chain.accepted_count for t in self.trainers) / self.iterations if self.iterations else 0.0

    @property
    def clamped_likelihoods(self) -> int:
        return sum(t.chain.clamped_likelihoods for t in self.trainers)

    def chain_summaries(self) -> list[dict]:
        return [{"chain": c, "seed": t.seed, "episodes": t.episodes_run, "iterations": t.chain.iteration,
                 "acceptance_rate": t.chain.acceptance_rate,
                 "best_score": t.chain.best_return if math.isfinite(t.chain.best_return) else None,
                 "solved_at": None if t.episodes_to_solve is None else self._episodes_at[c][t.episodes_to_solve]}
                for c, t in enumerate(self.trainers)]

    @property
    def done(self) -> bool:
        return self.final_eval is not None

    # -- checkpoints ---------------------------------------------------------------------------
    @property
    def between_batches(self) -> bool:
        return not self.outstanding

    def save_checkpoint(self, path: str) -> None:
        if not self.between_batches:
            raise RuntimeError("checkpoint only between generations")
        _save(path, self)

    @classmethod
    def load_checkpoint(cls, path: str, config: TrainConfig, n_params: int, seed: int) -> "ChainSet":
        return _load(path, cls, config, n_params, seed)
