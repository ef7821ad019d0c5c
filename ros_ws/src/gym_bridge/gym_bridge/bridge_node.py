"""gym_bridge node: a Gymnasium environment as a plant of the MH-SNN training graph.

Runs the episodes the sampler requests, in request order, batch_size (default 1) at a time in
lockstep: resets each env with its requested seed, publishes the states of every running
episode in one message, waits for the actions that answer exactly those (episode, attempt,
step), applies them, and publishes each episode's result when it ends.  Everything the
contract asks of a plant -- topics, request queue, action rule, re-sends, aborts, results,
counters -- is snn_mh_contract.plant.LockstepPlant; this node only makes the envs
(snn_mh_core.batches.make_batch: CartPole-v1 and Acrobot-v1 as numpy batches, any other
id as Gymnasium envs, the same numbers either way; with `randomize`, CartPole-v1 on a rig drawn
per episode: snn_mh_core.randomization) and reads its parameters.

    sub  mh/episode_request  (CONTROL_QOS)   queue an episode
    sub  policy/action       (STEP_QOS)      the action for the awaited state
    pub  plant/info          (LATCHED_QOS)   sizes, limits, solve threshold
    pub  plant/state         (STEP_QOS)      [episode_id, attempt, step, obs...]
    pub  mh/episode_result   (CONTROL_QOS)   return and steps, or status "aborted"
"""

from __future__ import annotations

from gym_bridge.settings import PARAMETERS, BridgeSettings
from snn_mh_contract import contract as c
from snn_mh_contract.node_support import ConfigError, declare_table, run_node
from snn_mh_contract.plant import LockstepPlant
from snn_mh_core.batches import make_batch
from snn_mh_core.episode_runner import EnvSpecError
from snn_mh_core.params import from_flat
from snn_mh_core.randomization import parse_randomize


class GymBridge(LockstepPlant):
    def __init__(self):
        super().__init__("gym_bridge")
        try:
            settings = from_flat(BridgeSettings, declare_table(self, PARAMETERS))
            randomization = parse_randomize(settings.randomize)
            envs = make_batch(
                settings.env_id,
                settings.batch_size,
                randomization=randomization,
                spec=settings.randomize,
                max_episode_steps=settings.max_episode_steps or None,
            )
        except (ValueError, EnvSpecError) as exc:
            raise ConfigError(str(exc)) from exc
        info = c.PlantInfo(plant="gym_bridge", batch_size=settings.batch_size, **envs.info)
        self.open_lockstep(envs, info, settings.lockstep, f"gym_bridge:{settings.env_id}")
        self.get_logger().info(
            f"plant {info.env_id}: obs_dim={info.obs_dim} n_actions={info.n_actions} "
            f"threshold={info.reward_threshold} batch_size={info.batch_size} "
            f"control_period_s={info.control_period_s}"
            + (f" randomize={settings.randomize}" if randomization is not None else "")
        )


def main(args=None):
    raise SystemExit(run_node(GymBridge, args, lean=True))


if __name__ == "__main__":
    main()
