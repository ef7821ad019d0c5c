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
from std_msgs.msg import String

from snn_mh_contract import cdr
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
    c.TOPIC_PROGRESS,
}
# summary.json's keys (snn_mh_core.run_folder.summarize); the bag determines every one of them as
# the live run wrote it but wall_time_s (from the sampler's last mh/progress, a moment later);
# a run with several workers adds worker_namespaces
SUMMARY_KEYS = (
    "env_id",
    "run_id",
    "seed",
    "episodes",
    "iterations",
    "acceptance_rate",
    "plant_episodes",
    "plant_steps",
    "plant_time_s",
    "plant_time_note",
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
    "test_mean_interval",
    "test_seeds",
    "train_seeds",
    "reward_threshold",
    "solved",
    "n_neurons",
    "n_params",
    "transport",
    "plant",
    "clamped_likelihoods",
    "init",
    "chains",
    "counters",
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
    sampler_report: dict = field(default_factory=dict)  # its last /diagnostics values
    progress: dict = field(default_factory=dict)  # its last mh/progress
    plant_namespaces: set = field(default_factory=set)  # where plant/info was announced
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


def _messages(bags: list[Path], wanted):
    """(recorded topic, recorded type, raw bytes) of every message of the topics for which
    wanted(topic) holds, of all bags, in time order."""
    with open_bags(bags) as reader:
        conns = [x for x in reader.connections if wanted(x.topic)]
        for conn, _stamp, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, raw


def _contract_or_diagnostics(topic: str) -> bool:
    return topic == c.TOPIC_DIAGNOSTICS or contract_topic(topic) is not None


STRING = "std_msgs/msg/String"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
DECODERS = {
    c.TOPIC_PLANT_INFO: c.decode_plant_info,
    c.TOPIC_POLICY_LAYOUT: c.decode_layout,
    c.TOPIC_RUN_INFO: c.decode_run_info,
    c.TOPIC_EPISODE_REQUEST: c.decode_request,
    c.TOPIC_DECISION: c.decode_decision,
    c.TOPIC_EPISODE_RESULT: c.decode_result,
    c.TOPIC_PROGRESS: c.decode_json,
}


def decode_recorded(topic: str, msgtype: str, raw) -> object:
    """A recorded message of a contract JSON topic, decoded as the live nodes decode it (the
    bytes' text with bytes that are not UTF-8 replaced, as rclpy does, then the contract's
    decoder); ContractError with the reason for anything else: bytes that are not a
    serialized std_msgs/String (bad_layout), and every reason of the decoder."""
    if msgtype != STRING:
        raise c.ContractError("bad_layout", f"recorded as {msgtype}, not {STRING}")
    try:
        text = cdr.decode_string(raw)
    except cdr.CdrError as exc:
        raise c.ContractError("bad_layout", f"not a serialized {STRING}: {exc}") from None
    return DECODERS[topic](String(data=text))


def diagnostic_statuses(msgtype: str, raw) -> list[tuple[str, str, dict]]:
    """(node name, hardware_id, {key: value}) of each status of a recorded /diagnostics
    message; [] for bytes that are not a serialized DiagnosticArray (junk is skipped)."""
    if msgtype != DIAGNOSTICS:
        return []
    try:
        msg = TYPESTORE.deserialize_cdr(bytes(raw), DIAGNOSTICS)
        return [
            (str(st.name), str(st.hardware_id), {str(kv.key): str(kv.value) for kv in st.values})
            for st in msg.status
        ]
    except Exception:  # rosbags raises SerdeError and others on bytes that are no message
        return []


def count_skipped(run, topic: str, reason: str, n: int = 1) -> None:
    key = f"{topic}: {reason}"
    run.skipped[key] = run.skipped.get(key, 0) + n


def load(bags) -> BagRun:
    """The run recorded in one bag, or in the bags of one run (its resumed parts) together.
    A message that does not decode (junk somebody published on a contract topic) is skipped
    and counted in `skipped`; bags of two different runs are refused (BagError)."""
    run = BagRun()
    results = []
    run_ids = []
    for recorded, msgtype, raw in _messages(bag_list(bags), _contract_or_diagnostics):
        if recorded == c.TOPIC_DIAGNOSTICS:
            for _name, hardware_id, values in diagnostic_statuses(msgtype, raw):
                if hardware_id == SAMPLER_HARDWARE_ID:
                    run.sampler_report = values  # the last one: its final counters
            continue
        topic = contract_topic(recorded)
        try:
            value = decode_recorded(topic, msgtype, raw)
        except c.ContractError as exc:
            count_skipped(run, topic, exc.reason)
            continue
        if topic == c.TOPIC_PLANT_INFO:
            run.plant = value.__dict__
            run.plant_namespaces.add(recorded[: -len("/" + topic)])
        elif topic == c.TOPIC_POLICY_LAYOUT:
            run.layout = value
        elif topic == c.TOPIC_RUN_INFO:
            run.run_info = value
            if value["run_id"] not in run_ids:
                run_ids.append(value["run_id"])
        elif topic == c.TOPIC_EPISODE_REQUEST:
            run.request_log.setdefault(value.episode_id, []).append(value)
            prev = run.requests.get(value.episode_id)
            if prev is None or value.attempt >= prev.attempt:
                run.requests[value.episode_id] = value
        elif topic == c.TOPIC_DECISION:
            run.decisions[value["iteration"]] = value
        elif topic == c.TOPIC_PROGRESS:
            run.progress = value  # the last one: the finished run's ("done")
        else:
            results.append(value)
    check_one_run(run_ids)
    try:  # the run's plant as the sampler took it (mh/run_info), if it is a valid one
        plant = c.decode_plant_info(c.encode_json(run.run_info["config"]["plant"]))
        run.plant = plant.__dict__
    except (KeyError, TypeError, ValueError):  # (ContractError is a ValueError)
        pass
    for res in results:
        if res.status == "completed":
            key = (res.episode_id, res.attempt, res.proposal_id, res.role, res.seed)
            run.completed.setdefault(key, []).append(res)
    for eid, req in run.requests.items():
        res = result_of(run, req)
        if res is not None:
            run.scored[eid] = res
    return run


SAMPLER_HARDWARE_ID = "mh_sampler"  # its /diagnostics status (mh_sampler.sampler_node)


def check_one_run(run_ids: list) -> None:
    """BagError if the bags' mh/run_info messages name more than one run."""
    if len(run_ids) > 1:
        raise BagError(
            f"the bags hold {len(run_ids)} different runs (run ids "
            f"{', '.join(map(str, run_ids))}); pass the bags of one run only"
        )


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
    try:
        chains = ChainSet(
            TrainConfig.from_flat(config),
            run.layout["n_params"],
            run.run_info["seed"],
            run.plant.get("reward_threshold"),
            run.plant.get("return_bounds"),
            warm_start.from_run_config(config),  # a warm start's theta_init, as the run began
        )
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise BagError(
            f"the bag's mh/run_info does not hold a run's configuration ({exc}); it cannot be "
            f"replayed"
        ) from None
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
    """summary.json as the live run wrote it, from the bag: the replayed chain set, the plant,
    layout and config the run announced, and the counters of the sampler's last /diagnostics
    report (its final one, sent when it stops: summary.json's counters, fixed when the run
    folder was written).  wall_time_s is the elapsed_s of the sampler's last mh/progress (the
    run's own is taken a moment before it)."""
    config = run.run_info.get("config", {})
    elapsed = run.progress.get("elapsed_s")
    out = summarize(
        run.chains,
        run.plant,
        run.layout,
        config,
        wall_time_s=elapsed if isinstance(elapsed, (int, float)) else None,
        transport=str(run.run_info.get("transport", "ros2")),
        counters={k: int(v) for k, v in run.sampler_report.items() if _decimal(v)},
    )
    workers = config.get("workers", "")
    if workers == "auto":  # every namespace that announced a plant (docs/distributed.md)
        out["worker_namespaces"] = sorted(run.plant_namespaces)
    elif isinstance(workers, str) and workers:
        out["worker_namespaces"] = sorted(ns.strip().rstrip("/") for ns in workers.split(","))
    return out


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
      from the first report they hold, and a resumed sampler from its first report after it
      resumed (it sends one at once): what it carried over from its checkpoint was published
      before these bags began.

    Junk is skipped and counted (`skipped`, "topic: reason"): requests and run infos that do
    not decode, /diagnostics messages that are no DiagnosticArray.  Bags of two different
    runs are refused (BagError), as bag_report refuses them.
    """
    bags = bag_list(bags)
    reports: dict[str, list[dict]] = {}  # node -> its /diagnostics values, in time order
    recorded: dict[str, int] = {}
    skipped: dict[str, int] = {}
    first_request = None
    run_ids = []
    with open_bags(bags) as reader:
        for conn in reader.connections:
            recorded[conn.topic] = recorded.get(conn.topic, 0) + conn.msgcount

    def wanted(topic):
        return topic == c.TOPIC_DIAGNOSTICS or contract_topic(topic) in (
            c.TOPIC_EPISODE_REQUEST,
            c.TOPIC_RUN_INFO,
        )

    for topic, msgtype, raw in _messages(bags, wanted):
        if topic == c.TOPIC_DIAGNOSTICS:
            statuses = diagnostic_statuses(msgtype, raw)
            if not statuses:
                skipped[f"{topic}: bad_layout"] = skipped.get(f"{topic}: bad_layout", 0) + 1
            for name, _hardware_id, values in statuses:
                reports.setdefault(name, []).append(values)
            continue
        which = contract_topic(topic)
        try:
            value = decode_recorded(which, msgtype, raw)
        except c.ContractError as exc:
            key = f"{which}: {exc.reason}"
            skipped[key] = skipped.get(key, 0) + 1
            continue
        if which == c.TOPIC_RUN_INFO:
            if value["run_id"] not in run_ids:
                run_ids.append(value["run_id"])
        else:
            eid = value.episode_id
            first_request = eid if first_request is None else min(first_request, eid)
    check_one_run(run_ids)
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
    return {
        "topics": topics,
        "missing": missing,
        "starts_with_its_run": starts_with_its_run,
        "skipped": skipped,
    }


def published_by(reports: list[dict], from_its_start: bool) -> dict[str, int]:
    """What one node published by topic, from its /diagnostics reports in time order, summed
    over its processes (see completeness); not `from_its_start`: counted from the first one."""

    def counts(report):
        out = {}
        for key, value in report.items():
            if key.startswith("published.") and _decimal(value):
                out[key[len("published.") :]] = int(value)
        return out

    def resumed(report):
        value = report.get("resumed", "")
        return int(value) if _decimal(value) else 0

    before: dict[str, int] = {}  # what it had published before the bags began
    if not from_its_start and reports:
        before = {k: -n for k, n in counts(reports[0]).items()}
    total, last, last_resumed = dict(before), {}, 0
    for report in reports:
        now, now_resumed = counts(report), resumed(report)
        if now_resumed > last_resumed:  # a resumed sampler: its counts are the run's again
            if from_its_start:  # (its own first report, before it resumed, may say 0)
                total = dict(before)
            else:  # what it carried over from its checkpoint was published before the bags:
                # its first report after resuming (sent at once) is the baseline
                total = {k: -n for k, n in now.items()}
        elif any(now.get(k, 0) < n for k, n in last.items()):  # a new process of the node
            for k, n in last.items():
                total[k] = total.get(k, 0) + n
        last, last_resumed = now, max(last_resumed, now_resumed)
    for k, n in last.items():
        total[k] = total.get(k, 0) + n
    return {k: max(0, n) for k, n in total.items()}


def _decimal(value) -> bool:
    """A /diagnostics value that is a decimal count (str.isdigit() also takes '²')."""
    return isinstance(value, str) and value.isascii() and value.isdigit() and len(value) < 20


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
