"""Which policy + plant pairs can take episodes: a requester's worker pool, without ROS.

The node feeds the pool what it sees (announcements, and a `GraphView` of each worker's
topics: subscribers of its request topic, publishers of its state and action topics) and
acts on the `WorkerEvent`s the pool returns (log, count, move episodes).  The rules
(docs/topics.md, "Worker namespaces"):

* a worker is ready once its plant and policy have announced themselves, the policy has
  sized itself to the plant, `min_request_subscribers` nodes subscribe to its requests (after
  the first time: its plant and policy only, so a recorder that dies does not stop training)
  and, with several workers, both publish their step topics;
* with several workers, one whose env, sizes, plant kind or policy layout differs from the
  run's is refused;
* more than one publisher where only one may publish -- plant/state and mh/episode_result
  (its plant), policy/action (its policy), mh/episode_request (this sampler) -- is a
  conflict: the worker pauses, the results it sends meanwhile are dropped, its episodes in
  flight are re-run, and the conflict ends the run if it lasts `conflict_timeout_s`;
* a ready worker that stops being ready (with several workers) is lost.

`PeerWatch` keeps what each worker's own nodes -- its plant and its policy -- last reported on
/diagnostics (docs/topics.md, "Diagnostics"): requests they dropped, their reason, and whether
the plant is stepping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum


class WorkerEvent(StrEnum):
    JOINED = "joined"  # became ready (several workers)
    LOST = "lost"  # was ready, is not any more (several workers)
    REFUSED = "refused"  # its plant or layout differs from the run's
    CONFLICT = "conflict"  # a second plant or policy appeared on its topics
    CONFLICT_OVER = "conflict_over"  # one of each again
    CONFLICT_TIMEOUT = "conflict_timeout"  # the conflict lasted conflict_timeout_s


@dataclass(frozen=True)
class GraphView:
    """What the DDS graph shows of one worker's topics."""

    request_subscribers: int
    plants: int  # publishers of its plant/state
    policies: int  # publishers of its policy/action
    result_publishers: int = 1  # of its mh/episode_result: its plant only
    request_publishers: int = 1  # of its mh/episode_request: this sampler only

    @property
    def conflict(self) -> bool:
        """More than one node publishes where only one may: results would be mixed."""
        return (
            self.plants > 1
            or self.policies > 1
            or self.result_publishers > 1
            or self.request_publishers > 1
        )

    def describe(self) -> str:
        return (
            f"{self.plants} plant(s), {self.policies} policy(ies), {self.result_publishers} "
            f"result publisher(s) and {self.request_publishers} request publisher(s)"
        )


@dataclass
class WorkerState:
    ns: str  # "" = the sampler's own namespace (the single-pair graph)
    plant: object | None = None  # its PlantInfo
    layout: dict | None = None
    ready: bool = False
    was_ready: bool = False  # it has been ready once
    refused: bool = False
    conflict: bool = False
    conflict_since: float = 0.0

    @property
    def label(self) -> str:
        return f"worker {self.ns}" if self.ns else "worker"


def same_plant(a, b) -> bool:
    """Same env, sizes, limits, plant kind, timing, control period and settings (`details`:
    e.g. a randomisation profile); batch sizes may differ."""

    def key(p):
        return (
            p.env_id,
            p.obs_dim,
            p.n_actions,
            p.max_episode_steps,
            p.reward_threshold,
            p.plant,
            p.timing,
            p.control_period_s,
            p.return_bounds,
            p.details,
        )

    return key(a) == key(b)


def same_layout(a: dict, b: dict) -> bool:
    """Same parameter layout and policy settings (a policy's capacity may differ)."""

    def key(x):
        settings = {k: v for k, v in x.get("settings", {}).items() if k != "max_episodes"}
        return {k: v for k, v in x.items() if k != "settings"} | {"settings": settings}

    return key(a) == key(b)


@dataclass
class WorkerPool:
    multi: bool  # workers:=auto or a list (else the one pair of the sampler's namespace)
    min_request_subscribers: int = 2
    max_in_flight: int = -1  # -1: the plant's batch_size + 1 (RequesterSettings.max_in_flight)
    workers: dict[str, WorkerState] = field(default_factory=dict)

    def add(self, ns: str) -> WorkerState:
        worker = self.workers[ns] = WorkerState(ns)
        return worker

    def ready(self) -> list[WorkerState]:
        return [w for w in self.workers.values() if w.ready]

    def update(self, graph: dict[str, GraphView], run_plant, run_layout) -> list[tuple]:
        """Recompute readiness from the graph; returns (event, worker) pairs."""
        events = []
        for worker in self.workers.values():
            was_ready = worker.ready
            worker.ready, refused_now = self._ready(worker, graph[worker.ns], run_plant, run_layout)
            if refused_now:
                events.append((WorkerEvent.REFUSED, worker))
            if worker.ready and not was_ready and self.multi:
                events.append((WorkerEvent.JOINED, worker))
            elif (
                was_ready
                and not worker.ready
                and self.multi
                and not (worker.conflict or worker.refused)
            ):
                events.append((WorkerEvent.LOST, worker))
        return events

    def _ready(self, worker: WorkerState, view: GraphView, run_plant, run_layout):
        """(ready, refused just now)."""
        if worker.plant is None or worker.layout is None or worker.conflict:
            return False, False
        sizes = (worker.layout["obs_dim"], worker.layout["n_actions"])
        if sizes != (worker.plant.obs_dim, worker.plant.n_actions):
            return False, False  # its policy has not sized itself to its plant yet
        if worker.was_ready and not self.multi:
            return True, False  # the one pair: its requests go out whatever happens
        needed = (
            min(2, self.min_request_subscribers)
            if worker.was_ready
            else self.min_request_subscribers
        )
        if view.request_subscribers < needed:
            return False, False
        if self.multi and (view.plants == 0 or view.policies == 0):
            return False, False
        if (
            self.multi
            and run_plant is not None
            and not (same_plant(worker.plant, run_plant) and same_layout(worker.layout, run_layout))
        ):
            refused_now = not worker.refused
            worker.refused = True
            return False, refused_now
        worker.refused = False
        worker.was_ready = True
        return True, False

    def check_conflicts(
        self, graph: dict[str, GraphView], now: float, timeout_s: float
    ) -> list[tuple]:
        """Exactly one plant and one policy may serve each worker; returns (event, worker)."""
        events = []
        for worker in self.workers.values():
            view = graph[worker.ns]
            conflict = view.conflict
            if conflict and not worker.conflict:
                worker.conflict_since = now
                events.append((WorkerEvent.CONFLICT, worker))
            elif conflict and now - worker.conflict_since > timeout_s:
                events.append((WorkerEvent.CONFLICT_TIMEOUT, worker))
            elif worker.conflict and not conflict:
                events.append((WorkerEvent.CONFLICT_OVER, worker))
            worker.conflict = conflict
        return events

    def capacity(self, worker: WorkerState) -> int:
        """Episodes it may hold at once: max_in_flight, else its plant's batch_size + 1 (one
        queued), never more than its policy keeps networks for."""
        limit = self.max_in_flight if self.max_in_flight > 0 else worker.plant.batch_size + 1
        policy_capacity = worker.layout.get("settings", {}).get("max_episodes")
        if isinstance(policy_capacity, int) and policy_capacity > 0:
            limit = min(
                limit, policy_capacity
            )  # more would make the policy forget running episodes
        return limit

    def startup_problem(self, graph: dict[str, GraphView], min_workers: int, request_topic) -> str:
        """Why training has not started, in one line."""
        if not self.workers:
            return "no worker (no namespace publishes plant/info)"
        ready = [w.ns for w in self.ready()]
        if ready and self.multi:
            return (
                f"only {len(ready)} of min_workers={min_workers} workers ready ({', '.join(ready)})"
            )
        problems = []
        for w in self.workers.values():
            missing = [
                n for n, v in (("plant/info", w.plant), ("policy/layout", w.layout)) if v is None
            ]
            if not missing:
                missing = [
                    f"{self.min_request_subscribers} subscribers of {request_topic(w.ns)} "
                    f"(have {graph[w.ns].request_subscribers})"
                ]
            problems.append(("" if not self.multi else f"{w.label}: ") + " and ".join(missing))
        return "no " + "; ".join(problems)


ROLES = ("plant", "policy")  # the nodes of a worker that report on /diagnostics


@dataclass(frozen=True)
class PeerReport:
    """One /diagnostics report of a worker's plant or policy (the keys of docs/topics.md)."""

    node: str  # fully qualified node name
    requests_dropped: int  # requests it dropped, every reason
    conflicts: int  # of those, dropped as request_conflict
    steps: int  # actions applied (a plant)
    last_request_drop: str  # "reason: detail" of the last dropped request
    stepped_at: float  # when `steps` was last seen to rise (-inf: not yet)

    @property
    def refused(self) -> int:
        """Requests dropped for another reason than a request conflict."""
        return self.requests_dropped - self.conflicts


class PeerWatch:
    """What each worker's plant and policy report on /diagnostics.

    * report() returns how many more requests the node dropped as `request_conflict` since its
      previous report (a second publisher on the worker's request topic, too brief for the
      graph query to show);
    * refusal(ns) says whether the worker's plant or policy dropped requests for any other
      reason since the first request was sent to it (a node that cannot take this run's
      requests: another contract version, a deployed network that is not this one, ...);
    * stepping(ns) whether its plant applied actions lately (busy, not hung).
    A node's first report is its baseline, unless requests were sent to its worker before it
    came; a restarted node (its counts fell) starts afresh."""

    def __init__(self):
        self.reports: dict[tuple[str, str], PeerReport] = {}
        self.baseline: dict[tuple[str, str], int] = {}  # refused requests when first asked
        self.asked: set[str] = set()  # workers that have been sent a request

    def first_request(self, ns: str) -> None:
        """A request goes to worker `ns`: refusals from now on count (a node not heard from yet
        has refused none before)."""
        if ns in self.asked:
            return
        self.asked.add(ns)
        for role in ROLES:
            report = self.reports.get((ns, role))
            self.baseline[(ns, role)] = report.refused if report is not None else 0

    def report(self, ns: str, role: str, node: str, values: dict, now: float) -> int:
        """Take one report (its key -> value strings); returns the new request_conflict drops."""

        def number(key: str) -> int:
            try:
                return max(0, int(values.get(key, 0)))
            except (TypeError, ValueError):
                return 0

        key = (ns, role)
        old = self.reports.get(key)
        steps = number("steps")
        new = PeerReport(
            node=node,
            requests_dropped=number("requests_dropped"),
            conflicts=number("dropped.request_conflict"),
            steps=steps,
            last_request_drop=str(values.get("last_request_drop", "")),
            stepped_at=(
                now
                if old is not None and steps > old.steps
                else (old.stepped_at if old else -math.inf)
            ),
        )
        self.reports[key] = new
        if old is None and ns in self.asked:
            # its first report since the run began sending: what it dropped may have been
            # this run's requests (a report comes only every second or so)
            return new.conflicts
        if old is None or new.node != old.node:
            return 0
        if new.requests_dropped < old.requests_dropped or new.steps < old.steps:  # restarted
            self.baseline[key] = 0
            return new.conflicts
        return new.conflicts - old.conflicts

    def refusal(self, ns: str) -> str | None:
        """'its plant /w0/gym_bridge dropped 3 requests sent to it (last: bad_field: ...)', or
        None."""
        if ns not in self.asked:
            return None
        for role in ROLES:
            report = self.reports.get((ns, role))
            if report is None:
                continue
            refused = report.refused - self.baseline.get((ns, role), 0)
            if refused > 0:
                last = f" (last: {report.last_request_drop})" if report.last_request_drop else ""
                return f"its {role} {report.node} dropped {refused} request(s){last}"
        return None

    def stepping(self, ns: str, now: float, within_s: float) -> bool:
        report = self.reports.get((ns, "plant"))
        return report is not None and now - report.stepped_at <= within_s
