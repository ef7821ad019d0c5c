"""Rebuild a training run from its bag alone: the bag is the source of truth.

Reads the contract topics with rosbags' AnyReader and decodes them with the contract codec
(rosbags' message objects have the same fields as rclpy's).  The episode log is rebuilt by
the sampler's own rules: a result counts only if it completes the latest attempt of a
requested episode and names that request's proposal, role and seed; then the sampler's
ChainSet is replayed on those returns (`replay`), so the rows, validation checks and test
of the report are exactly the live run's, and a bag that does not hold a whole run is
refused (BagError) instead of being reported as one.  A well-formed request that is not the
sampler's (another node published it: its content is not what the replayed chain asks for
under that episode id) is skipped and counted, as undecodable messages are.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from snn_mh_contract import contract as c
from snn_mh_core import warm_start
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.run_folder import best_params as run_folder_best_params
from snn_mh_core.run_folder import summarize

TOPICS = {
    c.TOPIC_PLANT_INFO,
    c.TOPIC_POLICY_LAYOUT,
    c.TOPIC_RUN_INFO,
    c.TOPIC_EPISODE_REQUEST,
    c.TOPIC_EPISODE_RESULT,
    c.TOPIC_DECISION,
}
# summary.json keys that the bag determines (everything but wall time, transport, counters)
SUMMARY_KEYS = (
    "env_id",
    "run_id",
    "seed",
    "episodes",
    "iterations",
    "acceptance_rate",
    "plant_episodes",
    "plant_steps",
    "plant_episodes_to_solve",
    "training_episodes_to_solve",
    "episodes_at_solve",
    "validated",
    "validation",
    "best_episode_return",
    "best_score",
    "best_proposal_id",
    "best_found_at_episode",
    "initial_return",
    "test_episodes",
    "test_mean_return",
    "test_std_return",
    "test_min_return",
    "test_seeds",
    "train_seeds",
    "reward_threshold",
    "solved",
    "n_neurons",
    "n_params",
    "plant",
    "init",
    "config",
)


@dataclass
class BagRun:
    plant: dict = field(default_factory=dict)
    layout: dict = field(default_factory=dict)
    run_info: dict = field(default_factory=dict)
    requests: dict = field(default_factory=dict)  # episode_id -> latest EpisodeRequest
    scored: dict = field(default_factory=dict)  # episode_id -> EpisodeResult used
    decisions: dict = field(default_factory=dict)  # iteration -> decision
    skipped: dict = field(default_factory=dict)  # "topic: reason" -> messages not of the run
    request_log: dict = field(default_factory=dict)  # episode_id -> every request of that id
    # (episode_id, attempt, proposal_id, role, seed) -> the completed results of that key
    completed: dict = field(default_factory=dict)
    _chains: ChainSet | None = None

    @property
    def chains(self) -> ChainSet:
        """The sampler's ChainSet replayed on the bag's returns (BagError if the bag does not
        hold one whole run)."""
        if self._chains is None:
            check_starts_with_its_run(self)
            self._chains = replay(self)
            self._chains.run_id = self.run_info.get("run_id")
        return self._chains

    @property
    def rows(self) -> list:
        return self.chains.rows

    @property
    def validation_rows(self) -> list:
        return self.chains.validation_rows

    @property
    def test_returns(self) -> list:
        return self.chains.final_eval["returns"]


def contract_topic(name: str) -> str | None:
    """The contract topic a recorded topic is, in any namespace (/w0/mh/episode_request of a
    worker pair is mh/episode_request), or None."""
    return next((t for t in TOPICS if name == "/" + t or name.endswith("/" + t)), None)


def bag_list(bags) -> list[Path]:
    """One bag folder, or the bags of one run in order (a resumed run records bag, bag.1, ...)."""
    return [Path(bags)] if isinstance(bags, (str, Path)) else [Path(b) for b in bags]


@contextmanager
def open_bags(bags: list[Path]):
    """AnyReader on closed bags; a bag that is missing, was never closed (a killed recorder's:
    no metadata.yaml) or cannot be read is a BagError that says so, not a traceback."""
    for bag in bags:
        if not bag.is_dir():
            raise BagError(f"{bag} is not a bag folder")
        if not (bag / "metadata.yaml").is_file():
            raise BagError(
                f"{bag} was never closed (no metadata.yaml: its recorder was killed, or is "
                f"still recording); repair it with `make recover BAG={bag}` (bag_recover), "
                f"then run this again"
            )
    try:
        with AnyReader(bags, default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            yield reader
    except AnyReaderError as exc:
        raise BagError(f"cannot read {' '.join(map(str, bags))}: {exc}") from None


def _messages(bags: list[Path]):
    with open_bags(bags) as reader:  # messages of all bags, in time order
        conns = [x for x in reader.connections if contract_topic(x.topic) is not None]
        for conn, _stamp, raw in reader.messages(connections=conns):
            yield contract_topic(conn.topic), reader.deserialize(raw, conn.msgtype)


DECODERS = {
    c.TOPIC_PLANT_INFO: c.decode_plant_info,
    c.TOPIC_POLICY_LAYOUT: c.decode_layout,
    c.TOPIC_RUN_INFO: c.decode_json,
    c.TOPIC_EPISODE_REQUEST: c.decode_request,
    c.TOPIC_DECISION: c.decode_json,
    c.TOPIC_EPISODE_RESULT: c.decode_result,
}


def load(bags) -> BagRun:
    """The run recorded in one bag, or in the bags of one run (its resumed parts) together.
    A message that does not decode (junk somebody published on a contract topic) is skipped
    and counted in `skipped`; bags of two different runs are refused (BagError)."""
    run = BagRun()
    results = []
    run_ids = []
    for topic, msg in _messages(bag_list(bags)):
        try:
            value = DECODERS[topic](msg)
        except c.ContractError as exc:
            run.skipped[f"{topic}: {exc.reason}"] = run.skipped.get(f"{topic}: {exc.reason}", 0) + 1
            continue
        if topic == c.TOPIC_PLANT_INFO:
            run.plant = value.__dict__
        elif topic == c.TOPIC_POLICY_LAYOUT:
            run.layout = value
        elif topic == c.TOPIC_RUN_INFO:
            run.run_info = value
            if value.get("run_id") not in run_ids:
                run_ids.append(value.get("run_id"))
        elif topic == c.TOPIC_EPISODE_REQUEST:
            run.request_log.setdefault(value.episode_id, []).append(value)
            prev = run.requests.get(value.episode_id)
            if prev is None or value.attempt >= prev.attempt:
                run.requests[value.episode_id] = value
        elif topic == c.TOPIC_DECISION:
            run.decisions[value["iteration"]] = value
        else:
            results.append(value)
    if len(run_ids) > 1:
        raise BagError(
            f"the bags hold {len(run_ids)} different runs (run ids "
            f"{', '.join(map(str, run_ids))}); pass the bags of one run only"
        )
    for res in results:
        if res.status == "completed":
            key = (res.episode_id, res.attempt, res.proposal_id, res.role, res.seed)
            run.completed.setdefault(key, []).append(res)
    for eid, req in run.requests.items():
        res = result_of(run, req)
        if res is not None:
            run.scored[eid] = res
    return run


def result_of(run: BagRun, req):
    """The result the sampler scores for a request: a completed one of the same attempt,
    proposal, role and seed (None if the bag has none); BagError if there are two that differ."""
    found = run.completed.get((req.episode_id, req.attempt, req.proposal_id, req.role, req.seed))
    if not found:
        return None
    if len({(res.episode_return, res.steps) for res in found}) > 1:
        raise BagError(
            f"episode {req.episode_id} attempt {req.attempt} has two different "
            f"results in the bag (a second publisher on mh/episode_result); it "
            f"cannot tell which one the run used"
        )
    return found[0]


class BagError(ValueError):
    """The bag does not determine the run (the bag tools exit with status 2 and say why)."""


NOT_SENT_BY_THE_SAMPLER = f"{c.TOPIC_EPISODE_REQUEST}: not_sent_by_the_sampler"


def asks_for(req, job) -> bool:
    """The request asks for exactly this job of the chain (any attempt)."""
    return (req.proposal_id, req.role, req.seed, req.iteration) == (
        job.proposal_id,
        job.role,
        job.seed,
        job.iteration,
    ) and np.array_equal(req.theta, job.theta)


def sampler_request(run: BagRun, job):
    """The sampler's request of a replayed job: the bag's latest request of its episode id if it
    asks for the job, else the latest attempt of those that do (None if none does).  Requests
    of that id that ask for something else came from another node: counted in run.skipped."""
    log = run.request_log.get(job.episode_id, [])
    theirs = [r for r in log if asks_for(r, job)]
    if len(log) > len(theirs):
        run.skipped[NOT_SENT_BY_THE_SAMPLER] = (
            run.skipped.get(NOT_SENT_BY_THE_SAMPLER, 0) + len(log) - len(theirs)
        )
    req = run.requests.get(job.episode_id)
    if req is not None and asks_for(req, job):
        return req
    if not theirs:
        return None
    req = max(reversed(theirs), key=lambda r: r.attempt)  # the last of the highest attempt
    run.requests[job.episode_id] = req
    run.scored.pop(job.episode_id, None)
    res = result_of(run, req)
    if res is not None:
        run.scored[job.episode_id] = res
    return req


def replay(run: BagRun) -> ChainSet:
    """The sampler's own ChainSet, fed the bag's scored returns in the order it asks for them.

    The rows, the validation checks, the run's best (which can move to another chain on a
    check that no message announces) and the test all come out of the same rules as live.
    Every job it issues must be the bag's request of that episode id (proposal, role, seed,
    iteration and theta), so a bag of another config, a resumed run's later bag or a bag that
    ends early is refused, never silently rebuilt wrong.  Requests another node sent (not
    what the chain asks for under their episode id, or ids it never asks for) are skipped,
    counted in run.skipped and dropped from run.requests."""
    config = run.run_info.get("config")
    if not config or not run.layout or not run.plant:
        raise BagError(
            "the bag has no mh/run_info, policy/layout or plant/info message; it does not "
            "start with its run"
        )
    chains = ChainSet(
        TrainConfig.from_flat(config),
        run.layout["n_params"],
        run.run_info["seed"],
        run.plant.get("reward_threshold"),
        run.plant.get("return_bounds"),
        warm_start.from_run_config(config),  # a warm start's theta_init, as the run began
    )
    issued = set()
    while not chains.done:
        jobs = chains.next_jobs()
        if not jobs and not chains.done:
            raise BagError("the chain set stalled while replaying the bag")
        for job in jobs:
            issued.add(job.episode_id)
            if job.episode_id not in run.requests and job.episode_id > max(run.requests, default=0):
                raise BagError(
                    f"the bag ends before its run does: episode {job.episode_id} was never "
                    f"requested in it"
                )
            req = sampler_request(run, job)
            res = run.scored.get(job.episode_id)
            if req is None:
                raise BagError(
                    f"episode {job.episode_id} of the replayed run is not the bag's request "
                    f"(a bag of another run, or altered)"
                )
            if res is None:
                raise BagError(
                    f"the bag ends before its run does: episode {job.episode_id} has no result"
                )
            chains.record_result(job.episode_id, res.episode_return, res.steps)
    for eid in sorted(set(run.request_log) - issued):  # ids the chain never asks for
        run.skipped[NOT_SENT_BY_THE_SAMPLER] = run.skipped.get(NOT_SENT_BY_THE_SAMPLER, 0) + len(
            run.request_log[eid]
        )
        run.requests.pop(eid, None)
        run.scored.pop(eid, None)
    return chains


def check_starts_with_its_run(run: BagRun) -> None:
    """A resumed run records a new bag from where it resumed; that bag alone is not the run."""
    if not run.run_info.get("config") or not run.layout or not run.plant:
        raise BagError(
            "the bag has no mh/run_info, policy/layout or plant/info message; it does not "
            "start with its run"
        )
    first = min(run.requests, default=1)
    if first != 1 or (run.decisions and min(run.decisions) != 1):
        raise BagError(
            f"the bag starts in the middle of its run (its first request is episode {first}): "
            f"a resumed run records a new bag (bag.1, ...); pass all of its bags, in order"
        )


def summary(run: BagRun) -> dict:
    """The bag-determined part of summary.json (keys SUMMARY_KEYS)."""
    full = summarize(
        run.chains,
        run.plant,
        run.layout,
        run.run_info.get("config", {}),
        wall_time_s=0.0,
        transport="ros2",
    )
    return {k: full[k] for k in SUMMARY_KEYS}


def completeness(bags) -> dict:
    """Recorded vs published message counts per topic, of one bag or of the bags of one run.

    Every node counts what it publishes (`published.<topic>` on /diagnostics, with a last
    report when it shuts down); the recorder stops last, so the bags hold those final counts.
    A node's counts start again with each of its processes (a count that drops starts a new
    one), so its published messages are the sum over its processes, each up to its last
    report.  Where that cannot be known, the count is a lower bound, so that a message the
    bags hold is never called missing:

    * a resumed sampler continues the counts of its checkpoint (its `resumed` count went up):
      its last report stands for the whole run, its earlier processes included (what one
      sent between its last checkpoint and its end is not in it);
    * bags that start in the middle of their run (a resumed run's later bag alone, a
      restarted recorder's bag: `starts_with_its_run` False) count each node's first process
      from the first report they hold.
    """
    bags = bag_list(bags)
    reports: dict[str, list[dict]] = {}  # node -> its /diagnostics values, in time order
    recorded: dict[str, int] = {}
    first_request = None
    with open_bags(bags) as reader:
        for conn in reader.connections:
            recorded[conn.topic] = recorded.get(conn.topic, 0) + conn.msgcount
        wanted = [
            x
            for x in reader.connections
            if x.topic == c.TOPIC_DIAGNOSTICS or contract_topic(x.topic) == c.TOPIC_EPISODE_REQUEST
        ]
        for conn, _, raw in reader.messages(connections=wanted):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic != c.TOPIC_DIAGNOSTICS:
                try:
                    eid = c.decode_request(msg).episode_id
                except c.ContractError:
                    continue
                first_request = eid if first_request is None else min(first_request, eid)
                continue
            for status in msg.status:
                reports.setdefault(status.name, []).append(
                    {kv.key: kv.value for kv in status.values}
                )
    starts_with_its_run = first_request in (None, 1)
    published: dict[str, int] = {}
    for node, values in reports.items():
        namespace = node.rsplit("/", 1)[0]  # nodes count their relative topic names
        for topic, n in published_by(values, starts_with_its_run).items():
            published[f"{namespace}/{topic}"] = published.get(f"{namespace}/{topic}", 0) + n
    topics = {
        t: {"published": n, "recorded": recorded.get(t, 0)} for t, n in sorted(published.items())
    }
    missing = sum(max(0, v["published"] - v["recorded"]) for v in topics.values())
    return {"topics": topics, "missing": missing, "starts_with_its_run": starts_with_its_run}


def published_by(reports: list[dict], from_its_start: bool) -> dict[str, int]:
    """What one node published by topic, from its /diagnostics reports in time order, summed
    over its processes (see completeness); not `from_its_start`: counted from the first one."""

    def counts(report):
        out = {}
        for key, value in report.items():
            if key.startswith("published.") and str(value).isdigit():
                out[key[len("published.") :]] = int(value)
        return out

    def resumed(report):
        return int(report["resumed"]) if str(report.get("resumed", "")).isdigit() else 0

    before: dict[str, int] = {}  # what it had published before the bags began
    if not from_its_start and reports:
        before = {k: -n for k, n in counts(reports[0]).items()}
    total, last, last_resumed = dict(before), {}, 0
    for report in reports:
        now, now_resumed = counts(report), resumed(report)
        if now_resumed > last_resumed:  # a resumed sampler: its counts are the run's again
            total = dict(before)  # (its own first report, before it resumed, may say 0)
        elif any(now.get(k, 0) < n for k, n in last.items()):  # a new process of the node
            for k, n in last.items():
                total[k] = total.get(k, 0) + n
        last, last_resumed = now, max(last_resumed, now_resumed)
    for k, n in last.items():
        total[k] = total.get(k, 0) + n
    return {k: max(0, n) for k, n in total.items()}


def best_params(run: BagRun) -> dict:
    """best_params.json content from the bag (the replayed run's chosen best)."""
    return run_folder_best_params(run.chains, run.plant, run.layout)


def chain_of(run: BagRun, proposal_id: int) -> int:
    """Which chain a proposal belongs to (the W_0 of chain c is proposal c)."""
    d = next((d for d in run.decisions.values() if d["proposal_id"] == proposal_id), None)
    return (
        d.get("chain", 0)
        if d is not None
        else (proposal_id if proposal_id < run_chains(run) else 0)
    )


def run_chains(run: BagRun) -> int:
    return int(run.run_info.get("config", {}).get("chains", 1))


def chain_trace(run: BagRun, chain: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(iterations, theta of the current sample W_{n-1} scored in each iteration) of one chain."""
    its, thetas = [], []
    for eid in sorted(run.requests):
        req = run.requests[eid]
        d = run.decisions.get(req.iteration)
        if (
            req.role == "current"
            and d is not None
            and d.get("chain", 0) == chain
            and (not its or its[-1] != req.iteration)
        ):
            its.append(req.iteration)
            thetas.append(req.theta)
    return np.asarray(its), np.asarray(thetas)
