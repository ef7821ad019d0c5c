"""Evaluation of a trained network (`make evaluate`): the seeds of its episodes and their
summary in evaluation.json and a histogram, evaluation.png.

Plain Python/numpy (matplotlib for the plot), no ROS.  Used by the evaluator node (mh_sampler's
`evaluator_node`) and the evaluate launcher; the network itself comes from best_params.json
(snn_mh_core.best_params).

Evaluation figures (per episode i with return R_i, n episodes):

    mean = (1/n) Σ R_i,   std = sqrt((1/n) Σ (R_i - mean)²)   (population std, as summary.json)
    failures = #{i : R_i < reward_threshold}   (the env's own bar applied to each episode)
    falls    = #{i : terminated_i}             (CartPole / the rig: the pole fell or the cart
                                                left the track; not a step-limit truncation)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from snn_mh_core.best_params import DeployedNetwork
from snn_mh_core.confidence import test_interval
from snn_mh_core.hold import HOLD_FILE, hold_figure, hold_steps_of
from snn_mh_core.hold import describe as describe_hold
from snn_mh_core.seeds import SEED_RULES, STREAM_SIZE, TEST_SEED_BASE

EVALUATION_JSON = "evaluation.json"
EVALUATION_PNG = "evaluation.png"


def evaluation_seed(i: int) -> int:
    """Env seed of evaluation episode i (from 0): the run's test stream, 4.1e9 + i (wrapping
    after 10^8 episodes), the seeds of its final test -- on a seeded plant an evaluation of
    test_episodes episodes repeats that test exactly."""
    return TEST_SEED_BASE + i % STREAM_SIZE


@dataclass(frozen=True)
class EvaluatedEpisode:
    """One scored episode of an evaluation (from a completed mh/episode_result)."""

    episode_id: int
    seed: int
    episode_return: float
    steps: int
    terminated: bool
    truncated: bool
    deadline_misses: int = 0
    seeded: bool = True


def evaluation_report(
    net: DeployedNetwork,
    plant: dict,
    episodes: list[EvaluatedEpisode],
    wall_time_s: float,
    counters: dict | None = None,
    continuous: dict | None = None,
    hold_s: float | None = None,
) -> dict:
    """evaluation.json.  `continuous` (the episodes=0 mode, stopped by a signal) adds the
    uptime: {"unfinished_steps": steps of the episode running at the stop, "stopped_by": ...}.
    `hold_s`: the episodes were a hold (the plant's max_episode_steps lifted to hold_s of
    plant time): `hold` has their falls, times to fall and MTBF (snn_mh_core.hold).
    Plant time is steps x the plant's control_period_s (None if it announced none)."""
    episodes = sorted(episodes, key=lambda e: e.episode_id)  # arrival order never matters
    returns = np.array([e.episode_return for e in episodes], dtype=np.float64)
    steps = np.array([e.steps for e in episodes], dtype=np.int64)
    n = int(returns.size)
    threshold = plant.get("reward_threshold")
    period = plant.get("control_period_s")
    misses = int(sum(e.deadline_misses for e in episodes))
    total_steps = int(steps.sum())

    def stat(f):
        return float(f(returns)) if n else None

    report = {
        "params_file": net.path,
        "proposal_id": net.proposal_id,
        "trained_on": net.env_id,
        "env_id": plant.get("env_id"),
        "plant": plant.get("plant"),
        "mode": "continuous" if continuous is not None else "episodes",
        "episodes": n,
        "mean": stat(np.mean),
        "std": stat(np.std),
        "min": stat(np.min),
        "max": stat(np.max),
        "mean_interval": test_interval(returns, plant.get("return_bounds")),
        "returns": returns.tolist(),  # in episode order: episode i ran on seed 4.1e9 + i
        "reward_threshold": threshold,
        "failures": None if threshold is None else int(np.sum(returns < threshold)),
        "failure_rule": (
            None if threshold is None else f"episode return < reward_threshold ({threshold:g})"
        ),
        "solved": None if threshold is None or not n else bool(returns.mean() >= threshold),
        "terminated": int(sum(e.terminated for e in episodes)),
        "truncated": int(sum(e.truncated for e in episodes)),
        "deadline_misses": misses,
        "deadline_miss_rate": misses / total_steps if total_steps else 0.0,
        "steps": total_steps,
        "plant_time_s": total_steps * period if period else None,
        "seeds": {
            "first": min((e.seed for e in episodes), default=None),
            "last": max((e.seed for e in episodes), default=None),
            "rule": SEED_RULES["test"].replace("test_episodes", "episodes"),
            "seeded": all(e.seeded for e in episodes),  # False on a rig: seeds only label
        },
        "wall_time_s": wall_time_s,
        "policy_settings": net.settings(),
        "plant_info": plant,
        "counters": counters or {},
    }
    report["hold"] = None
    if hold_s and n:
        report["hold"] = hold_figure(
            steps,
            [e.terminated for e in episodes],
            int(plant.get("max_episode_steps") or hold_steps_of(hold_s, period)),
            period,
        )
    if continuous is not None:
        unfinished = int(continuous.get("unfinished_steps", 0))
        up_steps = total_steps + unfinished
        report.update(
            {
                "falls": report["terminated"],
                "mean_steps": float(steps.mean()) if n else None,
                "longest_steps": int(max(steps.max() if n else 0, unfinished)),
                "unfinished_steps": unfinished,
                "uptime": {
                    "plant_s": up_steps * period if period else None,
                    "wall_s": wall_time_s,
                    "steps": up_steps,
                },
                "stopped_by": continuous.get("stopped_by", "signal"),
            }
        )
    return report


def known_holds(folder) -> list[tuple[str, dict]]:
    """The hold figures a run folder keeps for its controller, as [(file, figure)]: RUN/hold.json
    (python -m snn_mh_core.hold) and evaluation.json's `hold` (make evaluate HOLD_S=).  An
    unreadable file counts as none."""
    out = []
    for name, key in ((HOLD_FILE, None), (EVALUATION_JSON, "hold")):
        path = os.path.join(folder, name)
        try:
            with open(path) as fh:
                doc = json.load(fh)
        except (OSError, ValueError):
            continue
        figure = doc.get(key) if key and isinstance(doc, dict) else doc
        if isinstance(figure, dict) and "falls" in figure and "plant_time_s" in figure:
            out.append((path, figure))
    return out


def summary_line(report: dict) -> str:
    """The evaluation in one console line."""
    where = f"{report['env_id']} on {report['plant']}"
    if report["mode"] == "continuous":
        up = report["uptime"]
        plant_s = f"{up['plant_s']:.1f} s of plant time, " if up["plant_s"] is not None else ""
        return (
            f"{where}: up {plant_s}{up['wall_s']:.1f} s wall, {up['steps']} steps; "
            f"{report['episodes']} episodes ended, {report['falls']} falls, mean "
            f"{report['mean_steps'] or 0:.1f} steps; {report['deadline_misses']} deadline misses"
        )
    if not report["episodes"]:
        return f"{where}: no episodes"
    failures = "" if report["failures"] is None else f", {report['failures']} failures"
    hold = f"; {describe_hold(report['hold'])}" if report.get("hold") else ""
    return (
        f"{where}: {report['episodes']} episodes, mean {report['mean']:.1f} ± "
        f"{report['std']:.1f} (min {report['min']:.1f}){failures}, "
        f"{report['deadline_misses']} deadline misses{hold}"
    )


def write_evaluation(out_dir, report: dict, episodes: list[EvaluatedEpisode]) -> tuple[str, str]:
    """Write out_dir/evaluation.json and out_dir/evaluation.png (histogram of the returns);
    returns both paths.  OSError if the folder cannot be written."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, EVALUATION_JSON)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(report, fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)
    png = os.path.join(out_dir, EVALUATION_PNG)
    plot_histogram(png, [e.episode_return for e in episodes], report)
    return path, png


def plot_histogram(path, returns, report: dict) -> None:
    """Histogram of the episode returns, with their mean and the reward threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    values = np.asarray(returns, dtype=np.float64)
    if values.size:
        lo, hi = float(values.min()), float(values.max())
        bins = np.linspace(lo - 0.5, hi + 0.5, min(25, max(2, int(hi - lo) + 2)))
        ax.hist(values, bins=bins, color="tab:blue", alpha=0.8, label="episodes")
        ax.axvline(values.mean(), color="tab:orange", lw=2, label=f"mean {values.mean():.1f}")
    if report.get("reward_threshold") is not None:
        ax.axvline(
            report["reward_threshold"],
            color="tab:green",
            ls="--",
            label=f"threshold {report['reward_threshold']:g}",
        )
    ax.set_xlabel("episode return")
    ax.set_ylabel("episodes")
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_title(
        f"{report['env_id']} on {report['plant']}: {values.size} episodes "
        f"(proposal {report['proposal_id']})"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
