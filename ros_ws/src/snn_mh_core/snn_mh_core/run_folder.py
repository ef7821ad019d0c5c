"""The run folder: summary.json, episodes.csv, validation.csv, best_params.json, reward_curve.png.

Plain Python (matplotlib for the plot); used by the sampler node and any other front end,
so every transport writes the same files.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np

from snn_mh_core import best_params as params_file
from snn_mh_core.chains import ChainSet
from snn_mh_core.confidence import test_interval
from snn_mh_core.lif import SKIP_LAYOUT_KIND
from snn_mh_core.seeds import SEED_RULES, TEST_SEED_BASE

# the files every front end writes into a run folder
RUN_FILES = (
    "summary.json",
    "episodes.csv",
    "validation.csv",
    params_file.FILE_NAME,
    "reward_curve.png",
)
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
NO_PLANT_TIME = "the plant announced no control_period_s (plant/info)"


def plant_time(steps: dict, control_period_s: float | None) -> dict | None:
    """Plant time [s] by role: plant_steps x the plant's control period (None: unknown)."""
    if not control_period_s:
        return None
    return {role: round(n * control_period_s, 9) for role, n in steps.items()}


def summarize(
    chains: ChainSet,
    plant: dict,
    layout: dict,
    config: dict,
    wall_time_s: float,
    transport: str,
    counters: dict | None = None,
) -> dict:
    """summary.json.  Every plant episode is counted by role: `plant_episodes` and
    `plant_steps` (training, validation, test, total) and `plant_time_s` (the steps x the
    plant's `control_period_s`; null, with `plant_time_note`, if it announced none);
    `plant_episodes_to_solve` is training +
    validation episodes until the first passing check (what a rig operator pays);
    `training_episodes_to_solve` the training episodes run when that candidate became best.
    `test_*` and `solved` come from the test episodes, which no decision reads.  `init`
    names a warm start's source with its own figures, which are never added to these."""
    final = chains.final_eval
    rows = chains.rows
    test_n = len(final["returns"])
    seeds = [r.seed for r in rows]
    steps = chains.plant_steps()
    episodes = {
        "training": chains.episodes_run,
        "validation": chains.validation_run,
        "test": test_n,
    }
    episodes["total"] = sum(episodes.values())
    best = chains.best_chain.best_return
    return {
        "env_id": plant["env_id"],
        "run_id": chains.run_id,
        "seed": chains.seed,
        "episodes": chains.episodes_run,  # training episodes (as before)
        "iterations": chains.iterations,
        "acceptance_rate": chains.acceptance_rate,
        "plant_episodes": episodes,
        "plant_steps": steps,
        "plant_time_s": plant_time(steps, plant.get("control_period_s")),
        "plant_time_note": None if plant.get("control_period_s") else NO_PLANT_TIME,
        "plant_episodes_to_solve": chains.plant_episodes_to_solve,
        "training_episodes_to_solve": chains.episodes_to_solve,
        "episodes_at_solve": (
            None
            if chains.solved_after is None
            else dict(zip(("training", "validation"), chains.solved_after))
        ),
        "validated": chains.plant_episodes_to_solve is not None,
        "validation": {
            "checks": chains.checks_run,
            "passed": chains.checks_passed,
            "episodes": chains.validation_run,
            "rule": check_rule(chains),
            # the training score a best needed to be checked (TrainConfig.candidate_margin)
            "candidate_bar": chains.trainers[0].candidate_bar,
            "seeds": SEED_RULES["validation"],
        },
        "best_episode_return": max((r.episode_return for r in rows), default=None),
        "best_score": best if math.isfinite(best) else None,
        "best_proposal_id": final["proposal_id"],
        "best_found_at_episode": chains.best_found_at,
        "initial_return": next((r.episode_return for r in rows if r.role == "current"), None),
        "test_episodes": test_n,
        "test_mean_return": final["mean"],
        "test_std_return": final["std"],
        "test_min_return": final["min"],
        "test_mean_interval": test_interval(final["returns"], plant.get("return_bounds")),
        "test_seeds": {
            "first": TEST_SEED_BASE if test_n else None,
            "last": TEST_SEED_BASE + test_n - 1 if test_n else None,
            "count": test_n,
            "rule": SEED_RULES["test"],
        },
        "train_seeds": {
            "first": min(seeds, default=None),
            "last": max(seeds, default=None),
            "rule": SEED_RULES["training"],
        },
        "reward_threshold": plant.get("reward_threshold"),
        "solved": final["solved"],  # on the test episodes
        "n_neurons": layout["n_neurons"],
        "hidden_neurons": layout.get("hidden_neurons", 0),
        "hidden_skip": layout.get("kind") == SKIP_LAYOUT_KIND,
        "n_params": layout["n_params"],
        "wall_time_s": wall_time_s,
        "transport": transport,
        "plant": plant.get("plant"),
        "clamped_likelihoods": chains.clamped_likelihoods,
        # a warm start's source and what it cost (snn_mh_core.warm_start); None: from the prior
        "init": None if chains.init is None else chains.init.describe(),
        "chains": chains.chain_summaries(),
        "counters": counters or {},
        "config": config,
    }


def check_rule(chains: ChainSet) -> str:
    """The validation rule in one line, as summary.json records it."""
    cfg = chains.config.check
    bounds = chains.trainers[0].return_bounds
    if bounds is None:
        return (
            f"fixed: {cfg.validation_max_episodes} episodes, pass iff their mean >= the threshold"
        )
    return (
        f"sequential betting test on returns in [{bounds[0]:g}, {bounds[1]:g}]: pass error "
        f"<= {cfg.validation_alpha:g}, early-fail error <= {cfg.validation_beta:g}, "
        f"{cfg.validation_min_episodes}..{cfg.validation_max_episodes} episodes in blocks of "
        f"{cfg.validation_block}"
        + (
            f", futility after {cfg.validation_futility_episodes} episodes "
            f"(z {cfg.validation_futility_z:g})"
            if cfg.validation_futility_episodes
            else ""
        )
        + (
            f"; candidate gate {chains.config.candidate_min_episodes} training episodes "
            f"(z {chains.config.candidate_z:g})"
            if chains.config.candidate_min_episodes > 1 or chains.config.candidate_z > 0
            else ""
        )
    )


def duration_text(seconds: float) -> str:
    """Plant time for a person: '42 s' under two minutes, else '12.5 min'."""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def deadline_line(summary: dict) -> str | None:
    """A console line when a real-time plant missed deadlines (the sampler's counters
    plant_deadline_misses, of every episode the plant reported, and the episodes it aborted
    for them or for a policy gone: episodes_aborted.deadline_misses, .policy_timeout), or
    None when it missed none."""
    counters = summary.get("counters") or {}
    misses = int(counters.get("plant_deadline_misses", 0))
    reasons = {
        k.split(".", 1)[1]: int(v)
        for k, v in counters.items()
        if k.startswith("episodes_aborted.") and v
    }
    if not misses and not reasons:
        return None
    steps = (summary.get("plant_steps") or {}).get("total")
    share = f" ({misses / steps:.2%} of {steps} scored steps)" if steps else ""
    aborted = ", ".join(f"{n} for {r}" for r, n in sorted(reasons.items()))
    return (
        f"the plant missed {misses} deadlines{share} (the last force held: a busy computer); "
        f"episodes aborted and re-run: {aborted or 'none'}"
    )


def budget_line(summary: dict) -> str:
    """The run's last console line: what the plant paid (episodes and plant time) and what the
    untouched test says (mean ± std, its confidence interval, its plant time)."""
    e, time_s = summary["plant_episodes"], summary.get("plant_time_s")
    paid = ""
    if time_s is not None:
        paid = f"{duration_text(time_s['training'] + time_s['validation'])} of plant time"
    if summary["validated"]:
        at = summary["episodes_at_solve"]
        head = f"trained in {at['training']} training + {at['validation']} validation episodes"
        if (at["training"], at["validation"]) != (e["training"], e["validation"]):
            paid += f"{', ' if paid else ''}{e['training']} + {e['validation']} run in all"
        if paid:
            head += f" ({paid})"
    else:
        head = (
            f"not validated within the budget ({e['training']} training + "
            f"{e['validation']} validation episodes{', ' + paid if paid else ''})"
        )
    if not summary["test_episodes"]:
        return head + "; no test episodes"
    test = f"test {summary['test_mean_return']:.1f} ± {summary['test_std_return']:.1f} over "
    test += f"{summary['test_episodes']} episodes"
    interval = summary.get("test_mean_interval")
    if interval is not None:
        low, high, level = interval["low"], interval["high"], interval["level"]
        test += f", {level * 100:g} % CI [{low:.1f}, {high:.1f}]"
    if time_s is not None:
        test += f" in {duration_text(time_s['test'])} of plant time"
    return f"{head}; {test} (never used for a decision)"


def best_params(chains: ChainSet, plant: dict, layout: dict) -> dict:
    """best_params.json of the run (snn_mh_core.best_params owns the format)."""
    proposal_id, theta = chains.chosen_best()
    best = chains.best_chain.best_return
    return params_file.to_payload(
        plant["env_id"],
        proposal_id,
        best if math.isfinite(best) else None,
        layout,
        theta,
        chains.best_chain.proposal_state(),
    )


def write_run_folder(out_dir: str, summary: dict, chains: ChainSet, params: dict) -> None:
    os.makedirs(out_dir, exist_ok=True)
    _write_json(os.path.join(out_dir, "summary.json"), summary)
    _write_json(os.path.join(out_dir, params_file.FILE_NAME), params)
    write_episodes_csv(os.path.join(out_dir, "episodes.csv"), chains.rows)
    write_validation_csv(os.path.join(out_dir, "validation.csv"), chains.validation_rows)
    plot_reward_curve(
        os.path.join(out_dir, "reward_curve.png"),
        [r.episode_return for r in chains.rows],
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


VALIDATION_COLUMNS = (
    "episode",
    "chain",
    "check",
    "proposal_id",
    "seed",
    "return",
    "steps",
    "after_training_episodes",
    "verdict",
)


def write_validation_csv(path, rows):
    """Every validation episode: (chain, ValidationRow) pairs, run-numbered."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(VALIDATION_COLUMNS)
        for chain, r in rows:
            writer.writerow(
                [
                    r.episode,
                    chain,
                    r.check,
                    r.proposal_id,
                    r.seed,
                    repr(r.episode_return),
                    r.steps,
                    r.after_training_episodes,
                    r.verdict,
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
