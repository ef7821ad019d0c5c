"""Evaluate a trained controller: a plant, snn_policy deploying best_params.json and the
evaluator node, as three processes over DDS; writes <run>/evaluation.json and evaluation.png.

    ros2 run snn_mh_launch evaluate --run runs/<run> [--plant gym|emulator] [--episodes N]

This is what `make evaluate` calls.  The plant is gym_bridge (the run's env_id, lockstep,
several episodes per state message) or the real-time cart-pole rig emulator.  The policy is
started with params_file:=<run>/best_params.json, so it runs that network with the file's
settings and refuses a plant whose plant/info does not fit it (exit 2, its reason on one
line).  The evaluator sends one test-role request per episode on the test seeds 4.1e9 + i
(N: the run's test_episodes, else 100) and exits when the report is written.  --episodes 0
runs episodes until Ctrl-C (SIGINT) or SIGTERM: the evaluator is stopped first and reports
uptime and falls, then the others.  Nodes are started and watched as in train_graph.py: one
that fails to start ends the run with its own error line; a plant or policy that dies
mid-run is restarted and the evaluator re-sends its episodes.  Exit codes: docs/faults.md.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from snn_mh_contract.node_support import EXIT_CONFIG_ERROR, EXIT_INTERRUPTED
from snn_mh_core import best_params
from snn_mh_core.best_params import BestParamsError, load_best_params
from snn_mh_core.evaluation import EVALUATION_JSON, EVALUATION_PNG, summary_line
from snn_mh_core.hold import hold_steps_of
from snn_mh_launch import cli, graph, tables

TOOL = "evaluate"

DEFAULT_EPISODES = 100


def parse_args(argv=None):
    args = cli.parser(TOOL, tables.EVALUATE_ARGUMENTS, __doc__).parse_args(argv)
    return args


def default_episodes(run: Path) -> int:
    """The run's own test size: summary.json's test_episodes (or its config's), else 100."""
    try:
        summary = json.loads((run / "summary.json").read_text())
    except (OSError, ValueError):
        return DEFAULT_EPISODES
    for value in (summary.get("test_episodes"), summary.get("config", {}).get("test_episodes")):
        if isinstance(value, int) and not isinstance(value, bool) and value > 0:
            return value
    return DEFAULT_EPISODES


def say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def evaluate(argv=None) -> int:
    args = parse_args(argv)
    target = Path(args.run).resolve()
    params_file = Path(best_params.resolve(target))
    run = params_file.parent
    try:
        net = load_best_params(
            params_file
        )  # the nodes check it again; this fails before any starts
    except BestParamsError as exc:
        say(f"[evaluate] {exc}")
        return EXIT_CONFIG_ERROR
    if not os.access(run, os.W_OK):
        say(f"[evaluate] cannot write the evaluation into {run}: not writable")
        return 2
    hold = args.hold_s
    if args.episodes is not None:
        episodes = args.episodes
    else:
        episodes = tables.HOLD_EPISODES if hold else default_episodes(run)
    if episodes < 0:
        say(f"[evaluate] --episodes must be >= 0, got {episodes}")
        return 2
    if hold < 0 or (hold and episodes == 0):
        say("[evaluate] --hold-s must be > 0 with --episodes > 0 (or 0: no hold)")
        return EXIT_CONFIG_ERROR
    plant = tables.PLANTS[args.plant].node
    if tables.PLANTS[args.plant].timing == "realtime":
        if args.batch not in ("auto", 1):
            say("[evaluate] the emulator is one rig: --batch must be 1 (or auto)")
            return EXIT_CONFIG_ERROR
        plant_params = {}
    else:
        auto = max(1, min(episodes or tables.EVALUATE_AUTO_BATCH, tables.EVALUATE_AUTO_BATCH))
        plant_params = {"batch_size": auto if args.batch == "auto" else args.batch}
        if net.env_id:
            plant_params["env_id"] = net.env_id
    evaluator_params = {
        "params_file": str(params_file),
        "output_dir": str(run),
        "episodes": episodes,
    }
    if hold:
        try:
            period = tables.plant_period(
                args.plant, net.env_id or "CartPole-v1", tables.overrides(args.plant_param)
            )
            plant_params["max_episode_steps"] = hold_steps_of(hold, period)
        except ValueError as exc:
            say(f"[evaluate] --hold-s: {exc}")
            return EXIT_CONFIG_ERROR
        evaluator_params["hold_s"] = hold
    logs = run / "logs" / f"evaluate-{args.plant}"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        say(f"[evaluate] cannot create {logs}: {exc.strerror or exc}")
        return 2
    domain = tables.pick_domain_id(args.domain_id)
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(logs / "ros")

    nodes = graph.Supervisor(env, restart=True, say=say)
    continuous = episodes == 0
    interrupted: list[int] = []
    evaluator: graph.SupervisedNode | None = None

    def on_signal(signum, _frame):
        interrupted.append(signum)
        if continuous and evaluator is not None and evaluator.proc.poll() is None:
            evaluator.proc.send_signal(signal.SIGINT)  # it reports, then the others stop
        else:
            nodes.running = False  # a node that stops now is not restarted
            nodes.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    what = "episodes until Ctrl-C" if continuous else f"{episodes} episodes"
    if hold:
        what += f" of up to {hold:g} s (a hold, {plant_params['max_episode_steps']} steps)"
    print(
        f"[evaluate] {net.describe()} on {plant.name}, {what}; ROS_DOMAIN_ID={domain} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST",
        flush=True,
    )
    code = 1
    try:
        for start in (
            tables.NodeStart(plant, plant.name, plant_params, args.plant_param, respawn=True),
            tables.NodeStart(
                tables.POLICY,
                tables.POLICY.name,
                {"params_file": str(params_file)},
                args.policy_param,
                respawn=True,
            ),
        ):
            nodes.start(graph.SupervisedNode.of(start, env, logs / f"{start.name}.log"))
        evaluator_start = tables.NodeStart(
            tables.EVALUATOR,
            tables.EVALUATOR.name,
            evaluator_params,
            args.evaluator_param,
        )
        # its lines go to this console, as the sampler's do in `train`
        evaluator = nodes.start(graph.SupervisedNode.of(evaluator_start, env, None))
        nodes.running = True  # from here a plant or policy that dies is restarted
        while evaluator.proc.poll() is None and not (interrupted and not continuous):
            nodes.check(ignore=(evaluator,))
            time.sleep(0.2)
        code = evaluator.proc.wait(60 if continuous else 15)
    except graph.NodeFailed as exc:  # a node failed to start, or refused the plant
        nodes.stop()
        if not interrupted:
            say(f"[evaluate] {exc}")
            rc = exc.node.proc.returncode
            return rc if rc and rc > 0 else 1
    except subprocess.TimeoutExpired:
        say("[evaluate] the evaluator did not stop; all nodes stopped, nothing written")
        return 1
    finally:
        nodes.stop()
    if interrupted and not (continuous and code == 0):
        say("[evaluate] interrupted; all nodes stopped, nothing written")
        return EXIT_INTERRUPTED
    report_path = run / EVALUATION_JSON
    if code != 0 or not report_path.is_file():
        say(f"[evaluate] evaluator failed with exit code {code}; logs in {logs}")
        return code or 1
    report = json.loads(report_path.read_text())
    print(f"[evaluate] {summary_line(report)}", flush=True)
    print(f"[evaluate] wrote {report_path} and {run / EVALUATION_PNG}", flush=True)
    return 0


def main(argv=None) -> int:
    return cli.finish(TOOL, evaluate(argv))


if __name__ == "__main__":
    sys.exit(main())
