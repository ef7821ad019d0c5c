"""Rebuild a training run from its bag alone: the bag is the source of truth.

Reads the contract topics with rosbags' AnyReader and decodes them with the contract codec
(rosbags' message objects have the same fields as rclpy's).  The episode log is rebuilt by
the sampler's own rules: a result counts only if it completes the latest attempt of a
requested episode and names that request's proposal, role and seed; training rows are the
scored proposal/current episodes of iterations that have a decision, in episode-id order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from snn_mh_contract import contract as c
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.run_folder import constrained_values, summarize
from snn_mh_core.seeds import heldout_seeds
from snn_mh_core.trainer import EpisodeRow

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
    "seed",
    "episodes",
    "iterations",
    "acceptance_rate",
    "best_episode_return",
    "best_score",
    "best_proposal_id",
    "best_found_at_episode",
    "initial_return",
    "eval_episodes",
    "eval_mean_return",
    "eval_std_return",
    "eval_seeds",
    "train_seeds",
    "reward_threshold",
    "solved",
    "episodes_to_solve",
    "n_neurons",
    "n_params",
    "plant",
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
    rows: list = field(default_factory=list)
    heldout: dict = field(default_factory=dict)  # proposal_id -> [returns] in episode order
    heldout_after: dict = field(default_factory=dict)  # proposal_id -> iterations done when checked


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


def load(bags) -> BagRun:
    """The run recorded in one bag, or in the bags of one run (its resumed parts) together."""
    run = BagRun()
    results = []
    for topic, msg in _messages(bag_list(bags)):
        if topic == c.TOPIC_PLANT_INFO:
            run.plant = c.decode_plant_info(msg).__dict__
        elif topic == c.TOPIC_POLICY_LAYOUT:
            run.layout = c.decode_layout(msg)
        elif topic == c.TOPIC_RUN_INFO:
            run.run_info = c.decode_json(msg)
        elif topic == c.TOPIC_EPISODE_REQUEST:
            req = c.decode_request(msg)
            prev = run.requests.get(req.episode_id)
            if prev is None or req.attempt >= prev.attempt:
                run.requests[req.episode_id] = req
        elif topic == c.TOPIC_DECISION:
            d = c.decode_json(msg)
            run.decisions[d["iteration"]] = d
        elif topic == c.TOPIC_EPISODE_RESULT:
            try:
                results.append(c.decode_result(msg))
            except c.ContractError:
                pass  # the sampler dropped it too
    for res in results:
        req = run.requests.get(res.episode_id)
        if (
            req is None
            or res.episode_id in run.scored
            or res.status != "completed"
            or (res.attempt, res.proposal_id, res.role, res.seed)
            != (req.attempt, req.proposal_id, req.role, req.seed)
        ):
            continue
        run.scored[res.episode_id] = res
    _rebuild_rows(run)
    return run


def _rebuild_rows(run: BagRun):
    episode = 0
    for eid in sorted(run.scored):
        req, res = run.requests[eid], run.scored[eid]
        if req.role == "heldout":
            run.heldout.setdefault(req.proposal_id, []).append(res.episode_return)
            run.heldout_after.setdefault(req.proposal_id, req.iteration)
        elif req.iteration in run.decisions:
            episode += 1
            run.rows.append(
                EpisodeRow(
                    episode,
                    req.iteration,
                    req.proposal_id,
                    req.role,
                    req.seed,
                    res.episode_return,
                    res.steps,
                    bool(run.decisions[req.iteration]["accepted"]),
                )
            )


class BagError(ValueError):
    """The bag does not determine the run (the bag tools exit with status 2 and say why)."""


def replay(run: BagRun) -> ChainSet:
    """The sampler's own ChainSet, fed the bag's scored returns in the order it asks for them.

    Used for runs of several chains, whose best can move to another chain on a held-out
    check that no message announces: the chain set decides that again from the same returns.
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
    )
    while not chains.done:
        jobs = chains.next_jobs()
        if not jobs and not chains.done:
            raise BagError("the chain set stalled while replaying the bag")
        for job in jobs:
            req, res = run.requests.get(job.episode_id), run.scored.get(job.episode_id)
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
    first = min(run.requests, default=1)
    if first != 1 or (run.decisions and min(run.decisions) != 1):
        raise BagError(
            f"the bag starts in the middle of its run (its first request is episode {first}): "
            f"a resumed run records a new bag (bag.1, ...); pass all of its bags, in order"
        )


def summary(run: BagRun) -> dict:
    """The bag-determined part of summary.json (keys SUMMARY_KEYS)."""
    check_starts_with_its_run(run)
    last = run.decisions[max(run.decisions)] if run.decisions else {}
    config = run.run_info.get("config", {})
    if config.get("chains", 1) != 1:
        full = summarize(
            replay(run), run.plant, run.layout, config, wall_time_s=0.0, transport="ros2"
        )
        return {k: full[k] for k in SUMMARY_KEYS}
    threshold = run.plant.get("reward_threshold")
    n_heldout = config.get("heldout_episodes", 100)
    best_id = last.get("best_proposal_id")
    best_id = 0 if best_id is None else best_id
    final = np.asarray(run.heldout.get(best_id, []), dtype=np.float64)
    passes = lambda v: threshold is not None and len(v) > 0 and float(np.mean(v)) >= threshold  # noqa: E731
    # The trainer's rule: the first held-out run that passes (a check, or the final evaluation)
    # fixes episodes_to_solve at the training episodes run when that sample became best, which
    # the decision of the iteration after which it was queued carries.
    episodes_to_solve = None
    if config.get("heldout_checks", True):
        first_episode = {}
        for eid, r in run.requests.items():
            if r.role == "heldout":
                first_episode[r.proposal_id] = min(eid, first_episode.get(r.proposal_id, eid))
        for pid in sorted(run.heldout, key=first_episode.get):
            if passes(run.heldout[pid]):
                episodes_to_solve = run.decisions[run.heldout_after[pid]]["best_found_at"]
                break
    seeds = [r.seed for r in run.rows]
    accepted = sum(1 for d in run.decisions.values() if d["accepted"])
    return {
        "env_id": run.plant.get("env_id"),
        "seed": run.run_info.get("seed"),
        "episodes": len(run.rows),
        "iterations": len(run.decisions),
        "acceptance_rate": accepted / len(run.decisions) if run.decisions else 0.0,
        "best_episode_return": max((r.episode_return for r in run.rows), default=None),
        "best_score": last.get("best_score"),
        "best_proposal_id": best_id,
        "best_found_at_episode": last.get("best_found_at", 0),
        "initial_return": next((r.episode_return for r in run.rows if r.role == "current"), None),
        "eval_episodes": int(final.size),
        "eval_mean_return": float(final.mean()) if final.size else None,
        "eval_std_return": float(final.std()) if final.size else None,
        "eval_seeds": {
            "first": heldout_seeds(n_heldout)[0],
            "last": heldout_seeds(n_heldout)[-1],
            "count": n_heldout,
            "rule": "10**12 + i for i in range(count)",
        },
        "train_seeds": {
            "first": min(seeds, default=None),
            "last": max(seeds, default=None),
            "rule": "seed * 10**6 + k",
        },
        "reward_threshold": threshold,
        "solved": bool(passes(final)),
        "episodes_to_solve": episodes_to_solve,
        "n_neurons": run.layout.get("n_neurons"),
        "n_params": run.layout.get("n_params"),
        "plant": run.plant.get("plant"),
        "config": config,
    }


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
    """best_params.json content from the bag: the final best's theta as requested."""
    s = summary(run)
    pid = s["best_proposal_id"]
    reqs = [r for e, r in sorted(run.requests.items()) if r.proposal_id == pid]
    theta = reqs[0].theta
    return {
        "env_id": s["env_id"],
        "proposal_id": pid,
        "score": s["best_score"]
        if s["best_score"] is None or math.isfinite(s["best_score"])
        else None,
        "layout": run.layout,
        "theta": theta,
        "values": constrained_values(run.layout, theta),
        "settings": run.layout.get("settings", {}),
    }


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
