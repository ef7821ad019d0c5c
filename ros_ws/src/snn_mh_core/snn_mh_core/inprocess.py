"""The same training with no ROS at all: ChainSet jobs run directly on the episode runners.

Same core as the three-node graph (snn_mh_core.chains, snn_mh_core.lif,
snn_mh_core.episode_runner), so the same seed and config give the same chain as over ROS with
the lockstep gym_bridge, for any batch size: up to `batch_size` episodes of a generation
run at once (one vectorised LIF call per step for all of them, one env each), and a slot
whose episode ends takes the next job at once.  This is the speed limit the ROS graph is
measured against, and a fast path for users who only want the algorithm.

    train_inprocess --env CartPole-v1 --seed 0 --out runs/x [--batch-size 64] [--randomize rig]
        [--init RUN] [name:=value ...]

name:=value sets an mh_sampler parameter, or the network's architecture (snn_policy's
hidden_neurons and hidden_skip, snn_mh_core.lif.Architecture).
    python -m snn_mh_core.inprocess ...          (the same, with only this package installed)
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from snn_mh_core.batches import require_randomizable
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig, flat_defaults, resolve_reward_shift
from snn_mh_core.episode_runner import EnvSpecError, env_info, make_env
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.lif import Architecture, DeviceModel, policy_settings
from snn_mh_core.mh import BlockScales
from snn_mh_core.params import from_flat, param_table
from snn_mh_core.randomization import Randomization, parse_randomize
from snn_mh_core.task_defaults import AUTO, check_input_scale, resolve_input_scale
from snn_mh_core.warm_start import WarmStart, WarmStartError, summary_line
from snn_mh_core.warm_start import load as load_warm_start


def train_inprocess(
    env_id: str,
    seed: int,
    config: TrainConfig,
    sim_steps: int = 8,
    input_scale: float | None = None,
    device: DeviceModel | None = None,
    batch_size: int = 1,
    randomization: Randomization | None = None,
    init: WarmStart | None = None,
    hidden_neurons: int = 0,
    hidden_skip: bool = False,
) -> ChainSet:
    """Train on `env_id` (with `randomization`: a rig drawn per episode, CartPole-v1 only;
    with `init`: every chain starts at that warm start's theta, snn_mh_core.warm_start;
    `input_scale` None: the task's, snn_mh_core.task_defaults; `hidden_neurons`,
    `hidden_skip`: the network's hidden layer, 0 = none, and its skip path)."""
    evaluator = BatchEvaluator(
        env_id,
        batch_size,
        sim_steps,
        input_scale,
        device,
        randomization=randomization,
        hidden_neurons=hidden_neurons,
        hidden_skip=hidden_skip,
    )
    try:
        info = evaluator.info
        chains = ChainSet(
            config,
            evaluator.shape.n_params,
            seed,
            info["reward_threshold"],
            info.get("return_bounds"),
            init,
            BlockScales.of(config.mh, evaluator.shape.layout()),
        )
        while not chains.done:
            evaluator.run(
                chains.next_jobs(),
                lambda job, ret, steps: chains.record_result(job.episode_id, ret, steps),
            )
        chains.env_steps = evaluator.steps
        return chains
    finally:
        evaluator.close()


# -- command line: the same run folder as the ROS graph writes ------------------------------
def param_value(text: str):
    """The value of a NAME:=VALUE text as ROS reads it: [a, b] a list of strings, then an int,
    a float, true / false, else the text."""
    if text.startswith("[") and text.endswith("]"):  # a list of strings, as ROS reads [a, b]
        return [item.strip() for item in text[1:-1].split(",") if item.strip()]
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def main(argv=None) -> int:
    from snn_mh_core.run_folder import best_params, budget_line, summarize, write_run_folder

    ap = argparse.ArgumentParser(
        description="MH-SNN training in one process, no ROS (TRANSPORT=inprocess)"
    )
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--episodes", type=int, default=None, help="training budget (default: the parameter file's)"
    )
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--batch-size", type=int, default=1, help="episodes evaluated at once")
    ap.add_argument("--sim-steps", type=int, default=8)
    ap.add_argument(
        "--input-scale",
        type=float,
        default=AUTO,
        help="observation gain into the LIF inputs (nan, the default: the task's, "
        "snn_mh_core.task_defaults; 0, its earlier spelling, is taken too)",
    )
    ap.add_argument(
        "--randomize",
        default="",
        metavar="SPEC",
        help="domain randomisation: rig, rig:force_n=8..12, ... (docs/randomization.md)",
    )
    ap.add_argument(
        "--init",
        default="",
        metavar="RUN",
        help="warm start: every chain starts at that run folder's best theta (docs/model.md)",
    )
    ap.add_argument(
        "params",
        nargs="*",
        metavar="NAME:=VALUE",
        help="mh_sampler parameters, and snn_policy's hidden_neurons and hidden_skip",
    )
    args = ap.parse_args(argv)
    network = {spec.name: spec.default for spec in param_table(Architecture)}
    params = {
        **flat_defaults(),
        "reward_shift": math.nan,
        "seed": args.seed,
        "output_dir": args.out,
        **network,
    }
    if args.episodes is not None:
        params["episodes"] = args.episodes
    for item in args.params:
        name, sep, value = item.partition(":=")
        if not sep:
            ap.error(f"parameter {item!r} is not NAME:=VALUE")
        if name not in params:
            print(
                f"configuration error: unknown parameter {name!r} (known: "
                f"{', '.join(sorted(params))})",
                file=sys.stderr,
            )
            return 2
        params[name] = param_value(value)
    architecture_values = {name: params.pop(name) for name in network}
    try:
        architecture = from_flat(Architecture, architecture_values)
        if args.batch_size < 1:
            raise ValueError("--batch-size must be >= 1")
        randomization = parse_randomize(args.randomize)
        if randomization is not None:
            require_randomizable(args.env)
        env = make_env(args.env)  # validates the id, as the bridge does
        info = {
            **env_info(env, args.env),
            "plant": "inprocess",
            "seedable": True,
            "contract_version": 1,
            "timing": "lockstep",
            "batch_size": 1,
            "details": (
                {}
                if randomization is None
                else {"randomization": randomization.details(args.randomize)}
            ),
        }  # what a plant would announce (plant/info)
        env.close()
        params = resolve_reward_shift(params, info["max_episode_steps"])
        config = TrainConfig.from_flat(params)
        shape = architecture.shape(info["obs_dim"], info["n_actions"])
        layout = shape.layout()
        if args.input_scale == 0.0:
            print(
                "--input-scale 0 is deprecated: write nan (or leave it out), the same (the task's)",
                file=sys.stderr,
            )
            args.input_scale = AUTO
        if not check_input_scale(args.input_scale):
            raise ValueError(
                f"--input-scale must be nan (the task's) or > 0, got {args.input_scale}"
            )
        input_scale = resolve_input_scale(args.input_scale, args.env)
        layout["settings"] = policy_settings(args.sim_steps, input_scale, DeviceModel())
        BlockScales.of(config.mh, layout)  # a block the layout lacks: one line, exit 2
        init = load_warm_start(args.init) if args.init else None
        if init is not None and init.mismatch(info, layout):
            raise WarmStartError(init.mismatch(info, layout))
    except (EnvSpecError, ValueError, TypeError) as exc:  # WarmStartError is a ValueError
        print(f"configuration error: {exc}", file=sys.stderr)
        return 2
    started = time.monotonic()
    chains = train_inprocess(
        args.env,
        args.seed,
        config,
        args.sim_steps,
        input_scale,
        batch_size=args.batch_size,
        randomization=randomization,
        init=init,
        hidden_neurons=architecture.hidden_neurons,
        hidden_skip=architecture.hidden_skip,
    )
    wall = time.monotonic() - started
    run_config = {
        **params,
        "batch_size": args.batch_size,
        "policy_settings": layout["settings"],
        "plant": info,
        "init": None if init is None else init.as_dict(),
    }
    summary = summarize(
        chains,
        info,
        layout,
        run_config,
        wall_time_s=wall,
        transport="inprocess",
        counters={"env_steps": chains.env_steps},
    )
    write_run_folder(args.out, summary, chains, best_params(chains, info, layout))
    print(
        f"[train] {summary['env_id']} in-process (batch {args.batch_size}), seed {args.seed}: "
        f"acceptance {summary['acceptance_rate']:.2f}, solved on test={summary['solved']}, "
        f"{wall:.1f} s, {chains.env_steps / wall:,.0f} env steps/s"
    )
    print(f"[train] run folder: {args.out}")
    if summary_line(summary):
        print(f"[train] {summary_line(summary)}")
    print(f"[train] {budget_line(summary)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
