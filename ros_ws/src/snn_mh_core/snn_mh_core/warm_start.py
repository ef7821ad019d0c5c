"""Warm start: a run whose chains all start at another run's best theta (`make train INIT=`).

A finished run folder (the source) gives the new run

    theta     best_params.json's theta, the parameters the source's final test ran, checked as
              snn_policy's params_file is (snn_mh_core.best_params) and, before the first episode,
              against the new plant (observation and action sizes, task) and the new policy's
              layout (kind, sizes, blocks; its settings, e.g. the emulated chip, may differ);
    proposal  best_params.json's `proposal` if the source adapted it (adaptation "scale" or
              "ram"): s_0 (and S_0) of every new chain, see MHChain.warm_start.  A source that
              did not adapt, or whose file predates the entry, leaves the new run's own
              proposal_std;
    source    what the source's summary.json says it cost and scored (env, plant, plant
              episodes and steps, plant time if present, test mean), reported in the new
              run's summary.json as `init`, beside the new plant's figures, never added to them.

Every chain c starts at W_0 = theta_init (with chains > 1 all at the same point, each with its
own random stream), scored as the current sample of its first iteration like any current
sample; validation and the test are unchanged.  The start is recorded in the run's config
(`config.init`, also in mh/run_info and the checkpoint), so a bag replay, a resumed run and the
tests rebuild exactly the same chain from the run folder alone.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from snn_mh_core import best_params
from snn_mh_core.mh import ADAPTATIONS, MHChain, MHConfig

SUMMARY_FILE = "summary.json"
ADAPTED = ("scale", "ram")  # a source with one of these hands on its final proposal
# what summary.json's `init` copies from the source's summary.json (absent keys are left out)
SOURCE_KEYS = (
    "env_id",
    "plant",
    "seed",
    "transport",
    "plant_episodes",
    "plant_steps",
    "plant_time_s",
    "validated",
    "test_episodes",
    "test_mean_return",
)


class WarmStartError(ValueError):
    """A source run that cannot start this run; the message is one line naming the folder."""


@dataclass(frozen=True)
class WarmStart:
    """Where every chain of a run starts: theta_init and, if the source adapted its proposal,
    the scale s (and Cholesky factor S for "ram") it ended with."""

    run: str  # the source run folder (absolute)
    theta: tuple  # theta_init, n_params floats exactly as best_params.json holds them
    proposal_id: int | None  # which sample of the source it is
    proposal_scale: float | None  # s_0; None: the new run's proposal_std
    proposal_chol: tuple | None  # S_0 rows ("ram" sources); None: s_0 I
    source: dict  # the source's figures (SOURCE_KEYS of its summary.json)
    net: best_params.DeployedNetwork | None = field(default=None, compare=False, repr=False)

    @property
    def n_params(self) -> int:
        return len(self.theta)

    def chain(self, config: MHConfig, seed: int, scales=None) -> MHChain:
        """A new chain at W_0 = theta_init, with the inherited proposal (and `scales`, the
        chain's per-block factors, snn_mh_core.mh.BlockScales)."""
        return MHChain.warm_start(
            config,
            np.asarray(self.theta, dtype=np.float64),
            seed,
            self.proposal_scale,
            None if self.proposal_chol is None else np.asarray(self.proposal_chol),
            scales,
        )

    def mismatch(self, plant: dict, layout: dict) -> str | None:
        """Why theta_init cannot be trained on the plant that announced `plant` (plant/info) by
        the policy that announced `layout`, or None (the checks of a deployed network)."""
        if self.net is None:
            return None
        why = best_params.check_against(self.net, plant) or best_params.check_shape(
            self.net, layout
        )
        return None if why is None else f"cannot warm-start from {self.run}: {why}"

    def as_dict(self) -> dict:
        """The start as the run's config records it (plain JSON; from_dict reads it back)."""
        return {
            "run": self.run,
            "theta": list(self.theta),
            "proposal_id": self.proposal_id,
            "proposal_scale": self.proposal_scale,
            "proposal_chol": None
            if self.proposal_chol is None
            else [list(r) for r in self.proposal_chol],
            "source": dict(self.source),
        }

    @classmethod
    def from_dict(cls, d: dict) -> WarmStart:
        chol = d.get("proposal_chol")
        return cls(
            run=d["run"],
            theta=tuple(float(x) for x in d["theta"]),
            proposal_id=d.get("proposal_id"),
            proposal_scale=d.get("proposal_scale"),
            proposal_chol=None if chol is None else tuple(tuple(map(float, r)) for r in chol),
            source=dict(d.get("source", {})),
        )

    def describe(self) -> dict:
        """summary.json's `init`: the source and what it cost, beside the run's own figures."""
        return {
            "run": self.run,
            "proposal_id": self.proposal_id,
            "proposal_scale": self.proposal_scale,
            **self.source,
        }


def from_run_config(config: dict) -> WarmStart | None:
    """The start a run's config (summary.json, mh/run_info) records; None: from the prior."""
    init = config.get("init")
    return None if init is None else WarmStart.from_dict(init)


def load(run_folder: str) -> WarmStart:
    """The start that the finished run in `run_folder` gives; WarmStartError (one line) if it
    gives none."""
    run = os.path.abspath(run_folder)
    try:
        best_params.in_run(run_folder)
    except best_params.BestParamsError as exc:
        raise WarmStartError(f"init_from {exc}") from exc
    try:
        net = best_params.load_best_params(os.path.join(run, best_params.FILE_NAME))
    except best_params.BestParamsError as exc:
        raise WarmStartError(f"init_from: {exc}") from exc
    scale, chol = _inherited_proposal(net.proposal, net.shape.n_params, net.path)
    return WarmStart(
        run=run,
        theta=net.theta,
        proposal_id=net.proposal_id,
        proposal_scale=scale,
        proposal_chol=chol,
        source=_source_figures(os.path.join(run, SUMMARY_FILE)),
        net=net,
    )


def _inherited_proposal(proposal, n_params: int, path: str):
    """(s, S) a source hands on: its final proposal if it adapted one, else (None, None)."""
    if proposal is None:  # written before the proposal was kept: the new run's proposal_std
        return None, None

    def bad(why):
        return WarmStartError(f"init_from: {path}: proposal {why}")

    if not isinstance(proposal, dict) or proposal.get("adaptation") not in ADAPTATIONS:
        raise bad(f"must be an object with adaptation in {ADAPTATIONS}")
    if proposal["adaptation"] not in ADAPTED:
        return None, None
    scale = proposal.get("scale")
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < math.inf:
        raise bad(f"scale must be a number > 0 and finite, got {scale!r}")
    chol = proposal.get("chol")
    if chol is None:
        return float(scale), None
    try:
        matrix = np.asarray(chol, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.zeros(0)
    if matrix.shape != (n_params, n_params) or not np.all(np.isfinite(matrix)):
        raise bad(f"chol must be a finite {n_params} x {n_params} matrix")
    return float(scale), tuple(tuple(float(x) for x in row) for row in matrix)


def _source_figures(summary_path: str) -> dict:
    """SOURCE_KEYS of the source's summary.json ({} if it has none: a hand-made folder)."""
    if not os.path.isfile(summary_path):
        return {}
    try:
        with open(summary_path) as fh:
            summary = json.load(fh)
    except (OSError, ValueError) as exc:
        raise WarmStartError(f"init_from: cannot read {summary_path}: {exc}") from exc
    if not isinstance(summary, dict):
        raise WarmStartError(f"init_from: {summary_path} is not a JSON object")
    return {k: summary[k] for k in SOURCE_KEYS if k in summary}


def summary_line(summary: dict) -> str | None:
    """A console line naming a warm-started run's source and what it cost, or None."""
    init = summary.get("init")
    if not init:
        return None
    episodes = init.get("plant_episodes") or {}
    cost = (
        f"; it cost {episodes.get('training')} training + {episodes.get('validation')} "
        f"validation episodes on {init.get('plant')}, not counted here"
        if episodes
        else ""
    )
    test = init.get("test_mean_return")
    tested = f" (its test {test:.1f})" if isinstance(test, (int, float)) else ""
    return f"warm-started from {init['run']}{tested}{cost}"
