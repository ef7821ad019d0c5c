#!/usr/bin/env python3
"""Chip-in-the-loop experiment (in-process, same core as the ROS graph): does training on an
emulated analog device help, and what happens to ideally trained parameters on such a device?

For each seed: (a) train on the ideal network, evaluate on the 100 test seeds on the ideal
network and on the device; (b) train on the device (every episode runs on it), evaluate on it.

    .venv/bin/python tools/mismatch_experiment.py [--seeds 0,1,2] [--episodes 400]
        [--device '{"weight_bits": 6, "mismatch_std": 0.2, "membrane_noise_std": 0.05,
                    "device_seed": 1}']
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from snn_mh_core.config import TrainConfig
from snn_mh_core.episode_runner import EpisodeRunner, run_episode
from snn_mh_core.inprocess import train_inprocess
from snn_mh_core.lif import DeviceModel, LifNetwork, LifShape
from snn_mh_core.seeds import seeds_for_test

REPO = Path(__file__).resolve().parents[1]

DEFAULT_DEVICE = {
    "weight_bits": 6,
    "mismatch_std": 0.2,
    "membrane_noise_std": 0.05,
    "device_seed": 1,
}


def heldout(env_id, theta, device, n=100):
    runner = EpisodeRunner(env_id)
    shape = LifShape(runner.info["obs_dim"], runner.info["n_actions"])
    out = []
    for seed in seeds_for_test(n):
        net = LifNetwork(shape, theta, device=device, noise_seed=seed)
        out.append(
            run_episode(runner, lambda o: int(net.step(o[None, :])[0][0]), seed).episode_return
        )
    return float(np.mean(out))


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--device", default=json.dumps(DEFAULT_DEVICE))
    args = ap.parse_args(argv)
    chip = DeviceModel(**json.loads(args.device))
    cfg = TrainConfig(episodes=args.episodes)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        ideal = train_inprocess(args.env, seed, cfg)
        on_chip = train_inprocess(args.env, seed, cfg, device=chip)
        row = {
            "seed": seed,
            "ideal_trained.episodes_to_solve": ideal.episodes_to_solve,
            "ideal_trained.heldout_ideal": ideal.final_eval["mean"],
            "ideal_trained.heldout_on_device": heldout(args.env, ideal.chosen_best()[1], chip),
            "device_trained.episodes_to_solve": on_chip.episodes_to_solve,
            "device_trained.heldout_on_device": on_chip.final_eval["mean"],
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"env": args.env, "device": chip.as_dict(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
