"""The same training with no ROS at all: Trainer jobs run directly on the episode runner.

Same core as the three-node graph (mh_sampler.training, snn_policy.lif,
gym_bridge.episode_runner), so the same seed and config give the same chain as over ROS with
the lockstep gym_bridge.  Used as the reference in tests.
"""
from __future__ import annotations

from gym_bridge.episode_runner import EpisodeRunner, run_episode
from mh_sampler.training import TrainConfig, Trainer
from snn_policy.lif import DeviceModel, LifNetwork, LifShape


def train_inprocess(env_id: str, seed: int, config: TrainConfig, sim_steps: int = 8,
                    input_scale: float = 1.0, device: DeviceModel | None = None) -> Trainer:
    runner = EpisodeRunner(env_id)
    try:
        shape = LifShape(runner.info["obs_dim"], runner.info["n_actions"])
        trainer = Trainer(config, shape.n_params, seed, runner.info["reward_threshold"])
        while not trainer.done:
            for job in trainer.next_jobs():
                net = LifNetwork(shape, job.theta, sim_steps=sim_steps, input_scale=input_scale,
                                 device=device, noise_seed=job.seed)
                out = run_episode(runner, lambda obs: int(net.step(obs[None, :])[0][0]), job.seed)
                trainer.record_result(job.episode_id, out.episode_return, out.steps)
        return trainer
    finally:
        runner.close()
