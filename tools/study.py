"""Sample-efficiency study (issue #6): every method on the same SNN, seeds and budget, measured
by one protocol, written to docs/results.md, docs/results.json and docs/img/study_*.png.

    .venv-study/bin/python tools/study.py --out docs [--seeds 20] [--dqn-seeds 5]
        [--envs CartPole-v1 Acrobot-v1] [--methods mh_paper mh_default ...] [--budget N]

`make study` creates .venv-study (torch CPU, stable-baselines3, cma) and runs this.  The
protocol and the methods are in tools/study_methods.py; every number in the outputs comes
from the run that wrote them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

import study_methods as sm  # noqa: E402

from snn_mh_core.mh import MHConfig  # noqa: E402


# -- the project default (make train's config) -----------------------------------------------------
def project_default_config(env_id: str) -> dict:
    """The config chosen by this study for `make train` (docs/results.md gives the evidence)."""
    return {
        "kind": "mh",
        "common_random_numbers": True,
        "evals_per_iteration": 1,
        "mh": MHConfig(**PROJECT_DEFAULT_MH),
    }


PROJECT_DEFAULT_MH = dict(
    proposal_std=0.6,
    prior_std=1.0,
    acceptance="tempered",
    temperature=10.0,
    best="sample_mean",
    best_min_episodes=1,
    independence_prob=0.2,
)


def ablation(**change):
    """The project default with one lever set back (evidence for each choice, from the same run)."""

    def make(env_id):
        cfg = project_default_config(env_id)
        cfg["mh"] = MHConfig(**{**PROJECT_DEFAULT_MH, **change})
        return cfg

    return make


def _describe_mh(cfg: dict) -> str:
    mh = cfg["mh"]
    base = MHConfig(
        **sm.PREVIOUS_DEFAULT_MH
    )  # configs are described as changes from the pre-#6 default
    parts = [
        f"{k}={getattr(mh, k)!r}"
        for k in MHConfig.__dataclass_fields__
        if getattr(mh, k) != getattr(base, k)
    ]
    parts += [
        f"evals_per_iteration={cfg.get('evals_per_iteration', 1)}",
        f"common_random_numbers={cfg.get('common_random_numbers', True)}",
    ]
    return ", ".join(parts) or "MHConfig() defaults"


# -- methods of the study -----------------------------------------------------------------------
METHODS = {
    "mh_paper": {
        "label": "MH, paper-faithful (Algorithm 1)",
        "kind": "snn",
        "make": sm.paper_config,
    },
    "mh_default": {"label": "MH, project default", "kind": "snn", "make": project_default_config},
    "mh_previous": {
        "label": "MH, previous default (before #6)",
        "kind": "snn",
        "make": sm.current_default_config,
    },
    "ablation_no_independence": {
        "label": "default without independence proposals (independence_prob 0)",
        "kind": "snn",
        "make": ablation(independence_prob=0.0),
    },
    "ablation_sigma_0.3": {
        "label": "default with the previous proposal_std 0.3",
        "kind": "snn",
        "make": ablation(proposal_std=0.3),
    },
    "ablation_min_episodes_3": {
        "label": "default with the previous best_min_episodes 3",
        "kind": "snn",
        "make": ablation(best_min_episodes=3),
    },
    "ablation_adaptive_scale": {
        "label": "default + adaptive proposal scale (target acceptance 0.234)",
        "kind": "snn",
        "make": ablation(adaptation="scale"),
    },
    "random_search": {
        "label": "random search",
        "kind": "snn",
        "make": lambda env: {"kind": "random_search", "prior_std": 1.0, "evals": 1},
    },
    "hill_climber": {
        "label": "hill-climber (1+1)",
        "kind": "snn",
        "make": lambda env: {"kind": "hill_climber", "proposal_std": 0.3, "evals": 1},
    },
    "cmaes": {
        "label": "CMA-ES (pycma)",
        "kind": "snn",
        "needs": "cma",
        "make": lambda env: {"kind": "cmaes", "sigma0": 1.0, "prior_std": 1.0},
    },
    "dqn_small": {
        "label": "SB3 DQN, 1 hidden layer of the SNN's size",
        "kind": "dqn",
        "needs": "stable_baselines3",
        "arch": lambda env: [sm.ENVS[env]["neurons"]],
    },
    "dqn_zoo": {
        "label": "SB3 DQN, zoo [256, 256]",
        "kind": "dqn",
        "needs": "stable_baselines3",
        "arch": lambda env: [256, 256],
    },
}
# Opt-in (--methods): not in the default run.  temperature 3 looked better on the tuning seeds
# 100.. but was worse on the study seeds 0..19 (see the report of issue #6).
METHODS["ablation_temperature_3"] = {
    "label": "default with temperature 3",
    "kind": "snn",
    "make": ablation(temperature=3.0),
}
DEFAULT_METHODS = [m for m in METHODS if m != "ablation_temperature_3"]


def available(method: str) -> bool:
    need = METHODS[method].get("needs")
    if not need:
        return True
    try:
        __import__(need)
        return True
    except ImportError:
        return False


def method_config_text(method: str, env_id: str) -> str:
    m = METHODS[method]
    if m["kind"] == "dqn":
        zoo = ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in sm.ZOO_DQN[env_id].items()
        )
        return f"net_arch={m['arch'](env_id)}, rl-zoo: {zoo}"
    cfg = m["make"](env_id)
    if cfg["kind"] == "mh":
        return _describe_mh(cfg)
    return ", ".join(f"{k}={v}" for k, v in cfg.items() if k != "kind")


# -- aggregation -----------------------------------------------------------------------------------
def aggregate(runs: list[dict], budget: int) -> dict:
    """Figures over the seeds.  Episodes-to-solve of an unsolved seed counts as +inf (beyond the
    budget), so the median/IQR are over all seeds and are null when they fall there."""
    ets = np.array(
        [r["episodes_to_solve"] if r["episodes_to_solve"] is not None else math.inf for r in runs],
        dtype=float,
    )
    BIG = 1e18  # stands for "not solved within the budget" in the order statistics
    fin = lambda x: None if not math.isfinite(x) or x > budget else float(x)  # noqa: E731
    big = np.where(np.isfinite(ets), ets, BIG)
    q25, q50, q75 = (
        float(np.percentile(big, q, method="linear")) if len(ets) else math.nan
        for q in (25, 50, 75)
    )
    held = np.array([r["heldout_mean"] for r in runs], dtype=float)
    best_ep = np.array([r["best_train_episode"] for r in runs], dtype=float)
    conv = [r["first_train_episode_at_threshold"] for r in runs]
    conv_f = np.array([c if c is not None else BIG for c in conv], dtype=float)
    return {
        "seeds": len(runs),
        "budget": budget,
        "success_rate": float(np.mean(np.isfinite(ets))) if len(ets) else math.nan,
        "solved": int(np.isfinite(ets).sum()),
        "median_episodes_to_solve": fin(q50),
        "iqr": [fin(q25), fin(q75)],
        "heldout_mean": float(held.mean()),
        "heldout_median": float(np.median(held)),
        "heldout_min": float(held.min()),
        "heldout_max": float(held.max()),
        "final_solved": int(sum(r["final_solved"] for r in runs)),
        "best_train_episode_max": float(best_ep.max()),
        "best_train_episode_median": float(np.median(best_ep)),
        "median_first_train_episode_at_threshold": fin(float(np.median(conv_f))),
        "per_seed": [
            {k: v for k, v in r.items() if k not in ("train_returns", "heldout_curve")}
            for r in runs
        ],
    }


# -- running --------------------------------------------------------------------------------------
def _run_task(env_id: str, method: str, seed, seeds: int, budget: int, heldout_n):
    """One unit of work: an SNN method on all seeds (one Engine), or one DQN seed."""
    t0 = time.time()
    m = METHODS[method]
    if m["kind"] == "snn":
        runs = sm.run_snn_method(env_id, m["make"](env_id), range(seeds), budget)
    else:
        runs = [sm.run_dqn(env_id, seed, m["arch"](env_id), budget, heldout_n=heldout_n)]
    return env_id, method, runs, time.time() - t0


def run_study(
    out: Path,
    envs,
    methods,
    seeds: int,
    dqn_seeds: int,
    budget: int | None = None,
    heldout_n: int | None = None,
    jobs: int = 1,
    log=print,
) -> dict:
    """Run every (env, method) and write the outputs.  jobs > 1 runs independent tasks (an SNN
    method on all seeds, or one DQN seed) in that many worker processes; results do not depend
    on it (every run is seeded and self-contained)."""
    out = Path(out)
    started = time.time()
    skipped: dict = {}
    tasks = []
    for env_id in envs:
        env_budget = budget or sm.ENVS[env_id]["budget"]
        for method in methods:
            m = METHODS[method]
            if not available(method):
                skipped[method] = (
                    f"python module {m['needs']!r} not installed (make study installs it)"
                )
                continue
            if m["kind"] == "snn":
                tasks.append((env_id, method, None, seeds, env_budget, heldout_n))
            else:
                tasks += [
                    (env_id, method, s, seeds, env_budget, heldout_n)
                    for s in range(min(seeds, dqn_seeds))
                ]
    for method, why in skipped.items():
        log(f"[study] {method}: skipped ({why})")
    runs_of: dict = {(t[0], t[1]): [] for t in tasks}
    time_of: dict = {(t[0], t[1]): 0.0 for t in tasks}

    def collect(res):
        env_id, method, runs, dt = res
        runs_of[(env_id, method)].extend(runs)
        time_of[(env_id, method)] += dt
        what = (
            f"seed {runs[0]['seed']}" if METHODS[method]["kind"] == "dqn" else f"{len(runs)} seeds"
        )
        log(
            f"[study] {env_id} {method} ({what}) done in {dt:.0f} s; "
            f"elapsed {time.time() - started:.0f} s"
        )

    if jobs > 1 and len(tasks) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # longest first: DQN (Acrobot before CartPole), then the SNN methods
        order = sorted(tasks, key=lambda t: (METHODS[t[1]]["kind"] != "dqn", t[0] != "Acrobot-v1"))
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork")) as pool:
            for fut in [pool.submit(_run_task, *t) for t in order]:
                collect(fut.result())
    else:
        for t in tasks:
            collect(_run_task(*t))
    results: dict = {}
    curves: dict = {}
    for env_id in envs:
        results[env_id], curves[env_id] = {}, {}
        for method in methods:
            if (env_id, method) not in runs_of:
                continue
            runs = sorted(runs_of[(env_id, method)], key=lambda r: r["seed"])
            m = METHODS[method]
            agg = aggregate(runs, budget or sm.ENVS[env_id]["budget"])
            agg["label"], agg["config"] = m["label"], method_config_text(method, env_id)
            agg["wall_time_s"] = round(time_of[(env_id, method)], 1)
            results[env_id][method] = agg
            curves[env_id][method] = [r["train_returns"] for r in runs]
            log(
                f"[study] {env_id} {method}: solved {agg['solved']}/{agg['seeds']}, median "
                f"{agg['median_episodes_to_solve']}, iqr {agg['iqr']}, "
                f"heldout {agg['heldout_mean']:.1f}"
            )
    meta = {
        "command": " ".join(["tools/study.py"] + sys.argv[1:])
        if sys.argv and sys.argv[0].endswith("study.py")
        else "tools/study.py (library call)",
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "seeds": seeds,
        "dqn_seeds": min(seeds, dqn_seeds),
        "envs": list(envs),
        "methods": list(methods),
        "budget": {e: budget or sm.ENVS[e]["budget"] for e in envs},
        "heldout_episodes": sm.HELDOUT_EPISODES,
        "dqn_eval_every": sm.DQN_EVAL_EVERY,
        "skipped": skipped,
        "jobs": jobs,
        "wall_time_s": round(time.time() - started, 1),
    }
    doc = {"meta": meta, "results": results}
    write_outputs(out, doc, curves)
    return doc


# -- outputs ---------------------------------------------------------------------------------------
TARGETS = {
    "CartPole-v1": "20/20 seeds solved, median episodes-to-solve <= 50 (budget 400)",
    "Acrobot-v1": "held-out mean >= -75 within 500 training episodes (9 neurons)",
}


def _num(x, fmt="{:.0f}"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _iqr(agg):
    lo, hi = agg["iqr"]
    if lo is None and hi is None:
        return "—"
    return f"{_num(lo)}–{_num(hi) if hi is not None else '>' + str(agg['budget'])}"


def target_verdict(env_id: str, agg: dict) -> tuple[bool, str]:
    if env_id == "CartPole-v1":
        ok = (
            agg["solved"] == agg["seeds"]
            and agg["seeds"] >= 20
            and (agg["median_episodes_to_solve"] or 1e9) <= 50
        )
        return ok, (
            f"{agg['solved']}/{agg['seeds']} solved, "
            f"median {_num(agg['median_episodes_to_solve'])} episodes"
        )
    if env_id == "Acrobot-v1":
        ok = agg["heldout_mean"] >= -75.0
        return ok, f"held-out mean {agg['heldout_mean']:.1f} (mean over {agg['seeds']} seeds)"
    return False, "no target"


def write_outputs(out: Path, doc: dict, curves: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    images = plot(out / "img", doc, curves)
    (out / "results.json").write_text(
        json.dumps(doc, indent=1, allow_nan=False, default=_json_default) + "\n"
    )
    (out / "results.md").write_text(render_markdown(doc, images))


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(type(x))


def render_markdown(doc: dict, images: list[str]) -> str:
    meta, results = doc["meta"], doc["results"]
    L = [
        "# Sample-efficiency study (issue #6)",
        "",
        f"Generated by `{meta['command']}` on {meta['date_utc']} ({meta['cpus']} CPUs, "
        f"Python {meta['python']}, {meta['wall_time_s']:.0f} s). "
        "Do not edit by hand: `make study` rewrites this file, "
        "[results.json](results.json) and the plots from one run.",
        "",
        "**Protocol.** Every training episode a method runs is counted (re-evaluations of the "
        "current sample, populations, several episodes per candidate). Training episode k of seed "
        "S uses env seed S·10⁶ + k; held-out evaluation is 100 episodes on seeds 10¹² + i, "
        "disjoint from all of them. Solved = held-out mean ≥ Gymnasium's reward_threshold "
        "(CartPole-v1 475, Acrobot-v1 −100). Episodes-to-solve = the first training-episode count "
        "after which the method's then-best parameters (what it would return if stopped there) "
        "pass; SNN methods are checked at every change of their best (exact: a check stops early "
        f"only when the threshold is out of reach), DQN every {meta['dqn_eval_every']} episodes "
        "(its then-best is its current greedy network). Methods never see held-out results and run "
        "their whole budget; held-out mean = the final returned parameters on the 100 held-out "
        "seeds. Over the seeds: success rate, median and IQR of episodes-to-solve (an unsolved "
        "seed counts as beyond the budget, so '—' means more than half / a quarter of the seeds "
        "did not solve), mean of the final held-out means.",
        "",
        f"Seeds: {meta['seeds']} per SNN method (0..{meta['seeds'] - 1}), "
        f"{meta['dqn_seeds']} per DQN variant "
        f"(0..{meta['dqn_seeds'] - 1}). Budgets: "
        + ", ".join(f"{e} {b} episodes" for e, b in meta["budget"].items())
        + ".",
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
            "| method | seeds | solved | median episodes-to-solve | IQR | "
            "held-out mean (min … max) | final best solved | best training episode (max) | "
            "wall time |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, a in methods.items():
            L.append(
                f"| {a['label']} (`{name}`) | {a['seeds']} | {a['solved']}/{a['seeds']} "
                f"({a['success_rate']:.0%}) | {_num(a['median_episodes_to_solve'])} | {_iqr(a)} | "
                f"{a['heldout_mean']:.1f} ({a['heldout_min']:.1f} … {a['heldout_max']:.1f}) | "
                f"{a['final_solved']}/{a['seeds']} | {a['best_train_episode_max']:.0f} | "
                f"{a['wall_time_s']:.0f} s |"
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
                    (lambda a: a["heldout_mean"])
                    if env_id == "Acrobot-v1"
                    else (lambda a: (a["solved"], -(a["median_episodes_to_solve"] or 1e9)))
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
                    f"{_num(a['median_first_train_episode_at_threshold'])} episodes (paper-style, "
                    f"one episode), but held-out solved by {a['solved']}/{a['seeds']} seeds "
                    f"(median episodes-to-solve {_num(a['median_episodes_to_solve'])}), held-out "
                    f"mean {a['heldout_mean']:.1f}.",
                    "",
                ]
        L += ["Configs:", ""]
        L += [f"- `{name}`: {a['config']}" for name, a in methods.items()]
        L.append("")
    if images:
        L += ["## Plots", ""] + [f"![{Path(i).stem}](img/{Path(i).name})" for i in images] + [""]
    return "\n".join(L)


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
            ets = [r["episodes_to_solve"] for r in a["per_seed"]]
            frac = [np.mean([e is not None and e <= x for e in ets]) for x in xs]
            axes[0].step(xs, frac, where="post", label=name)
            held = [r["heldout_mean"] for r in a["per_seed"]]
            axes[1].scatter([name] * len(held), held, s=12, alpha=0.7)
            rets = [np.asarray(c) for c in curves.get(env_id, {}).get(name, []) if len(c)]
            if rets:
                n = min(len(c) for c in rets)
                med = np.median(np.stack([c[:n] for c in rets]), axis=0)
                w = 20
                smooth = np.convolve(med, np.ones(w) / w, mode="valid") if n > w else med
                axes[2].plot(np.arange(smooth.size) + 1, smooth, label=name)
        thr = sm.ENVS[env_id]["threshold"]
        axes[0].set(
            xlabel="training episodes",
            ylabel="fraction of seeds solved (held-out)",
            title=f"{env_id}: episodes-to-solve",
        )
        axes[0].legend(fontsize=7)
        axes[1].axhline(thr, color="k", lw=0.8, ls="--")
        axes[1].set(ylabel="final held-out mean (100 ep.)", title="final held-out mean per seed")
        axes[1].tick_params(axis="x", rotation=45, labelsize=7)
        axes[2].axhline(thr, color="k", lw=0.8, ls="--")
        axes[2].set(
            xlabel="training episode",
            ylabel="return (median over seeds, 20-ep. mean)",
            title="training episode returns",
        )
        axes[2].legend(fontsize=7)
        fig.tight_layout()
        path = img_dir / f"study_{env_id.split('-')[0].lower()}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        made.append(str(path))
    return made


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs", help="folder for results.md, results.json, img/")
    ap.add_argument("--seeds", type=int, default=20, help="training seeds per SNN method (0..N-1)")
    ap.add_argument(
        "--dqn-seeds", type=int, default=5, help="seeds per DQN variant (at most --seeds)"
    )
    ap.add_argument("--envs", nargs="+", default=list(sm.ENVS), choices=list(sm.ENVS))
    ap.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=list(METHODS))
    ap.add_argument(
        "--budget",
        type=int,
        default=None,
        help="training episodes (default: 400 CartPole, 500 Acrobot)",
    )
    ap.add_argument(
        "--jobs", type=int, default=1, help="worker processes (independent tasks in parallel)"
    )
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.dqn_seeds < 0:
        ap.error("need --seeds >= 1 and --dqn-seeds >= 0")
    doc = run_study(
        Path(args.out),
        args.envs,
        args.methods,
        args.seeds,
        args.dqn_seeds,
        args.budget,
        jobs=args.jobs,
    )
    print(
        f"[study] wrote {Path(args.out) / 'results.md'} and results.json in "
        f"{doc['meta']['wall_time_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
