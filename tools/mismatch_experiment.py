#!/usr/bin/env python3
"""Chip-in-the-loop experiment (in-process, same core as the ROS graph): does training on an
emulated analog device help, what happens to ideally trained parameters on such a device, and
does a network trained on one chip carry to the next chip?

For each seed, three trainings of the same budget:
  ideal      on the ideal network;
  one chip   every episode on the device (`device_seed`, the chip of --device);
  per-episode chips  every episode on a new chip (mismatch_per_episode: the mismatch drawn from
             the episode's seed), i.e. chip randomisation;
each evaluated on the 100 test seeds: ideal network, the training chip, and chips none of them
trained on (--test-chips, other device_seeds).

    .venv/bin/python tools/mismatch_experiment.py [--seeds 0,1,2] [--episodes 400]
        [--device '{"weight_bits": 6, "mismatch_std": 0.2, "membrane_noise_std": 0.05,
                    "device_seed": 1}'] [--test-chips 2,3,4,5,6] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from multiprocessing import get_context

import numpy as np

from snn_mh_core.config import TrainConfig
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.inprocess import train_inprocess
from snn_mh_core.lif import DeviceModel
from snn_mh_core.seeds import seeds_for_test

DEFAULT_DEVICE = {
    "weight_bits": 6,
    "mismatch_std": 0.2,
    "membrane_noise_std": 0.05,
    "device_seed": 1,
}
DEFAULT_TEST_CHIPS = (2, 3, 4, 5, 6)


@dataclass
class _Job:
    theta: np.ndarray
    seed: int


def test_mean(env_id: str, theta, device: DeviceModel | None, n: int = 100) -> float:
    """Mean return of theta over the n test seeds on `device` (None: the ideal network)."""
    seeds = seeds_for_test(n)
    evaluator = BatchEvaluator(env_id, n, device=device)
    returns: dict[int, float] = {}
    try:
        evaluator.run(
            [_Job(np.asarray(theta), s) for s in seeds],
            lambda job, ret, _steps: returns.__setitem__(job.seed, ret),
        )
    finally:
        evaluator.close()
    return float(np.mean([returns[s] for s in seeds]))


def seed_row(env_id: str, seed: int, episodes: int, chip: DeviceModel, test_chips) -> dict:
    """One seed: the three trainings and their test means on every chip."""
    cfg = TrainConfig(episodes=episodes)
    per_episode = replace(chip, mismatch_per_episode=True)
    unseen = [replace(chip, device_seed=d) for d in test_chips]
    row: dict = {"seed": seed}
    for name, device in (("ideal", None), ("one_chip", chip), ("per_episode_chips", per_episode)):
        chains = train_inprocess(env_id, seed, cfg, device=device, batch_size=100)
        theta = chains.chosen_best()[1]
        on_unseen = [test_mean(env_id, theta, d) for d in unseen]
        row[name] = {
            "plant_episodes": chains.episodes_run + chains.validation_run,
            "validated": chains.plant_episodes_to_solve is not None,
            "test_ideal": test_mean(env_id, theta, None),
            "test_training_chip": test_mean(env_id, theta, chip),
            "test_unseen_chips": on_unseen,
            "test_unseen_mean": float(np.mean(on_unseen)),
        }
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=TrainConfig().episodes)
    ap.add_argument("--device", default=json.dumps(DEFAULT_DEVICE))
    ap.add_argument(
        "--test-chips",
        default=",".join(map(str, DEFAULT_TEST_CHIPS)),
        help="device_seeds of the chips no training saw",
    )
    ap.add_argument("--jobs", type=int, default=1, help="seeds trained at once (processes)")
    args = ap.parse_args(argv)
    chip = DeviceModel(**json.loads(args.device))
    test_chips = [int(d) for d in args.test_chips.split(",")]
    if chip.device_seed in test_chips:
        ap.error(f"--test-chips must not contain the training chip {chip.device_seed}")
    seeds = [int(s) for s in args.seeds.split(",")]
    work = [(args.env, s, args.episodes, chip, test_chips) for s in seeds]
    with get_context("fork").Pool(max(1, args.jobs)) as pool:
        rows = pool.starmap(seed_row, work)
    for row in rows:
        print(json.dumps(row), flush=True)
    print(
        json.dumps(
            {"env": args.env, "device": chip.as_dict(), "test_chips": test_chips, "rows": rows},
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
