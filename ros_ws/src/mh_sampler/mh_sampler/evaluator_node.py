"""evaluator node: runs a trained network on test seeds through the graph and writes the report.

    sub  plant/info          (LATCHED_QOS)   the plant: must fit the network (else exit 2)
    sub  policy/layout       (LATCHED_QOS)   the policy: must run the network as the file says
    pub  mh/episode_request  (CONTROL_QOS)   one per episode: role "test", seed 4.1e9 + i,
                                             the network's theta
    sub  mh/episode_result   (CONTROL_QOS)   the return of exactly one requested episode
    sub  /diagnostics        (DIAGNOSTICS_QOS) what the plant and policy report dropping
    sub  plant/state         (STEP_QOS)      episodes=0 only: how far the running episode got

The sampler's counterpart for a finished run: no chain, no decisions, one network.  The network
is the `params_file`'s (a run folder's best_params.json) or, without one, the network that a
snn_policy started with params_file announces in its layout.  Every request carries that theta,
so a deployed policy can check that it runs what is being scored.

Everything between the jobs and the results is the contract's episode client
(snn_mh_contract.requester.EpisodeClient), the one the sampler uses: the same id rules, aborted
episodes re-run under the next attempt (max_attempts, then exit 3), a restarted plant's episodes
re-run at once, conflicts, time-outs; episodes go out up to each worker's batch_size + 1 at a
time.

`episodes` N > 0: once N results are in, evaluation.json and evaluation.png are written
(snn_mh_core.evaluation) and the node exits 0.  `episodes` 0: episodes run one after the other until
SIGINT or SIGTERM; the report (uptime, falls, mean steps) is written then and the node exits 0.
"""

from __future__ import annotations

import os
import time

from std_msgs.msg import Float64MultiArray

from mh_sampler.evaluator_settings import PARAMETERS, EvaluatorSettings
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import (
    EXIT_OK,
    EXIT_WRITE_FAILED,
    ConfigError,
    declare_table,
    run_node,
)
from snn_mh_contract.requester import RequesterNode
from snn_mh_core.best_params import (
    BestParamsError,
    check_against,
    check_layout,
    from_layout,
    load_best_params,
)
from snn_mh_core.evaluation import (
    EvaluatedEpisode,
    evaluation_report,
    evaluation_seed,
    summary_line,
    write_evaluation,
)
from snn_mh_core.hold import hold_problem
from snn_mh_core.params import from_flat
from snn_mh_core.seeds import Role
from snn_mh_core.trainer import EpisodeJob


class Evaluator(RequesterNode):
    def __init__(self):
        super().__init__("evaluator")
        try:
            self.settings = from_flat(EvaluatorSettings, declare_table(self, PARAMETERS))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        s = self.settings
        self.net = None
        if s.params_file:
            try:
                self.net = load_best_params(s.params_file)
            except BestParamsError as exc:
                raise ConfigError(f"params_file: {exc}") from exc
        self.output_dir = s.output_dir or (
            os.path.dirname(os.path.abspath(s.params_file)) if s.params_file else ""
        )
        if not self.output_dir:
            raise ConfigError("set params_file (a best_params.json) or output_dir")
        self.continuous = s.episodes == 0

        self.stopped_cleanly = False  # episodes=0: stopped by a signal, report written
        self.open_requester(s.requester, hardware_id="evaluator")
        if self.continuous:
            self.create_subscription(Float64MultiArray, c.TOPIC_STATE, self.on_state, c.STEP_QOS)
        self.issued = 0  # episodes handed to the client (episode i has id i + 1)
        self.scored: list[EvaluatedEpisode] = []
        self.live_steps: dict[int, int] = {}  # episode_id -> last step seen (episodes=0)
        self.started_at: float | None = None
        self.last_progress = 0.0
        what = "until stopped" if self.continuous else f"{s.episodes} episodes"
        self.get_logger().info(
            f"waiting for plant/info and policy/layout ({what}; network: "
            f"{s.params_file or 'the one the policy deploys'}; output_dir={self.output_dir})"
        )

    # -- the episode client's job source (snn_mh_contract.requester.JobSource) ------------------
    def problem(self, plant: c.PlantInfo, layout: dict) -> str | None:
        """The plant must fit the network and the policy must run it as the file says (both
        checks in snn_mh_core.best_params)."""
        if self.net is None:  # no params_file: evaluate the network the policy deploys
            try:
                self.net = from_layout(layout)
            except BestParamsError as exc:
                return str(exc)
        return (
            check_against(self.net, plant.__dict__)
            or check_layout(self.net, layout)
            or hold_problem(self.settings.hold_s, plant.max_episode_steps, plant.control_period_s)
        )

    def start(self, plant: c.PlantInfo, layout: dict) -> bool:
        self.started_at = time.monotonic()
        self.get_logger().info(
            f"evaluating {self.net.describe()} on {plant.env_id} ({plant.plant}, {plant.timing}, "
            f"batch {plant.batch_size}): "
            + (
                "episodes until stopped"
                if self.continuous
                else f"{self.settings.episodes} episodes"
            )
        )
        return True

    def jobs(self, idle: bool, room: int) -> list[EpisodeJob]:
        out = []
        while (self.continuous or self.issued < self.settings.episodes) and len(out) < room:
            out.append(self.next_job())
        if not out and idle and not self.continuous and self.issued >= self.settings.episodes:
            self.complete()
        return out

    def next_job(self) -> EpisodeJob:
        i = self.issued
        self.issued += 1
        return EpisodeJob(
            episode_id=i + 1,
            proposal_id=self.net.proposal_id or 0,
            role=Role.TEST,
            seed=evaluation_seed(i),
            theta=self.net.theta_array,
            iteration=0,
        )

    def take(self, job, res: c.EpisodeResult, worker: str) -> None:
        self.live_steps.pop(res.episode_id, None)
        self.scored.append(
            EvaluatedEpisode(
                episode_id=res.episode_id,
                seed=res.seed,
                episode_return=res.episode_return,
                steps=res.steps,
                terminated=res.terminated,
                truncated=res.truncated,
                deadline_misses=res.deadline_misses,
                seeded=res.seeded,
            )
        )
        self.progress()

    def on_state(self, msg: Float64MultiArray):
        """episodes=0: the step each running episode has reached, for the uptime at the stop."""
        plant = self.client.plant
        if plant is None:
            return
        rows = self.counters.decode(c.decode_states, msg, "state", plant.obs_dim)
        for row in rows or []:
            f = self.client.ledger.in_flight.get(row.episode_id)
            if f is not None and f.attempt == row.attempt:
                self.live_steps[row.episode_id] = row.step

    def progress(self, force: bool = False):
        now = time.monotonic()
        if not force and now - self.last_progress < self.settings.progress_period_s:
            return
        n = len(self.scored)
        if not n:
            return
        self.last_progress = now
        mean = sum(e.episode_return for e in self.scored) / n
        falls = sum(e.terminated for e in self.scored)
        total = "" if self.continuous else f"/{self.settings.episodes}"
        self.get_logger().info(
            f"episodes {n}{total}: mean return {mean:.1f}, {falls} terminated, "
            f"{sum(e.deadline_misses for e in self.scored)} deadline misses, "
            f"{now - self.started_at:.0f} s"
        )

    def tick(self):
        if self.started_at is not None:
            self.progress()

    # -- end ------------------------------------------------------------------------------------
    def report(self, continuous: dict | None = None) -> bool:
        """Write evaluation.json and evaluation.png; False (after an error line) if it cannot."""
        report = evaluation_report(
            self.net,
            self.client.plant.__dict__,
            self.scored,
            wall_time_s=time.monotonic() - self.started_at,
            counters=self.counters.snapshot(),
            continuous=continuous,
            hold_s=self.settings.hold_s or None,
        )
        try:
            path, png = write_evaluation(self.output_dir, report, self.scored)
        except OSError as exc:
            self.client.fail(
                EXIT_WRITE_FAILED, f"cannot write the evaluation: {exc.strerror or exc}"
            )
            return False
        self.get_logger().info(f"done: {summary_line(report)}; wrote {path} and {png}")
        return True

    def complete(self):
        if self.report():
            self.finished.set_result(EXIT_OK)

    def close(self):
        """At shutdown; in the episodes=0 mode the signal is the end of the evaluation."""
        if self.continuous and self.started_at is not None and not self.finished.done():
            unfinished = sum(
                self.live_steps.get(e, 0) for e in self.client.ledger.in_flight
            )  # the running episode's steps so far: uptime, not an episode
            if self.report({"unfinished_steps": unfinished, "stopped_by": "signal"}):
                self.stopped_cleanly = True
        super().close()


def main(args=None):
    made: list[Evaluator] = []

    def factory():
        made.append(Evaluator())
        return made[0]

    code = run_node(factory, args, until_finished=True)
    node = made[0] if made else None
    if code == 130 and node is not None and node.continuous:  # episodes=0: a signal ends it
        if node.stopped_cleanly:
            code = EXIT_OK
        elif node.finished.done():
            code = node.finished.result()  # the report could not be written
    raise SystemExit(code)


if __name__ == "__main__":
    main()
