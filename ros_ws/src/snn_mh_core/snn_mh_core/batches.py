"""The batch factory: which batch of episode slots runs an env id (the numpy CartPole /
Acrobot, Gymnasium's envs, or CartPole-v1 on a randomised rig).

Plain numpy + Gymnasium, no ROS.  Used by the evaluator (snn_mh_core.evaluator), gym_bridge
and the study; it sits above both episode_runner and randomization, which know nothing of it.
"""

from __future__ import annotations

from snn_mh_core.episode_runner import (
    VECTORISED_FROM,
    AcrobotBatch,
    CartPoleBatch,
    EnvSpecError,
    GymBatch,
    make_env,
)
from snn_mh_core.randomization import RandomizedCartPoleBatch

RANDOMIZABLE_ENVS = ("CartPole-v1",)
MAX_EPISODE_STEPS = 10**7  # a step limit a plant takes at most (the rig's own bound)


def require_randomizable(env_id: str) -> None:
    """EnvSpecError unless domain randomisation (snn_mh_core.randomization) covers env_id."""
    if env_id not in RANDOMIZABLE_ENVS:
        raise EnvSpecError(
            f"randomization is defined for {', '.join(RANDOMIZABLE_ENVS)} only, not {env_id}"
        )


def make_batch(
    env_id: str,
    batch_size: int,
    vectorised: bool | None = None,
    randomization=None,
    spec: str | None = None,
    max_episode_steps: int | None = None,
):
    """A batch of `batch_size` episode slots: the numpy CartPole / Acrobot for those ids (from
    VECTORISED_FROM slots on, unless `vectorised` says otherwise), else Gymnasium envs.
    Both give the same numbers bit for bit.  With a `randomization`
    (snn_mh_core.randomization.Randomization): CartPole-v1 on a rig drawn per episode; `spec`,
    the string it was parsed from, goes into info `details.randomization.randomize`.
    `max_episode_steps`: the step limit instead of the env's own (None), e.g. a hold's."""
    if max_episode_steps is not None and not 1 <= int(max_episode_steps) <= MAX_EPISODE_STEPS:
        raise ValueError(
            f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps}"
        )
    limit = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    if randomization is not None:
        require_randomizable(env_id)
        return RandomizedCartPoleBatch(batch_size, randomization, spec=spec, **limit)
    if vectorised is None:
        vectorised = batch_size >= VECTORISED_FROM
    numpy_batch = {"CartPole-v1": CartPoleBatch, "Acrobot-v1": AcrobotBatch}.get(env_id)
    if vectorised and numpy_batch is not None:
        make_env(env_id).close()  # same validation as every other id
        return numpy_batch(batch_size, **limit)
    return GymBatch(env_id, batch_size, max_episode_steps)
