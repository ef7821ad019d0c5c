#!/usr/bin/env python3
"""Train the same seeds through gym_bridge (lockstep) and the real-time rig emulator, and
print a markdown table of the results (the README's comparison).

    .venv/bin/python tools/compare_plants.py --seeds 0 1 2 --time-scale 1 --out runs/compare

Each run is tools/train_graph.py with the defaults of `make train` (recording off, so the
two plants are compared on training alone).  The test runs on the plant the policy was
trained on; the table also re-scores each emulator-trained policy on the Gymnasium test
seeds and each bridge-trained policy on the rig (in-process, B = 1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

import numpy as np  # noqa: E402

from rig_emulator.cartpole_rig import CartPoleRig, RigConfig  # noqa: E402
from snn_mh_bag.report import reeval  # noqa: E402
from snn_mh_core.best_params import in_run, load_best_params  # noqa: E402
from snn_mh_core.config import TrainConfig  # noqa: E402
from snn_mh_core.lif import LifNetwork  # noqa: E402
from snn_mh_core.seeds import seeds_for_test  # noqa: E402
from snn_mh_launch import graph  # noqa: E402


def train(plant: str, seed: int, out: Path, time_scale: float, episodes: int, tests: int) -> dict:
    cmd = [
        str(graph.resolve_executable("snn_mh_launch", "train", os.environ)),
        "--plant",
        plant,
        "--seed",
        str(seed),
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--record",
        "0",
        "--sampler-param",
        f"test_episodes:={tests}",
    ]
    if plant == "emulator":
        cmd += ["--plant-param", f"time_scale:={time_scale}"]
    subprocess.run(cmd, check=True)
    return json.loads((out / "summary.json").read_text())


def network(run: Path) -> LifNetwork:
    net = load_best_params(in_run(run))
    return LifNetwork(net.shape, net.theta_array, net.sim_steps, net.input_scale, net.device)


def on_gymnasium(run: Path, n: int) -> float:
    return reeval(in_run(run), seeds_for_test(n), env_id="CartPole-v1")["mean"]


def on_rig(run: Path, n: int, seed: int = 12345) -> float:
    """The rig at its defaults with every action on time (actions arrive 1 ms into the period)."""
    rig = CartPoleRig(RigConfig(), rng=np.random.default_rng(seed))
    returns = []
    for _ in range(n):
        net, obs, total = network(run), rig.reset(), 0.0
        while True:
            rig.command(0, int(net.step(obs)[0][0]), arrival_s=0.001)
            out = rig.advance()
            obs, total = out.obs, total + float(out.reward[0])
            if out.terminated[0] or out.truncated[0]:
                break
        returns.append(total)
    return float(np.mean(returns))


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--time-scale", type=float, default=1.0, help="the emulator's time_scale")
    ap.add_argument("--episodes", type=int, default=TrainConfig().episodes)
    ap.add_argument("--test-episodes", type=int, default=100, help="test episodes of each run")
    ap.add_argument("--heldout", type=int, dest="old_heldout", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="runs/compare-plants")
    args = ap.parse_args()
    if args.old_heldout is not None:
        print("compare_plants: --heldout is deprecated: use --test-episodes", file=sys.stderr)
        args.test_episodes = args.old_heldout
    out = Path(args.out).resolve()
    rows = []
    for seed in args.seeds:
        for plant in ("gym", "emulator"):
            run = out / f"{plant}-seed{seed}"
            s = train(plant, seed, run, args.time_scale, args.episodes, args.test_episodes)
            n = args.test_episodes
            other = on_rig(run, n) if plant == "gym" else on_gymnasium(run, n)
            rows.append(
                {
                    "plant": s["plant"],
                    "seed": seed,
                    "episodes_to_solve": s["training_episodes_to_solve"],
                    "episodes": s["episodes"],
                    "test_mean": s["test_mean_return"],
                    "test_std": s["test_std_return"],
                    "other_plant_mean": other,
                    "deadline_misses": s["counters"].get("plant_deadline_misses", 0),
                    "wall_time_s": s["wall_time_s"],
                }
            )
    (out / "comparison.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(
        "\n| plant | seed | episodes to solve | test mean ± std (own plant) | "
        "on the other plant | deadline misses | wall time |\n|---|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['plant']} | {r['seed']} | {r['episodes_to_solve'] or '— (not solved)'} | "
            f"{r['test_mean']:.1f} ± {r['test_std']:.1f} | {r['other_plant_mean']:.1f} | "
            f"{r['deadline_misses'] if r['plant'] != 'gym_bridge' else '—'} | "
            f"{r['wall_time_s']:.0f} s |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
