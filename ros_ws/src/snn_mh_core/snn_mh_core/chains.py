"""Several independent MH chains run at once, with one numbering for the whole run.

A batched plant gets 2 * chains episodes per generation instead of 2.  `ChainSet` is what
every front end drives; with chains = 1 it is exactly the single Trainer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import IterationRecord, MHChain
from snn_mh_core.seeds import TRAIN_SEED_STRIDE, Role, chain_seed
from snn_mh_core.trainer import EpisodeJob, EpisodeRow, Next, Trainer


@dataclass
class Decision:
    """One accept/reject as mh/decision publishes it: ids and counts are the run's (global)."""

    iteration: int
    chain: int
    proposal_id: int
    record: IterationRecord
    best_proposal_id: int | None  # the run's best so far (its leading chain's best)
    best_score: float
    best_found_at: int  # training episodes of the run when that best was found
    episodes: int  # training episodes of the run after this generation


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

    def __init__(
        self, config: TrainConfig, n_params: int, seed: int, reward_threshold: float | None
    ):
        if not 0 <= seed < TRAIN_SEED_STRIDE // config.chains:
            raise ValueError(
                f"seed must be in [0, {TRAIN_SEED_STRIDE // config.chains}) with {config.chains} "
                f"chains (chain c uses seed * chains + c < {TRAIN_SEED_STRIDE}), got {seed}"
            )
        self.config, self.seed, self.n_params = config, seed, n_params
        per_chain = replace(config, episodes=config.episodes // config.chains, chains=1)
        self.trainers = [
            Trainer(per_chain, n_params, chain_seed(seed, config.chains, c), reward_threshold)
            for c in range(config.chains)
        ]
        self._proposal_ids = {(c, 0): c for c in range(config.chains)}  # (chain, own id) -> run id
        self._iterations: dict[tuple[int, int], int] = {}
        self._episodes_at = [
            {0: 0} for _ in self.trainers
        ]  # chain's episodes_run -> run's, per generation
        self._rows_seen = [0] * len(self.trainers)
        self._history_seen = [0] * len(self.trainers)
        self.outstanding: dict[
            int, tuple[int, int]
        ] = {}  # run episode id -> (chain, own episode id)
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
        if role == Role.HELDOUT:  # iterations completed when queued: the chain's last one
            return self._iterations.get((c, own), 0)
        if (c, own) not in self._iterations:
            self._iterations[(c, own)] = len(self._iterations) + 1
        return self._iterations[(c, own)]

    def _issue(self, c: int, job: EpisodeJob) -> EpisodeJob:
        run_job = EpisodeJob(
            self.next_episode_id,
            self._run_proposal_id(c, job.proposal_id),
            job.role,
            job.seed,
            job.theta,
            self._run_iteration(c, job.iteration, job.role),
        )
        self.outstanding[run_job.episode_id] = (c, job.episode_id)
        self.next_episode_id += 1
        return run_job

    # -- jobs and results ------------------------------------------------------------------
    def next_jobs(self) -> list[EpisodeJob]:
        """The next generation's jobs ([] while one is outstanding or when finished)."""
        if self.outstanding or self.done:
            return []
        if self.final_chain is None:
            stopped = self.config.stop_when_solved and any(
                t.episodes_to_solve is not None for t in self.trainers
            )
            running = (
                []
                if stopped
                else [
                    c
                    for c, t in enumerate(self.trainers)
                    if t.next_kind() in (Next.TRAIN, Next.CHECK)
                ]
            )
            if running:
                return [
                    self._issue(c, job) for c in running for job in self.trainers[c].next_jobs()
                ]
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
            new_rows = trainer.rows[self._rows_seen[c] :]
            self._rows_seen[c] = len(trainer.rows)
            for r in new_rows:
                self.episodes_run += 1
                self.rows.append(
                    EpisodeRow(
                        self.episodes_run,
                        self._iterations[(c, r.iteration)],
                        self._proposal_ids[(c, r.proposal_id)],
                        r.role,
                        r.seed,
                        r.episode_return,
                        r.steps,
                        r.accepted,
                    )
                )
            fresh += [(c, rec) for rec in trainer.chain.history[self._history_seen[c] :]]
            self._history_seen[c] = len(trainer.chain.history)
        for c, trainer in enumerate(self.trainers):
            if trainer.episodes_run not in self._episodes_at[c]:
                self._episodes_at[c][trainer.episodes_run] = self.episodes_run
        lead = self.trainers[self.leader()]
        best_id = self.best_proposal_id
        for c, rec in fresh:
            self.decisions.append(
                Decision(
                    self._iterations[(c, rec.iteration)],
                    c,
                    self._proposal_ids[(c, rec.proposal_id)],
                    rec,
                    best_id,
                    lead.chain.best_return,
                    self.best_found_at,
                    self.episodes_run,
                )
            )
        self._maybe_finish()

    def _maybe_finish(self):
        if (
            self.final_chain is None
            or not self.trainers[self.final_chain].done
            or self.final_eval is not None
        ):
            return
        trainer = self.trainers[self.final_chain]
        self.final_eval = dict(
            trainer.final_eval,
            proposal_id=self._proposal_ids[(self.final_chain, trainer.final_eval["proposal_id"])],
        )
        if trainer.episodes_to_solve is not None:
            self.episodes_to_solve = self._episodes_at[self.final_chain][trainer.episodes_to_solve]

    # -- the run's best ----------------------------------------------------------------------
    def leader(self) -> int:
        if self.final_chain is not None:
            return self.final_chain
        solved = [
            (self._episodes_at[c][t.episodes_to_solve], c)
            for c, t in enumerate(self.trainers)
            if t.episodes_to_solve is not None
        ]
        if solved:
            return min(solved)[1]
        return max(
            range(len(self.trainers)), key=lambda c: (self.trainers[c].chain.best_return, -c)
        )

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
        return (
            sum(t.chain.accepted_count for t in self.trainers) / self.iterations
            if self.iterations
            else 0.0
        )

    @property
    def clamped_likelihoods(self) -> int:
        return sum(t.chain.clamped_likelihoods for t in self.trainers)

    def chain_summaries(self) -> list[dict]:
        return [
            {
                "chain": c,
                "seed": t.seed,
                "episodes": t.episodes_run,
                "iterations": t.chain.iteration,
                "acceptance_rate": t.chain.acceptance_rate,
                "best_score": t.chain.best_return if math.isfinite(t.chain.best_return) else None,
                "solved_at": None
                if t.episodes_to_solve is None
                else self._episodes_at[c][t.episodes_to_solve],
            }
            for c, t in enumerate(self.trainers)
        ]

    @property
    def done(self) -> bool:
        return self.final_eval is not None

    # -- checkpoints (snn_mh_core.checkpoint writes and reads the state) ---------------------
    @property
    def between_batches(self) -> bool:
        return not self.outstanding
