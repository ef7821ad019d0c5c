#!/usr/bin/env python3
"""Run one training: a plant, snn_policy and mh_sampler as three processes over DDS.

The plant is gym_bridge (a Gymnasium env in lockstep, `--plant gym`) or the real-time
cart-pole rig emulator (`--plant emulator`); sampler and policy are the same either way.

This is what `make train` calls (a launch file would do the same on a full ROS install).
It checks that the run folder can be written, picks a ROS_DOMAIN_ID for the run, confines
discovery to loopback, starts the nodes the way `ros2 run` does and watches every one of
them: a node that exits before training is under way ends the run at once with that node's
own error line (exit code: the node's); a plant, policy or recorder that dies mid-run is
restarted (`--restart 0`: the run ends instead), the recorder into the next bag.N.  When the
sampler finishes the others are stopped.  Ctrl-C or SIGTERM stops all of them; if this
launcher is killed, the nodes get SIGTERM from the kernel.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import graph

from snn_mh_core import run_folder
from snn_mh_core.run_folder import budget_line
from snn_mh_core.warm_start import summary_line

# --plant choice -> (package, executable, log name); ros2 run <package> <executable>
PLANTS = {
    "gym": ("gym_bridge", "gym_bridge_node", "gym_bridge"),
    "emulator": ("rig_emulator", "cartpole_rig_node", "cartpole_rig"),
}
# How each plant paces an episode (its plant/info `timing`): a lockstep simulator can run many
# episodes per state message; a real-time plant is one rig, stepping on its own clock.
PLANT_TIMING = {"gym": "lockstep", "emulator": "realtime"}
# --batch auto: the lockstep Gymnasium bridge runs AUTO_BATCH episodes per state message, so
# the whole test runs in one round (B >= test_episodes); training and validation run 2 episodes
# per generation whatever B >= 2 is.  The chain does not depend on B
# (tests/integration/test_batched.py), only the wall time does (make bench: bench/results.md).
# A real-time plant stays at 1.
AUTO_BATCH = 128

# ros2 launch mh_sampler train.launch.py NAME:=VALUE -> the option of this launcher it stands
# for (ros_ws/src/mh_sampler/launch/train.launch.py declares exactly these arguments, with
# the same defaults: tests/unit/test_launch_static.py)
LAUNCH_ARGUMENTS = {
    "env_id": "--env",
    "seed": "--seed",
    "episodes": "--episodes",
    "output_dir": "--out",
    "domain_id": "--domain-id",
    "record": "--record",
    "storage": "--storage",
    "record_steps": "--record-steps",
    "plant": "--plant",
    "batch_size": "--batch",
    "workers": "--workers",
    "restart": "--restart",
    "sampler_params": "--sampler-param",
    "policy_params": "--policy-param",
    "plant_params": "--plant-param",
}


def batch_arg(value: str) -> str | int:
    """--batch: 'auto' or an integer >= 1."""
    if value == "auto":
        return value
    try:
        b = int(value)
    except ValueError:
        b = 0
    if b < 1:
        raise argparse.ArgumentTypeError(f"must be 'auto' or an integer >= 1, not {value!r}")
    return b


def resolve_batch(batch: str | int, plant: str) -> int:
    """'auto' -> AUTO_BATCH for a lockstep plant, 1 for a real-time one; a number stays."""
    if batch != "auto":
        return int(batch)
    return AUTO_BATCH if PLANT_TIMING[plant] == "lockstep" else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--env", default="CartPole-v1", help="Gymnasium id (Box observation, Discrete actions)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--episodes", type=int, default=400, help="training budget in environment episodes"
    )
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: random in 1..200)"
    )
    ap.add_argument(
        "--record", type=int, default=1, choices=(0, 1), help="record a bag into <out>/bag"
    )
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"), help="bag storage")
    ap.add_argument(
        "--record-steps",
        type=int,
        default=1,
        choices=(0, 1),
        help="0: leave the high-rate plant/state and policy/action topics out of the bag",
    )
    ap.add_argument(
        "--sampler-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="extra mh_sampler parameter (repeatable)",
    )
    ap.add_argument("--policy-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument(
        "--plant",
        default="gym",
        choices=sorted(PLANTS),
        help=(
            "gym: gym_bridge (lockstep simulator); emulator: rig_emulator's real-time cart-pole rig"
        ),
    )
    ap.add_argument(
        "--plant-cmd",
        default="",
        metavar="COMMAND",
        help="start this command as the plant instead of --plant (your own plant, e.g. "
        "examples/plant_template.py; split like shell words, run without a shell; it gets "
        "--plant-param values as --ros-args -p and announces its own batch_size)",
    )
    ap.add_argument(
        "--randomize",
        default="",
        metavar="SPEC",
        help="domain randomisation on gym_bridge (its randomize parameter): rig, "
        "rig:force_n=8..12, ... (docs/randomization.md); not with the emulator or --plant-cmd",
    )
    ap.add_argument(
        "--batch",
        type=batch_arg,
        default="auto",
        help=(
            "gym_bridge batch_size: episodes run in lockstep per state message (1 = one at a "
            f"time); auto (default): {AUTO_BATCH} with --plant gym, 1 with the real-time emulator"
        ),
    )
    ap.add_argument(
        "--plant-param",
        "--bridge-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="extra parameter of the plant node (repeatable)",
    )
    ap.add_argument(
        "--restart",
        type=int,
        default=1,
        choices=(0, 1),
        help="1: restart a plant, policy or recorder that dies mid-run (the sampler re-runs its "
        "episodes); 0: end the run instead",
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=0,
        help="N >= 1: N policy + plant pairs in namespaces /w0 .. /w<N-1>, the sampler with "
        "workers:=auto; 0: one pair in the root namespace",
    )
    return ap


def parse_args(argv=None):
    args = build_parser().parse_args(argv)
    args.batch_requested, args.batch = args.batch, resolve_batch(args.batch, args.plant)
    if args.plant_cmd:  # a plant of your own runs what it announces
        args.batch = 1
    return args


RUN_FILES = (*run_folder.RUN_FILES, "report", "logs")  # what a finished run leaves


def prepare_run_folder(out: Path) -> str | None:
    """Make sure the run folder can be written before any node starts; a folder holding a
    finished run has that run moved aside (its bags too), so the new run starts clean.
    Returns a note for the console, or raises OSError with the reason."""
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-test"
    with open(probe, "w") as fh:  # writable, and not a full disk
        fh.write("x" * 4096)
        fh.flush()
        os.fsync(fh.fileno())
    probe.unlink()
    if (out / "summary.json").is_file() and not (out / "checkpoint.json").is_file():
        aside = out / time.strftime("previous-%Y%m%d-%H%M%S")
        aside.mkdir()
        for path in sorted(out.iterdir()):
            if path.name in RUN_FILES or path.name == "bag" or path.name.startswith("bag."):
                path.rename(aside / path.name)
        return f"{out} held a finished run; moved it to {aside}"
    return None


def run_bags(out: Path) -> list[Path]:
    """The bags of the run in `out`, in order: bag, bag.1, bag.2, ... (a resumed run, a
    restarted recorder); `make report` takes them all."""
    later = [p for p in out.glob("bag.*") if p.is_dir() and p.suffix[1:].isdigit()]
    first = [out / "bag"] if (out / "bag").is_dir() else []
    return first + sorted(later, key=lambda p: int(p.suffix[1:]))


def check_bags(out: Path, args, env, say) -> None:
    """bag_check on all bags of the run together, and one warning line if they do not hold
    every message the nodes published (or cannot be read): the run folder is complete either
    way, so the launcher's exit code stays 0; `make report` refuses bags that lack the run."""
    bags = run_bags(out)
    excluded = [] if args.record_steps else ["/plant/state", "/policy/action"]
    check = subprocess.run(
        [str(graph.resolve_executable("snn_mh_bag", "bag_check", env)), *map(str, bags)]
        + [a for t in excluded for a in ("--exclude", t)],
        env=env,
    )
    if len(bags) > 1:
        print(
            f'[train] the run is in {len(bags)} bags: make report BAG="{" ".join(map(str, bags))}"',
            flush=True,
        )
    if check.returncode == 1:
        say(
            "[train] warning: the bags of this run lack messages the nodes published (bag_check "
            "above); the run folder is complete, but a report from the bags may be refused"
        )
    elif check.returncode != 0:
        say(
            f"[train] warning: bag_check could not check the bags of this run (exit code "
            f"{check.returncode}, above); the run folder is complete"
        )


def next_bag(out: Path) -> Path:
    """bag, then bag.1, bag.2, ...: a resumed run, or a restarted recorder, records a new bag."""
    bag = out / "bag"
    n = 0
    while bag.exists():
        n += 1
        bag = out / f"bag.{n}"
    return bag


def main(argv=None) -> int:
    args = parse_args(argv)
    plant_package, plant_executable, plant_name = PLANTS[args.plant]
    plant_params = {"env_id": args.env, "batch_size": args.batch} if args.plant == "gym" else {}
    plant_cmd = shlex.split(args.plant_cmd) if args.plant_cmd else None
    if plant_cmd:
        if args.batch_requested != "auto":
            print("[train] --plant-cmd: the plant announces its own batch_size", file=sys.stderr)
            return 2
        plant_package, plant_executable, plant_name, plant_params = None, None, "plant", {}
    if args.randomize and (plant_cmd or args.plant != "gym"):
        print(
            "[train] --randomize (RANDOMIZE) perturbs gym_bridge's simulation; a real plant "
            "(--plant emulator, --plant-cmd) is not randomised",
            file=sys.stderr,
        )
        return 2
    if args.randomize:
        plant_params["randomize"] = args.randomize
    if not plant_cmd and args.plant == "emulator" and args.batch != 1:
        print("[train] the emulator is one rig: --batch must be 1 (or auto)", file=sys.stderr)
        return 2
    if not plant_cmd and args.plant == "emulator" and args.env != "CartPole-v1":
        print(f"[train] the emulator is a cart-pole rig; it cannot run {args.env}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    try:
        note = prepare_run_folder(out)
        logs = out / "logs"
        logs.mkdir(exist_ok=True)
    except OSError as exc:
        print(f"[train] cannot use run folder {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if note:
        print(f"[train] {note}", flush=True)
    domain = args.domain_id if args.domain_id is not None else graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(logs / "ros")

    def ros_args(package, params, extra):
        """The package's installed parameter file, then explicit -p overrides (later wins)."""
        defaults = (
            []
            if package is None
            else ["--params-file", str(graph.default_params_file(package, env))]
        )
        return defaults + graph.param_args(params) + [a for item in extra for a in ("-p", item)]

    def say(line):
        print(line, file=sys.stderr, flush=True)

    graph_nodes = graph.Supervisor(env, restart=bool(args.restart), say=say)
    interrupted = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        graph_nodes.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(
        f"[train] ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST run folder {out}",
        flush=True,
    )
    auto = " (auto)" if args.batch_requested == "auto" else ""
    if plant_cmd:
        print(f"[train] plant: {' '.join(plant_cmd)}", flush=True)
    else:
        print(
            f"[train] plant {plant_name}, {args.batch} episode(s) per state message{auto}",
            flush=True,
        )
    started = time.monotonic()
    bags: list[Path] = []
    recorder = None

    def recorder_args():
        bags.append(next_bag(out))
        params = {
            "output_dir": str(bags[-1]),
            "storage": args.storage,
            "record_steps": bool(args.record_steps),
        }
        return ros_args("snn_mh_bag", params, [])

    def say_how_to_resume(rc) -> None:
        """A node that could not write (exit 4: the sampler at a checkpoint, or the recorder)
        left the run at its last complete checkpoint."""
        if rc == graph.EXIT_WRITE_FAILED and (out / "checkpoint.json").is_file():
            say(
                "[train] the run stopped at its last complete checkpoint: with space on "
                "the disk, the same command resumes it"
                + (f" and make recover BAG={bags[-1]} repairs its bag" if bags else "")
            )

    try:
        subscribers = 2
        if args.record:
            recorder = graph_nodes.start(
                graph.SupervisedNode(
                    "recorder",
                    "snn_mh_bag",
                    "recorder_node",
                    recorder_args,
                    logs / "recorder.log",
                    respawn=True,
                )
            )
            # a plant starts only once this recorder listens (its own "ready": a resumed
            # run's recorder.log holds the first run's lines too, which do not count)
            graph_nodes.wait_for_line(recorder, "; ready")
            subscribers = 3  # the sampler starts once the recorder listens too
        namespaces = [f"/w{i}" for i in range(args.workers)] or [""]
        workers = []
        for ns in namespaces:  # one policy + plant pair per worker namespace
            remap = ["-r", f"__ns:={ns}"] if ns else []
            for package, executable, name, params, extra, command in (
                (
                    plant_package,
                    plant_executable,
                    plant_name,
                    plant_params,
                    args.plant_param,
                    plant_cmd,
                ),
                ("snn_policy", "snn_policy_node", "snn_policy", {}, args.policy_param, None),
            ):
                log_name = f"{name}{ns.replace('/', '.')}"
                node_args = ros_args(package, params, extra) + remap
                workers.append(
                    graph_nodes.start(
                        graph.SupervisedNode(
                            log_name,
                            package,
                            executable,
                            lambda a=node_args: a,
                            logs / f"{log_name}.log",
                            respawn=True,
                            command=command,
                        )
                    )
                )
        if args.record:  # every message of the run must reach the bag: the sampler starts
            # once the recorder has matched every contract topic's publisher
            needed = ["plant/info", "policy/layout", "mh/episode_result"]
            needed += ["plant/state", "policy/action"] if args.record_steps else []
            for ns in namespaces:
                for topic in needed:
                    graph_nodes.wait_for_line(recorder, f"matched {ns}/{topic}\n")
        sampler_params = {
            "seed": args.seed,
            "episodes": args.episodes,
            "output_dir": str(out),
            "min_request_subscribers": subscribers,
        }
        if args.workers:
            sampler_params["workers"] = "auto"
            sampler_params["min_workers"] = args.workers  # every pair works from the first round
        sampler_args = ros_args("mh_sampler", sampler_params, args.sampler_param)
        sampler = graph_nodes.start(
            graph.SupervisedNode(
                "mh_sampler",
                "mh_sampler",
                "mh_sampler_node",
                lambda: sampler_args,
                None,
                respawn=False,
            )
        )
        graph_nodes.running = True  # from here a plant, policy or recorder that dies is restarted
        while sampler.proc.poll() is None and not interrupted:
            graph_nodes.check(ignore=(sampler,))
            time.sleep(0.2)
        code = sampler.proc.wait()
    except (graph.NodeFailed, RuntimeError) as exc:  # a node died, or did not come up
        graph_nodes.stop()
        if interrupted:
            code = 130
        else:
            say(f"[train] {exc}")
            rc = exc.node.proc.returncode if isinstance(exc, graph.NodeFailed) else 1
            say_how_to_resume(rc)
            return rc if rc and rc > 0 else 1
    finally:
        workers_and_sampler = [n for n in graph_nodes.nodes if n is not recorder]
        graph_nodes.stop(workers_and_sampler)
        if recorder is not None:
            graph_nodes.stop([recorder], timeout=30)  # last, so it has every message
    if interrupted:
        say("[train] interrupted; all nodes stopped")
        return 130
    summary = out / "summary.json"
    if code != 0 or not summary.is_file():
        say(f"[train] mh_sampler failed with exit code {code}; logs in {logs}")
        say_how_to_resume(code)
        return code or 1
    s = json.loads(summary.read_text())
    print(
        f"[train] {s['env_id']} on {s['plant']}, seed {s['seed']}: {s['iterations']} iterations, "
        f"acceptance {s['acceptance_rate']:.2f}, solved on test={s['solved']}, "
        f"{time.monotonic() - started:.1f} s",
        flush=True,
    )
    if args.record:
        for bag in bags:
            print(f"[train] bag: {bag} ({args.storage})", flush=True)
        check_bags(out, args, env, say)
        if len(bags) > 1:
            print(
                f"[train] the recorder was restarted: the run is in {len(bags)} bags, with a "
                f"gap at each restart",
                flush=True,
            )
    print(f"[train] run folder: {out}", flush=True)
    if summary_line(s):  # a warm start's source, beside (never in) this run's figures
        print(f"[train] {summary_line(s)}", flush=True)
    print(f"[train] {budget_line(s)}", flush=True)  # what the plant paid, and the test
    return 0


if __name__ == "__main__":
    sys.exit(main())
