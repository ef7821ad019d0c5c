"""A run's resumable state as an explicit, versioned JSON document (no code in the file).

The sampler writes `checkpoint.json` into the run folder after every generation and removes
it when the run finishes; started again on that folder it resumes exactly the chain it was
running (same ids, seeds, parameters and random stream).  The file holds plain data only:

    {"format": "snn_mh_checkpoint", "version": 6, "sha256": <digest of "state">,
     "state": {"config": {...}, "seed": S, "n_params": P, "init": null | {...},
               "chain_set": {...}}}

Arrays are lists of floats (JSON keeps every float64 exactly); non-finite floats are written
as {"$float": "-inf"}; the numpy PCG64 generator is its `bit_generator.state`.  Loading checks
the format, version and digest, then that the file belongs to this run (same config, seed and
parameter count, and the same warm start `init`, snn_mh_core.warm_start; a file without `init`
is a run from the prior), and raises CheckpointError with the reason otherwise.  The digest catches
edits and truncation; it is not a signature (whoever can write the run folder can also write
a consistent file), but nothing in the file can run code: the worst a forged file can do is
start the chain from another state.

Version 5 added the validation and test bookkeeping, version 6 the sum of squared training
returns of every held sample (the candidate gate's pooled variance); a file of another version
is refused.  A checkpoint from before version 4 (`checkpoint.pkl`) is never read: that
format could run code when loaded.  Its presence is reported by `legacy_checkpoint()`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import TYPE_CHECKING

import numpy as np

from snn_mh_core.chains import ChainSet, Decision
from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import IterationRecord, MHChain
from snn_mh_core.seeds import Role
from snn_mh_core.trainer import Candidate, EpisodeRow, Phase, Trainer, ValidationRow
from snn_mh_core.validation import SequentialCheck

if TYPE_CHECKING:  # only the type: warm_start reads run folders, which import chains
    from snn_mh_core.warm_start import WarmStart

FORMAT = "snn_mh_checkpoint"
VERSION = 6
FILE_NAME = "checkpoint.json"
LEGACY_FILE_NAMES = ("checkpoint.pkl",)  # versions 1-3, never loaded


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, edited, foreign or of another version."""


def path_in(run_folder: str) -> str:
    return os.path.join(run_folder, FILE_NAME)


def legacy_checkpoint(run_folder: str) -> str | None:
    """Path of an old-format checkpoint in the run folder, if there is one."""
    for name in LEGACY_FILE_NAMES:
        path = os.path.join(run_folder, name)
        if os.path.exists(path):
            return path
    return None


# -- writing -------------------------------------------------------------------------------------
def save(path: str, chain_set: ChainSet) -> None:
    """Write the state atomically (temporary file, fsync, rename); only between generations,
    so a resumed run re-issues exactly the generation that was in flight."""
    if not chain_set.between_batches:
        raise RuntimeError("checkpoint only between generations")
    state = {
        "config": dataclasses.asdict(chain_set.config),
        "seed": chain_set.seed,
        "n_params": chain_set.n_params,
        "init": None if chain_set.init is None else chain_set.init.as_dict(),
        "chain_set": _chain_set_state(chain_set),
    }
    state = _encode_floats(state)
    doc = {"format": FORMAT, "version": VERSION, "sha256": _digest(state), "state": state}
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as fh:
            json.dump(doc, fh, allow_nan=False, separators=(",", ":"))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:  # never leave a partial file for a resume to trip on
            os.remove(tmp)
        except OSError:
            pass
        raise


def _digest(state) -> str:
    canonical = json.dumps(state, sort_keys=True, allow_nan=False, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def _encode_floats(x):
    if isinstance(x, float) and not math.isfinite(x):
        return {"$float": repr(x)}
    if isinstance(x, dict):
        return {k: _encode_floats(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_encode_floats(v) for v in x]
    return x


def _decode_floats(x):
    if isinstance(x, dict):
        if set(x) == {"$float"}:
            return float(x["$float"])
        return {k: _decode_floats(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_decode_floats(v) for v in x]
    return x


def _array(x):
    return None if x is None else np.asarray(x, dtype=np.float64).tolist()


def _chain_state(chain: MHChain) -> dict:
    if chain._pending is not None:
        raise RuntimeError("checkpoint with an iteration pending")
    rng = chain.rng.bit_generator.state
    return {
        "seed": chain.seed,
        "theta0": _array(chain.theta0),
        "theta": _array(chain.theta),
        "iteration": chain.iteration,
        "proposals_made": chain.proposals_made,
        "accepted_count": chain.accepted_count,
        "clamped_likelihoods": chain.clamped_likelihoods,
        "best_return": chain.best_return,
        "best_theta": _array(chain.best_theta),
        "best_proposal_id": chain.best_proposal_id,
        "best_episodes": chain.best_episodes,
        "history": [dataclasses.asdict(r) for r in chain.history],
        "current_proposal_id": chain.current_proposal_id,
        "rng": rng,
        "proposal_scale": chain.proposal_scale,
        "proposal_chol": _array(chain.proposal_chol),
        "independent_proposals": chain.independent_proposals,
        "sample_stats": [
            [pid, _array(theta), total, n, squares]
            for pid, (theta, total, n, squares) in chain.sample_stats.items()
        ],
    }


def _candidate_state(cand: Candidate | None) -> dict | None:
    if cand is None:
        return None
    return {
        "number": cand.number,
        "proposal_id": cand.proposal_id,
        "theta": _array(cand.theta),
        "found_at": cand.found_at,
        "returns": cand.check.returns,
        "blocks": cand.check.blocks,
    }


def _trainer_state(t: Trainer) -> dict:
    if not t.between_batches:
        raise RuntimeError("checkpoint with a batch outstanding")
    return {
        "seed": t.seed,
        "reward_threshold": t.reward_threshold,
        "return_bounds": None if t.return_bounds is None else list(t.return_bounds),
        "chain": _chain_state(t.chain),
        "rows": [dataclasses.asdict(r) for r in t.rows],
        "validation_rows": [dataclasses.asdict(r) for r in t.validation_rows],
        "episodes_run": t.episodes_run,
        "validation_run": t.validation_run,
        "steps": t.steps,
        "train_seeds_used": t.train_seeds_used,
        "next_episode_id": t.next_episode_id,
        "phase": str(t.phase),
        "best_found_at": t.best_found_at,
        "candidates": [_candidate_state(c) for c in t.candidates],
        "checked": sorted(t.checked),
        "checks_run": t.checks_run,
        "validated": _candidate_state(t.validated),
        "episodes_to_solve": t.episodes_to_solve,
        "solved_after": None if t.solved_after is None else list(t.solved_after),
        "final_eval": t.final_eval,
    }


def _chain_set_state(cs: ChainSet) -> dict:
    return {
        "trainers": [_trainer_state(t) for t in cs.trainers],
        "proposal_ids": [[c, own, run] for (c, own), run in cs._proposal_ids.items()],
        "iterations": [[c, own, run] for (c, own), run in cs._iterations.items()],
        "episodes_at": [[[k, v] for k, v in at.items()] for at in cs._episodes_at],
        "run_id": cs.run_id,
        "node_counters": cs.node_counters,
        "rows_seen": cs._rows_seen,
        "validation_seen": cs._validation_seen,
        "history_seen": cs._history_seen,
        "solved_at": [[c, list(at)] for c, at in cs._solved_at.items()],
        "next_episode_id": cs.next_episode_id,
        "rows": [dataclasses.asdict(r) for r in cs.rows],
        "validation_rows": [[c, dataclasses.asdict(r)] for c, r in cs.validation_rows],
        "decisions": [dataclasses.asdict(d) for d in cs.decisions],
        "episodes_run": cs.episodes_run,
        "validation_run": cs.validation_run,
        "final_chain": cs.final_chain,
        "final_eval": cs.final_eval,
        "episodes_to_solve": cs.episodes_to_solve,
        "plant_episodes_to_solve": cs.plant_episodes_to_solve,
        "solved_after": None if cs.solved_after is None else list(cs.solved_after),
    }


# -- reading -------------------------------------------------------------------------------------
def load(
    path: str,
    config: TrainConfig,
    n_params: int,
    seed: int,
    init: WarmStart | None = None,
    scales=None,
) -> ChainSet:
    """The saved ChainSet, after checking the file is intact and belongs to this run (`init`:
    the warm start it was started with, None: from the prior; `scales`: the chains'
    snn_mh_core.mh.BlockScales, from the config and the policy's layout)."""
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read it ({exc})") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not a JSON checkpoint ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: not a checkpoint of this project (format {FORMAT!r} expected)"
        )
    if doc.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {doc.get('version')!r}, this sampler "
            f"reads version {VERSION} only"
        )
    state = doc.get("state")
    if _digest(state) != doc.get("sha256"):
        raise CheckpointError(
            f"{path}: its content does not match its sha256 digest (edited or "
            f"damaged); refusing to resume from it"
        )
    state = _decode_floats(state)
    if (state.get("config"), state.get("seed"), state.get("n_params")) != (
        json.loads(json.dumps(dataclasses.asdict(config))),  # (tuples as the file has them)
        seed,
        n_params,
    ):
        raise CheckpointError(
            f"{path} was written by a run with another config, seed or parameter "
            f"count; use another run folder, or the same settings to resume"
        )
    saved_init = state.get("init")  # a file without the entry: a run from the prior
    if saved_init != (None if init is None else init.as_dict()):
        was = "from the prior" if saved_init is None else f"from {saved_init.get('run')}"
        now = "from the prior" if init is None else f"from {init.run}"
        raise CheckpointError(
            f"{path} was written by a run warm-started {was}, this one starts {now}; resume "
            f"with the same init_from (INIT=), or use another run folder"
        )
    try:
        return _restore_chain_set(state["chain_set"], config, n_params, seed, init, scales)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CheckpointError(f"{path}: malformed state ({type(exc).__name__}: {exc})") from exc


def _restore_chain(s: dict, config, scales) -> MHChain:
    chain = MHChain(config, np.asarray(s["theta0"], dtype=np.float64), s["seed"], scales=scales)
    for name in (
        "iteration",
        "proposals_made",
        "accepted_count",
        "clamped_likelihoods",
        "best_return",
        "best_proposal_id",
        "best_episodes",
        "current_proposal_id",
        "proposal_scale",
        "independent_proposals",
    ):
        setattr(chain, name, s[name])
    chain.theta = np.asarray(s["theta"], dtype=np.float64)
    chain.best_theta = np.asarray(s["best_theta"], dtype=np.float64)
    chain.proposal_chol = None if s["proposal_chol"] is None else np.asarray(s["proposal_chol"])
    chain.history = [IterationRecord(**r) for r in s["history"]]
    if s["rng"].get("bit_generator") != "PCG64":
        raise ValueError(f"random generator {s['rng'].get('bit_generator')!r}, expected PCG64")
    chain.rng.bit_generator.state = s["rng"]
    chain.sample_stats = {
        pid: [np.asarray(theta, dtype=np.float64), total, n, squares]
        for pid, theta, total, n, squares in s["sample_stats"]
    }
    return chain


def _row(r: dict) -> EpisodeRow:
    return EpisodeRow(**{**r, "role": Role(r["role"])})


def _restore_candidate(s: dict | None, t: Trainer) -> Candidate | None:
    if s is None:
        return None
    check = SequentialCheck(t.config.check, t.reward_threshold, t.return_bounds)
    done = 0
    for size in s["blocks"]:  # the same blocks again give the same capital and verdict
        check.add(s["returns"][done : done + size])
        done += size
    if done != len(s["returns"]):
        raise ValueError("a check's blocks do not add up to its returns")
    return Candidate(
        s["number"],
        s["proposal_id"],
        np.asarray(s["theta"], dtype=np.float64),
        s["found_at"],
        check,
    )


def _restore_trainer(s: dict, config, n_params, scales=None) -> Trainer:
    t = Trainer(
        config, n_params, s["seed"], s["reward_threshold"], s["return_bounds"], None, scales
    )
    t.chain = _restore_chain(s["chain"], config.mh, t.scales)
    t.rows = [_row(r) for r in s["rows"]]
    t.validation_rows = [ValidationRow(**r) for r in s["validation_rows"]]
    for name in (
        "episodes_run",
        "validation_run",
        "train_seeds_used",
        "next_episode_id",
        "best_found_at",
        "checks_run",
        "episodes_to_solve",
        "final_eval",
    ):
        setattr(t, name, s[name])
    t.steps = dict(s["steps"])
    t.phase = Phase(s["phase"])
    t.candidates = [_restore_candidate(c, t) for c in s["candidates"]]
    t.checked = set(s["checked"])
    t.validated = _restore_candidate(s["validated"], t)
    t.solved_after = None if s["solved_after"] is None else tuple(s["solved_after"])
    return t


def _restore_chain_set(
    s: dict, config: TrainConfig, n_params: int, seed: int, init: WarmStart | None, scales=None
) -> ChainSet:
    cs = ChainSet(config, n_params, seed, None, None, init, scales)
    if len(s["trainers"]) != len(cs.trainers):
        raise ValueError(f"{len(s['trainers'])} chains saved, the config has {len(cs.trainers)}")
    cs.trainers = [
        _restore_trainer(t, cs.trainers[0].config, n_params, scales) for t in s["trainers"]
    ]
    cs._proposal_ids = {(c, own): run for c, own, run in s["proposal_ids"]}
    cs._iterations = {(c, own): run for c, own, run in s["iterations"]}
    cs._episodes_at = [{k: v for k, v in at} for at in s["episodes_at"]]
    cs._rows_seen, cs._history_seen = list(s["rows_seen"]), list(s["history_seen"])
    cs._validation_seen = list(s["validation_seen"])
    cs.run_id = s["run_id"]
    cs.node_counters = s["node_counters"]
    cs._solved_at = {c: tuple(at) for c, at in s["solved_at"]}
    cs.rows = [_row(r) for r in s["rows"]]
    cs.validation_rows = [(c, ValidationRow(**r)) for c, r in s["validation_rows"]]
    cs.decisions = [
        Decision(**{**d, "record": IterationRecord(**d["record"])}) for d in s["decisions"]
    ]
    for name in (
        "next_episode_id",
        "episodes_run",
        "validation_run",
        "final_chain",
        "final_eval",
        "episodes_to_solve",
        "plant_episodes_to_solve",
    ):
        setattr(cs, name, s[name])
    cs.solved_after = None if s["solved_after"] is None else tuple(s["solved_after"])
    return cs
