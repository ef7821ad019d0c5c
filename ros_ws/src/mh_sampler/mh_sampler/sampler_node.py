"""mh_sampler node: runs reward-driven MH training over the ROS graph and writes the run folder.

    sub  plant/info          (LATCHED_QOS)   env id, sizes, reward threshold
    sub  policy/layout       (LATCHED_QOS)   how many parameters, what they mean
    pub  mh/episode_request  (CONTROL_QOS)   one per episode: ids, role, seed, theta
    sub  mh/episode_result   (CONTROL_QOS)   the return of exactly one requested episode
    sub  /diagnostics        (DIAGNOSTICS_QOS) what its plants and policies report dropping
    pub  mh/decision         (CONTROL_QOS)   accept/reject of every iteration
    pub  mh/run_info         (LATCHED_QOS)   the run's id, seed and configuration
    pub  mh/progress         (CONTROL_QOS)   progress figures every 2-10 s (mh_sampler.progress)

The MH logic lives in snn_mh_core (chains, trainer, mh); everything between the jobs and the
results -- workers, ids and attempts, aborts, conflicts, restarted plants, time-outs -- is the
contract's episode client (snn_mh_contract.requester.EpisodeClient), the same the evaluator
uses; the parameters are mh_sampler.settings.  This node is the client's job source: it hands
out the chain set's jobs a generation at a time, feeds back the returns, publishes decisions and
progress, checkpoints between batches, and writes the run folder when training and the final
test are done, then exits.

Workers: by default one policy + plant pair in the node's own namespace; with workers:=auto (or
a list of namespaces) every namespace <ns> with a <ns>/plant/info topic is a worker pair
(docs/distributed.md).
"""

from __future__ import annotations

import math
import os
import time
import uuid

from std_msgs.msg import String

from mh_sampler.progress import ProgressTracker
from mh_sampler.settings import PARAMETERS, configs
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    EXIT_CONFIG_ERROR,
    EXIT_OK,
    EXIT_WRITE_FAILED,
    ConfigError,
    declare_table,
    run_node,
)
from snn_mh_contract.requester import EXIT_FAILED, RequesterNode
from snn_mh_core import checkpoint, warm_start
from snn_mh_core.chains import ChainSet
from snn_mh_core.mh import BlockScales
from snn_mh_core.run_folder import best_params, budget_line, summarize, write_run_folder


class MhSampler(RequesterNode):
    def __init__(self):
        super().__init__("mh_sampler")
        self.values = declare_table(self, PARAMETERS)
        try:  # checked now; the plant's autos are filled in when it announces itself (start)
            settings, self.train_config, self.params = configs(self.values)
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.settings = settings
        self.seed, self.output_dir = settings.seed, settings.output_dir
        try:  # a source that cannot start the run is refused before any graph is up
            self.init = warm_start.load(settings.init_from) if settings.init_from else None
        except warm_start.WarmStartError as exc:
            raise ConfigError(str(exc)) from exc

        self.decision_pub = self.create_publisher(String, c.TOPIC_DECISION, c.CONTROL_QOS)
        self.run_info_pub = self.create_publisher(String, c.TOPIC_RUN_INFO, c.LATCHED_QOS)
        self.progress_pub = self.create_publisher(String, c.TOPIC_PROGRESS, c.CONTROL_QOS)
        self.progress: ProgressTracker | None = None  # from the start of training
        self.chains: ChainSet | None = None
        self.train_started_at = None
        self.decisions_sent = 0
        self.open_requester(settings.requester, hardware_id="mh_sampler")
        self.get_logger().info(
            f"waiting for plant/info and policy/layout (seed={self.seed}, "
            f"budget={self.train_config.episodes} episodes, workers="
            f"{settings.requester.workers or 'own namespace'}, output_dir={self.output_dir})"
        )

    # -- the episode client's job source (snn_mh_contract.requester.JobSource) ------------------
    def problem(self, plant: c.PlantInfo, layout: dict) -> str | None:
        return None  # the first ready worker defines the run; the client refuses unlike ones

    def start(self, plant: c.PlantInfo, layout: dict) -> bool:
        # what the run was started with, its autos now the plant's
        _, self.train_config, self.params = configs(
            self.values, plant.timing, plant.max_episode_steps
        )
        why = self.init and self.init.mismatch(plant.__dict__, layout)
        try:  # prior_scales / proposal_scales name blocks of this policy's layout
            self.scales = BlockScales.of(self.train_config.mh, layout)
        except ValueError as exc:
            why = why or str(exc)
        if why:
            self.client.fail(EXIT_CONFIG_ERROR, why)
            return False
        self.chains = self.new_or_resumed_chains(plant, layout)
        if self.chains is None:
            return False
        self.run_info_pub.publish(
            c.encode_json(
                {
                    "run_id": self.chains.run_id,
                    "seed": self.seed,
                    "config": self.run_config(),
                    "transport": "ros2",
                }
            )
        )
        self.train_started_at = time.monotonic()
        self.progress = ProgressTracker(self.chains, self.train_started_at, plant.control_period_s)
        self.get_logger().info(
            f"training {plant.env_id} on plant {plant.plant}: {layout['n_params']} parameters, "
            f"{layout['n_neurons']} neurons"
            + ("" if self.init is None else f", every chain from {self.init.run}'s best")
        )
        return True

    def jobs(self, idle: bool, room: int) -> list:
        """The chain set's next generation, once the last one is all back."""
        if not idle:
            return []
        jobs = self.chains.next_jobs()
        self.progress.observe(self.chains, time.monotonic())
        if self.chains.done:
            self.complete()
        return jobs

    def take(self, job, res: c.EpisodeResult, worker: str) -> None:
        if self.chains.record_result(res.episode_id, res.episode_return, res.steps):
            self.progress.record(job.role, time.monotonic(), res.steps)
        # decisions go out before the checkpoint: killed in between, the resumed run publishes
        # the same decision again (harmless for a bag), instead of never (a hole in the bag)
        self.publish_decisions()
        self.checkpoint()

    # -- the chain set and its checkpoint --------------------------------------------------------
    def new_or_resumed_chains(self, plant: c.PlantInfo, layout: dict):
        legacy = checkpoint.legacy_checkpoint(self.output_dir)
        if legacy is not None:
            self.client.fail(
                EXIT_FAILED,
                f"{legacy} is a checkpoint of an older version, in a format that can run code "
                f"when loaded; it is not read. Resume it with the version that wrote it, or "
                f"delete it (or use another output_dir) to train afresh",
            )
            return None
        path = checkpoint.path_in(self.output_dir)
        if not (self.settings.resume and os.path.isfile(path)):
            if os.path.isfile(os.path.join(self.output_dir, "summary.json")):
                self.get_logger().warning(
                    f"{self.output_dir} holds a finished run; training afresh replaces its files"
                )
            chains = ChainSet(
                self.train_config,
                layout["n_params"],
                self.seed,
                plant.reward_threshold,
                plant.return_bounds,
                self.init,
                self.scales,
            )
            chains.run_id = uuid.uuid4().hex  # names this run in mh/run_info and its bags
            return chains
        try:
            chains = checkpoint.load(
                path, self.train_config, layout["n_params"], self.seed, self.init, self.scales
            )
        except checkpoint.CheckpointError as exc:
            self.client.fail(EXIT_FAILED, f"cannot resume: {exc}")
            return None
        self.decisions_sent = len(chains.decisions)
        self.counters.restore(chains.node_counters)  # what the run counted before the resume
        self.counters.count("resumed")
        # at once, before any request: bag_check takes what the run carried over from this
        # report when it checks the resumed run's later bag alone (docs/bags.md)
        self.counters.publish()
        self.get_logger().warning(
            f"resuming from {path}: {chains.episodes_run} training episodes, "
            f"{chains.iterations} iterations, acceptance {chains.acceptance_rate:.2f}"
        )
        return chains

    def checkpoint(self):
        if self.chains.between_batches and not self.chains.done:
            # the node's counters go into the checkpoint too: summary.json covers the whole
            # run across resumes
            self.chains.node_counters = self.counters.state()
            try:
                os.makedirs(self.output_dir, exist_ok=True)
                checkpoint.save(checkpoint.path_in(self.output_dir), self.chains)
            except OSError as exc:
                self.cannot_write("the checkpoint", exc)

    def cannot_write(self, what: str, exc: OSError):
        """A full disk or an unwritable folder: stop with one line, keep what is complete."""
        self.client.fail(
            EXIT_WRITE_FAILED,
            f"cannot write {what} in {self.output_dir}: {exc.strerror or exc}; stopping (the "
            f"last complete checkpoint is kept: start again on the same output_dir to resume)",
        )

    def publish_decisions(self):
        decisions = self.chains.decisions
        while self.decisions_sent < len(decisions):
            d = decisions[self.decisions_sent]
            rec = d.record
            self.decisions_sent += 1
            self.decision_pub.publish(
                c.encode_json(
                    {
                        "iteration": d.iteration,
                        "chain": d.chain,
                        "proposal_id": d.proposal_id,
                        "r_proposal": rec.r_proposal,
                        "r_current": rec.r_current,
                        "log_p": max(rec.log_p, -1e300),
                        "u": rec.u,
                        "accepted": rec.accepted,
                        "best_proposal_id": d.best_proposal_id,
                        "best_score": d.best_score if math.isfinite(d.best_score) else None,
                        "best_found_at": d.best_found_at,
                        "episodes": d.episodes,
                    }
                )
            )
            self.counters.count("published.mh/decision")
            if d.iteration % 25 == 0:
                self.get_logger().info(
                    f"iteration {d.iteration}: episodes {d.episodes}, "
                    f"R'={rec.r_proposal:.1f} R={rec.r_current:.1f}, acceptance "
                    f"{self.chains.acceptance_rate:.2f}, best {d.best_score:.1f}"
                )

    # -- the timer --------------------------------------------------------------------------------
    def tick(self):
        self.report_progress(time.monotonic())

    def report_progress(self, now: float, final: bool = False):
        """A progress line and an mh/progress message when one is due (mh_sampler.progress);
        final: the last message, when the run folder is written (published, not logged)."""
        if self.progress is None:
            return
        p = self.progress.snapshot(
            self.chains, now, self.client.in_flight, run_id=self.chains.run_id
        )
        if not (final or self.progress.due(p, now)):
            return
        self.progress.mark(p, now)
        if not final:
            self.get_logger().info(p.line())
        self.progress_pub.publish(c.encode_json(p.to_json()))
        if not final:  # (the last one is counted in complete(), before the counters are fixed)
            self.counters.count(f"published.{c.TOPIC_PROGRESS}")

    def run_config(self) -> dict:
        # what the run was started with (mh/run_info carries it too); the workers that served it
        # are known only at the end: summary.json's worker_namespaces
        return {
            **self.params,
            "policy_settings": self.client.layout.get("settings", {}),
            "plant": self.client.plant.__dict__,
            "init": None if self.init is None else self.init.as_dict(),  # rebuilds the start
        }

    # -- end ---------------------------------------------------------------------------------------
    def complete(self):
        plant, layout = self.client.plant, self.client.layout
        # the last mh/progress (below) is counted before the counters are fixed: summary.json's
        # counters are this node's last /diagnostics report, which bag_report reads back
        self.counters.count(f"published.{c.TOPIC_PROGRESS}")
        now = time.monotonic()  # (the last mh/progress's elapsed_s is this wall time too)
        summary = summarize(
            self.chains,
            plant.__dict__,
            layout,
            self.run_config(),
            wall_time_s=now - self.train_started_at,
            transport="ros2",
            counters=self.counters.freeze(),
        )
        if self.client.multi:
            summary["worker_namespaces"] = sorted(self.client.workers)
        try:
            write_run_folder(
                self.output_dir,
                summary,
                self.chains,
                best_params(self.chains, plant.__dict__, layout),
            )
        except OSError as exc:
            self.cannot_write("the run folder", exc)
            return
        self.report_progress(now, final=True)
        try:  # the run is complete: nothing to resume (a new start trains afresh)
            os.remove(checkpoint.path_in(self.output_dir))
        except FileNotFoundError:
            pass
        self.get_logger().info(
            f"done: {budget_line(summary)}; run folder {os.path.abspath(self.output_dir)}"
        )
        self.finished.set_result(EXIT_OK)


def main(args=None):
    raise SystemExit(run_node(MhSampler, args, until_finished=True))


if __name__ == "__main__":
    main()
