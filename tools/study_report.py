"""The study's report: statistics over the seeds, the verdict against each target, the
markdown of docs/results.md, the plots, and results.json.

Reads only what a run wrote (the runs' figures and the run's own settings in `meta`), so
`tools/study.py --render-only` rebuilds docs/results.md from results.json alone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import study_methods as sm

# -- statistics over the seeds ---------------------------------------------------------------------
BIG = 1e18  # stands for "not solved within the budget" in the order statistics


def order_stats(values, budget: int):
    """Median and IQR over all seeds, a None value (never passed) counting as beyond the budget;
    a statistic that falls there is None."""
    x = np.array([v if v is not None else BIG for v in values], dtype=float)
    if not x.size:
        return None, [None, None]
    q25, q50, q75 = (float(np.percentile(x, q, method="linear")) for q in (25, 50, 75))
    fin = lambda v: None if v > budget else v  # noqa: E731
    return fin(q50), [fin(q25), fin(q75)]


def _median_known(values) -> float | None:
    """Median of the values, None if any is unknown."""
    if not values or any(v is None for v in values):
        return None
    return float(np.median(values))


def _total_steps(run: dict) -> int | None:
    """A run's plant steps, training + validation (None where a method does not count them)."""
    steps = run.get("plant_steps")
    return None if steps is None else steps["training"] + steps["validation"]


def aggregate(runs: list[dict], budget: int) -> dict:
    """Figures over the seeds (per_seed keeps every run's own, without its training curve)."""
    med_p, iqr_p = order_stats([r["plant_episodes_to_solve"] for r in runs], budget)
    med_t, iqr_t = order_stats([r["training_episodes_to_solve"] for r in runs], budget)
    med_first, _ = order_stats([r["first_train_episode_at_threshold"] for r in runs], budget)
    test = np.array([r["test_mean"] for r in runs], dtype=float)
    best_ep = np.array([r["best_train_episode"] for r in runs], dtype=float)
    passed = [r for r in runs if r["validated"]]
    hits = sum(r["solved"] for r in passed)
    solved = sum(r["solved"] for r in runs)
    return {
        "seeds": len(runs),
        "budget": budget,
        "solved": int(solved),  # on the test
        "success_rate": solved / len(runs),
        "validated": len(passed),
        "precision": {
            "test_solved": int(hits),
            "passed": len(passed),
            "value": hits / len(passed) if passed else None,
        },
        "median_plant_episodes_to_solve": med_p,
        "iqr_plant_episodes_to_solve": iqr_p,
        "median_training_episodes_to_solve": med_t,
        "iqr_training_episodes_to_solve": iqr_t,
        "test_mean": float(test.mean()),
        "test_median": float(np.median(test)),
        "test_min": float(test.min()),
        "test_max": float(test.max()),
        "checks_mean": float(np.mean([len(r["checks"]) for r in runs])),
        "plant_episodes_mean": float(np.mean([r["plant_episodes"] for r in runs])),
        # plant time per run, training + validation (a validated run stopped at its pass);
        # None where a method does not count steps (DQN)
        "median_plant_time_s": _median_known([r.get("plant_time_s") for r in runs]),
        "median_plant_steps": _median_known([_total_steps(r) for r in runs]),
        "validation_episodes_mean": float(np.mean([r["validation_episodes"] for r in runs])),
        # the part of each run's plant episodes (training + validation) its checks took
        "median_validation_share": float(
            np.median([r["validation_episodes"] / max(r["plant_episodes"], 1) for r in runs])
        ),
        "best_train_episode_max": float(best_ep.max()),
        "best_train_episode_median": float(np.median(best_ep)),
        "median_first_train_episode_at_threshold": med_first,
        "per_seed": [{k: v for k, v in r.items() if k != "train_returns"} for r in runs],
    }


# -- verdicts --------------------------------------------------------------------------------------
TARGETS = {
    "CartPole-v1": "20/20 seeds hold on the untouched test, median plant episodes to a validated "
    "controller <= 80, median validation share <= 40% (budget 400)",
    "Acrobot-v1": "20/20 seeds validated within 500 plant episodes, untouched-test mean over the "
    "seeds >= -80, every seed >= -90, median validation share <= 40% (9 neurons)",
}
MAX_VALIDATION_SHARE = 0.4


def _num(x, fmt="{:.0f}"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _median_iqr(med, lo, hi, budget) -> str:
    if med is None and lo is None and hi is None:
        return "—"
    iqr = f"{_num(lo)}–{_num(hi) if hi is not None else '>' + str(budget)}"
    return f"{_num(med)} ({iqr})"


def _steps_text(steps) -> str:
    """A median plant step count ('—' where a method does not count steps)."""
    return "—" if steps is None else f"{steps:,.0f}"


def _plant_time_text(seconds) -> str:
    """A median plant time in minutes ('—' where a method does not count steps)."""
    return "—" if seconds is None else f"{seconds / 60:.1f} min"


def _share_text(share) -> str:
    return "—" if share is None else f"{share:.0%}"


def size_text(agg: dict) -> str:
    """A row's 'neurons (parameters)' (study_catalogue.network_size), '—' if not recorded."""
    if agg.get("neurons") is None:
        return "—"
    return f"{agg['neurons']} ({agg['n_params']:,})"


def precision_text(agg) -> str:
    p = agg["precision"]
    if not p["passed"]:
        return "0/0"
    return f"{p['test_solved']}/{p['passed']} ({p['value']:.0%})"


def target_verdict(env_id: str, agg: dict) -> tuple[bool, str]:
    """The sample-efficiency issue's targets (TARGETS), each judged from the aggregate: all met,
    and a text giving every figure against its target."""
    share = agg.get("median_validation_share")
    share_ok = share is not None and share <= MAX_VALIDATION_SHARE
    share_text = (
        f"validation share {_share_text(share)} (target <= {_share_text(MAX_VALIDATION_SHARE)})"
    )
    full = agg["seeds"] >= 20
    if env_id == "CartPole-v1":
        median = agg["median_plant_episodes_to_solve"]
        held = agg["solved"] == agg["seeds"]
        fast = median is not None and median <= 80
        return full and held and fast and share_ok, (
            f"{agg['solved']}/{agg['seeds']} hold on test (target 20/20), median {_num(median)} "
            f"plant episodes to a validated controller (target <= 80), {share_text}"
        )
    if env_id == "Acrobot-v1":
        validated = agg["validated"] == agg["seeds"]
        means = [r["test_mean"] for r in agg.get("per_seed", [])]
        at_90 = sum(m >= -90.0 for m in means)
        good = agg["test_mean"] >= -80.0 and at_90 == len(means) > 0
        return full and validated and good and share_ok, (
            f"{agg['validated']}/{agg['seeds']} validated (target 20/20), test mean "
            f"{agg['test_mean']:.1f} over the seeds (target >= -80), {at_90}/{len(means)} seeds "
            f">= -90 (target all), {share_text}"
        )
    return False, "no target"


# -- markdown --------------------------------------------------------------------------------------
def _bounds_text(b) -> str:
    return "none (fixed-size check)" if b is None else f"[{_num(b[0])}, {_num(b[1])}]"


def _futility_text(chk: dict) -> str:
    first = chk.get("validation_futility_episodes", 0)
    if not first:
        return ""
    return (
        f"; futility: after {first} episodes a check fails once its pass capital is not "
        "expected to reach 1/α by the last episode even at the upper confidence bound mean + "
        f"{chk.get('validation_futility_z', 1.0):g}·s/√n"
    )


def protocol_text(meta: dict) -> str:
    """The protocol paragraph of results.md, from the run's own settings."""
    chk, envp = meta["check"], meta["env_protocol"]
    per_env = "; ".join(
        f"{e} threshold {_num(p['threshold'])}, returns {_bounds_text(p['return_bounds'])}, "
        f"a pass needs ≥ {p['min_episodes_to_pass']} episodes"
        for e, p in envp.items()
    )
    budgets = ", ".join(f"{e} {b}" for e, b in meta["budget"].items())
    every = meta["dqn_eval_every"]
    return (
        "**Protocol** (the one `make train` runs, identical for every method). "
        "*Seeds*: three disjoint streams (`snn_mh_core.seeds`): training episode k of run seed S "
        "on S·10⁶ + k; validation episode j of the run (j = its validation episodes so far, so "
        "every check sees fresh seeds) on 4·10⁹ + j; test episode i on 4.1·10⁹ + i. "
        "*Budget*: plant episodes = training + validation episodes, every one counted "
        "(re-evaluations of the current sample, populations, several episodes per candidate, "
        f"validation blocks): {budgets} plant episodes; a training step runs only if the budget "
        "left covers it, a validation block is cut to it. "
        "*Check*: every method exposes its then-best (what it would return if stopped now) and "
        "that best's training score — MH: the chain's best score (MH runs are `make train`'s own "
        "ChainSet job queue, default TrainConfig but for the chain settings); random search: the "
        "best candidate's mean training return; hill-climber: the current parameters' mean return "
        "in the latest iteration; CMA-ES: the latest generation's mean return, for the "
        f"distribution mean; DQN: the mean of its last {every} training returns, for its greedy "
        f"network every {every} episodes. When a then-best not checked before reaches the "
        "threshold on its training score, training pauses and a sequential betting test "
        "(`snn_mh_core.validation.SequentialCheck`, the project default CheckConfig: "
        f"P(pass | true mean below the threshold) ≤ α = {chk['validation_alpha']:g}, "
        f"P(early fail | mean at the threshold) ≤ β = {chk['validation_beta']:g}, "
        f"{chk['validation_min_episodes']}..{chk['validation_max_episodes']} episodes in blocks "
        f"of {chk['validation_block']}{_futility_text(chk)}) runs it on validation seeds until "
        f"it passes or fails ({per_env}; thresholds are Gymnasium's reward_threshold); an MH "
        "method with a candidate gate (see Configs) checks instead the held sample whose lower "
        "bound of its training mean reaches the threshold. The first pass stops the run: "
        "*plant episodes to solve* = training + validation episodes run until that pass, "
        "*training episodes to solve* = training episodes run when the passed candidate became "
        "the then-best. *Test*: the run returns the passed candidate, else its final then-best, "
        f"and runs it once on {meta['test_episodes']} test seeds; no decision reads a test return "
        "(the test is issued after the run has stopped). *Solved on test* = that test mean ≥ the "
        "threshold. Over the seeds: solved on test (k/N), median and IQR of plant episodes to "
        "solve (a seed whose check never passed counts as beyond the budget, so '—' means more "
        "than half / a quarter of the seeds never passed), median training episodes to solve "
        "(same rule), the mean over seeds of each seed's test mean (min … max), and the "
        "*validation precision*: of the runs whose check passed, those whose test mean reaches "
        "the threshold (k/n; α bounds the error of one check, a run may check several "
        "candidates)."
    )


def plot_path(img_dir: Path, env_id: str) -> Path:
    """Where the study's plot of one env goes."""
    return img_dir / f"study_{env_id.split('-')[0].lower()}.png"


def render_markdown(doc: dict, images: list[str]) -> str:
    meta, results = doc["meta"], doc["results"]
    first = meta.get("first_seed", 0)
    L = [
        "# Sample-efficiency study: every plant episode counted, an untouched test",
        "",
        f"Generated by `{meta['command']}` on {meta['date_utc']} ({meta['cpus']} CPUs, "
        f"Python {meta['python']}, {meta['wall_time_s']:.0f} s). "
        "Do not edit by hand: `make study` rewrites this file, "
        "[results.json](results.json) and the plots from one run.",
        "",
    ]
    for added in meta.get("added", []):
        L += [
            f"Rows added later on the same seeds, budgets and test by `{added['command']}` on "
            f"{added['date_utc']} ({added['wall_time_s']:.0f} s): "
            + ", ".join(f"`{m}`" for m in added["methods"])
            + f" ({', '.join(added['envs'])}; not in the plots).",
            "",
        ]
    L += [
        protocol_text(meta),
        "",
        f"Seeds: {meta['seeds']} per SNN method ({first}..{first + meta['seeds'] - 1}), "
        + (
            f"{meta['dqn_seeds']} per DQN variant ({first}..{first + meta['dqn_seeds'] - 1})"
            if meta["dqn_seeds"]
            else "none per DQN variant"
        )
        + ". Budgets: "
        + ", ".join(f"{e} {b} plant episodes" for e, b in meta["budget"].items())
        + f". Test: {meta['test_episodes']} episodes per run.",
        "",
    ]
    if meta["skipped"]:
        L += [
            "Skipped in this run: "
            + "; ".join(f"{k} ({v})" for k, v in meta["skipped"].items())
            + ".",
            "",
        ]
    for env_id, methods in results.items():
        L += [
            f"## {env_id}",
            "",
            "| method | neurons (parameters) | seeds | solved on test | "
            "median plant episodes to solve (IQR) | "
            "median plant steps per run | median plant time per run | "
            "median validation share | "
            "median training episodes to solve | test mean (min … max) | validation precision | "
            "wall time |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, a in methods.items():
            med, iqr = a["median_plant_episodes_to_solve"], a["iqr_plant_episodes_to_solve"]
            L.append(
                f"| {a['label']} (`{name}`) | {size_text(a)} | {a['seeds']} | "
                f"{a['solved']}/{a['seeds']} "
                f"({a['success_rate']:.0%}) | {_median_iqr(med, *iqr, a['budget'])} | "
                f"{_steps_text(a.get('median_plant_steps'))} | "
                f"{_plant_time_text(a.get('median_plant_time_s'))} | "
                f"{_share_text(a.get('median_validation_share'))} | "
                f"{_num(a['median_training_episodes_to_solve'])} | "
                f"{a['test_mean']:.1f} ({a['test_min']:.1f} … {a['test_max']:.1f}) | "
                f"{precision_text(a)} | {a['wall_time_s']:.0f} s |"
            )
        L.append("")
        if "mh_default" in methods:
            ok, text = target_verdict(env_id, methods["mh_default"])
            L += [
                f"**Target** ({TARGETS.get(env_id, '—')}): **{'met' if ok else 'not met'}** "
                f"by the project default — {text}."
            ]
            others = {k: v for k, v in methods.items() if k != "mh_default"}
            if not ok and others:
                key = (
                    (lambda a: a["test_mean"])
                    if env_id == "Acrobot-v1"
                    else (lambda a: (a["solved"], -(a["median_plant_episodes_to_solve"] or 1e9)))
                )
                bname, b = max(others.items(), key=lambda kv: key(kv[1]))
                L += [
                    f"Best other method in this run: {b['label']} — {target_verdict(env_id, b)[1]}."
                ]
            L.append("")
        if "mh_paper" in methods:
            a = methods["mh_paper"]
            paper = {"CartPole-v1": ("500", "6", "50"), "Acrobot-v1": ("−90", "9", "160")}.get(
                env_id
            )
            if paper:
                L += [
                    "**Paper vs measured (MH, paper-faithful).** Paper Table 1 (best accumulated "
                    f"reward): {paper[0]}; measured best single training episode: "
                    f"{a['best_train_episode_max']:.0f} (max over seeds; median "
                    f"{a['best_train_episode_median']:.0f}). Paper Table "
                    f"{'3' if env_id == 'CartPole-v1' else '2'} row: {paper[1]} neurons, "
                    f"{paper[2]} episodes to convergence; measured: {sm.ENVS[env_id]['neurons']} "
                    "neurons, first training episode at the threshold after a median of "
                    f"{_num(a['median_first_train_episode_at_threshold'])} training episodes "
                    f"(paper-style, one episode), but solved on test by {a['solved']}/{a['seeds']} "
                    "seeds (median plant episodes to solve "
                    f"{_num(a['median_plant_episodes_to_solve'])}), test mean "
                    f"{a['test_mean']:.1f}.",
                    "",
                ]
        L += ["Configs:", ""]
        L += [f"- `{name}`: {a['config']}" for name, a in methods.items()]
        L.append("")
    if images:
        L += ["## Plots", ""] + [f"![{Path(i).stem}](img/{Path(i).name})" for i in images] + [""]
    return "\n".join(L)


# -- plots -----------------------------------------------------------------------------------------
def plot(img_dir: Path, doc: dict, curves: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for env_id, methods in doc["results"].items():
        if not methods:
            continue
        fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
        budget = doc["meta"]["budget"][env_id]
        xs = np.arange(0, budget + 1)
        for name, a in methods.items():
            ets = [r["plant_episodes_to_solve"] for r in a["per_seed"]]
            frac = [np.mean([e is not None and e <= x for e in ets]) for x in xs]
            axes[0].step(xs, frac, where="post", label=name)
            test = [r["test_mean"] for r in a["per_seed"]]
            axes[1].scatter([name] * len(test), test, s=12, alpha=0.7)
            rets = [np.asarray(c, dtype=float) for c in curves.get(env_id, {}).get(name, [])]
            rets = [c for c in rets if c.size]
            if rets:  # runs stop at their first pass: the median is over the seeds still training
                n = max(c.size for c in rets)
                padded = np.full((len(rets), n), np.nan)
                for i, c in enumerate(rets):
                    padded[i, : c.size] = c
                med = np.nanmedian(padded, axis=0)
                w = 20
                smooth = np.convolve(med, np.ones(w) / w, mode="valid") if n > w else med
                axes[2].plot(np.arange(smooth.size) + 1, smooth, label=name)
        thr = doc["meta"]["env_protocol"][env_id]["threshold"]
        axes[0].set(
            xlabel="plant episodes (training + validation)",
            ylabel="fraction of seeds whose check passed",
            title=f"{env_id}: plant episodes to solve",
        )
        axes[0].legend(fontsize=7)
        axes[1].axhline(thr, color="k", lw=0.8, ls="--")
        axes[1].set(
            ylabel=f"test mean ({doc['meta']['test_episodes']} ep.)",
            title="test mean of the returned parameters, per seed",
        )
        axes[1].tick_params(axis="x", rotation=45, labelsize=7)
        axes[2].axhline(thr, color="k", lw=0.8, ls="--")
        axes[2].set(
            xlabel="training episode",
            ylabel="return (median, 20-ep. mean)",
            title="training returns (median over the seeds still training)",
        )
        axes[2].legend(fontsize=7)
        fig.tight_layout()
        path = plot_path(img_dir, env_id)
        fig.savefig(path, dpi=90)
        plt.close(fig)
        made.append(str(path))
    return made


# -- results.json, results.md and the plots, from one run ------------------------------------------
def write_outputs(out: Path, doc: dict, curves: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    images = plot(out / "img", doc, curves)
    (out / "results.json").write_text(
        json.dumps(doc, indent=1, allow_nan=False, default=json_default) + "\n"
    )
    (out / "results.md").write_text(render_markdown(doc, images))


def json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(type(x))
