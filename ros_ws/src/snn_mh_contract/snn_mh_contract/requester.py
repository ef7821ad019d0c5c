"""The requesting side of the contract: one episode client for every node that asks plants for
episodes -- the sampler (training) and the evaluator (a trained network's test).

    per worker (a policy + plant pair in namespace <ns>; "" = the node's own namespace):
    sub  <ns>/plant/info          (LATCHED_QOS)      the plant (its topic's one publisher: a
                                                     forger's is dropped); one of another major
                                                     contract version ends the run (exit 2)
    sub  <ns>/policy/layout       (LATCHED_QOS)      the parameter layout of its policy
    pub  <ns>/mh/episode_request  (CONTROL_QOS)      one per episode attempt
    sub  <ns>/mh/episode_result   (CONTROL_QOS)      the return of one requested episode
    sub  /diagnostics             (DIAGNOSTICS_QOS)  its plant's and policy's request drops, steps

The node hands the client a `JobSource` -- what to run (snn_mh_core.trainer.EpisodeJob) and what
to do with a scored result -- and the client does everything in between, by the rules of
docs/topics.md ("Id rules", "Worker namespaces", "Timeouts and re-requests"):

* workers: the node's own pair, a list of namespaces, or every namespace that publishes
  plant/info (workers:=auto), joining and leaving at any time (snn_mh_contract.workers);
* ids and attempts: which episode runs on which worker under which attempt and which result
  counts (snn_mh_contract.dispatch.EpisodeLedger): a result is used only if it names an
  outstanding episode, its attempt, proposal, role and seed, from the worker it is assigned to;
* aborts: re-run under attempt + 1, up to max_attempts, then the run ends (exit 3);
* conflicts: more than one publisher on a worker's topics pauses the worker, results are dropped
  and what was in flight is re-run once it is over; a plant or policy that reports dropping
  requests as `request_conflict` (a second publisher too short-lived for the graph to show) has
  the worker's episodes in flight re-run at once under the next attempt;
* restarts: a plant that announces itself again has the worker's episodes re-run at once;
* time-outs: an episode without a result for episode_timeout_s while its worker's plant is not
  stepping is requested again (or moved to another ready worker); the run ends (exit 3) with the
  plant's own reason if the plant or the policy reported dropping requests sent to it, and after
  max_timeouts time-outs of one episode in a row.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from snn_mh_contract import contract as c
from snn_mh_contract.announcements import CONFIRM, DROPPED, TAKEN, Announcements
from snn_mh_contract.dispatch import EpisodeLedger, Verdict, timeout_line
from snn_mh_contract.node_support import EXIT_CONFIG_ERROR, EXIT_NO_PROGRESS, DropCounters
from snn_mh_contract.workers import GraphView, PeerWatch, WorkerEvent, WorkerPool, same_plant
from snn_mh_core.params import AUTO_COUNT, in_range, param, positive_finite, validate

EXIT_FAILED = EXIT_NO_PROGRESS  # an episode that always aborts, a graph that never came up
ENDPOINT_REFRESH_S = 1.0  # how often the worker nodes' names are looked up (for /diagnostics)
TICK_S = 0.25  # the requester's timer: discovery, start-up, conflicts, time-outs


def _workers_rule():
    def check(v):
        return v in ("", "auto") or all(ns.strip().startswith("/") for ns in v.split(","))

    return check, "'', 'auto' or a list /ns1,/ns2,..."


def abort_reason_key(reason: str) -> str:
    """A plant's abort reason as a counter key (episodes_aborted.<key>): the reason itself if
    it is a short identifier (policy_timeout, deadline_misses, ...), else "other"."""
    ok = 0 < len(reason) <= 40 and reason.replace("_", "").isalnum() and reason.isascii()
    return reason if ok else "other"


@dataclass(frozen=True)
class RequesterSettings:
    """How a node that requests episodes treats its workers (the sampler's and the evaluator's
    parameters of the same names)."""

    episode_timeout_s: float = param(
        60.0,
        "an episode without result for this long while its plant is not stepping is requested "
        "again (or moved to another worker)",
        positive_finite(),
    )
    max_timeouts: int = param(
        3,
        "time-outs in a row of one episode after which the run ends (exit 3): its worker "
        "cannot run it",
        in_range(1, 1000),
    )
    max_attempts: int = param(
        5, "aborted runs of one episode before the run fails (exit 3)", in_range(1, 1000)
    )
    max_in_flight: int = param(
        AUTO_COUNT,
        "episode requests outstanding at once per worker (-1: the plant's batch_size + 1, so "
        "it always has one queued; 0, its earlier spelling, is taken too)",
        (lambda v: v == AUTO_COUNT or 1 <= v <= 100000, "-1 (auto) or in [1, 100000]"),
        old_auto=(0,),
    )
    min_request_subscribers: int = param(
        2,
        "start only when this many nodes subscribe to a worker's mh/episode_request (plant + "
        "policy; +1 for a recorder)",
        in_range(0, 10000),
    )
    conflict_timeout_s: float = param(
        120.0,
        "give up (exit 3) if more than one plant, policy or request publisher stays this long "
        "(a SIGKILLed node stays in the graph until its DDS lease expires, about 20 s)",
        positive_finite(),
    )
    workers: str = param(
        "",
        "where the policy + plant pairs are: '' = this node's own namespace (one pair); "
        "'auto' = every namespace that publishes plant/info; or a comma-separated list of "
        "namespaces, e.g. /w0,/w1",
        _workers_rule(),
    )
    min_workers: int = param(
        1,
        "start only once this many workers are ready (workers:=auto or a list); more may "
        "join later at any time",
        in_range(1, 10000),
    )
    startup_timeout_s: float = param(
        60.0,
        "wait this long for plant/info, policy/layout and the request subscribers (then exit 3)",
        positive_finite(),
    )

    def __post_init__(self):
        validate(self)


class JobSource(Protocol):
    """What a node that requests episodes decides; EpisodeClient calls these."""

    def problem(self, plant: c.PlantInfo, layout: dict) -> str | None:
        """Why this worker's plant or policy cannot serve the node (a configuration error that
        ends the run, exit 2), else None."""

    def start(self, plant: c.PlantInfo, layout: dict) -> bool:
        """The first worker is ready: begin (False if the node could not, after failing)."""

    def jobs(self, idle: bool, room: int) -> list:
        """Episode jobs to queue now; `idle`: nothing is queued or outstanding; `room`: how
        many more the ready workers can take at once.  May finish the node."""

    def take(self, job, result: c.EpisodeResult, worker: str) -> None:
        """A scored result of `job` from worker namespace `worker`."""


class Worker:
    """The topics of one policy + plant pair, in ROS namespace `state.ns` ("" = the
    requesting node's own: relative topic names)."""

    def __init__(self, client: "EpisodeClient", state):
        node = client.node
        self.state = state
        self.ns = state.ns
        self.request_pub = node.create_publisher(
            String, self.topic(c.TOPIC_EPISODE_REQUEST), c.CONTROL_QOS
        )
        # the worker's announcements, from their topic's one publisher only
        self.plant_info = Announcements(
            node,
            self.topic(c.TOPIC_PLANT_INFO),
            client.counters,
            "plant info",
            lambda m, confirmed: client.on_plant_info(self, m, confirmed),
        )
        self.layout = Announcements(
            node,
            self.topic(c.TOPIC_POLICY_LAYOUT),
            client.counters,
            "policy layout",
            lambda m, confirmed: client.on_layout(self, m, confirmed),
        )
        node.create_subscription(
            String,
            self.topic(c.TOPIC_EPISODE_RESULT),
            lambda m: client.on_result(self, m),
            c.CONTROL_QOS,
        )
        resolve = node.resolve_topic_name
        self.state_topic = resolve(self.topic(c.TOPIC_STATE))
        self.action_topic = resolve(self.topic(c.TOPIC_ACTION))
        self.result_topic = resolve(self.topic(c.TOPIC_EPISODE_RESULT))
        self.request_topic = resolve(self.topic(c.TOPIC_EPISODE_REQUEST))
        self.published = f"published.{self.topic(c.TOPIC_EPISODE_REQUEST).lstrip('/')}"

    def topic(self, name: str) -> str:
        return f"{self.ns}/{name}" if self.ns else name

    @property
    def label(self) -> str:
        return self.state.label


class EpisodeClient:
    """Sends a JobSource's episodes to the workers and hands back the results that count.

    The node calls `tick()` from a timer (discovery, start-up, graph conflicts, time-outs, the
    next jobs); everything else happens in the subscriptions' callbacks.  `fail(code, line)`
    ends the node: one error line, then `finished` holds the exit code."""

    def __init__(self, node, counters, settings: RequesterSettings, source: JobSource, finished):
        self.node, self.counters, self.settings = node, counters, settings
        self.source, self.finished = source, finished
        self.log = node.get_logger()
        self.multi = settings.workers != ""
        self.pool = WorkerPool(self.multi, settings.min_request_subscribers, settings.max_in_flight)
        self.ledger = EpisodeLedger()
        self.peers = PeerWatch()
        self.workers: dict[str, Worker] = {}
        self.plant: c.PlantInfo | None = None  # the run's plant and layout: every worker matches
        self.layout: dict | None = None
        self.started = False
        self.created_at = time.monotonic()
        self.last_discovery = self.last_endpoints = 0.0
        self.ready_logged = 0
        self.endpoints: dict[str, tuple[str, str]] = {}  # node name -> (worker ns, plant|policy)
        node.create_subscription(
            DiagnosticArray, c.TOPIC_DIAGNOSTICS, self.on_diagnostics, c.DIAGNOSTICS_QOS
        )
        if settings.workers == "":
            self.add_worker("")  # the plant and policy in the node's own namespace
        elif settings.workers != "auto":
            for ns in settings.workers.split(","):
                self.add_worker(ns.strip().rstrip("/"))

    # -- the end -------------------------------------------------------------------------------
    @property
    def stopped(self) -> bool:
        return self.finished.done()

    def fail(self, code: int, line: str) -> None:
        """End the node with `code` after one error line (the first failure wins)."""
        if self.stopped:
            return
        prefix = "configuration error: " if code == EXIT_CONFIG_ERROR else ""
        self.log.error(prefix + line)
        self.finished.set_result(code)

    @property
    def in_flight(self) -> int:
        return len(self.ledger.in_flight)

    # -- workers -------------------------------------------------------------------------------
    def add_worker(self, ns: str) -> Worker:
        worker = self.workers[ns] = Worker(self, self.pool.add(ns))
        if self.multi:
            self.log.info(f"worker {ns}: found; waiting for its plant/info and policy/layout")
        return worker

    def discover_workers(self) -> None:
        """workers:=auto -- every namespace with a plant/info publisher is a worker."""
        suffix = "/" + c.TOPIC_PLANT_INFO
        for name, _types in self.node.get_topic_names_and_types():
            if name.endswith(suffix):
                ns = name[: -len(suffix)]
                if ns not in self.workers and self.node.count_publishers(name) > 0:
                    self.add_worker(ns)

    def describe(self, worker: Worker) -> str:
        """Which worker, for a log line: its plant (plant/info's `plant`) and its namespace."""
        plant = worker.state.plant.plant if worker.state.plant is not None else "plant"
        return f"{worker.label} ({plant} + policy in namespace {worker.ns or '/'})"

    def on_plant_info(self, worker: Worker, msg: String, confirmed: bool) -> str:
        """A plant/info of the worker's one publisher (snn_mh_contract.announcements): one
        that would end the run or refuse the worker -- another major version, another plant --
        counts only once that publisher is confirmed to announce it (CONFIRM until then)."""
        try:
            plant = c.decode_plant_info(msg)
        except c.ContractError as exc:
            if exc.reason != "bad_version":
                self.counters.drop(exc.reason, f"plant info: {exc.detail}")
                return DROPPED
            if not confirmed:
                return CONFIRM
            # another major version: its plant cannot serve this run
            self.fail(EXIT_CONFIG_ERROR, f"{worker.label}: {c.version_refusal(exc)}")
            return DROPPED
        state = worker.state
        if state.plant is not None and not same_plant(plant, state.plant) and not confirmed:
            return CONFIRM
        if state.plant is None or not self.started:
            state.plant = plant
            self.try_start()
            return TAKEN
        # a plant (re)started: it has lost its queue, so every episode in flight runs again
        self.counters.count("plant_announcements")
        if not same_plant(plant, state.plant):
            self.another_plant(worker, plant)
            return TAKEN
        self.ledger.heard_from(worker.ns)
        if state.conflict:  # e.g. a killed plant's ghost is still in the graph
            self.log.warning(
                f"{worker.label}: plant announced itself again during a graph conflict; its "
                f"episodes in flight are re-run once the conflict is over"
            )
            return TAKEN
        self.log.warning(
            f"{worker.label}: plant announced itself again; re-running the episodes in flight "
            f"under the next attempt"
        )
        # the next attempt: the policy still holds the old attempt's network mid-episode and
        # would drop a restarted plant's step 0 of it as stale
        self.rerun(self.ledger.on_worker(worker.ns))
        return TAKEN

    def another_plant(self, worker: Worker, plant: c.PlantInfo) -> None:
        """A worker's plant was replaced by a different one mid-run: its results would not be
        the run's.  With other workers it is refused (its episodes move); alone, the run ends."""
        run = self.plant
        line = (
            f"{worker.label}: a different plant announced itself ({plant.env_id}, {plant.plant}) "
            f"during the run on {run.env_id} ({run.plant})"
        )
        if not self.multi:
            self.fail(EXIT_CONFIG_ERROR, line)
            return
        worker.state.plant = plant  # the pool refuses it from now on
        self.log.error(line + "; not using it")
        self.update_workers()

    def on_layout(self, worker: Worker, msg: String, confirmed: bool) -> str:
        """A policy/layout of the worker's one publisher; another layout than the one it had
        counts only once that publisher is confirmed to announce it."""
        layout = self.counters.decode(c.decode_layout, msg, "policy layout")
        if layout is None:
            return DROPPED
        if worker.state.layout not in (None, layout) and not confirmed:
            return CONFIRM
        worker.state.layout = layout
        if not self.multi and self.started:
            self.layout = layout  # one pair: its policy's latest announcement is the run's
        self.try_start()
        return TAKEN

    def view(self, worker: Worker) -> GraphView:
        node = self.node
        return GraphView(
            worker.request_pub.get_subscription_count(),
            node.count_publishers(worker.state_topic),
            node.count_publishers(worker.action_topic),
            node.count_publishers(worker.result_topic),
            node.count_publishers(worker.request_topic),
        )

    def graph_view(self) -> dict[str, GraphView]:
        return {ns: self.view(w) for ns, w in self.workers.items()}

    def update_workers(self) -> None:
        """Which workers can take episodes now; a lost one's episodes go to the others."""
        for event, state in self.pool.update(self.graph_view(), self.plant, self.layout):
            if event == WorkerEvent.REFUSED:
                self.counters.count("workers_refused")
                self.log.error(
                    f"{state.label}: plant {state.plant.env_id}/{state.plant.plant} or its "
                    f"policy layout differs from the run's ({self.plant.env_id}/"
                    f"{self.plant.plant}); not using it"
                )
                self.release(state)
            elif event == WorkerEvent.JOINED:
                self.counters.count("workers_joined")
                self.log.info(
                    f"{state.label}: ready ({state.plant.plant}, batch_size "
                    f"{state.plant.batch_size})"
                )
            elif event == WorkerEvent.LOST:
                self.counters.count("workers_lost")
                moved = self.release(state)
                self.log.warning(
                    f"{state.label}: lost; {len(moved)} episode(s) in flight go to other workers"
                )

    def release(self, state) -> list[int]:
        """Its episodes in flight are re-run elsewhere under the next attempt, so a late result
        from it is stale and nothing is counted twice."""
        moved = self.ledger.release_worker(state.ns)  # assign() gives them to other workers
        self.counters.count("episodes_redispatched", len(moved))
        return moved

    # -- start-up ------------------------------------------------------------------------------
    def try_start(self) -> None:
        if self.started or self.stopped:
            return
        self.update_workers()
        for state in self.pool.workers.values():  # what the node itself cannot run
            if state.plant is not None and state.layout is not None:
                sizes = (state.layout["obs_dim"], state.layout["n_actions"])
                if sizes == (state.plant.obs_dim, state.plant.n_actions):
                    problem = self.source.problem(state.plant, state.layout)
                    if problem:
                        self.fail(EXIT_CONFIG_ERROR, problem)
                        return
        ready = self.pool.ready()
        need = self.settings.min_workers if self.multi else 1
        if self.multi and 0 < len(ready) < need and len(ready) != self.ready_logged:
            self.ready_logged = len(ready)
            self.log.info(f"{len(ready)} of min_workers={need} workers ready; waiting")
        if len(ready) < need:
            return  # tick() tries again
        self.plant, self.layout = ready[0].plant, ready[0].layout
        if not self.source.start(self.plant, self.layout):
            return
        self.started = True
        self.update_workers()  # the others are checked against the run's plant now
        self.dispatch()

    def startup_problem(self) -> str:
        """Why no work has started yet, in one line."""
        return self.pool.startup_problem(
            self.graph_view(),
            self.settings.min_workers,
            lambda ns: self.workers[ns].topic(c.TOPIC_EPISODE_REQUEST),
        )

    # -- jobs <-> messages -----------------------------------------------------------------------
    def room(self) -> int:
        capacity = sum(self.pool.capacity(w) for w in self.pool.ready())
        return max(0, capacity - len(self.ledger.queued) - len(self.ledger.in_flight))

    def dispatch(self) -> None:
        """Queue what the source has, then fill every ready worker up to its capacity:
        episodes that lost their worker first, then new ones."""
        if self.stopped or not self.started:
            return
        self.ledger.queue(self.source.jobs(self.ledger.idle, self.room()))
        if self.stopped:  # the source finished
            return
        capacity = {w.ns: self.pool.capacity(w) for w in self.pool.ready()}
        for episode_id in self.ledger.assign(capacity):
            self.send(episode_id)

    def send(self, episode_id: int) -> None:
        f = self.ledger.sent(episode_id, time.monotonic())
        worker = self.workers[f.worker]
        self.peers.first_request(worker.ns)
        worker.request_pub.publish(
            c.encode_request(c.EpisodeRequest.of_job(f.job, f.attempt, self.layout["kind"]))
        )
        self.counters.count(worker.published)

    def rerun(self, episode_ids: list[int]) -> None:
        """The same episodes again at once, under their next attempt, on their workers."""
        for episode_id in episode_ids:
            self.ledger.retry(episode_id)
            self.send(episode_id)

    def on_result(self, worker: Worker, msg: String) -> None:
        res = self.counters.decode(c.decode_result, msg, "episode result")
        if res is None or self.stopped:
            return
        if not worker.state.conflict and self.view(worker).conflict:
            self.check_graph()  # a second publisher appeared: pause before using anything
        was_silent = worker.ns in self.ledger.silent
        verdict, why = self.ledger.judge(res, worker.ns, worker_in_conflict=worker.state.conflict)
        if was_silent:
            self.log.info(f"{self.describe(worker)}: answering again")
        if verdict == Verdict.ABORTED:
            self.counters.count("episodes_aborted")
            self.counters.count(f"episodes_aborted.{abort_reason_key(res.reason)}")
            self.counters.count("plant_deadline_misses", res.deadline_misses)  # unscored, paid
            aborts = self.ledger.abort(res.episode_id)  # re-run it under the next attempt
            if aborts >= self.settings.max_attempts:
                refusal = self.peers.refusal(worker.ns)
                self.fail(
                    EXIT_FAILED,
                    f"episode {res.episode_id} aborted {aborts} times ({res.reason}); giving up"
                    + (f" ({refusal})" if refusal else ""),
                )
                return
            self.log.warning(f"{why}; re-running")
            self.send(res.episode_id)
            return
        if verdict != Verdict.USE:
            self.counters.drop(verdict, why)
            if verdict == Verdict.MISMATCHED_RESULT and self.ledger.ran_forged(res, worker.ns):
                # the plant ran another request under this episode's (id, attempt) and caches
                # its result: asking again under the same attempt would get it back again
                self.counters.count("episodes_rerun_after_mismatched_result")
                self.ledger.retry(res.episode_id)
                self.send(res.episode_id)
            return
        job = self.ledger.complete(res.episode_id)
        self.counters.count("env_steps", res.steps)  # every scored episode's steps
        self.counters.count("plant_deadline_misses", res.deadline_misses)  # realtime plants
        if self.multi:
            self.counters.count(f"results.{worker.ns}")
        if not res.seeded:
            self.counters.count("unseeded_episodes")  # the plant could not apply the seed
        self.source.take(job, res, worker.ns)
        self.dispatch()

    # -- what the worker nodes report on /diagnostics --------------------------------------------
    def refresh_endpoints(self) -> None:
        """Which node is which worker's plant (it publishes plant/state) and policy (it
        publishes policy/action), by fully qualified name."""
        endpoints = {}
        for ns, worker in self.workers.items():
            for topic, role in ((worker.state_topic, "plant"), (worker.action_topic, "policy")):
                for info in self.node.get_publishers_info_by_topic(topic):
                    name = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                    endpoints[name] = (ns, role)
        self.endpoints = endpoints

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        if not self.started or self.stopped:
            return
        now = time.monotonic()
        for status in msg.status:
            where = self.endpoints.get(status.name)
            if where is None:
                continue
            ns, role = where
            values = {kv.key: kv.value for kv in status.values}
            conflicts = self.peers.report(ns, role, status.name, values, now)
            if conflicts:
                self.request_conflict_reported(self.workers[ns], role, conflicts)

    def request_conflict_reported(self, worker: Worker, role: str, n: int) -> None:
        """Its plant or policy dropped requests because a second node published requests, too
        briefly for the graph query to show it: anything in flight may have been dropped there,
        and requests sent meanwhile may be forged, so re-run what is in flight at once under
        the next attempt and start new episodes at a higher one."""
        self.counters.count("request_conflicts_reported", n)
        if worker.state.conflict:
            return  # the graph conflict re-runs them when it is over
        self.ledger.raise_attempt_floor()
        episodes = self.ledger.on_worker(worker.ns)
        self.counters.count("episodes_rerun_after_request_conflict", len(episodes))
        self.log.warning(
            f"{self.describe(worker)}: its {role} reported {n} request(s) dropped as "
            f"request_conflict (a second publisher on {worker.request_topic}); re-running its "
            f"{len(episodes)} episode(s) in flight under the next attempt"
        )
        self.rerun(episodes)

    # -- the timer ---------------------------------------------------------------------------------
    def tick(self) -> None:
        if self.stopped:
            return
        now = time.monotonic()
        if self.settings.workers == "auto" and now - self.last_discovery >= 1.0:
            self.last_discovery = now
            self.discover_workers()
        if not self.started:
            self.try_start()
            if not self.started and now - self.created_at > self.settings.startup_timeout_s:
                self.fail(
                    EXIT_FAILED,
                    f"{self.startup_problem()} after {self.settings.startup_timeout_s:.0f} s; "
                    f"is the graph on this ROS_DOMAIN_ID?",
                )
            return
        if now - self.last_endpoints >= ENDPOINT_REFRESH_S:
            self.last_endpoints = now
            self.refresh_endpoints()
        self.check_graph()
        self.time_out_episodes(now)
        self.dispatch()

    def time_out_episodes(self, now: float) -> None:
        """Episodes without a result for episode_timeout_s: keep waiting while the worker's
        plant is stepping (it is busy); end the run if its plant or policy dropped requests
        sent to it, or after max_timeouts in a row; else one warning per worker and occurrence
        naming the worker and its episodes, and run them elsewhere if another worker is ready
        (a silent worker: link down?), or request them again."""
        timeout = self.settings.episode_timeout_s
        for ns, episode_ids in self.ledger.overdue_by_worker(now, timeout).items():
            worker = self.workers[ns]
            if worker.state.conflict:
                continue
            if self.peers.stepping(ns, now, timeout):
                self.ledger.wait_again(episode_ids, now)  # busy with the episodes ahead of them
                continue
            refusal = self.peers.refusal(ns)
            if refusal:
                self.fail(
                    EXIT_FAILED,
                    f"{self.describe(worker)}: no result for episode {episode_ids[0]} after "
                    f"{timeout:.0f} s: {refusal}; it cannot run this node's episodes",
                )
                return
            worst = max(self.ledger.in_flight[e].timeouts for e in episode_ids) + 1
            if worst >= self.settings.max_timeouts:
                self.fail(
                    EXIT_FAILED,
                    f"{self.describe(worker)}: no result for episode {episode_ids[0]} after "
                    f"{worst} time-outs of {timeout:.0f} s in a row; is its plant or policy "
                    f"hung?",
                )
                return
            move = any(w is not worker.state for w in self.pool.ready())
            newly = self.ledger.time_out(ns, episode_ids, move)
            self.log.warning(
                timeout_line(
                    self.describe(worker),
                    [(e, self.ledger.in_flight[e]) for e in episode_ids],
                    timeout,
                    move,
                    newly,
                )
            )
            if move:
                self.counters.count("episodes_redispatched", len(episode_ids))
            else:
                self.counters.count("requests_resent", len(episode_ids))
                for episode_id in episode_ids:
                    self.send(episode_id)

    def check_graph(self) -> None:
        """Exactly one plant, one policy and this node may publish on each worker's topics;
        more would mix in results (or requests) nobody asked for."""
        if self.stopped:
            return
        graph = self.graph_view()
        timeout = self.settings.conflict_timeout_s
        for event, state in self.pool.check_conflicts(graph, time.monotonic(), timeout):
            view = graph[state.ns]
            if event == WorkerEvent.CONFLICT:
                self.counters.count("graph_conflicts")
                self.log.error(
                    f"{view.describe()} on the topics of {state.label}, where one of each may "
                    f"publish; pausing, and the episodes in flight will be re-run once one of "
                    f"each is left"
                )
                self.ledger.taint_worker(state.ns)
                self.ledger.raise_attempt_floor()  # what anyone sent meanwhile is stale
            elif event == WorkerEvent.CONFLICT_TIMEOUT:
                self.fail(
                    EXIT_FAILED,
                    f"still {view.describe()} after {timeout:.0f} s; giving up (the checkpoint, "
                    f"if any, is kept)",
                )
                return
            elif event == WorkerEvent.CONFLICT_OVER:
                self.log.info(f"{state.label}: one publisher of each again; resuming")
                for episode_id in self.ledger.retry_tainted(state.ns):  # tainted: stale attempt
                    self.send(episode_id)
        self.update_workers()


class RequesterNode(Node):
    """A node that requests episodes (the sampler, the evaluator): its drop counters, its
    `finished` exit code and its episode client, ticked every TICK_S.  The subclass is the
    client's JobSource (problem, start, jobs, take) and may add `tick()`, its own periodic
    work, which runs after the client's while the node goes on."""

    def open_requester(self, settings: RequesterSettings, hardware_id: str) -> None:
        self.finished = Future()
        self.counters = DropCounters(self, hardware_id=hardware_id)
        self.client = EpisodeClient(
            self, self.counters, settings, source=self, finished=self.finished
        )
        self.create_timer(TICK_S, self._on_timer)

    def _on_timer(self) -> None:
        self.client.tick()
        if not self.finished.done():
            self.tick()

    def tick(self) -> None:
        """The node's own periodic work (progress lines)."""

    def close(self) -> None:
        self.counters.publish_final()  # final counters, for recorders and monitors
