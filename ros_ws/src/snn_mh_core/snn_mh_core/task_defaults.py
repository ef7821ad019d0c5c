"""Per-task defaults of the policy network: the one table of settings tuned for one env.

rl-baselines3-zoo keeps one tuned hyperparameter table per algorithm and env; this is ours, for
what the sample-efficiency study found to depend on the task.  A task not in the table gets the
generic value.  Every place that builds the policy network for a task without being given a
value reads it here: the snn_policy node (`input_scale` 0, from the env its plant/info names),
the in-process training, BatchEvaluator (make evaluate, the bag tools, the studies).  What a run
used is written to its run folder (best_params.json `settings`), and a deployed network takes
it from there, never from this table.

input_scale  s in  J = W_in (s ⊙ obs) + ...: the observation's gain into the LIF inputs, one
             number for every input or one per input.  Chosen on the tuning seeds (100-159,
             never the study's) by the number of plant episodes to a validated controller:
             CartPole-v1 [x, ẋ, θ, θ̇]: every input halved.
             Acrobot-v1 [cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2]: the angular velocities (up to
             4π and 9π rad/s) count 4× the four bounded cos/sin terms; scaling every input
             alike was no better than 1, and only the velocities down was far worse.
             docs/results.md's `ablation_input_scale_1` (the generic 1 on every input) is the
             evidence on the study's own seeds.
"""

from __future__ import annotations

import math

from snn_mh_core.params import AUTO_REAL, is_auto

GENERIC_INPUT_SCALE = 1.0

INPUT_SCALE: dict[str, float | tuple[float, ...]] = {
    "CartPole-v1": 0.5,
    "Acrobot-v1": (0.5, 0.5, 0.5, 0.5, 2.0, 2.0),
}

AUTO = AUTO_REAL  # an input_scale of nan asks for the task's value from this table


def input_scale_for(env_id: str) -> float | tuple[float, ...]:
    """The default input_scale of `env_id` (GENERIC_INPUT_SCALE for a task not in the table)."""
    return INPUT_SCALE.get(env_id, GENERIC_INPUT_SCALE)


def resolve_input_scale(value, env_id: str):
    """`value` as given (a number > 0, or a per-input sequence), or the task's default when it
    is None or AUTO (nan)."""
    if value is None or (isinstance(value, float) and is_auto(value)):
        return input_scale_for(env_id)
    return value


def check_input_scale(value: float) -> bool:
    """The constraint of an input_scale parameter: AUTO (nan) or a finite number > 0."""
    return is_auto(value) or 0.0 < value < math.inf
