"""Running the study: every (env, method) of the catalogue on the same seeds and plant budget,
optionally in worker processes, then the report from what the runs returned.

A task is an SNN method on all seeds (one Engine) or one DQN seed; every run is seeded and
self-contained, so the results do not depend on the number of worker processes.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import study_methods as sm
from study_catalogue import METHODS, available, method_config_text, network_size
from study_report import (
    aggregate,
    json_default,
    plot_path,
    precision_text,
    render_markdown,
    write_outputs,
)

from snn_mh_core.batches import make_batch
from snn_mh_core.seeds import SEED_RULES
from snn_mh_core.validation import CheckConfig, SequentialCheck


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
    write: bool = True,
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
            agg["neurons"], agg["n_params"] = network_size(method, env_id)
            agg["wall_time_s"] = round(time_of[(env_id, method)], 1)
            results[env_id][method] = agg
            curves[env_id][method] = [r["train_returns"] for r in runs]
            log(
                f"[study] {env_id} {method}: solved on test {agg['solved']}/{agg['seeds']}, "
                f"median plant episodes to solve {agg['median_plant_episodes_to_solve']}, iqr "
                f"{agg['iqr_plant_episodes_to_solve']}, test mean {agg['test_mean']:.1f}, "
                f"precision {precision_text(agg)}"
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
    if write:
        write_outputs(out, doc, curves)
    return doc


class AddError(ValueError):
    """Rows that cannot join a results.json (missing file, another protocol)."""


def add_rows(out: Path, envs, methods, jobs: int = 1, log=print, **given) -> dict:
    """Run `methods` on the seeds, budgets and test of <out>/results.json's run and add their
    rows to it (a row of the same method and env is replaced); rewrite results.md.  `given`:
    seeds, first_seed, test_episodes, budget as the command line gave them (None: the file's);
    one that differs from the file's is refused, so every row of the table ran one protocol.
    Rows there without a network size get it from the catalogue."""
    path = Path(out) / "results.json"
    if not path.is_file():
        raise AddError(f"{path} not found: --add adds rows to an existing study")
    base = json.loads(path.read_text())
    meta = base["meta"]
    budgets = meta["budget"]
    own = {
        "seeds": meta["seeds"],
        "first_seed": meta.get("first_seed", 0),
        "test_episodes": meta["test_episodes"],
    }
    for key, value in given.items():
        if key == "budget":
            if value is not None and any(value != budgets.get(e) for e in envs):
                raise AddError(f"--budget {value}: the file's runs had {budgets}")
        elif value is not None and value != own[key]:
            raise AddError(f"--{key.replace('_', '-')} {value}: the file's runs had {own[key]}")
    missing = [e for e in envs if e not in budgets]
    if missing:
        raise AddError(f"{', '.join(missing)}: not in the file's study ({', '.join(budgets)})")
    docs = [
        run_study(
            out,
            [env_id],
            methods,
            own["seeds"],
            meta["dqn_seeds"],
            budgets[env_id],
            test_episodes=own["test_episodes"],
            jobs=jobs,
            log=log,
            first_seed=own["first_seed"],
            write=False,
        )
        for env_id in envs
    ]
    for doc in docs:
        for env_id, rows in doc["results"].items():
            base["results"].setdefault(env_id, {}).update(rows)
    for env_id, rows in base["results"].items():
        for name, agg in rows.items():
            if agg.get("neurons") is None and name in METHODS:
                agg["neurons"], agg["n_params"] = network_size(name, env_id)
    meta.setdefault("added", []).append(
        {
            "command": docs[0]["meta"]["command"],
            "date_utc": docs[0]["meta"]["date_utc"],
            "envs": list(envs),
            "methods": list(methods),
            "wall_time_s": round(sum(d["meta"]["wall_time_s"] for d in docs), 1),
            "skipped": {k: v for d in docs for k, v in d["meta"]["skipped"].items()},
        }
    )
    path.write_text(json.dumps(base, indent=1, allow_nan=False, default=json_default) + "\n")
    paths = (plot_path(Path(out) / "img", env_id) for env_id in base["results"])
    images = [str(p) for p in paths if p.exists()]
    (Path(out) / "results.md").write_text(render_markdown(base, images))
    return base
