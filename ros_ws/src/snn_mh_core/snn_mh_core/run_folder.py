"""The run folder: summary.json, episodes.csv, best_params.json, reward_curve.png.

Plain Python (matplotlib for the plot); used by the sampler node and any other front end,
so every transport writes the same files.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np

from snn_mh_core.chains import ChainSet
from snn_mh_core.seeds import heldout_seeds

EPISODE_COLUMNS = (
    "episode",
    "iteration",
    "proposal_id",
    "role",
    "seed",
    "return",
    "steps",
    "accepted",
)
MOVING_AVERAGE_WIDTH = 50
TRANSFORMS = {"identity": lambda x: x, "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)), "exp": np.exp}


def constrained_values(layout: dict, theta) -> dict:
    """Map theta through the policy's announced layout: block name -> constrained values."""
    theta = np.asarray(theta, dtype=np.float64)
    out = {}
    for block in layout["blocks"]:
        raw = theta[block["offset"] : block["offset"] + block["size"]].reshape(block["shape"])
        out[block["name"]] = TRANSFORMS[block["transform"]](raw).tolist()
    return out


def summarize(
    trainer: ChainSet,
    plant: dict,
    layout: dict,
    config: dict,
    wall_time_s: float,
    transport: str,
    counters: dict | None = None,
) -> dict:
    final = trainer.final_eval
    rows = trainer.rows
    heldout = trainer.config.heldout_episodes
    seeds = [r.seed for r in rows]
    return {
        "env_id": plant["env_id"],
        "seed": trainer.seed,
        "episodes": trainer.episodes_run,
        "iterations": trainer.iterations,
        "acceptance_rate": trainer.acceptance_rate,
        "best_episode_return": max((r.episode_return for r in rows), default=None),
        "best_score": trainer.best_chain.best_return
        if math.isfinite(trainer.best_chain.best_return)
        else None,
        "best_proposal_id": final["proposal_id"],
        "best_found_at_episode": trainer.best_found_at,
        "initial_return": next((r.episode_return for r in rows if r.role == "current"), None),
        "eval_episodes": len(final["returns"]),
        "eval_mean_return": final["mean"],
        "eval_std_return": final["std"],
        "eval_seeds": {
            "first": heldout_seeds(heldout)[0],
            "last": heldout_seeds(heldout)[-1],
            "count": heldout,
            "rule": "10**12 + i for i in range(count)",
        },
        "train_seeds": {
            "first": min(seeds, default=None),
            "last": max(seeds, default=None),
            "rule": "seed * 10**6 + k",
        },
        "reward_threshold": plant.get("reward_threshold"),
        "solved": final["solved"],
        "episodes_to_solve": trainer.episodes_to_solve,
        "n_neurons": layout["n_neurons"],
        "n_params": layout["n_params"],
        "wall_time_s": wall_time_s,
        "transport": transport,
        "plant": plant.get("plant"),
        "clamped_likelihoods": trainer.clamped_likelihoods,
        "chains": trainer.chain_summaries(),
        "counters": counters or {},
        "config": config,
    }


def best_params(trainer: ChainSet, plant: dict, layout: dict) -> dict:
    theta = trainer.best_chain.best_theta
    return {
        "env_id": plant["env_id"],
        "proposal_id": trainer.final_eval["proposal_id"],
        "score": trainer.best_chain.best_return
        if math.isfinite(trainer.best_chain.best_return)
        else None,
        "layout": layout,
        "theta": [float(x) for x in theta],
        "values": constrained_values(layout, theta),
        "settings": layout.get("settings", {}),
    }


def write_run_folder(out_dir: str, summary: dict, trainer: ChainSet, params: dict) -> None:
    os.makedirs(out_dir, exist_ok=True)
    _write_json(os.path.join(out_dir, "summary.json"), summary)
    _write_json(os.path.join(out_dir, "best_params.json"), params)
    write_episodes_csv(os.path.join(out_dir, "episodes.csv"), trainer.rows)
    plot_reward_curve(
        os.path.join(out_dir, "reward_curve.png"),
        [r.episode_return for r in trainer.rows],
        f"{summary['env_id']} seed {summary['seed']} ({summary['transport']})",
    )


def _write_json(path, payload):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(payload, fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)


def write_episodes_csv(path, rows):
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(EPISODE_COLUMNS)
        for r in rows:
            writer.writerow(
                [
                    r.episode,
                    r.iteration,
                    r.proposal_id,
                    r.role,
                    r.seed,
                    repr(r.episode_return),
                    r.steps,
                    int(r.accepted),
                ]
            )


def read_episodes_csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def moving_average(values, width=MOVING_AVERAGE_WIDTH) -> np.ndarray:
    """Trailing mean over the last `width` values (fewer at the start)."""
    values = np.asarray(values, dtype=np.float64)
    csum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(1, values.size + 1)
    lo = np.maximum(0, idx - width)
    return (csum[idx] - csum[lo]) / (idx - lo)


def plot_reward_curve(path, returns, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    x = np.arange(1, len(returns) + 1)
    ax.plot(x, returns, color="tab:blue", lw=0.8, label="episode return")
    if len(returns):
        ax.plot(
            x,
            moving_average(returns),
            color="tab:orange",
            lw=2,
            label=f"moving average (width {MOVING_AVERAGE_WIDTH})",
        )
    ax.set_xlabel("training episode")
    ax.set_ylabel("accumulated reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
