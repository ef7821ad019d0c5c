"""Rebuild a training run from its bag alone: the bag is the source of truth.

Reads the contract topics with rosbags' AnyReader and decodes them with the contract codec
(rosbags' message objects have the same fields as rclpy's).  The episode log is rebuilt by
the sampler's own rules: a result counts only if it completes the latest attempt of a
requested episode and names that request's proposal, role and seed; then the sampler's
ChainSet is replayed on those returns (`replay`), so the rows, validation checks and test
of the report are exactly the live run's, and a bag that does not hold a whole run is
refused (BagError) instead of being reported as one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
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
    skipped: dict = field(default_factory=dict)  # "topic: reason" -> undecodable messages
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


def _messages(bags: list[Path]):
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader(bags, default_typestore=store) as reader:  # messages of all bags, in time order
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
        req = run.requests.get(res.episode_id)
        if (
            req is None
            or res.status != "completed"
            or (res.attempt, res.proposal_id, res.role, res.seed)
            != (req.attempt, req.proposal_id, req.role, req.seed)
        ):
            continue
        used = run.scored.get(res.episode_id)
        if used is not None and (used.episode_return, used.steps) != (
            res.episode_return,
            res.steps,
        ):
            raise BagError(
                f"episode {res.episode_id} attempt {res.attempt} has two different "
                f"results in the bag (a second publisher on mh/episode_result); it "
                f"cannot tell which one the run used"
            )
        run.scored.setdefault(res.episode_id, res)
    return run


class BagError(ValueError):
    """The bag does not determine the run (the bag tools exit with status 2 and say why)."""


def replay(run: BagRun) -> ChainSet:
    """The sampler's own ChainSet, fed the bag's scored returns in the order it asks for them.

    The rows, the validation checks, the run's best (which can move to another chain on a
    check that no message announces) and the test all come out of the same rules as live.
    Every job it issues must be the bag's request of that episode id (proposal, role, seed,
    iteration and theta), so a bag of another config, a resumed run's later bag or a bag that
    ends early is refused, never silently rebuilt wrong."""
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
    while not chains.done:
        jobs = chains.next_jobs()
        if not jobs and not chains.done:
            raise BagError("the chain set stalled while replaying the bag")
        for job in jobs:
            req, res = run.requests.get(job.episode_id), run.scored.get(job.episode_id)
            if req is None and job.episode_id > max(run.requests, default=0):
                raise BagError(
                    f"the bag ends before its run does: episode {job.episode_id} was never "
                    f"requested in it"
                )
            if (
                req is None
                or (req.proposal_id, req.role, req.seed, req.iteration)
                != (job.proposal_id, job.role, job.seed, job.iteration)
                or not np.array_equal(req.theta, job.theta)
            ):
                raise BagError(
                    f"episode {job.episode_id} of the replayed run is not the bag's request "
                    f"(a bag of another run, or altered)"
                )
            if res is None:
                raise BagError(
                    f"the bag ends before its run does: episode {job.episode_id} has no result"
                )
            chains.record_result(job.episode_id, res.episode_return, res.steps)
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


def completeness(bag: str | Path) -> dict:
    """Recorded vs published message counts per topic.

    Every node counts what it publishes (`published.<topic>` on /diagnostics, with a last
    report when it shuts down); the recorder stops last, so the bag holds those final counts.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    last = {}
    with AnyReader([Path(bag)], default_typestore=store) as reader:
        recorded = {x.topic: x.msgcount for x in reader.connections}
        diag = [x for x in reader.connections if x.topic == c.TOPIC_DIAGNOSTICS]
        for conn, _, raw in reader.messages(connections=diag):
            for status in reader.deserialize(raw, conn.msgtype).status:
                last[status.name] = {kv.key: kv.value for kv in status.values}
    published = {}
    for node, values in last.items():
        namespace = node.rsplit("/", 1)[0]  # nodes count their relative topic names
        for key, value in values.items():
            if key.startswith("published."):
                topic = f"{namespace}/{key[len('published.') :]}"
                published[topic] = published.get(topic, 0) + int(value)
    topics = {
        t: {"published": n, "recorded": recorded.get(t, 0)} for t, n in sorted(published.items())
    }
    missing = sum(max(0, v["published"] - v["recorded"]) for v in topics.values())
    return {"topics": topics, "missing": missing}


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
