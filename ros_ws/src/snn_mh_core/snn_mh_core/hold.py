"""Hold: how long a controller keeps a cart-pole up when no episode limit stops it (issue #33).

Plain numpy (no ROS).  A 500-step episode says whether a controller balances for 10 s; a plant
runs for as long as it runs.  A *hold* is N episodes whose limit is lifted to H steps
(H = hold_s / T, T the control period; `make evaluate HOLD_S=`, `make rig-study`, the
in-process command below), or one unbroken run of a robot (`make deploy`).  Its figures:

    falls          episodes (or balances) that ended by termination: the pole fell or the
                   cart reached the end of the track, before H
    time to fall   of each fall, steps x T from the start of its episode (its balance)
    plant time     P = sum of every episode's steps x T (the time the plant was up)
    MTBF           mean time between falls = P / falls; with no fall it is unknown, only
                   longer than P (`mtbf_s` null, `mtbf_more_than_s` = P)
    held           episodes that reached H (no fall); `all_held`: every one did

An episode that terminates on its H-th step is a fall (Gymnasium's rule: termination wins over
truncation).  The figure of one run is `hold_figure` (episodes) or `balance_figure` (a
robot's balances); `run_hold` measures one on any numpy batch of the core's interface
(CartPole-v1, randomised CartPole-v1, the rig emulator's model in lockstep).

    python -m snn_mh_core.hold RUN [--hold-s 600] [--episodes 10] [--randomize SPEC]
        the in-process plant (CartPole-v1, randomised with SPEC), on the test seeds; prints the
        figure and writes RUN/hold.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

HOLD_FILE = "hold.json"
MTBF_RULE = "plant time / falls (no fall: unknown, longer than the plant time)"


def hold_steps_of(hold_s: float, control_period_s: float) -> int:
    """H: the whole number of control periods in hold_s (at least 1)."""
    if not (hold_s > 0 and math.isfinite(hold_s)):
        raise ValueError(f"hold_s must be > 0 and finite, got {hold_s!r}")
    if not (control_period_s and control_period_s > 0):
        raise ValueError("a hold needs the plant's control period")
    return max(1, int(round(hold_s / control_period_s)))


def hold_problem(hold_s: float, max_episode_steps, control_period_s) -> str | None:
    """Why a plant announcing (max_episode_steps, control_period_s) cannot run a hold of hold_s
    (0: no hold), or None: its episodes must end at hold_s / control_period_s steps."""
    if not hold_s:
        return None
    if not control_period_s:
        return f"a hold of {hold_s:g} s needs a plant that announces control_period_s"
    steps = hold_steps_of(hold_s, control_period_s)
    if max_episode_steps != steps:
        return (
            f"a hold of {hold_s:g} s is {steps} steps of {control_period_s:g} s, but the "
            f"plant's episodes end at {max_episode_steps} steps: start it with "
            f"max_episode_steps:={steps}"
        )
    return None


def _mtbf(plant_time_s: float, falls: int) -> dict:
    return {
        "mtbf_s": plant_time_s / falls if falls else None,
        "mtbf_more_than_s": None if falls else plant_time_s,
        "mtbf_rule": MTBF_RULE,
    }


def hold_figure(steps, terminated, hold_steps: int, control_period_s: float) -> dict:
    """The figures of N hold episodes: `steps` of each, `terminated` (a fall) of each."""
    steps = np.asarray(steps, dtype=np.int64)
    fell = np.asarray(terminated, dtype=bool) | (steps < hold_steps)
    period = float(control_period_s)
    plant_time = float(steps.sum()) * period
    fall_times = [float(s) * period for s in steps[fell]]
    return {
        "hold_s": hold_steps * period,
        "hold_steps": int(hold_steps),
        "control_period_s": period,
        "episodes": int(steps.size),
        "falls": int(fell.sum()),
        "held": int((~fell).sum()),
        "all_held": bool(steps.size and not fell.any()),
        "fall_times_s": fall_times,
        "first_fall_s": min(fall_times) if fall_times else None,
        "steps": steps.tolist(),
        "plant_time_s": plant_time,
        **_mtbf(plant_time, int(fell.sum())),
    }


def balance_figure(balances_s, balance_at_stop_s: float, uptime_s: float) -> dict:
    """The figures of one unbroken run of a robot: each balance a fall ended (s), the one
    running at the stop (s, not a fall) and the plant time up (s)."""
    falls = [float(b) for b in balances_s]
    return {
        "falls": len(falls),
        "fall_times_s": falls,
        "balance_at_stop_s": float(balance_at_stop_s),
        "plant_time_s": float(uptime_s),
        **_mtbf(float(uptime_s), len(falls)),
    }


def describe(figure: dict) -> str:
    """One line: falls, MTBF, over how much plant time."""
    up = figure["plant_time_s"]
    if figure["falls"]:
        mtbf = f"MTBF {duration(figure['mtbf_s'])}"
    else:
        mtbf = f"MTBF > {duration(up)} (no fall)"
    episodes = (
        f"hold of {figure['episodes']} episodes of {duration(figure['hold_s'])}: "
        if "episodes" in figure
        else ""
    )
    return f"{episodes}{figure['falls']} falls in {duration(up)} of plant time, {mtbf}"


def duration(seconds: float) -> str:
    """A plant time as the hold figures print it: seconds below 2 min, else minutes."""
    if seconds >= 120:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


@dataclass
class _Job:
    theta: np.ndarray
    seed: int


def episode_ends(theta, envs, seeds, evaluator=None) -> dict[int, tuple[int, bool]]:
    """Run one episode per seed on `envs` (a numpy batch) with the network theta:
    {seed: (steps, terminated)}.  `evaluator`: a BatchEvaluator over `envs` (default: one with
    the task's policy settings)."""
    from snn_mh_core.evaluator import BatchEvaluator

    own = evaluator is None
    if own:
        size = len(envs.runners) if hasattr(envs, "runners") else len(envs.seeds)  # Gym / numpy
        evaluator = BatchEvaluator(envs.info["env_id"], size, envs=envs)
    ends: dict[int, tuple[int, bool]] = {}
    try:
        evaluator.run(
            [_Job(np.asarray(theta, dtype=float), int(s)) for s in seeds],
            lambda job, ret, steps: ends.__setitem__(
                job.seed, (steps, bool(evaluator.outcome.terminated))
            ),
        )
    finally:
        if own:
            evaluator.close()
    return ends


def run_hold(theta, envs, seeds, evaluator=None) -> dict:
    """The hold_figure of one episode per seed on `envs`, whose max_episode_steps is the
    hold's H (episode_ends)."""
    ends = episode_ends(theta, envs, seeds, evaluator)
    steps = [ends[int(s)][0] for s in seeds]
    terminated = [ends[int(s)][1] for s in seeds]
    return hold_figure(steps, terminated, envs.max_episode_steps, envs.info["control_period_s"])


# -- command line: a run's controller on the in-process plant --------------------------------
def main(argv=None) -> int:
    from snn_mh_core import best_params
    from snn_mh_core.batches import make_batch, require_randomizable
    from snn_mh_core.evaluator import BatchEvaluator
    from snn_mh_core.randomization import parse_randomize
    from snn_mh_core.seeds import seeds_for_test

    ap = argparse.ArgumentParser(description="hold figures of a run's controller, in-process")
    ap.add_argument("run", help="run folder or its best_params.json")
    ap.add_argument("--hold-s", type=float, default=600.0, help="plant time per episode [s]")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--randomize", default="", metavar="SPEC", help="docs/randomization.md")
    args = ap.parse_args(argv)
    try:
        path = best_params.resolve(args.run)
        net = best_params.load_best_params(path)
        if args.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        randomization = parse_randomize(args.randomize)
        if randomization is not None:
            require_randomizable(net.env_id)
        probe = make_batch(net.env_id, 1, randomization=randomization)
        hold = hold_steps_of(args.hold_s, probe.info["control_period_s"])
        envs = make_batch(
            net.env_id,
            args.episodes,
            randomization=randomization,
            spec=args.randomize,
            max_episode_steps=hold,
        )
    except (ValueError, best_params.BestParamsError) as exc:
        print(f"configuration error: {exc}", file=sys.stderr)
        return 2
    evaluator = BatchEvaluator(
        net.env_id,
        args.episodes,
        net.sim_steps,
        net.input_scale,
        net.device,
        envs=envs,
        hidden_neurons=net.shape.hidden_neurons,  # the file's network, hidden layer and all
        hidden_skip=net.shape.hidden_skip,
    )
    try:
        figure = run_hold(net.theta_array, envs, seeds_for_test(args.episodes), evaluator)
    finally:
        evaluator.close()
    figure["plant"] = {"env_id": net.env_id, "randomize": args.randomize, "transport": "inprocess"}
    figure["seeds"] = "test seeds 4.1e9 + i"
    out = os.path.join(os.path.dirname(os.path.abspath(path)), HOLD_FILE)
    with open(out, "w") as fh:
        json.dump(figure, fh, indent=1)
    print(
        f"[hold] {net.env_id}{' randomize=' + args.randomize if args.randomize else ''}: "
        f"{describe(figure)}; wrote {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
