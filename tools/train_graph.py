#!/usr/bin/env python3
"""Run one training: gym_bridge, snn_policy and mh_sampler as three processes over DDS.

This is what `make train` calls (a launch file would do the same on a full ROS install).
It picks a ROS_DOMAIN_ID for the run, confines discovery to loopback, starts the nodes the
way `ros2 run` does, waits for the sampler to finish, then stops the other two.  Ctrl-C or
SIGTERM stops all three; if this launcher is killed, the nodes get SIGTERM from the kernel.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import graph  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="CartPole-v1", help="Gymnasium id (Box observation, Discrete actions)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=400, help="training budget in environment episodes")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: random in 1..200)")
    ap.add_argument("--sampler-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra mh_sampler parameter (repeatable)")
    ap.add_argument("--policy-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--bridge-param", action="append", default=[], metavar="NAME:=VALUE")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(logs / "ros")
    def ros_args(package, params, extra):
        """The package's installed parameter file, then explicit -p overrides (later wins)."""
        return (["--params-file", str(graph.default_params_file(package, env))] + graph.param_args(params)
                + [a for item in extra for a in ("-p", item)])

    procs = []
    interrupted = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        graph.stop(procs, signal.SIGINT)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"[train] ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST run folder {out}", flush=True)
    started = time.monotonic()
    try:
        bridge_log = open(logs / "gym_bridge.log", "w")
        policy_log = open(logs / "snn_policy.log", "w")
        procs.append(graph.start_node("gym_bridge", "gym_bridge_node", env,
                                      ros_args("gym_bridge", {"env_id": args.env}, args.bridge_param),
                                      stdout=bridge_log, stderr=bridge_log))
        procs.append(graph.start_node("snn_policy", "snn_policy_node", env,
                                      ros_args("snn_policy", {}, args.policy_param),
                                      stdout=policy_log, stderr=policy_log))
        sampler = graph.start_node("mh_sampler", "mh_sampler_node", env, ros_args(
            "mh_sampler", {"seed": args.seed, "episodes": args.episodes, "output_dir": str(out)},
            args.sampler_param))
        procs.append(sampler)
        while sampler.poll() is None:
            for p, name in zip(procs[:2], ("gym_bridge", "snn_policy")):
                if p.poll() is not None and not interrupted:
                    print(f"[train] {name} exited with {p.returncode}; see {logs / (name + '.log')}",
                          file=sys.stderr, flush=True)
                    graph.stop(procs, signal.SIGINT)
            time.sleep(0.2)
        code = sampler.returncode
    finally:
        graph.stop(procs, signal.SIGINT)
    if interrupted:
        print("[train] interrupted; all nodes stopped", file=sys.stderr, flush=True)
        return 130
    summary = out / "summary.json"
    if code != 0 or not summary.is_file():
        print(f"[train] mh_sampler failed with exit code {code}; logs in {logs}", file=sys.stderr, flush=True)
        return code or 1
    s = json.loads(summary.read_text())
    print(f"[train] {s['env_id']} seed {s['seed']}: {s['episodes']} episodes, {s['iterations']} iterations, "
          f"acceptance {s['acceptance_rate']:.2f}, held-out mean {s['eval_mean_return']:.1f} "
          f"(solved={s['solved']}, episodes_to_solve={s['episodes_to_solve']}), "
          f"{time.monotonic() - started:.1f} s", flush=True)
    print(f"[train] run folder: {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
