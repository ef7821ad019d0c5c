#!/usr/bin/env python3
"""`make bench`: the speed of the three-node graph against the in-process core, one run, one
machine.

Writes <out>/results.json (flat keys naming figure, transport and batch, e.g.
`throughput.B64.ros_over_inprocess_ratio`, `roundtrip.p50_ms`) and <out>/results.md:

  roundtrip      one state -> action -> back over DDS between this process (playing the
                 plant) and a snn_policy process, p50/p99 over --roundtrips steps; the plant
                 side with message objects and rclpy's executor (roundtrip.*, as before issue
                 #16) and with bytes and the lean wait loop, as the plants talk (roundtrip.raw.*)
  throughput     env steps/s evaluating the same episodes (a good CartPole policy, ~500
                 steps each, distinct seeds) through gym_bridge(batch_size=B) + snn_policy,
                 driven by this process as the sampler, and in-process with BatchEvaluator(B);
                 the nodes' re-sent states/actions and drops in that run (lost messages: 0)
  solve          wall time to a test-solved CartPole policy (the run's wall_time_s:
                 training + validation + test), default config, seeds 0..4, over ROS and
                 in-process, for each --solve config: B (plant batch) or BxC (batch B, C chains
                 at once, episodes counted over all chains)
  rss / cpu      peak RSS (VmHWM) and CPU share (CPU time / wall time) of each node process
                 during the ROS solve runs

Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST on its own ROS_DOMAIN_ID.

`make train`'s default batch (BATCH empty = `--batch auto`, snn_mh_launch.tables AUTO_BATCH) is
stated in the header of results.md, with the reason: these figures.  If <out>/baseline.json
exists (the results.json of an earlier run, e.g. before a change), results.md shows its
figures next to the new ones.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# E402: everything below is imported only after the environment above is set, on purpose
import numpy as np  # noqa: E402

from snn_mh_core.config import TrainConfig  # noqa: E402
from snn_mh_core.evaluator import BatchEvaluator  # noqa: E402
from snn_mh_core.inprocess import train_inprocess  # noqa: E402
from snn_mh_core.trainer import EpisodeJob  # noqa: E402
from snn_mh_launch import graph  # noqa: E402
from snn_mh_launch.tables import AUTO_BATCH  # noqa: E402

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


# -- helpers ------------------------------------------------------------------------------------
def start(package, executable, env, params, log_dir: Path):
    fh = open(log_dir / f"{executable}.log", "w")
    return graph.start_node(
        package, executable, env, graph.param_args(params), stdout=fh, stderr=subprocess.STDOUT
    )


def proc_stats(pid: int) -> tuple[float, float]:
    """(peak RSS in MB, CPU seconds) of a live process."""
    rss = 0.0
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                rss = int(line.split()[1]) / 1024.0
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return rss, (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def good_theta() -> np.ndarray:
    """A CartPole policy that balances (in-process training, seed 0): ~500-step episodes."""
    return np.asarray(
        train_inprocess("CartPole-v1", 0, TrainConfig(test_episodes=10)).best_chain.best_theta
    )


# -- figures --------------------------------------------------------------------------------------
def roundtrip(n: int, log_dir: Path, block: int = 250) -> dict:
    """State -> action round trips to one snn_policy process from this process playing the
    plant, n of each kind, in alternating blocks of `block` steps (one episode throughout;
    the plant's subscription is replaced at each switch, so the policy answers one reader):

      messages  message objects and rclpy's SingleThreadedExecutor, as this benchmark measured
                before issue #16 (`roundtrip.*`);
      raw       serialized bytes and node_support.LeanLoop, as gym_bridge and the rig emulator
                talk since (`roundtrip.raw.*`; decoding the action is in the time).
    """
    from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

    from snn_mh_contract import contract as c
    from snn_mh_contract.node_support import LeanLoop

    domain = graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(log_dir / "ros")
    policy = start("snn_policy", "snn_policy_node", env, {}, log_dir)
    client = graph.InProcessNode(domain, "bench_client")
    try:
        layouts, last = [], [-1]  # the last step answered
        node = client.node
        info = node.create_publisher(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
        requests = node.create_publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
        states = node.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        node.create_subscription(String, c.TOPIC_POLICY_LAYOUT, layouts.append, c.LATCHED_QOS)
        info.publish(
            c.encode_plant_info(c.PlantInfo("CartPole-v1", 4, 2, 500, 475.0, plant="bench"))
        )
        client.spin_until(
            lambda: (
                layouts
                and requests.get_subscription_count() >= 1
                and states.get_subscription_count() >= 1
            ),
            30,
        )
        requests.publish(c.encode_request(c.EpisodeRequest(1, 0, 1, "proposal", 0, [0.1] * 16)))

        def on_message(msg):
            last[0] = msg.data[2]

        def on_bytes(data):
            last[0] = int(c.decode_action_table(data)[0, 2])  # what a plant does with it

        obs = np.array([[0.01, -0.02, 0.03, 0.04]])
        times = {"messages": [], "raw": []}
        step = 0
        while any(len(t) < n for t in times.values()):
            for kind, t in times.items():
                raw = kind == "raw"
                sub = node.create_subscription(
                    Int64MultiArray,
                    c.TOPIC_ACTION,
                    on_bytes if raw else on_message,
                    c.STEP_QOS,
                    raw=raw,
                )
                loop = LeanLoop(node, client.executor) if raw else client.executor
                count = min(block, n - len(t))
                for k in range(count + 20):  # the first 20 after a switch warm up
                    msg = (
                        c.encode_state_table(np.array([[1, 0, step]]), obs)
                        if raw
                        else c.encode_states([c.StateRow(1, 0, step, obs[0])])
                    )
                    deadline = time.monotonic() + 10
                    t0 = resent = time.perf_counter()
                    states.publish(msg)
                    while last[0] < step:
                        if time.monotonic() > deadline:
                            raise TimeoutError(f"no action for step {step} ({kind})")
                        if k < 20 and time.perf_counter() - resent > 0.5:
                            # the policy may have answered before it matched the new reader
                            resent = time.perf_counter()
                            states.publish(msg)  # a re-sent state gets the same action again
                        loop.spin_once(timeout_sec=0.05)
                    if k >= 20:
                        t.append(time.perf_counter() - t0)
                    step += 1
                if raw:
                    loop.close()
                node.destroy_subscription(sub)
        out = {}
        for kind, prefix in (("messages", "roundtrip"), ("raw", "roundtrip.raw")):
            ms = np.array(times[kind]) * 1e3
            out.update(
                {
                    f"{prefix}.p50_ms": float(np.percentile(ms, 50)),
                    f"{prefix}.p99_ms": float(np.percentile(ms, 99)),
                    f"{prefix}.mean_ms": float(ms.mean()),
                    f"{prefix}.samples": int(ms.size),
                }
            )
        return out
    finally:
        client.close()
        graph.stop([policy], signal.SIGINT)


def jobs_for(theta, n: int) -> list[EpisodeJob]:
    return [EpisodeJob(k + 1, 1, "proposal", 777_000 + k, theta, 1) for k in range(n)]


def throughput_ros(theta, batch: int, episodes: int, log_dir: Path) -> tuple[float, dict]:
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String

    from snn_mh_contract import contract as c

    domain = graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(log_dir / "ros")
    procs = {
        "gym_bridge": start("gym_bridge", "gym_bridge_node", env, {"batch_size": batch}, log_dir),
        "snn_policy": start("snn_policy", "snn_policy_node", env, {}, log_dir),
    }
    client = graph.InProcessNode(domain, "bench_client")
    try:
        node = client.node
        results, infos = {}, []
        requests = node.create_publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
        node.create_subscription(String, c.TOPIC_PLANT_INFO, infos.append, c.LATCHED_QOS)

        def on_result(msg):
            r = c.decode_result(msg)
            results[r.episode_id] = r

        node.create_subscription(String, c.TOPIC_EPISODE_RESULT, on_result, c.CONTROL_QOS)
        counters = {}  # node name -> its last /diagnostics counters

        def on_diagnostics(msg):
            for status in msg.status:
                name = status.name.rsplit("/", 1)[-1]
                counters[name] = {kv.key: int(kv.value) for kv in status.values}

        node.create_subscription(
            DiagnosticArray, c.TOPIC_DIAGNOSTICS, on_diagnostics, c.DIAGNOSTICS_QOS
        )
        client.spin_until(lambda: infos and requests.get_subscription_count() >= 2, 30)
        time.sleep(0.5)  # let the policy see plant/info and size itself
        jobs = jobs_for(theta, episodes)
        sent = done_before = sent_before = 0
        cpu0 = {name: proc_stats(p.pid)[1] for name, p in procs.items()}
        t0 = last_progress = time.perf_counter()
        while len(results) < len(jobs):
            if len(results) > done_before or sent > sent_before:
                done_before, sent_before, last_progress = len(results), sent, time.perf_counter()
            elif time.perf_counter() - last_progress > 60:
                raise TimeoutError(
                    f"B={batch}: no result for 60 s ({len(results)}/{len(jobs)} episodes done); "
                    f"see the node logs in {log_dir}"
                )
            while (
                sent < len(jobs) and sent - len(results) < batch + 1
            ):  # the sampler's in-flight rule
                j = jobs[sent]
                requests.publish(
                    c.encode_request(
                        c.EpisodeRequest(j.episode_id, 0, 1, "proposal", j.seed, j.theta.tolist())
                    )
                )
                sent += 1
            client.executor.spin_once(timeout_sec=0.05)
        wall = time.perf_counter() - t0
        steps = sum(r.steps for r in results.values())
        assert all(r.status == "completed" for r in results.values())
        stats = {}
        for name, p in procs.items():  # CPU time spent in the measured window only
            rss, cpu = proc_stats(p.pid)
            stats[name] = (rss, cpu - cpu0[name])

        def settled():  # the 1 Hz counters of both nodes have caught up with the run
            bridge, policy = counters.get("gym_bridge", {}), counters.get("snn_policy", {})
            return bridge.get("steps", 0) >= steps and policy.get("actions", 0) >= steps

        try:
            client.spin_until(settled, 5, "the nodes' /diagnostics")
        except TimeoutError:
            pass
        bridge, policy = counters.get("gym_bridge", {}), counters.get("snn_policy", {})
        # in lockstep a lost state or action message costs a re-send after action_timeout_s
        lost = {
            "states_resent": bridge.get("states_resent", 0),
            "actions_resent": policy.get("actions_resent", 0),
            "dropped": bridge.get("dropped.total", 0) + policy.get("dropped.total", 0),
        }
        return steps / wall, {"steps": steps, "wall_s": wall, "procs": stats, "lost": lost}
    finally:
        client.close()
        graph.stop(list(procs.values()), signal.SIGINT)


def throughput_inprocess(theta, batch: int, episodes: int) -> float:
    evaluator = BatchEvaluator("CartPole-v1", batch)
    try:
        t0 = time.perf_counter()
        evaluator.run(jobs_for(theta, episodes), lambda job, ret, steps: None)
        return evaluator.steps / (time.perf_counter() - t0)
    finally:
        evaluator.close()


def solve_ros(seed: int, batch: int, log_dir: Path, chains: int = 1) -> dict:
    """One `make train`-equivalent run (recording off), with the node processes' RSS and CPU."""
    domain = graph.pick_domain_id()
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(log_dir / "ros")
    out = log_dir / f"solve-ros-B{batch}-chains{chains}-seed{seed}"
    shutil.rmtree(out, ignore_errors=True)  # a previous bench's checkpoint would be resumed
    pfile = lambda pkg: ["--params-file", str(graph.default_params_file(pkg, env))]  # noqa: E731
    procs = {}
    for name, pkg, exe, params in (
        ("gym_bridge", "gym_bridge", "gym_bridge_node", {"batch_size": batch}),
        ("snn_policy", "snn_policy", "snn_policy_node", {}),
        (
            "mh_sampler",
            "mh_sampler",
            "mh_sampler_node",
            {"seed": seed, "output_dir": str(out), "chains": chains},
        ),
    ):
        fh = open(log_dir / f"{name}-B{batch}-chains{chains}-seed{seed}.log", "w")
        procs[name] = graph.start_node(
            pkg,
            exe,
            env,
            pfile(pkg) + graph.param_args(params),
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    t0 = time.perf_counter()
    stats = {}
    try:
        while procs["mh_sampler"].poll() is None:
            for name, p in procs.items():
                try:
                    stats[name] = proc_stats(p.pid)
                except OSError:
                    pass
            time.sleep(0.2)
            if time.perf_counter() - t0 > 600:
                raise TimeoutError(f"seed {seed} did not finish")
        wall = time.perf_counter() - t0
    finally:
        graph.stop(list(procs.values()), signal.SIGINT)
    s = json.loads((out / "summary.json").read_text())
    return {
        "seed": seed,
        "solved": s["solved"],
        "wall_time_s": s["wall_time_s"],
        "process_wall_s": wall,
        "episodes_to_solve": s["training_episodes_to_solve"],
        "procs": {n: {"rss_mb": r, "cpu_share": cpu / wall} for n, (r, cpu) in stats.items()},
    }


def solve_inprocess(seed: int, batch: int, chains: int = 1) -> dict:
    t0 = time.perf_counter()
    run = train_inprocess("CartPole-v1", seed, TrainConfig(chains=chains), batch_size=batch)
    return {
        "seed": seed,
        "solved": run.final_eval["solved"],
        "wall_time_s": time.perf_counter() - t0,
        "episodes_to_solve": run.episodes_to_solve,
    }


def solve_config(spec: str) -> tuple[int, int]:
    """ "64" -> (64, 1); "8x4" -> batch 8 with 4 chains."""
    batch, _, chains = spec.partition("x")
    return int(batch), int(chains or 1)


def solve_key(batch: int, chains: int) -> str:
    return f"solve.B{batch}" + (f".chains{chains}" if chains > 1 else "")


# -- report ----------------------------------------------------------------------------------------
def default_batch_note() -> str:
    """What `make train` runs by default, and why (the header of results.md)."""
    return (
        f"`make train` default: `BATCH` empty = auto = B = {AUTO_BATCH} episodes per state "
        f"message with the Gymnasium bridge, B = 1 with the real-time rig emulator (one rig). "
        f"The chain does not depend on B (tests/integration/test_batched.py); a batch only runs "
        f"more episodes per round trip, and the per-message cost dominates at B = 1 (the "
        f"throughput rows). The 100 test episodes, most of a CartPole run's plant steps, then "
        f"run in one round instead of one after the other; training and validation run 2 "
        f"episodes per generation whatever B is (more with `chains:=N`, which changes the run)."
    )


def markdown(r: dict, before: dict | None = None) -> str:
    """The table of results.md; with `before` (an earlier results.json: bench/baseline.json),
    its figures in two more columns, for the same rows."""

    def cols(x: dict | None, row: str) -> list[str]:
        """[over ROS, in-process, ROS / in-process] of one row in results `x`, "—" if absent."""
        try:
            return ROWS[row](x)
        except (KeyError, TypeError, ZeroDivisionError):
            return ["—", "—", "—"]

    ROWS = {  # noqa: N806  (row label -> its cells, from any results dict)
        "state→action round trip p50 / p99 (plant side: message objects, rclpy executor)": (
            lambda x: [f"{x['roundtrip.p50_ms']:.3f} / {x['roundtrip.p99_ms']:.3f} ms", "—", "—"]
        ),
        "state→action round trip p50 / p99 (plant side: bytes, lean loop, as the plants)": (
            lambda x: [
                f"{x['roundtrip.raw.p50_ms']:.3f} / {x['roundtrip.raw.p99_ms']:.3f} ms",
                "—",
                "—",
            ]
        ),
    }
    for b in r["batches"]:
        k = f"throughput.B{b}"
        ROWS[f"env steps/s at B={b}"] = lambda x, k=k: [
            f"{x[k + '.ros_steps_per_s']:,.0f}",
            f"{x[k + '.inprocess_steps_per_s']:,.0f}",
            f"{x[k + '.ros_over_inprocess_ratio']:.1%}",
        ]
    ROWS["throughput runs: states re-sent / actions re-sent / inputs dropped (lost messages)"] = (
        lambda x: [
            " / ".join(
                str(sum(x[f"throughput.B{b}.{what}"] for b in x["batches"]))
                for what in ("states_resent", "actions_resent", "dropped")
            ),
            "—",
            "—",
        ]
    )
    for spec in r["solve_configs"]:
        b, ch = solve_config(spec)
        k, n = solve_key(b, ch), len(r["seeds"])
        what = f"B={b}" + (f", {ch} chains" if ch > 1 else "")
        ROWS[f"wall time to a solved CartPole, {what}, median of {n} seeds"] = lambda x, k=k, n=n: [
            f"{x[k + '.ros_median_s']:.1f} s ({x[k + '.ros_solved']}/{n} solved)",
            f"{x[k + '.inprocess_median_s']:.2f} s ({x[k + '.inprocess_solved']}/{n} solved)",
            f"{x[k + '.ros_median_s'] / x[k + '.inprocess_median_s']:.1f}× slower",
        ]
        ROWS[f"episodes to solve, {what}, median (solved runs)"] = lambda x, k=k: [
            f"{x[k + '.ros_median_episodes']}",
            f"{x[k + '.inprocess_median_episodes']}",
            "",
        ]
    for name in ("gym_bridge", "snn_policy", "mh_sampler"):
        ROWS[f"{name}: peak RSS / CPU share (solve runs, {r['solve_configs'][-1]})"] = (
            lambda x, name=name: [
                f"{x[f'rss_mb.{name}']:.0f} MB / {x[f'cpu_share.{name}']:.0%}",
                "—",
                "—",
            ]
        )
    head = "| figure | over ROS | in-process | ROS / in-process |"
    rule = "|---|---|---|---|"
    lines = [
        f"Benchmark ({r['machine.cpus']} CPUs, Python {r['machine.python']}, {r['machine.date']})",
        "",
        default_batch_note(),
        "",
    ]
    if before is not None:
        lines += [
            f"The last two columns are the figures before issue #16 (raw CDR step messages, array "
            f"bookkeeping in the nodes, the lean wait loop): `bench/baseline.json`, taken "
            f"{before.get('machine.date', '?')} on the same machine.",
            "",
        ]
        head += " before #16: over ROS | before #16: ROS / in-process |"
        rule += "---|---|"
    lines += [head, rule]
    for row in ROWS:
        cells = cols(r, row)
        if before is not None:
            old = cols(before, row)
            cells += [old[0], old[2]]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench")
    ap.add_argument("--roundtrips", type=int, default=2000)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument(
        "--solve",
        nargs="+",
        default=["64", "8x4"],
        metavar="B[xCHAINS]",
        help="batch sizes (and chains) of the time-to-solve runs",
    )
    args = ap.parse_args()
    print(f"[bench] {default_batch_note()}", flush=True)
    out = Path(args.out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    r = {
        "machine.cpus": os.cpu_count(),
        "machine.python": platform.python_version(),
        "machine.date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "batches": args.batches,
        "seeds": args.seeds,
        "solve_configs": args.solve,
    }
    print("[bench] round trip ...", flush=True)
    r.update(roundtrip(args.roundtrips, logs))
    theta = good_theta()
    for b in args.batches:
        episodes = max(6, 2 * b)
        print(f"[bench] throughput B={b} ({episodes} episodes) ...", flush=True)
        ros, detail = throughput_ros(theta, b, episodes, logs)
        inproc = throughput_inprocess(theta, b, episodes)
        k = f"throughput.B{b}"
        r.update(
            {
                f"{k}.ros_steps_per_s": ros,
                f"{k}.inprocess_steps_per_s": inproc,
                f"{k}.ros_over_inprocess_ratio": ros / inproc,
                f"{k}.steps": detail["steps"],
                **{f"{k}.{name}": n for name, n in detail["lost"].items()},
            }
        )
        for name, (rss, cpu) in detail["procs"].items():
            r[f"{k}.rss_mb.{name}"] = rss
            r[f"{k}.cpu_share.{name}"] = cpu / detail["wall_s"]
    for spec in args.solve:
        b, ch = solve_config(spec)
        print(f"[bench] time to solve, B={b}, {ch} chain(s), seeds {args.seeds} ...", flush=True)
        ros = [solve_ros(s, b, logs, ch) for s in args.seeds]
        inproc = [solve_inprocess(s, b, ch) for s in args.seeds]
        k = solve_key(b, ch)

        def median_episodes(runs):
            return statistics.median(
                [x["episodes_to_solve"] for x in runs if x["solved"]] or [None]
            )

        r.update(
            {
                f"{k}.ros_median_s": statistics.median(x["wall_time_s"] for x in ros),
                f"{k}.inprocess_median_s": statistics.median(x["wall_time_s"] for x in inproc),
                f"{k}.ros_solved": sum(x["solved"] for x in ros),
                f"{k}.inprocess_solved": sum(x["solved"] for x in inproc),
                f"{k}.ros_median_episodes": median_episodes(ros),
                f"{k}.inprocess_median_episodes": median_episodes(inproc),
                f"{k}.ros_runs": ros,
                f"{k}.inprocess_runs": inproc,
            }
        )
        for name in ("gym_bridge", "snn_policy", "mh_sampler"):
            r[f"rss_mb.{name}"] = max(x["procs"][name]["rss_mb"] for x in ros)
            r[f"cpu_share.{name}"] = statistics.median(x["procs"][name]["cpu_share"] for x in ros)
    (out / "results.json").write_text(json.dumps(r, indent=2) + "\n")
    baseline = out / "baseline.json"  # the figures of an earlier run, shown next to these
    before = json.loads(baseline.read_text()) if baseline.is_file() else None
    (out / "results.md").write_text(markdown(r, before))
    print(markdown(r, before))
    return 0


if __name__ == "__main__":
    sys.exit(main())
