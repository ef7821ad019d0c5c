#!/usr/bin/env python3
"""How good can the SNN get on a task, whatever the plant budget? (issue #25)

The study (docs/results.md) measures every method under make train's protocol: a plant budget
of 400-500 episodes, a validation check, the first candidate that passes is returned.  This
probe drops the protocol to measure the network itself: CMA-ES (pycma, the strongest optimiser
of the study) trains the same SNN (the same Engine, task input scale and training seed stream
as the study) for up to ~150 times the study's budget, and at fixed checkpoints its
distribution mean (xfavorite) runs on the test seeds.  No validation and no decision: the
optimiser never sees a test return, the test is read for this report only.  If the network
plateaus below a target with that budget, a better training procedure of it cannot be expected
to meet the target within the study's budget.

Probes (PROBES):

    budget    popsize 16, each candidate on 1 training episode: the study's budget and beyond
    ceiling   popsize 16, each candidate on 16 training episodes (one generation's candidates
              share its seeds): far less noise in the ranking, up to 76,800 episodes

    make ceiling        (tools/ceiling.py --out docs, niced; a few minutes on 2 cores)
    .venv/bin/python tools/ceiling.py --out DIR [--envs Acrobot-v1] [--seeds 6]
        [--first-seed 100] [--probes budget ceiling] [--hidden-neurons 0 8] [--max-episodes N]
        [--test-episodes 300] [--jobs 2] [--render-only]

--hidden-neurons H ...: the network with a hidden layer of H LIF neurons (0: the paper's
one layer; snn_mh_core.lif.Architecture), each H a network of its own in the table.
--add: run only what the command line asks for and add its runs to <out>/ceiling.json beside
the runs there (a run of the same env, H, probe and seed is replaced), on that file's test
episodes; the rendering says which rows came later and how.

Seeds 100.. are the tuning seeds: disjoint from the study's 0..19.  Writes <out>/ceiling.json
and <out>/ceiling.md (its rendering; --render-only renders the json again).  When
<out>/results.json (the study) is there, its project default's Acrobot and CartPole figures
are copied into ceiling.json beside the probe, for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import study_methods as sm  # noqa: E402

from snn_mh_core.lif import Architecture, LifShape  # noqa: E402
from snn_mh_core.seeds import seeds_for_test, train_seed  # noqa: E402

REFERENCE_METHOD = "mh_default"  # the study's row copied beside the probe


@dataclass(frozen=True)
class Probe:
    """One CMA-ES setting: `popsize` candidates per generation, each scored on
    `episodes_per_candidate` training episodes (the generation's candidates share those seeds),
    fitness = the mean return; the distribution mean is tested after each checkpoint's number
    of training episodes (multiples of one generation's popsize * episodes_per_candidate)."""

    name: str
    popsize: int
    episodes_per_candidate: int
    checkpoints: tuple[int, ...]  # training episodes
    sigma0: float = 1.0  # as the study's CMA-ES method
    label: str = ""

    @property
    def generation_episodes(self) -> int:
        return self.popsize * self.episodes_per_candidate


PROBES = {
    p.name: p
    for p in (
        Probe("budget", 16, 1, (400, 1600), label="popsize 16, 1 episode per candidate"),
        Probe(
            "ceiling", 16, 16, (6400, 25600, 76800), label="popsize 16, 16 episodes per candidate"
        ),
    )
}


def _evaluate(engine: sm.Engine, jobs) -> list[float]:
    out: dict = {}
    engine.submit(jobs, lambda returns, _steps: out.update(returns=list(returns)))
    engine.run()
    return out["returns"]


def run_probe(
    env_id: str,
    probe: Probe,
    seed: int,
    test_episodes: int,
    max_episodes=None,
    hidden_neurons: int = 0,
):
    """One CMA-ES run of `probe` on `env_id` from `seed` (the network with `hidden_neurons`):
    a row per checkpoint (up to max_episodes training episodes) with the tested distribution
    mean (theta) and its test."""
    for c in probe.checkpoints:
        if c % probe.generation_episodes:
            raise ValueError(f"checkpoint {c} is not a whole number of generations")
    checkpoints = [c for c in probe.checkpoints if max_episodes is None or c <= max_episodes]
    engine = sm.Engine(env_id, 64, hidden_neurons=hidden_neurons)
    # the study's CMA-ES start (x0 a prior draw, its seeds), this probe's popsize and sigma0
    cfg = {"prior_std": 1.0, "sigma0": probe.sigma0, "popsize": probe.popsize}
    es = sm.CMAES(cfg, engine.n_params, seed).es
    test_seeds = seeds_for_test(test_episodes)
    used, rows = 0, []
    while checkpoints and used < checkpoints[-1]:
        xs = es.ask()
        seeds = [train_seed(seed, used + j) for j in range(probe.episodes_per_candidate)]
        used += len(seeds) * len(xs)  # every episode counts, as in the study
        returns = _evaluate(engine, [(x, s) for x in xs for s in seeds])
        fitness = np.asarray(returns).reshape(len(xs), len(seeds)).mean(axis=1)
        es.tell(xs, list(-fitness))  # CMA-ES minimises
        if used in checkpoints:
            theta = np.array(es.result.xfavorite)
            test = np.asarray(_evaluate(engine, [(theta, s) for s in test_seeds]))
            rows.append(
                {
                    "training_episodes": used,
                    "generations": used // probe.generation_episodes,
                    "generation_mean": float(fitness.mean()),
                    "test_mean": float(test.mean()),
                    "test_min": float(test.min()),
                    "theta": theta.tolist(),
                }
            )
    engine.close()
    return {
        "env_id": env_id,
        "probe": probe.name,
        "seed": seed,
        "hidden_neurons": hidden_neurons,
        "neurons": engine.shape.n_neurons,
        "n_params": engine.n_params,
        "checkpoints": rows,
    }


def _task(args):
    return run_probe(*args)


def reference(study_json: Path) -> dict:
    """The study's project default per env (copied, with where it came from), or {}."""
    if not study_json.is_file():
        return {}
    results = json.loads(study_json.read_text()).get("results", {})
    ref = {}
    for env_id, methods in results.items():
        row = methods.get(REFERENCE_METHOD)
        if row:
            ref[env_id] = {
                "method": REFERENCE_METHOD,
                "seeds": row["seeds"],
                "budget": row["budget"],
                "validated": row["validated"],
                "median_plant_episodes_to_solve": row["median_plant_episodes_to_solve"],
                "test_mean": row["test_mean"],
                "test_min": row["test_min"],
                "test_max": row["test_max"],
            }
    return ref


def summarize(runs: list[dict]) -> list[dict]:
    """Per (env, network, probe, checkpoint): the test means over seeds."""
    groups: dict[tuple, list[float]] = {}
    sizes: dict[tuple, tuple] = {}
    for run in runs:
        hidden = run.get("hidden_neurons", 0)  # (a file from before hidden layers: 0)
        env = sm.ENVS[run["env_id"]]
        shape = LifShape(env["obs_dim"], env["n_actions"], hidden)
        sizes[(run["env_id"], hidden)] = (
            run.get("neurons", shape.n_neurons),
            run.get("n_params", shape.n_params),
        )
        for row in run["checkpoints"]:
            key = (run["env_id"], hidden, run["probe"], row["training_episodes"])
            groups.setdefault(key, []).append(row["test_mean"])
    return [
        {
            "env_id": env_id,
            "hidden_neurons": hidden,
            "neurons": sizes[(env_id, hidden)][0],
            "n_params": sizes[(env_id, hidden)][1],
            "probe": probe,
            "training_episodes": episodes,
            "seeds": len(means),
            "test_mean": float(np.mean(means)),
            "test_min": float(np.min(means)),
            "test_max": float(np.max(means)),
        }
        for (env_id, hidden, probe, episodes), means in sorted(groups.items())
    ]


def render(doc: dict) -> str:
    meta = doc["meta"]
    L = [
        "# How far the SNN goes, whatever the budget",
        "",
        "Generated by `tools/ceiling.py` (`make ceiling`); do not edit. "
        f"{meta['when']}, {meta['machine']}, {meta['wall_s']:.0f} s.",
        "",
        "CMA-ES (pycma) trains the study's SNN (the same Engine, the task's input scale, the "
        "training seed stream) with no validation check and budgets up to ~150 times the "
        "study's; at each checkpoint its distribution mean runs once on "
        f"{meta['test_episodes']} test seeds. The optimiser never sees a test return. "
        f"Training seeds {meta['first_seed']}..{meta['first_seed'] + meta['seeds'] - 1} "
        "(tuning seeds, not the study's). Every training episode is counted.",
        "",
    ]
    for added in meta.get("added", []):
        L += [
            f"Added later ({added['when']}, {added['wall_s']:.0f} s): "
            f"hidden neurons {', '.join(map(str, added['hidden_neurons']))}, seeds "
            f"{added['first_seed']}..{added['first_seed'] + added['seeds'] - 1}, training "
            f"episodes up to {added['max_episodes'] or 'the last checkpoint'}.",
            "",
        ]
    L += [
        "| env | hidden neurons | neurons (parameters) | probe | training episodes | seeds | "
        "test mean over seeds (min … max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in doc["summary"]:
        label = PROBES[s["probe"]].label if s["probe"] in PROBES else s["probe"]
        size = "—" if s.get("neurons") is None else f"{s['neurons']} ({s['n_params']})"
        L.append(
            f"| {s['env_id']} | {s.get('hidden_neurons', 0)} | {size} | {s['probe']} ({label}) | "
            f"{s['training_episodes']:,} | {s['seeds']} | "
            f"{s['test_mean']:.1f} ({s['test_min']:.1f} … {s['test_max']:.1f}) |"
        )
    ref = doc.get("reference") or {}
    if ref:
        L += [
            "",
            "For comparison, the study's project default (docs/results.json when this ran):",
            "",
        ]
        for env_id, r in sorted(ref.items()):
            med = r["median_plant_episodes_to_solve"]
            L.append(
                f"- {env_id}: `{r['method']}`, {r['validated']}/{r['seeds']} validated within "
                f"{r['budget']} plant episodes, median "
                f"{'—' if med is None else f'{med:.0f}'} plant episodes to a validated "
                f"controller, test mean {r['test_mean']:.1f} "
                f"({r['test_min']:.1f} … {r['test_max']:.1f})."
            )
    L.append("")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs", help="folder for ceiling.json and ceiling.md")
    ap.add_argument("--envs", nargs="+", default=["Acrobot-v1"], choices=sorted(sm.ENVS))
    ap.add_argument("--seeds", type=int, default=6, help="training seeds per env and probe")
    ap.add_argument("--first-seed", type=int, default=100, help="seeds first..first+N-1")
    ap.add_argument("--probes", nargs="+", default=list(PROBES), choices=list(PROBES))
    ap.add_argument(
        "--hidden-neurons",
        nargs="+",
        type=int,
        default=[0],
        metavar="H",
        help="hidden layer sizes to probe, each a network of its own (0: the paper's)",
    )
    ap.add_argument(
        "--max-episodes", type=int, default=None, help="skip checkpoints beyond this many"
    )
    ap.add_argument("--test-episodes", type=int, default=300)
    ap.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1))
    ap.add_argument("--render-only", action="store_true", help="render ceiling.json again")
    ap.add_argument(
        "--add", action="store_true", help="add these runs to <out>/ceiling.json (its test)"
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.render_only:
        path = out / "ceiling.json"
        if not path.is_file():
            print(f"ceiling: no {path} to render", file=sys.stderr)
            return 2
        (out / "ceiling.md").write_text(render(json.loads(path.read_text())))
        return 0
    if args.seeds < 1 or args.test_episodes < 1:
        print("ceiling: --seeds and --test-episodes must be at least 1", file=sys.stderr)
        return 2
    try:
        for h in args.hidden_neurons:
            Architecture(hidden_neurons=h)  # the parameter's own rule
    except ValueError as exc:
        print(f"ceiling: --hidden-neurons: {exc}", file=sys.stderr)
        return 2
    base = None
    if args.add:
        path = out / "ceiling.json"
        if not path.is_file():
            print(f"ceiling: --add: no {path} to add to", file=sys.stderr)
            return 2
        base = json.loads(path.read_text())
        args.test_episodes = base["meta"]["test_episodes"]  # one test for every row
    tasks = [
        (env_id, PROBES[p], seed, args.test_episodes, args.max_episodes, h)
        for env_id in args.envs
        for h in args.hidden_neurons
        for p in args.probes
        for seed in range(args.first_seed, args.first_seed + args.seeds)
    ]
    start = time.monotonic()
    with get_context("fork").Pool(max(1, min(args.jobs, len(tasks)))) as pool:
        runs = pool.map(_task, tasks, chunksize=1)
    if base is not None:
        key = lambda r: (r["env_id"], r.get("hidden_neurons", 0), r["probe"], r["seed"])  # noqa: E731
        new = {key(r) for r in runs}
        base["runs"] = [r for r in base["runs"] if key(r) not in new] + runs
        base["meta"].setdefault("added", []).append(
            {
                "when": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "wall_s": time.monotonic() - start,
                "hidden_neurons": list(args.hidden_neurons),
                "seeds": args.seeds,
                "first_seed": args.first_seed,
                "max_episodes": args.max_episodes,
                "probes": {p: asdict(PROBES[p]) for p in args.probes},
            }
        )
        base["summary"] = summarize(base["runs"])
        doc = base
    else:
        doc = {
            "meta": {
                "when": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {args.jobs} jobs",
                "wall_s": time.monotonic() - start,
                "seeds": args.seeds,
                "first_seed": args.first_seed,
                "test_episodes": args.test_episodes,
                "probes": {p: asdict(PROBES[p]) for p in args.probes},
                "hidden_neurons": list(args.hidden_neurons),
            },
            "summary": summarize(runs),
            "reference": reference(out / "results.json"),
            "runs": runs,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "ceiling.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "ceiling.md").write_text(render(doc))
    for s in doc["summary"]:
        print(
            f"[ceiling] {s['env_id']} H={s['hidden_neurons']} {s['probe']} "
            f"{s['training_episodes']} episodes: "
            f"test mean {s['test_mean']:.1f} ({s['test_min']:.1f} … {s['test_max']:.1f})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
