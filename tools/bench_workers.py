#!/usr/bin/env python3
"""`make bench-workers`: training throughput with 1, 2 and 4 policy + plant worker pairs.

Each run is `tools/train_graph.py --workers N` (the sampler with workers:=auto, pairs in
/w0 .. /w<N-1>, all on this machine, loopback only) on the same fixed work: CartPole-v1,
seed 0, `--chains` chains so every worker can be kept busy, no early stop, no bag.  The run
folders are identical in content whatever N is (the chain does not depend on who ran which
episode), so the figures compare the same work: env steps/s (summary counters env_steps over
wall_time_s) and how the episodes spread over the workers.

Writes <out>/workers.json (keys `workers.N<n>.env_steps_per_s`, ...) and <out>/workers.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
from snn_mh_launch import graph  # noqa: E402


def run(n_workers: int, args, logs: Path) -> dict:
    out = logs / f"workers-{n_workers}"
    cmd = [
        str(graph.resolve_executable("snn_mh_launch", "train", os.environ)),
        "--seed",
        "0",
        "--episodes",
        str(args.episodes),
        "--out",
        str(out),
        "--domain-id",
        str(graph.pick_domain_id()),
        "--record",
        "0",
        "--workers",
        str(n_workers),
        "--batch",
        str(args.batch),
        "--sampler-param",
        f"chains:={args.chains}",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "test_episodes:=16",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{n_workers} workers: exit {proc.returncode}\n"
            f"{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
        )
    s = json.loads((out / "summary.json").read_text())
    counters = s["counters"]
    share = {k[len("results.") :]: v for k, v in counters.items() if k.startswith("results.")}
    episodes = (out / "episodes.csv").read_bytes()
    return {
        "workers": n_workers,
        "wall_time_s": s["wall_time_s"],
        "process_wall_s": time.perf_counter() - t0,
        "env_steps": counters["env_steps"],
        "env_steps_per_s": counters["env_steps"] / s["wall_time_s"],
        "episodes_per_worker": share,
        "episodes_csv_bytes": len(episodes),
        "episodes_csv": episodes.decode(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--episodes", type=int, default=240)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--batch", type=int, default=1, help="batch_size of every worker's gym_bridge")
    args = ap.parse_args()
    out = Path(args.out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    runs = []
    for n in args.workers:
        print(f"[bench-workers] {n} worker pair(s) ...", flush=True)
        runs.append(run(n, args, logs))
    same = len({r.pop("episodes_csv") for r in runs}) == 1
    base = runs[0]["env_steps_per_s"]
    r = {
        "machine.cpus": os.cpu_count(),
        "machine.date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "config": {"episodes": args.episodes, "chains": args.chains, "batch": args.batch},
        "identical_episode_logs": same,
    }
    for x in runs:
        k = f"workers.N{x['workers']}"
        r.update(
            {
                f"{k}.env_steps_per_s": x["env_steps_per_s"],
                f"{k}.speedup": x["env_steps_per_s"] / base,
                f"{k}.wall_time_s": x["wall_time_s"],
                f"{k}.episodes_per_worker": x["episodes_per_worker"],
            }
        )
    lines = [
        f"Worker scaling ({r['machine.cpus']} CPUs, {r['machine.date']}; CartPole-v1, seed 0, "
        f"{args.episodes} episodes, {args.chains} chains, batch {args.batch}; "
        f"episode logs identical: {same})",
        "",
        "| worker pairs | env steps/s | speed-up | wall time | "
        "episodes (incl. validation and test) per worker |",
        "|---|---|---|---|---|",
    ]
    for x in runs:
        lines.append(
            f"| {x['workers']} | {x['env_steps_per_s']:,.0f} | "
            f"{x['env_steps_per_s'] / base:.2f}× | {x['wall_time_s']:.1f} s | "
            f"{', '.join(f'{k}: {v}' for k, v in sorted(x['episodes_per_worker'].items())) or '—'}"
            " |"
        )
    (out / "workers.json").write_text(json.dumps(r, indent=2) + "\n")
    (out / "workers.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
