"""mh_sampler node: runs reward-driven MH training over the ROS graph and writes the run folder.

    sub  plant/info          (LATCHED_QOS)   env id, sizes, reward threshold
    sub  policy/layout       (LATCHED_QOS)   how many parameters, what they mean
    pub  mh/episode_request  (CONTROL_QOS)   one per episode: ids, role, seed, theta
    sub  mh/episode_result   (CONTROL_QOS)   the return of exactly one requested episode
    pub  mh/decision         (CONTROL_QOS)   accept/reject of every iteration

Workers: by default one policy + plant pair in the node's own namespace.  With workers:=auto
(or a list of namespaces) every namespace <ns> with a <ns>/plant/info topic is a worker pair
(<ns>/plant/info, <ns>/policy/layout, <ns>/mh/episode_request, <ns>/mh/episode_result): each
ready worker gets up to its capacity of episodes, workers may join at any time, and a worker
whose plant or policy leaves the graph is lost -- its episodes in flight are re-run on the
others under the next attempt number, so its late results are stale and nothing counts twice.

The MH logic lives in mh_sampler.training / mh_sampler.mh, the bookkeeping of which episode
runs where under which attempt in mh_sampler.dispatch; this node only moves jobs to messages
and back.  Each request carries a unique episode_id; a result is used only if it
names an outstanding episode_id with the same attempt, proposal_id, role and seed.  A result
that never comes is re-requested after episode_timeout_s; an aborted episode is re-run with
the next attempt number (its partial return is never used).  The node exits when training
and the held-out evaluation are done.
"""
from __future__ import annotations

import math
import os
import pickle
import time

from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from mh_sampler.dispatch import ABORTED, USE, EpisodeLedger
from mh_sampler.mh import ACCEPTANCE_RULES, ADAPTATIONS, BEST_RULES, MHConfig
from mh_sampler.run_folder import best_params, summarize, write_run_folder
from mh_sampler.training import TRAIN_SEED_STRIDE, ChainSet, TrainConfig
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import ConfigError, DropCounters, declare, run_node

EXIT_OK, EXIT_FAILED = 0, 3
CHECKPOINT_NAME = "checkpoint.pkl"


class Worker:
    """One policy + plant pair the sampler sends episodes to, in ROS namespace `ns` ("" = the
    sampler's own namespace: relative topic names, the single-pair graph)."""

    def __init__(self, node: "MhSampler", ns: str):
        self.ns = ns
        self.label = f"worker {ns}" if ns else "worker"
        self.plant: c.PlantInfo | None = None
        self.layout: dict | None = None
        self.ready = False
        self.was_ready = False                     # it has been ready once
        self.refused = False
        self.conflict = False                      # more than one plant or policy on its topics
        self.conflict_since = 0.0
        self.request_pub = node.create_publisher(String, self.topic(c.TOPIC_EPISODE_REQUEST), c.CONTROL_QOS)
        node.create_subscription(String, self.topic(c.TOPIC_PLANT_INFO), lambda m: node.on_plant_info(self, m),
                                 c.LATCHED_QOS)
        node.create_subscription(String, self.topic(c.TOPIC_POLICY_LAYOUT), lambda m: node.on_layout(self, m),
                                 c.LATCHED_QOS)
        node.create_subscription(String, self.topic(c.TOPIC_EPISODE_RESULT), lambda m: node.on_result(self, m),
                                 c.CONTROL_QOS)
        self.state_topic = node.resolve_topic_name(self.topic(c.TOPIC_STATE))
        self.action_topic = node.resolve_topic_name(self.topic(c.TOPIC_ACTION))

    def topic(self, name: str) -> str:
        return f"{self.ns}/{name}" if self.ns else name


class MhSampler(Node):
    def __init__(self):
        super().__init__("mh_sampler")
        T, M = TrainConfig(), MHConfig()            # the defaults live in the core's configs
        d = lambda *a, **k: declare(self, *a, **k)   # noqa: E731
        finite_pos = lambda v: 0.0 < v < math.inf     # noqa: E731
        self.seed = d("seed", 0, "seed of the chain and of the training episode seeds",
                      lambda v: 0 <= v < 10 ** 6, "0 <= seed < 1000000")
        self.output_dir = d("output_dir", "runs/latest", "run folder to write",
                            lambda v: bool(v.strip()), "non-empty path")
        d("episodes", T.episodes, "training budget in environment episodes (both roles counted)",
          lambda v: 2 <= v < 10 ** 6, "2 <= episodes < 1000000")
        d("evals_per_iteration", T.evals_per_iteration, "episodes per role per iteration (1 = paper)",
          lambda v: 1 <= v <= 1000, "1 <= evals_per_iteration <= 1000")
        d("common_random_numbers", T.common_random_numbers, "score proposal and current sample on the same seeds")
        d("heldout_episodes", T.heldout_episodes, "held-out evaluation episodes",
          lambda v: 1 <= v <= 100000, "1 <= heldout_episodes <= 100000")
        d("heldout_checks", T.heldout_checks, "score a new best on the held-out seeds once its training "
          "score reaches the threshold (gives episodes_to_solve)")
        d("stop_when_solved", T.stop_when_solved, "end training once a held-out check passes")
        d("chains", T.chains, "independent chains run at once (chain c: seed * chains + c, episodes // chains); "
          "fills a batched plant", lambda v: 1 <= v <= 10000, "1 <= chains <= 10000")
        d("proposal_std", M.proposal_std, "std of the Gaussian proposal in theta space", finite_pos, "> 0")
        d("prior_std", M.prior_std, "std of the zero-mean Gaussian prior on theta", finite_pos, "> 0")
        d("acceptance", M.acceptance, "likelihood ratio: tempered exp((R'-R)/T) or shifted (R'+c)/(R+c)",
          lambda v: v in ACCEPTANCE_RULES, f"one of {ACCEPTANCE_RULES}")
        d("temperature", M.temperature, "T of the tempered rule, in return units", finite_pos, "> 0")
        shift = d("reward_shift", float("nan"), "c of the shifted rule; nan = max_episode_steps + 1",
                  lambda v: math.isnan(v) or math.isfinite(v), "finite or nan")
        d("independence_prob", M.independence_prob, "probability that a proposal is a fresh draw from the "
          "prior (accepted on the likelihood ratio alone) instead of a random-walk step",
          lambda v: 0.0 <= v <= 1.0, "0 <= independence_prob <= 1")
        d("adaptation", M.adaptation, "random-walk step adaptation: none, scale (Robbins-Monro on log sigma) "
          "or ram (Vihola's robust adaptive Metropolis)", lambda v: v in ADAPTATIONS, f"one of {ADAPTATIONS}")
        d("target_acceptance", M.target_acceptance, "acceptance rate the adaptation aims at",
          lambda v: 0.0 < v < 1.0, "0 < target_acceptance < 1")
        d("adaptation_exponent", M.adaptation_exponent, "g of the adaptation step size min(1, d n^-g)",
          lambda v: 0.5 < v <= 1.0, "0.5 < adaptation_exponent <= 1")
        d("best", M.best, "best-parameter rule", lambda v: v in BEST_RULES, f"one of {BEST_RULES}")
        d("best_min_episodes", M.best_min_episodes, "episodes a sample needs before it can be best "
          "(sample_mean)", lambda v: 1 <= v <= 10000, "1 <= best_min_episodes <= 10000")
        self.episode_timeout_s = d("episode_timeout_s", 60.0, "re-request an episode without result after "
                                   "this many seconds", finite_pos, "> 0")
        self.max_attempts = d("max_attempts", 5, "aborted runs of one episode before training fails",
                              lambda v: 1 <= v <= 1000, "1 <= max_attempts <= 1000")
        self.max_in_flight = d("max_in_flight", 0, "episode requests outstanding at once (0: the plant's "
                               "batch_size + 1, so it always has one queued)",
                               lambda v: 0 <= v <= 100000, "0 <= max_in_flight <= 100000")
        self.min_request_subscribers = d("min_request_subscribers", 2, "start only when this many nodes "
                                         "subscribe to mh/episode_request (plant + policy; +1 for a recorder)",
                                         lambda v: 0 <= v <= 10000, "0 <= min_request_subscribers <= 10000")
        self.conflict_timeout_s = d("conflict_timeout_s", 120.0, "give up if more than one plant or policy "
                                    "publishes for this long (a SIGKILLed node stays in the graph until its "
                                    "DDS lease expires, about 20 s)", finite_pos, "> 0")
        self.workers_mode = d("workers", "", "where the policy + plant pairs are: '' = this node's own "
                              "namespace (one pair); 'auto' = every namespace that publishes plant/info; or "
                              "a comma-separated list of namespaces, e.g. /w0,/w1",
                              lambda v: v in ("", "auto") or all(ns.strip().startswith("/") for ns in v.split(",")),
                              "'', 'auto' or /ns1,/ns2,...")
        self.min_workers = d("min_workers", 1, "start training only once this many workers are ready "
                             "(workers:=auto or a list); more may join later at any time",
                             lambda v: 1 <= v <= 10000, "1 <= min_workers <= 10000")
        self.last_discovery = 0.0
        self.ready_logged = 0
        self.resume = d("resume", True, f"continue from output_dir/{CHECKPOINT_NAME} if it exists (an "
                        f"unfinished run; a finished run removes it)")
        self.startup_timeout_s = d("startup_timeout_s", 60.0, "wait this long for plant/info and "
                                   "policy/layout", finite_pos, "> 0")
        self.params = {p: self.get_parameter(p).value for p in sorted(self._parameters)
                       if p not in ("use_sim_time", "start_type_description_service")}
        self.auto_shift = math.isnan(shift)
        try:
            self.train_config = TrainConfig.from_flat({**self.params, "reward_shift": 0.0 if self.auto_shift
                                                       else shift})
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        if self.seed >= TRAIN_SEED_STRIDE // self.train_config.chains:
            raise ConfigError(f"seed must be < {TRAIN_SEED_STRIDE // self.train_config.chains} with "
                              f"{self.train_config.chains} chains (chain c uses seed * chains + c)")

        self.finished = Future()
        self.counters = DropCounters(self, hardware_id="mh_sampler")
        self.decision_pub = self.create_publisher(String, c.TOPIC_DECISION, c.CONTROL_QOS)
        self.run_info_pub = self.create_publisher(String, c.TOPIC_RUN_INFO, c.LATCHED_QOS)
        self.create_timer(0.25, self.on_timer)

        self.plant: c.PlantInfo | None = None      # the run's plant and layout: every worker must match
        self.layout: dict | None = None
        self.trainer: ChainSet | None = None
        self.ledger = EpisodeLedger()              # which episode runs where, under which attempt
        self.started_at = time.monotonic()
        self.train_started_at = None
        self.decisions_sent = 0
        self.workers: dict[str, Worker] = {}
        if self.workers_mode == "":
            self.add_worker("")                    # the plant and policy in the sampler's own namespace
        elif self.workers_mode != "auto":
            for ns in self.workers_mode.split(","):
                self.add_worker(ns.strip().rstrip("/"))
        self.get_logger().info(f"waiting for plant/info and policy/layout (seed={self.seed}, "
                               f"budget={self.train_config.episodes} episodes, workers="
                               f"{self.workers_mode or 'own namespace'}, output_dir={self.output_dir})")

    @property
    def multi(self) -> bool:
        return self.workers_mode != ""

    # -- workers -----------------------------------------------------------------------------
    def add_worker(self, ns: str) -> "Worker":
        worker = self.workers[ns] = Worker(self, ns)
        if self.multi:
            self.get_logger().info(f"worker {ns}: found; waiting for its plant/info and policy/layout")
        return worker

    def discover_workers(self):
        """workers:=auto -- every namespace with a plant/info topic is a worker."""
        suffix = "/" + c.TOPIC_PLANT_INFO
        for name, _types in self.get_topic_names_and_types():
            if name.endswith(suffix):
                ns = name[:-len(suffix)]
                if ns not in self.workers and self.count_publishers(name) > 0:
                    self.add_worker(ns)

    def compatible(self, worker: "Worker") -> bool:
        """Same env, sizes, plant kind and parameter layout as the run (batch sizes may differ)."""
        same = lambda p: (p.env_id, p.obs_dim, p.n_actions, p.max_episode_steps, p.reward_threshold,  # noqa: E731
                          p.plant, p.timing)
        layout = lambda x: {k: v for k, v in x.items() if k != "settings"} | {  # noqa: E731
            "settings": {k: v for k, v in x.get("settings", {}).items() if k != "max_episodes"}}
        return same(worker.plant) == same(self.plant) and layout(worker.layout) == layout(self.layout)

    def on_plant_info(self, worker: "Worker", msg: String):
        plant = self.counters.decode(c.decode_plant_info, msg, "plant info")
        if plant is None:
            return
        if worker.plant is not None and self.trainer is not None:
            # a plant (re)started: a restarted one has lost its queue, so ask again for every
            # episode in flight (a plant that still runs one ignores the duplicate request)
            self.counters.count("plant_announcements")
            if plant != worker.plant:
                self.get_logger().error(f"{worker.label}: a different plant announced itself ({plant.env_id}, "
                                        f"{plant.plant}); training continues with {self.plant.env_id}")
                return
            self.get_logger().warning(f"{worker.label}: plant announced itself again; re-sending the "
                                      f"episodes in flight")
            self.ledger.heard_from(worker.ns)
            for episode_id in self.ledger.on_worker(worker.ns):
                self.send(episode_id)
            return
        worker.plant = plant
        self.try_start()

    def on_layout(self, worker: "Worker", msg: String):
        layout = self.counters.decode(c.decode_layout, msg, "policy layout")
        if layout is None:
            return
        worker.layout = layout
        if not self.multi and self.trainer is not None:
            self.layout = layout                   # one pair: its policy's latest announcement is the run's
        self.try_start()

    def update_workers(self):
        """Which workers can take episodes now; a lost one's episodes go to the others."""
        for worker in self.workers.values():
            was_ready = worker.ready
            worker.ready = self.worker_ready(worker)
            if worker.ready and not was_ready and self.multi:
                self.counters.count("workers_joined")
                self.get_logger().info(f"{worker.label}: ready ({worker.plant.plant}, batch_size "
                                       f"{worker.plant.batch_size})")
            elif was_ready and not worker.ready and self.multi and not (worker.conflict or worker.refused):
                self.worker_lost(worker)

    def worker_ready(self, worker: "Worker") -> bool:
        if worker.plant is None or worker.layout is None or worker.conflict:
            return False
        if (worker.layout["obs_dim"], worker.layout["n_actions"]) != (worker.plant.obs_dim, worker.plant.n_actions):
            return False                           # its policy has not sized itself to its plant yet
        if worker.was_ready and not self.multi:
            return True                            # the one pair: its requests go out whatever happens
        # min_request_subscribers counts a recorder too: once it started, a pair only needs its
        # plant and policy (a recorder that dies must not stop training)
        needed = min(2, self.min_request_subscribers) if worker.was_ready else self.min_request_subscribers
        if worker.request_pub.get_subscription_count() < needed:
            return False
        if self.multi and (self.count_publishers(worker.state_topic) == 0
                           or self.count_publishers(worker.action_topic) == 0):
            return False
        if self.multi and self.plant is not None and not self.compatible(worker):
            if not worker.refused:
                worker.refused = True
                self.counters.count("workers_refused")
                self.get_logger().error(f"{worker.label}: plant {worker.plant.env_id}/{worker.plant.plant} or "
                                        f"its policy layout differs from the run's ({self.plant.env_id}/"
                                        f"{self.plant.plant}); not using it")
            return False
        worker.refused = False
        worker.was_ready = True
        return True

    def worker_lost(self, worker: "Worker"):
        """Its episodes in flight are re-run elsewhere under the next attempt, so a late result
        from it is stale and nothing is counted twice."""
        moved = self.ledger.release_worker(worker.ns)   # dispatch() gives them to other workers
        self.counters.count("workers_lost")
        self.counters.count("episodes_redispatched", len(moved))
        self.get_logger().warning(f"{worker.label}: lost; {len(moved)} episode(s) in flight go to other workers")

    def capacity(self, worker: "Worker") -> int:
        limit = self.max_in_flight or worker.plant.batch_size + 1
        policy_capacity = worker.layout.get("settings", {}).get("max_episodes")
        if isinstance(policy_capacity, int) and policy_capacity > 0:
            limit = min(limit, policy_capacity)    # more would make the policy forget running episodes
        return limit

    # -- start-up ---------------------------------------------------------------------------
    def try_start(self):
        if self.trainer is not None:
            return
        self.update_workers()
        ready = [w for w in self.workers.values() if w.ready]
        if self.multi and 0 < len(ready) < self.min_workers and len(ready) != self.ready_logged:
            self.ready_logged = len(ready)
            self.get_logger().info(f"{len(ready)} of min_workers={self.min_workers} workers ready; waiting")
        if not ready or (self.multi and len(ready) < self.min_workers):
            return                                 # on_timer tries again
        self.plant, self.layout = ready[0].plant, ready[0].layout
        if self.auto_shift and self.train_config.mh.acceptance == "shifted":
            steps = self.plant.max_episode_steps or 0
            self.params["reward_shift"] = float(steps + 1)
            self.train_config = TrainConfig.from_flat(self.params)
        self.params["reward_shift"] = self.train_config.mh.reward_shift
        self.trainer = self.new_or_resumed_trainer()
        if self.trainer is None:
            return
        self.update_workers()                      # the others are checked against the run's plant now
        self.run_info_pub.publish(c.encode_json({"seed": self.seed, "config": self.run_config(),
                                                 "transport": "ros2"}))
        self.train_started_at = time.monotonic()
        self.get_logger().info(f"training {self.plant.env_id} on plant {self.plant.plant}: "
                               f"{self.layout['n_params']} parameters, {self.layout['n_neurons']} neurons")
        self.dispatch()

    def new_or_resumed_trainer(self):
        path = os.path.join(self.output_dir, CHECKPOINT_NAME)
        if not (self.resume and os.path.isfile(path)):
            if os.path.isfile(os.path.join(self.output_dir, "summary.json")):
                self.get_logger().warning(f"{self.output_dir} holds a finished run; training afresh "
                                          f"replaces its files")
            return ChainSet(self.train_config, self.layout["n_params"], self.seed, self.plant.reward_threshold)
        try:
            trainer = ChainSet.load_checkpoint(path, self.train_config, self.layout["n_params"], self.seed)
        except (ValueError, OSError, EOFError, pickle.UnpicklingError) as exc:
            self.get_logger().error(f"cannot resume from {path}: {exc}")
            self.finished.set_result(EXIT_FAILED)
            return None
        self.decisions_sent = len(trainer.decisions)
        self.counters.count("resumed")
        self.get_logger().warning(f"resuming from {path}: {trainer.episodes_run} training episodes, "
                                  f"{trainer.iterations} iterations, acceptance {trainer.acceptance_rate:.2f}")
        return trainer

    def checkpoint(self):
        if self.trainer.between_batches and not self.trainer.done:
            os.makedirs(self.output_dir, exist_ok=True)
            self.trainer.save_checkpoint(os.path.join(self.output_dir, CHECKPOINT_NAME))

    # -- jobs <-> messages ----------------------------------------------------------------------
    def dispatch(self):
        """Fill every ready worker up to its capacity: re-dispatched episodes first, then new ones."""
        if self.finished.done():
            return
        if self.ledger.idle:
            self.ledger.queue(self.trainer.next_jobs())
            if self.trainer.done:
                self.complete()
                return
        capacity = {ns: self.capacity(w) for ns, w in self.workers.items() if w.ready}
        for episode_id in self.ledger.assign(capacity):
            self.send(episode_id)

    def send(self, episode_id: int):
        f = self.ledger.sent(episode_id, time.monotonic())
        job, worker = f.job, self.workers[f.worker]
        worker.request_pub.publish(c.encode_request(c.EpisodeRequest(
            episode_id=job.episode_id, attempt=f.attempt, proposal_id=job.proposal_id, role=job.role,
            seed=job.seed, theta=job.theta.tolist(), layout_kind=self.layout["kind"], iteration=job.iteration)))
        self.counters.count(f"published.{worker.topic(c.TOPIC_EPISODE_REQUEST).lstrip('/')}")

    def on_result(self, worker: "Worker", msg: String):
        res = self.counters.decode(c.decode_result, msg, "episode result")
        if res is None:
            return
        verdict, why = self.ledger.judge(res, worker.ns, worker_in_conflict=worker.conflict)
        if verdict == ABORTED:
            self.counters.count("episodes_aborted")
            if res.attempt + 1 >= self.max_attempts:
                self.get_logger().error(f"episode {res.episode_id} aborted {res.attempt + 1} times "
                                        f"({res.reason}); giving up")
                self.finished.set_result(EXIT_FAILED)
                return
            self.get_logger().warning(f"{why}; re-running")
            self.ledger.retry(res.episode_id)
            self.send(res.episode_id)
            return
        if verdict != USE:
            self.counters.drop(verdict, why)
            return
        self.ledger.complete(res.episode_id)
        self.counters.count("env_steps", res.steps)                          # every scored episode's steps
        self.counters.count("plant_deadline_misses", res.deadline_misses)   # realtime plants: late actions
        if self.multi:
            self.counters.count(f"results.{worker.ns}")
        if not res.seeded:
            self.counters.count("unseeded_episodes")          # the plant could not apply the seed
        self.trainer.record_result(res.episode_id, res.episode_return, res.steps)
        # decisions go out before the checkpoint: killed in between, the resumed run publishes
        # the same decision again (harmless for a bag), instead of never (a hole in the bag)
        self.publish_decisions()
        self.checkpoint()
        self.dispatch()

    def publish_decisions(self):
        decisions = self.trainer.decisions
        while self.decisions_sent < len(decisions):
            d = decisions[self.decisions_sent]
            rec = d.record
            self.decisions_sent += 1
            self.decision_pub.publish(c.encode_json({
                "iteration": d.iteration, "chain": d.chain, "proposal_id": d.proposal_id,
                "r_proposal": rec.r_proposal, "r_current": rec.r_current, "log_p": max(rec.log_p, -1e300),
                "u": rec.u, "accepted": rec.accepted, "best_proposal_id": d.best_proposal_id,
                "best_score": d.best_score if math.isfinite(d.best_score) else None,
                "best_found_at": d.best_found_at, "episodes": d.episodes}))
            self.counters.count("published.mh/decision")
            if d.iteration % 25 == 0:
                self.get_logger().info(f"iteration {d.iteration}: episodes {d.episodes}, "
                                       f"R'={rec.r_proposal:.1f} R={rec.r_current:.1f}, acceptance "
                                       f"{self.trainer.acceptance_rate:.2f}, best {d.best_score:.1f}")

    def on_timer(self):
        now = time.monotonic()
        if self.workers_mode == "auto" and now - self.last_discovery >= 1.0:
            self.last_discovery = now
            self.discover_workers()
        if self.trainer is None:
            self.try_start()
        if self.trainer is None:
            if now - self.started_at > self.startup_timeout_s and not self.finished.done():
                self.get_logger().error(f"{self.startup_problem()} after {self.startup_timeout_s:.0f} s; "
                                        f"is the graph on this ROS_DOMAIN_ID?")
                self.finished.set_result(EXIT_FAILED)
            return
        self.check_graph()
        for episode_id in self.ledger.overdue(now, self.episode_timeout_s):
            worker = self.workers[self.ledger.in_flight[episode_id].worker]
            if worker.conflict:
                continue
            others = [w for w in self.workers.values() if w.ready and w is not worker]
            if others:                             # a silent worker (link down?): run it elsewhere
                self.ledger.release(episode_id, timed_out=True)
                self.counters.count("episodes_redispatched")
                self.get_logger().warning(f"no result for episode {episode_id} from {worker.label} after "
                                          f"{self.episode_timeout_s:.0f} s; running it on another worker "
                                          f"(and no new episodes for it until it answers)")
            else:
                self.counters.count("requests_resent")
                self.get_logger().warning(f"no result for episode {episode_id} after "
                                          f"{self.episode_timeout_s:.0f} s; requesting it again")
                self.send(episode_id)
        self.dispatch()

    def startup_problem(self) -> str:
        if not self.workers:
            return "no worker (no namespace publishes plant/info)"
        ready = [w.ns for w in self.workers.values() if w.ready]
        if ready and self.multi:
            return f"only {len(ready)} of min_workers={self.min_workers} workers ready ({', '.join(ready)})"
        problems = []
        for w in self.workers.values():
            missing = [n for n, v in (("plant/info", w.plant), ("policy/layout", w.layout)) if v is None]
            if not missing:
                missing = [f"{self.min_request_subscribers} subscribers of {w.topic(c.TOPIC_EPISODE_REQUEST)} "
                           f"(have {w.request_pub.get_subscription_count()})"]
            problems.append(("" if not self.multi else f"{w.label}: ") + " and ".join(missing))
        return "no " + "; ".join(problems)

    def check_graph(self):
        """Exactly one plant and one policy may serve each worker; more would mix results."""
        if self.finished.done():
            return
        for worker in self.workers.values():
            plants = self.count_publishers(worker.state_topic)
            policies = self.count_publishers(worker.action_topic)
            conflict = plants > 1 or policies > 1
            if conflict and not worker.conflict:
                self.counters.count("graph_conflicts")
                self.get_logger().error(f"{plants} plants and {policies} policies publish on "
                                        f"{worker.state_topic} / {worker.action_topic}; pausing, and the "
                                        f"episodes in flight will be re-run once one of each is left")
                self.ledger.taint_worker(worker.ns)
                worker.conflict_since = time.monotonic()
            elif conflict and time.monotonic() - worker.conflict_since > self.conflict_timeout_s:
                self.get_logger().error(f"still {plants} plants and {policies} policies after "
                                        f"{self.conflict_timeout_s:.0f} s; giving up (the checkpoint is kept)")
                self.finished.set_result(EXIT_FAILED)
                return
            elif worker.conflict and not conflict:
                self.get_logger().info(f"{worker.label}: one plant and one policy again; resuming")
                for episode_id in self.ledger.retry_tainted(worker.ns):   # the tainted attempt is stale
                    self.send(episode_id)
            worker.conflict = conflict
        self.update_workers()
        self.dispatch()

    def run_config(self) -> dict:
        # what the run was started with (mh/run_info carries it too); the workers that served it
        # are known only at the end: summary.json's worker_namespaces
        return {**self.params, "policy_settings": self.layout.get("settings", {}), "plant": self.plant.__dict__}

    # -- end ------------------------------------------------------------------------------------------
    def complete(self):
        summary = summarize(self.trainer, self.plant.__dict__, self.layout, self.run_config(),
                            wall_time_s=time.monotonic() - self.train_started_at, transport="ros2",
                            counters=self.counters.snapshot())
        if self.multi:
            summary["worker_namespaces"] = sorted(self.workers)
        write_run_folder(self.output_dir, summary, self.trainer, best_params(self.trainer, self.plant.__dict__,
                                                                              self.layout))
        try:        # the run is complete: nothing to resume (a new start trains afresh)
            os.remove(os.path.join(self.output_dir, CHECKPOINT_NAME))
        except FileNotFoundError:
            pass
        self.get_logger().info(
            f"done: {summary['episodes']} training episodes, held-out mean {summary['eval_mean_return']:.1f} "
            f"over {summary['eval_episodes']} episodes, solved={summary['solved']}, episodes_to_solve="
            f"{summary['episodes_to_solve']}; run folder {os.path.abspath(self.output_dir)}")
        self.finished.set_result(EXIT_OK)


    def close(self):
        self.counters.publish()          # final counters, for recorders and monitors


def main(args=None):
    raise SystemExit(run_node(MhSampler, args, until_finished=True))


if __name__ == "__main__":
    main()
