"""The same training with no ROS at all: ChainSet jobs run directly on the episode runners.

Same core as the three-node graph (mh_sampler.training, snn_policy.lif,
gym_bridge.episode_runner), so the same seed and config give the same chain as over ROS with
the lockstep gym_bridge, for any batch size: up to `batch_size` episodes of a generation
run at once (one vectorised LIF call per step for all of them, one env each), and a slot
whose episode ends takes the next job at once.  This is the speed limit the ROS graph is
measured against, and a fast path for users who only want the algorithm.

    train_inprocess --env CartPole-v1 --seed 0 --out runs/x [--batch-size 64] [name:=value ...]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque

import numpy as np

from gym_bridge.episode_runner import EnvSpecError, env_info, make_batch, make_env
from mh_sampler.training import ChainSet, EpisodeJob, TrainConfig
from snn_mh_contract.contract import PlantInfo
from snn_policy.lif import DeviceModel, LifPool, LifShape, policy_settings


class BatchEvaluator:
    """Runs episode jobs `batch_size` at a time: B env slots and one LifPool, stepped together."""

    def __init__(self, env_id: str, batch_size: int = 1, sim_steps: int = 8, input_scale: float = 1.0,
                 device: DeviceModel | None = None):
        self.envs = make_batch(env_id, batch_size)
        self.batch_size = batch_size
        self.info = self.envs.info
        self.shape = LifShape(self.info["obs_dim"], self.info["n_actions"])
        self.pool = LifPool(self.shape, batch_size, sim_steps=sim_steps, input_scale=input_scale, device=device)
        self.steps = 0

    def run(self, jobs, on_result) -> None:
        """Run every job; on_result(job, episode_return, steps) as each episode ends."""
        todo = deque(jobs)
        active: dict[int, EpisodeJob] = {}            # slot -> job
        obs = np.zeros((self.batch_size, self.shape.obs_dim))
        while todo or active:
            for slot in range(self.batch_size):       # a slot whose episode ended takes the next job
                if slot not in active and todo:
                    job = active[slot] = todo.popleft()
                    self.pool.load(slot, job.theta, noise_seed=job.seed)
                    obs[slot] = self.envs.begin(slot, job.seed)
            slots = np.array(sorted(active), dtype=np.intp)
            actions = self.pool.step(slots, obs[slots])
            obs[slots], done = self.envs.step(slots, actions)
            self.steps += slots.size
            for slot in slots[done].tolist():
                out = self.envs.outcome(slot)
                on_result(active.pop(slot), out.episode_return, out.steps)

    def close(self):
        self.envs.close()


def train_inprocess(env_id: str, seed: int, config: TrainConfig, sim_steps: int = 8,
                    input_scale: float = 1.0, device: DeviceModel | None = None,
                    batch_size: int = 1) -> ChainSet:
    evaluator = BatchEvaluator(env_id, batch_size, sim_steps, input_scale, device)
    try:
        trainer = ChainSet(config, evaluator.shape.n_params, seed, evaluator.info["reward_threshold"])
        while not trainer.done:
            evaluator.run(trainer.next_jobs(), lambda job, ret, steps: trainer.record_result(job.episode_id, ret, steps))
        trainer.env_steps = evaluator.steps
        return trainer
    finally:
        evaluator.close()


# -- command line: the same run folder as the ROS graph writes ------------------------------
def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def default_sampler_params() -> dict:
    """mh_sampler's installed parameter file (what `make train` gives the node), if found."""
    import os

    import yaml
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        path = os.path.join(prefix, "share", "mh_sampler", "config", "mh_sampler.yaml")
        if prefix and os.path.isfile(path):
            with open(path) as fh:
                nodes = yaml.safe_load(fh)        # keyed "/**/mh_sampler" (any namespace)
                return dict(next(v for k, v in nodes.items() if k.split("/")[-1] == "mh_sampler")["ros__parameters"])
    return {}


def main(argv=None) -> int:
    from mh_sampler.run_folder import best_params, summarize, write_run_folder

    ap = argparse.ArgumentParser(description="MH-SNN training in one process, no ROS (TRANSPORT=inprocess)")
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=None, help="training budget (default: the parameter file's)")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--batch-size", type=int, default=1, help="episodes evaluated at once")
    ap.add_argument("--sim-steps", type=int, default=8)
    ap.add_argument("--input-scale", type=float, default=1.0)
    ap.add_argument("params", nargs="*", metavar="NAME:=VALUE", help="mh_sampler parameters")
    args = ap.parse_args(argv)
    params = default_sampler_params()
    params.update({"seed": args.seed, "output_dir": args.out})
    if args.episodes is not None:
        params["episodes"] = args.episodes
    for item in args.params:
        name, sep, value = item.partition(":=")
        if not sep:
            ap.error(f"parameter {item!r} is not NAME:=VALUE")
        params[name] = _value(value)
    try:
        if args.batch_size < 1:
            raise ValueError("--batch-size must be >= 1")
        env = make_env(args.env)                     # validates the id, as the bridge does
        info = PlantInfo(plant="inprocess", **env_info(env, args.env)).__dict__
        env.close()
        shift = params.get("reward_shift", float("nan"))
        if isinstance(shift, str) or (isinstance(shift, float) and math.isnan(shift)):
            params["reward_shift"] = float((info["max_episode_steps"] or 0) + 1) \
                if params.get("acceptance") == "shifted" else 0.0
        config = TrainConfig.from_flat(params)
    except (EnvSpecError, ValueError, TypeError) as exc:
        print(f"configuration error: {exc}", file=sys.stderr)
        return 2
    shape = LifShape(info["obs_dim"], info["n_actions"])
    layout = shape.layout()
    layout["settings"] = policy_settings(args.sim_steps, args.input_scale, DeviceModel())
    started = time.monotonic()
    trainer = train_inprocess(args.env, args.seed, config, args.sim_steps, args.input_scale,
                              batch_size=args.batch_size)
    wall = time.monotonic() - started
    run_config = {**params, "batch_size": args.batch_size, "policy_settings": layout["settings"], "plant": info}
    summary = summarize(trainer, info, layout, run_config, wall_time_s=wall, transport="inprocess",
                        counters={"env_steps": trainer.env_steps})
    write_run_folder(args.out, summary, trainer, best_params(trainer, info, layout))
    print(f"[train] {summary['env_id']} in-process (batch {args.batch_size}), seed {args.seed}: "
          f"{summary['episodes']} episodes, acceptance {summary['acceptance_rate']:.2f}, held-out mean "
          f"{summary['eval_mean_return']:.1f} (solved={summary['solved']}, episodes_to_solve="
          f"{summary['episodes_to_solve']}), {wall:.1f} s, {trainer.env_steps / wall:,.0f} env steps/s")
    print(f"[train] run folder: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
