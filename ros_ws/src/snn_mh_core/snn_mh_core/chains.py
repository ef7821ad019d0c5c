"""Several independent MH chains run at once, with one numbering for the whole run.

A batched plant gets 2 * chains episodes per generation instead of 2.  `ChainSet` is what
every front end drives; with chains = 1 it is exactly the single Trainer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import BlockScales, IterationRecord, MHChain
from snn_mh_core.seeds import MAX_CHAIN_SEED, Role, chain_seed
from snn_mh_core.trainer import EpisodeJob, EpisodeRow, Next, Trainer, ValidationRow

if TYPE_CHECKING:  # only the type: warm_start reads run folders, which import chains
    from snn_mh_core.warm_start import WarmStart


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

    Generations: next_jobs() hands out the next batch of every chain that still trains or
    validates, and nothing more until all of them are back, so the run is deterministic
    whatever order the results arrive in.  Chain c is the single-chain run of seed
    `seed * chains + c` with `episodes // chains` plant episodes: its chain, seeds and returns
    are exactly that run's, up to where the run stops.

    Numbering: episode ids, proposal ids and iterations are handed out in the order the jobs
    are issued (chain 0's batch first, then chain 1's, ...); the W_0 of chain c is proposal
    c.  Training and validation episodes are counted over all chains (episodes.csv,
    validation.csv, budget, episodes to solve), a generation's episodes all counted at its
    end.  With chains = 1 every number is the Trainer's own.

    The run's best is the best of its leading chain: the one whose validation check passed
    at the fewest run plant episodes (ties: the earlier found, then the lower index), else
    the one with the highest training score (Trainer best rule; ties: lower index).  With
    stop_when_solved the first pass ends training for every chain.  Only the leading chain's
    best is tested, so test results never choose between chains.

    Start: each chain's W_0 is a draw from the prior with its own seed, or with `init` (a warm
    start, snn_mh_core.warm_start) the same theta_init for every chain.
    """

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
        """`scales`: every chain's per-block prior and step factors (BlockScales.of(config.mh,
        the policy's layout); None: all 1)."""
        limit = MAX_CHAIN_SEED // config.chains
        if not 0 <= seed < limit:
            raise ValueError(
                f"seed must be in [0, {limit}) with {config.chains} chains (chain c uses "
                f"seed * chains + c < {MAX_CHAIN_SEED}), got {seed}"
            )
        self.config, self.seed, self.n_params = config, seed, n_params
        per_chain = replace(config, episodes=config.episodes // config.chains, chains=1)
        self.trainers = [
            Trainer(
                per_chain,
                n_params,
                chain_seed(seed, config.chains, c),
                reward_threshold,
                return_bounds,
                init,
                scales,
            )
            for c in range(config.chains)
        ]
        self.init = init  # every chain starts at init's theta (None: each at a prior draw)
        self._proposal_ids = {(c, 0): c for c in range(config.chains)}  # (chain, own) -> run id
        self._iterations: dict[tuple[int, int], int] = {}
        # per chain: its training episodes at a generation's end -> the run's
        self._episodes_at = [{0: 0} for _ in self.trainers]
        self._rows_seen = [0] * len(self.trainers)
        self._validation_seen = [0] * len(self.trainers)
        self._history_seen = [0] * len(self.trainers)
        self._solved_at: dict[int, tuple[int, int]] = {}  # chain -> run (training, validation)
        self.outstanding: dict[int, tuple[int, int]] = {}  # run episode id -> (chain, own id)
        self.next_episode_id = 1
        self.rows: list[EpisodeRow] = []
        self.validation_rows: list[tuple[int, ValidationRow]] = []  # (chain, row), run-numbered
        self.decisions: list[Decision] = []
        self.episodes_run = 0  # training episodes of the run
        self.validation_run = 0  # validation episodes of the run
        self.run_id: str | None = None  # set by the front end; names the run in its messages
        self.node_counters: dict = {}  # a front end's own counters, carried across resumes
        self.final_chain: int | None = None
        self.final_eval: dict | None = None
        self.episodes_to_solve: int | None = None  # run training episodes when found
        self.plant_episodes_to_solve: int | None = None  # run training + validation at the pass
        self.solved_after: tuple[int, int] | None = None  # (training, validation) at the pass

    # -- numbering -------------------------------------------------------------------------
    def _run_proposal_id(self, c: int, own: int) -> int:
        if (c, own) not in self._proposal_ids:
            self._proposal_ids[(c, own)] = len(self._proposal_ids)
        return self._proposal_ids[(c, own)]

    def _run_iteration(self, c: int, own: int, role: str) -> int:
        if role not in (Role.PROPOSAL, Role.CURRENT):  # iterations completed: the chain's last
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
                t.validated is not None for t in self.trainers
            )
            running = (
                []
                if stopped
                else [
                    c
                    for c, t in enumerate(self.trainers)
                    if t.next_kind() in (Next.TRAIN, Next.VALIDATE)
                ]
            )
            if running:
                return [
                    self._issue(c, job) for c in running for job in self.trainers[c].next_jobs()
                ]
            self.final_chain = self.leader()  # fixed before any test episode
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
            for r in trainer.rows[self._rows_seen[c] :]:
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
            self._rows_seen[c] = len(trainer.rows)
            for v in trainer.validation_rows[self._validation_seen[c] :]:
                self.validation_run += 1
                self.validation_rows.append(
                    (
                        c,
                        replace(
                            v,
                            episode=self.validation_run,
                            proposal_id=self._proposal_ids[(c, v.proposal_id)],
                            after_training_episodes=self.episodes_run,
                        ),
                    )
                )
            self._validation_seen[c] = len(trainer.validation_rows)
            fresh += [(c, rec) for rec in trainer.chain.history[self._history_seen[c] :]]
            self._history_seen[c] = len(trainer.chain.history)
        for c, trainer in enumerate(self.trainers):
            if trainer.episodes_run not in self._episodes_at[c]:
                self._episodes_at[c][trainer.episodes_run] = self.episodes_run
            if trainer.validated is not None and c not in self._solved_at:
                self._solved_at[c] = (self.episodes_run, self.validation_run)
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
        c = self.final_chain
        trainer = self.trainers[c]
        self.final_eval = dict(
            trainer.final_eval,
            proposal_id=self._proposal_ids[(c, trainer.final_eval["proposal_id"])],
        )
        if c in self._solved_at:
            self.episodes_to_solve = self._episodes_at[c][trainer.episodes_to_solve]
            self.plant_episodes_to_solve = sum(self._solved_at[c])
            self.solved_after = self._solved_at[c]

    # -- the run's best ----------------------------------------------------------------------
    def leader(self) -> int:
        if self.final_chain is not None:
            return self.final_chain
        if self._solved_at:
            return min(
                self._solved_at,
                key=lambda c: (
                    sum(self._solved_at[c]),
                    self._episodes_at[c][self.trainers[c].episodes_to_solve],
                    c,
                ),
            )
        return max(
            range(len(self.trainers)), key=lambda c: (self.trainers[c].chain.best_return, -c)
        )

    @property
    def best_chain(self) -> MHChain:
        return self.trainers[self.leader()].chain

    def chosen_best(self):
        """(run proposal id, theta) of what the run returns: the leader's chosen best."""
        c = self.leader()
        own, theta = self.trainers[c].chosen_best()
        return self._proposal_ids[(c, own)], theta

    @property
    def best_proposal_id(self) -> int | None:
        c = self.leader()
        trainer = self.trainers[c]
        own = (
            trainer.validated.proposal_id
            if trainer.validated is not None
            else trainer.chain.best_proposal_id
        )
        return None if own is None else self._proposal_ids[(c, own)]

    @property
    def best_found_at(self) -> int:
        c = self.leader()
        trainer = self.trainers[c]
        found = (
            trainer.validated.found_at if trainer.validated is not None else trainer.best_found_at
        )
        return self._episodes_at[c][found]

    @property
    def iterations(self) -> int:
        return sum(t.chain.iteration for t in self.trainers)

    @property
    def acceptance_rate(self) -> float:
        accepted = sum(t.chain.accepted_count for t in self.trainers)
        return accepted / self.iterations if self.iterations else 0.0

    @property
    def clamped_likelihoods(self) -> int:
        return sum(t.chain.clamped_likelihoods for t in self.trainers)

    @property
    def checks_run(self) -> int:
        return sum(t.checks_run for t in self.trainers)

    @property
    def checks_passed(self) -> int:
        return sum(t.validated is not None for t in self.trainers)

    def plant_steps(self) -> dict:
        steps = {
            k: sum(t.steps[k] for t in self.trainers) for k in ("training", "validation", "test")
        }
        return {**steps, "total": sum(steps.values())}

    def chain_summaries(self) -> list[dict]:
        out = []
        for c, t in enumerate(self.trainers):
            best = t.chain.best_return
            out.append(
                {
                    "chain": c,
                    "seed": t.seed,
                    "episodes": t.episodes_run,
                    "validation_episodes": t.validation_run,
                    "iterations": t.chain.iteration,
                    "acceptance_rate": t.chain.acceptance_rate,
                    "checks": t.checks_run,
                    "best_score": best if math.isfinite(best) else None,
                    "solved_at": (
                        None
                        if t.episodes_to_solve is None
                        else self._episodes_at[c][t.episodes_to_solve]
                    ),
                }
            )
        return out

    @property
    def done(self) -> bool:
        return self.final_eval is not None

    # -- checkpoints (snn_mh_core.checkpoint writes and reads the state) ---------------------
    @property
    def between_batches(self) -> bool:
        return not self.outstanding
