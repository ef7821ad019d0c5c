"""Sample-efficiency study (issue #6, protocol of "Honest plant budget"): every method on the
same SNN, seeds and plant budget, measured by the protocol `make train` runs (three seed streams,
training + validation episodes counted, the sequential validation check, an untouched test),
written to docs/results.md, docs/results.json and docs/img/study_*.png.

    .venv-study/bin/python tools/study.py --out docs [--seeds 20] [--dqn-seeds 5]
        [--envs CartPole-v1 Acrobot-v1] [--methods mh_paper mh_default ...] [--budget N]
        [--test-episodes 1000] [--jobs N]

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
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

import study_methods as sm  # noqa: E402

from snn_mh_core.batches import make_batch  # noqa: E402
from snn_mh_core.mh import MHConfig  # noqa: E402
from snn_mh_core.seeds import SEED_RULES  # noqa: E402
from snn_mh_core.task_defaults import GENERIC_INPUT_SCALE, input_scale_for  # noqa: E402
from snn_mh_core.validation import CheckConfig, SequentialCheck  # noqa: E402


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


def check_variant(
    futility_episodes: int, gate_episodes: int = 1, gate_z: float = 0.0, futility_z: float = 1.0
):
    """The project default with another futility rule (validation_futility_episodes, 0 = off;
    validation_futility_z) and candidate gate (candidate_min_episodes, candidate_z; 1 and 0 =
    off)."""

    def make(env_id):
        return {
            **project_default_config(env_id),
            "check": CheckConfig(
                validation_futility_episodes=futility_episodes, validation_futility_z=futility_z
            ),
            "candidate_min_episodes": gate_episodes,
            "candidate_z": gate_z,
        }

    return make


def _describe_check(cfg: dict) -> str:
    """The futility rule and the candidate gate of an MH method, as make train would run them."""
    t = sm.train_config(cfg, 1000, 1)  # any budget that fits every chain count
    first = t.check.validation_futility_episodes
    futility = (
        f"futility after {first} episodes (z {t.check.validation_futility_z:g})"
        if first
        else "no futility"
    )
    gated = t.candidate_min_episodes > 1 or t.candidate_z > 0
    gate = (
        f"candidate gate {t.candidate_min_episodes} episodes, z {t.candidate_z:g}"
        if gated
        else "no candidate gate"
    )
    return f"{futility}, {gate}, candidate margin {t.candidate_margin:g}"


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
        _describe_check(cfg),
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
    "ablation_ram": {
        "label": "default + robust adaptive Metropolis (adaptation ram)",
        "kind": "snn",
        "make": ablation(adaptation="ram"),
    },
    "ablation_no_futility": {
        "label": "default with the previous check (no futility rule, no candidate gate)",
        "kind": "snn",
        "make": check_variant(0),
    },
    "ablation_input_scale_1": {
        "label": "default with the generic input_scale 1.0",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "input_scale": GENERIC_INPUT_SCALE},
    },
    "ablation_candidate_margin_0": {
        "label": "default with candidate_margin 0 (a best is checked once it reaches the "
        "threshold)",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "candidate_margin": 0.0},
    },
    "ablation_candidate_gate": {
        "label": "default + candidate gate (2 training episodes, z 0)",
        "kind": "snn",
        "make": check_variant(CheckConfig().validation_futility_episodes, 2, 0.0),
    },
    "mh_2chains": {
        "label": "MH, project default with 2 chains",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "chains": 2},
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
# Opt-in tuning variants of the futility rule and the candidate gate (issue #25; measured on the
# tuning seeds, --first-seed 100): tune_f<futility episodes>[z<futility z>]_g<gate episodes>
# [_z<gate z>].
TUNING = {
    "tune_f0_g1": (0, 1, 0.0, 1.0),
    "tune_f4_g1": (4, 1, 0.0, 1.0),
    "tune_f2_g1": (2, 1, 0.0, 1.0),
    "tune_f4_g2": (4, 2, 0.0, 1.0),
    "tune_f4_g3": (4, 3, 0.0, 1.0),
    "tune_f2_g2": (2, 2, 0.0, 1.0),
    "tune_f0_g2": (0, 2, 0.0, 1.0),
    "tune_f4_g3_z1": (4, 3, 1.0, 1.0),
    "tune_f4z0.5_g1": (4, 1, 0.0, 0.5),
    "tune_f4z2_g1": (4, 1, 0.0, 2.0),
}
for _name, (_f, _g, _z, _fz) in TUNING.items():
    METHODS[_name] = {
        "label": f"default with futility {_f} (z {_fz:g}), candidate gate {_g} (z {_z:g})",
        "kind": "snn",
        "make": check_variant(_f, _g, _z, _fz),
    }
DEFAULT_METHODS = [m for m in METHODS if m != "ablation_temperature_3" and m not in TUNING]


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
    scale = f"input_scale={cfg.get('input_scale', input_scale_for(env_id))}"
    if cfg["kind"] == "mh":
        chains = f", chains={cfg['chains']}" if cfg.get("chains", 1) > 1 else ""
        return f"{_describe_mh(cfg)}{chains}, {scale}"
    return ", ".join(
        [f"{k}={v}" for k, v in cfg.items() if k not in ("kind", "input_scale")] + [scale]
    )


# -- aggregation -----------------------------------------------------------------------------------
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


# -- running --------------------------------------------------------------------------------------
def _run_task(
    env_id: str, method: str, seed, seeds: int, budget: int, test_episodes: int, first: int = 0
):
    """One unit of work: an SNN method on all seeds first.. (one Engine), or one DQN seed."""
    t0 = time.time()
    m = METHODS[method]
    if m["kind"] == "snn":
        runs = sm.run_snn_method(
            env_id,
            m["make"](env_id),
            range(first, first + seeds),
            budget,
            test_episodes=test_episodes,
        )
    else:
        runs = [sm.run_dqn(env_id, seed, m["arch"](env_id), budget, test_episodes=test_episodes)]
    return env_id, method, runs, time.time() - t0


def env_protocol(env_id: str) -> dict:
    """What the check of an env works with: threshold, return bounds, fewest episodes to pass."""
    envs = make_batch(env_id, 1, vectorised=True)
    info = envs.info
    envs.close()
    bounds = info.get("return_bounds")
    check = SequentialCheck(CheckConfig(), info["reward_threshold"], bounds)
    return {
        "threshold": info["reward_threshold"],
        "return_bounds": None if bounds is None else list(bounds),
        "min_episodes_to_pass": check.min_episodes_to_pass(),
    }


def run_study(
    out: Path,
    envs,
    methods,
    seeds: int,
    dqn_seeds: int,
    budget: int | None = None,
    test_episodes: int = sm.TEST_EPISODES,
    jobs: int = 1,
    log=print,
    first_seed: int = 0,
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
                tasks.append((env_id, method, None, seeds, env_budget, test_episodes, first_seed))
            else:
                tasks += [
                    (env_id, method, s, seeds, env_budget, test_episodes, first_seed)
                    for s in range(first_seed, first_seed + min(seeds, dqn_seeds))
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
                f"[study] {env_id} {method}: solved on test {agg['solved']}/{agg['seeds']}, "
                f"median plant episodes to solve {agg['median_plant_episodes_to_solve']}, iqr "
                f"{agg['iqr_plant_episodes_to_solve']}, test mean {agg['test_mean']:.1f}, "
                f"precision {_precision(agg)}"
            )
    meta = {
        "command": " ".join(["tools/study.py"] + sys.argv[1:])
        if sys.argv and sys.argv[0].endswith("study.py")
        else "tools/study.py (library call)",
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "seeds": seeds,
        "first_seed": first_seed,
        "dqn_seeds": min(seeds, dqn_seeds),
        "envs": list(envs),
        "methods": list(methods),
        "budget": {e: budget or sm.ENVS[e]["budget"] for e in envs},
        "test_episodes": test_episodes,
        "seed_rules": dict(SEED_RULES),
        "check": asdict(CheckConfig()),
        "env_protocol": {e: env_protocol(e) for e in envs},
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


def _precision(agg) -> str:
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
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(type(x))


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
            "| method | seeds | solved on test | median plant episodes to solve (IQR) | "
            "median plant steps per run | median plant time per run | "
            "median validation share | "
            "median training episodes to solve | test mean (min … max) | validation precision | "
            "wall time |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, a in methods.items():
            med, iqr = a["median_plant_episodes_to_solve"], a["iqr_plant_episodes_to_solve"]
            L.append(
                f"| {a['label']} (`{name}`) | {a['seeds']} | {a['solved']}/{a['seeds']} "
                f"({a['success_rate']:.0%}) | {_median_iqr(med, *iqr, a['budget'])} | "
                f"{_steps_text(a.get('median_plant_steps'))} | "
                f"{_plant_time_text(a.get('median_plant_time_s'))} | "
                f"{_share_text(a.get('median_validation_share'))} | "
                f"{_num(a['median_training_episodes_to_solve'])} | "
                f"{a['test_mean']:.1f} ({a['test_min']:.1f} … {a['test_max']:.1f}) | "
                f"{_precision(a)} | {a['wall_time_s']:.0f} s |"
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs", help="folder for results.md, results.json, img/")
    ap.add_argument(
        "--render-only",
        action="store_true",
        help="rewrite results.md from the folder's results.json (no runs)",
    )
    ap.add_argument("--seeds", type=int, default=20, help="training seeds per SNN method (0..N-1)")
    ap.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="first training seed (the study's are 0..; tuning seeds are 100..)",
    )
    ap.add_argument(
        "--dqn-seeds", type=int, default=5, help="seeds per DQN variant (at most --seeds)"
    )
    ap.add_argument("--envs", nargs="+", default=list(sm.ENVS), choices=list(sm.ENVS))
    ap.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=list(METHODS))
    ap.add_argument(
        "--budget",
        type=int,
        default=None,
        help="plant episodes (training + validation) per run (default: 400 CartPole, 500 Acrobot)",
    )
    ap.add_argument(
        "--test-episodes",
        type=int,
        default=sm.TEST_EPISODES,
        help="test episodes of each run's returned parameters (read by no decision)",
    )
    ap.add_argument(
        "--jobs", type=int, default=1, help="worker processes (independent tasks in parallel)"
    )
    args = ap.parse_args(argv)
    if args.render_only:  # results.md again from results.json (text only; plots stay)
        out = Path(args.out)
        doc = json.loads((out / "results.json").read_text())
        paths = (plot_path(out / "img", env_id) for env_id in doc["results"])
        images = [str(p) for p in paths if p.exists()]
        (out / "results.md").write_text(render_markdown(doc, images))
        print(f"[study] rewrote {out / 'results.md'} from {out / 'results.json'}")
        return 0
    if args.seeds < 1 or args.dqn_seeds < 0:
        ap.error("need --seeds >= 1 and --dqn-seeds >= 0")
    if args.test_episodes < 1:
        ap.error("need --test-episodes >= 1 (the figures are read from the test)")
    if args.budget is not None and args.budget < 2:
        ap.error("need --budget >= 2 (one MH iteration)")
    doc = run_study(
        Path(args.out),
        args.envs,
        args.methods,
        args.seeds,
        args.dqn_seeds,
        args.budget,
        test_episodes=args.test_episodes,
        jobs=args.jobs,
        first_seed=args.first_seed,
    )
    print(
        f"[study] wrote {Path(args.out) / 'results.md'} and results.json in "
        f"{doc['meta']['wall_time_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
