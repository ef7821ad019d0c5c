"""Sample-efficiency study (issue #6, protocol of "Honest plant budget"): every method on the
same SNN, seeds and plant budget, measured by the protocol `make train` runs (three seed streams,
training + validation episodes counted, the sequential validation check, an untouched test),
written to docs/results.md, docs/results.json and docs/img/study_*.png.

    .venv-study/bin/python tools/study.py --out docs [--seeds 20] [--dqn-seeds 5]
        [--envs CartPole-v1 Acrobot-v1] [--methods mh_paper mh_default ...] [--budget N]
        [--test-episodes 1000] [--jobs N] [--add]

--add runs only the given methods and adds their rows to <out>/results.json (and results.md)
beside the rows already there, on the seeds, budgets and test of that file's run; the header
says which rows came later, by which command.  The plots stay those of the full run.

`make study` creates .venv-study (torch CPU, stable-baselines3, cma) and runs this.  Every
number in the outputs comes from the run that wrote them.  The study is four modules:

    study_methods.py    the protocol and the methods (engines, MH through make train's
                        ChainSet, random search, hill climber, CMA-ES, DQN)
    study_catalogue.py  the methods compared, their labels and configs, the project default
    study_run.py        running every (env, method) on the seeds, in worker processes
    study_report.py     statistics over the seeds, verdicts, results.md, plots, results.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

import study_methods as sm  # noqa: E402
from study_catalogue import DEFAULT_METHODS, METHODS  # noqa: E402
from study_report import plot_path, render_markdown  # noqa: E402
from study_run import AddError, add_rows, run_study  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs", help="folder for results.md, results.json, img/")
    ap.add_argument(
        "--render-only",
        action="store_true",
        help="rewrite results.md from the folder's results.json (no runs)",
    )
    ap.add_argument(
        "--seeds", type=int, default=None, help="training seeds per SNN method (default 20)"
    )
    ap.add_argument(
        "--first-seed",
        type=int,
        default=None,
        help="first training seed (default 0: the study's; tuning seeds are 100..)",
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
        default=None,
        help=f"test episodes of each run's returned parameters (read by no decision; default "
        f"{sm.TEST_EPISODES})",
    )
    ap.add_argument(
        "--add",
        action="store_true",
        help="run only --methods and add their rows to <out>/results.json and results.md, on "
        "that file's seeds, budgets and test",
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
    if args.add:
        try:
            add_rows(
                Path(args.out),
                args.envs,
                args.methods,
                jobs=args.jobs,
                seeds=args.seeds,
                first_seed=args.first_seed,
                test_episodes=args.test_episodes,
                budget=args.budget,
            )
        except AddError as exc:
            print(f"study: --add: {exc}", file=sys.stderr)
            return 2
        print(f"[study] added {', '.join(args.methods)} to {Path(args.out) / 'results.md'}")
        return 0
    args.seeds = 20 if args.seeds is None else args.seeds
    args.first_seed = args.first_seed or 0
    args.test_episodes = sm.TEST_EPISODES if args.test_episodes is None else args.test_episodes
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
