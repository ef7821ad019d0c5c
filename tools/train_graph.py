#!/usr/bin/env python3
"""Run one training: a plant, snn_policy and mh_sampler as three processes over DDS.

The plant is gym_bridge (a Gymnasium env in lockstep, `--plant gym`) or the real-time
cart-pole rig emulator (`--plant emulator`); sampler and policy are the same either way.

This is what `make train` calls (a launch file would do the same on a full ROS install).
It picks a ROS_DOMAIN_ID for the run, confines discovery to loopback, starts the nodes the
way `ros2 run` does, waits for the sampler to finish, then stops the other two.  Ctrl-C or
SIGTERM stops all three; if this launcher is killed, the nodes get SIGTERM from the kernel.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import graph

# --plant choice -> (package, executable, log name); ros2 run <package> <executable>
PLANTS = {
    "gym": ("gym_bridge", "gym_bridge_node", "gym_bridge"),
    "emulator": ("rig_emulator", "cartpole_rig_node", "cartpole_rig"),
}


def parse_args(argv=None):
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
        "--batch",
        type=int,
        default=1,
        help=(
            "gym_bridge batch_size: episodes run in lockstep per state message (1 = one at a time)"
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
        "--workers",
        type=int,
        default=0,
        help="N >= 1: N policy + plant pairs in namespaces /w0 .. /w<N-1>, the sampler with "
        "workers:=auto; 0: one pair in the root namespace",
    )
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    plant_package, plant_executable, plant_name = PLANTS[args.plant]
    plant_params = {"env_id": args.env, "batch_size": args.batch} if args.plant == "gym" else {}
    if args.plant == "emulator" and args.batch != 1:
        print("[train] the emulator is one rig: --batch must be 1", file=sys.stderr)
        return 2
    if args.plant == "emulator" and args.env != "CartPole-v1":
        print(f"[train] the emulator is a cart-pole rig; it cannot run {args.env}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(logs / "ros")

    def ros_args(package, params, extra):
        """The package's installed parameter file, then explicit -p overrides (later wins)."""
        return (
            ["--params-file", str(graph.default_params_file(package, env))]
            + graph.param_args(params)
            + [a for item in extra for a in ("-p", item)]
        )

    procs = []
    recorder = []
    interrupted = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        graph.stop(procs, signal.SIGINT)
        graph.stop(recorder, signal.SIGINT)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(
        f"[train] ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST run folder {out}",
        flush=True,
    )
    started = time.monotonic()
    try:
        subscribers = 2
        bag = out / "bag"
        for n in range(1, 1000):  # a resumed run (same --out) records a new bag
            if not bag.exists():
                break
            bag = out / f"bag.{n}"
        if args.record:
            recorder_log = logs / "recorder.log"
            with open(recorder_log, "w") as fh:
                recorder.append(
                    graph.start_node(
                        "snn_mh_bag",
                        "recorder_node",
                        env,
                        ros_args(
                            "snn_mh_bag",
                            {
                                "output_dir": str(bag),
                                "storage": args.storage,
                                "record_steps": bool(args.record_steps),
                            },
                            [],
                        ),
                        stdout=fh,
                        stderr=fh,
                    )
                )
            graph.wait_for_line(recorder_log, "; ready", recorder[0])
            subscribers = 3  # the sampler starts once the recorder listens too
        namespaces = [f"/w{i}" for i in range(args.workers)] or [""]
        names = []
        for ns in namespaces:  # one policy + plant pair per worker namespace
            remap = ["-r", f"__ns:={ns}"] if ns else []
            for package, executable, name, params, extra in (
                (plant_package, plant_executable, plant_name, plant_params, args.plant_param),
                ("snn_policy", "snn_policy_node", "snn_policy", {}, args.policy_param),
            ):
                log_name = f"{name}{ns.replace('/', '.')}"
                log = open(logs / f"{log_name}.log", "w")
                procs.append(
                    graph.start_node(
                        package,
                        executable,
                        env,
                        ros_args(package, params, extra) + remap,
                        stdout=log,
                        stderr=log,
                    )
                )
                names.append(log_name)
        if args.record:  # every message of the run must reach the bag: wait for the matches
            needed = ["plant/info", "policy/layout", "mh/episode_result"]
            needed += ["plant/state", "policy/action"] if args.record_steps else []
            for ns in namespaces:
                for topic in needed:
                    graph.wait_for_line(recorder_log, f"matched {ns}/{topic}\n", recorder[0])
        sampler_params = {
            "seed": args.seed,
            "episodes": args.episodes,
            "output_dir": str(out),
            "min_request_subscribers": subscribers,
        }
        if args.workers:
            sampler_params["workers"] = "auto"
            sampler_params["min_workers"] = (
                args.workers
            )  # every pair gets work from the first round
        sampler = graph.start_node(
            "mh_sampler",
            "mh_sampler_node",
            env,
            ros_args("mh_sampler", sampler_params, args.sampler_param),
        )
        workers = list(procs)
        procs.append(sampler)
        while sampler.poll() is None:
            for p, name in zip(workers, names):
                if (
                    p.poll() is not None
                    and not interrupted
                    and (not args.workers or all(w.poll() is not None for w in workers))
                ):
                    print(
                        f"[train] {name} exited with {p.returncode}; see {logs / (name + '.log')}",
                        file=sys.stderr,
                        flush=True,
                    )
                    graph.stop(procs, signal.SIGINT)
            time.sleep(0.2)
        code = sampler.returncode
    except RuntimeError as exc:  # a node died while starting, or we were interrupted
        if not interrupted:
            print(f"[train] {exc}", file=sys.stderr, flush=True)
            return 1
        code = 130
    finally:
        graph.stop(procs, signal.SIGINT)
        graph.stop(recorder, signal.SIGINT, timeout=30)  # last, so it has every message
    if interrupted:
        print("[train] interrupted; all nodes stopped", file=sys.stderr, flush=True)
        return 130
    summary = out / "summary.json"
    if code != 0 or not summary.is_file():
        print(
            f"[train] mh_sampler failed with exit code {code}; logs in {logs}",
            file=sys.stderr,
            flush=True,
        )
        return code or 1
    s = json.loads(summary.read_text())
    print(
        f"[train] {s['env_id']} on {s['plant']}, seed {s['seed']}: {s['episodes']} episodes, "
        f"{s['iterations']} iterations, "
        f"acceptance {s['acceptance_rate']:.2f}, held-out mean {s['eval_mean_return']:.1f} "
        f"(solved={s['solved']}, episodes_to_solve={s['episodes_to_solve']}), "
        f"{time.monotonic() - started:.1f} s",
        flush=True,
    )
    if args.record:
        print(f"[train] bag: {bag} ({args.storage})", flush=True)
        excluded = [] if args.record_steps else ["/plant/state", "/policy/action"]
        subprocess.run(
            [str(graph.resolve_executable("snn_mh_bag", "bag_check", env)), str(bag)]
            + [a for t in excluded for a in ("--exclude", t)],
            env=env,
        )
    print(f"[train] run folder: {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
