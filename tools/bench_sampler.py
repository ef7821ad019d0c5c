#!/usr/bin/env python3
"""`make bench-sampler`: how many worker pairs one sampler can feed, from its measured cost.

One sampler serves every worker pair of a run, on one thread, so it is the part that does not
scale out.  This bench runs the launcher's `train` (the graph of `make train`, on loopback) and
reads the CPU time of the mh_sampler_node process (and of the recorder's) from /proc while it
trains, against the episode counts of its progress lines:

* per episode, with 4 chains (8 training episodes per generation) and with 64 chains (128 per
  generation; one batch of the bridge, B = 128, runs a generation), so that the cost per
  generation (the chains' step, the checkpoint) and the cost per contract message (one
  request and one result per episode) come apart;
* per second while nothing runs (discovery, graph checks, /diagnostics), with 1, 2, 4, 8 and
  12 pairs: it grows faster than the number of pairs, so it is fitted as a + b N + c N^2;
* the recorder's cost per recorded message (with the plant/state and policy/action topics).

From these it works out the number of worker pairs at which the sampler (and the recorder)
would need a whole core: for a real-time rig (50 Hz, the episode length measured here) and a
simulated pair.  All runs: CartPole-v1, seed 50, no validation, no early stop.

Writes <out>/sampler.json and <out>/sampler.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from snn_mh_launch import graph

TICK = os.sysconf("SC_CLK_TCK")
RIG_PERIOD_S = 0.02  # the CartPole rig's control period (rig_emulator, 50 Hz)
PROGRESS = re.compile(r"progress: (\w+) \| (\d+)/\d+ episodes")
CORE = 1.0  # the sampler and the recorder are single-threaded: one core each
SEED = 50  # neither a study seed (0-19) nor too large for 64 chains (seed * chains + c < 4000)
FEW, MANY = 4, 64  # chains of the two training runs: 8 and 128 training episodes per generation
IDLE_WORKERS = (1, 2, 4, 8, 12)  # worker pairs of the idle readings
DOMAINS = iter(())  # ROS domain ids of the runs (main: --domain, else random)


def cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (0.0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK


def child_named(parent: int, word: str, timeout: float = 120.0) -> int:
    """The pid of the launcher's child whose command line holds `word`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = (task / "children").read_text().split()
            except OSError:
                continue
            for pid in map(int, children):
                try:
                    if word in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                        return pid
                except OSError:
                    continue
        time.sleep(0.1)
    raise RuntimeError(f"no {word} process under the launcher after {timeout} s")


def launcher(out: Path, workers: int, batch: int, episodes: int, extra: list[str], record: bool):
    cmd = [
        str(graph.resolve_executable("snn_mh_launch", "train", os.environ)),
        "--seed",
        str(SEED),
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--domain-id",
        str(next(DOMAINS)),
        "--record",
        "1" if record else "0",
        "--workers",
        str(workers),
        "--batch",
        str(batch),
        "--sampler-param",
        "validation:=false",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "test_episodes:=2",
    ]
    for item in extra:
        cmd += ["--sampler-param", item]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )


def training_run(
    logs: Path,
    name: str,
    workers: int,
    batch: int,
    chains: int,
    episodes: int,
    record: bool = False,
) -> dict:
    """CPU of the sampler (and recorder) at every progress line of the training phase."""
    out = logs / name
    proc = launcher(out, workers, batch, episodes, [f"chains:={chains}"], record)
    sampler = child_named(proc.pid, "mh_sampler_node")
    recorder = child_named(proc.pid, "recorder_node") if record else None
    samples, start, text = [], None, []
    for line in proc.stdout:
        text.append(line)
        now = time.monotonic()
        if start is None and "training CartPole-v1 on plant" in line:
            start = (now, cpu_s(sampler), 0, cpu_s(recorder) if recorder else 0.0)
        match = PROGRESS.search(line)
        if match and start is not None and match[1] == "training":
            samples.append(
                (now, cpu_s(sampler), int(match[2]), cpu_s(recorder) if recorder else 0.0)
            )
    # training runs from its start to its last progress line (the test and the run folder's
    # files come after it and are left out)
    end = samples[-1] if samples else None
    if proc.wait() != 0 or start is None or end is None or end[2] == 0:
        raise RuntimeError(f"{name}: exit {proc.returncode}\n{''.join(text)[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    counters = summary["counters"]
    result = {
        "workers": workers,
        "batch": batch,
        "chains": chains,
        "episodes": end[2] - start[2],
        "training_wall_s": end[0] - start[0],
        "sampler_cpu_s": end[1] - start[1],
        "env_steps": counters["env_steps"],
        "steps_per_episode": summary["plant_steps"]["training"]
        / max(1, summary["plant_episodes"]["training"]),
    }
    result["generations"] = result["episodes"] / (2 * chains)  # evals_per_iteration 1
    # the cost per episode in the first and the second half of training (the checkpoint grows)
    points = [start, *samples]
    half = [p for p in points if p[2] <= result["episodes"] / 2][-1]
    for label, a, b in (("first_half", start, half), ("second_half", half, end)):
        if b[2] > a[2]:
            result[f"sampler_cpu_ms_per_episode_{label}"] = 1000 * (b[1] - a[1]) / (b[2] - a[2])
    if recorder:
        from snn_mh_bag import bag_run  # noqa: PLC0415  (the sourced workspace)

        topics = bag_run.completeness(out / "bag")["topics"]
        result["recorded_messages"] = sum(v["recorded"] for v in topics.values())
        result["recorder_cpu_s"] = end[3] - start[3]
        step_topics = sum(
            v["recorded"]
            for t, v in topics.items()
            if t.endswith(("/plant/state", "/policy/action"))
        )
        result["recorded_step_messages"] = step_topics
    return result


def idle_run(logs: Path, workers: int, seconds: float) -> dict:
    """The sampler with `workers` ready pairs and nothing to do (min_workers one more)."""
    out = logs / f"idle-{workers}"
    proc = launcher(out, workers, 1, 10, [f"min_workers:={workers + 1}"], record=False)
    sampler = child_named(proc.pid, "mh_sampler_node")
    ready = threading.Event()
    text = []

    def pump():
        for line in proc.stdout:
            text.append(line)
            if f"{workers} of min_workers={workers + 1} workers ready" in line:
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    if not ready.wait(180):
        os.killpg(proc.pid, signal.SIGTERM)
        raise RuntimeError(f"idle-{workers}: workers not ready\n{''.join(text)[-3000:]}")
    time.sleep(2.0)
    t0, c0 = time.monotonic(), cpu_s(sampler)
    time.sleep(seconds)
    t1, c1 = time.monotonic(), cpu_s(sampler)
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(60)
    return {"workers": workers, "seconds": t1 - t0, "sampler_cpu_s": c1 - c0}


def fit(runs: dict, idle: list[dict]) -> dict:
    """The idle cost as a + b N + c N^2 (least squares over the idle readings: it grows faster
    than the number of pairs); costs per episode, generation and message."""
    n = np.array([i["workers"] for i in idle], dtype=float)
    rate = np.array([i["sampler_cpu_s"] / i["seconds"] for i in idle])
    c, b, a = (float(x) for x in np.polyfit(n, rate, 2))
    if c < 0:  # no growth beyond linear in the readings: a straight line
        c, (b, a) = 0.0, (float(x) for x in np.polyfit(n, rate, 1))

    def background(workers):
        return a + b * workers + c * workers**2

    def net_per_episode(r):
        bg = background(r["workers"]) * r["training_wall_s"]
        return max(r["sampler_cpu_s"] - bg, 0.0) / r["episodes"]

    one, many = runs[f"chains{FEW}"], runs[f"chains{MANY}"]
    e1, e16 = net_per_episode(one), net_per_episode(many)
    g1, g16 = one["generations"] / one["episodes"], many["generations"] / many["episodes"]
    # per episode = per-generation cost x generations per episode + 2 messages x per-message cost
    per_generation = (e1 - e16) / (g1 - g16) if g1 != g16 else 0.0
    per_message = max(e16 - per_generation * g16, 0.0) / 2
    return {
        "sampler_background.a_s_per_s": a,
        "sampler_background.b_s_per_s_per_worker": b,
        "sampler_background.c_s_per_s_per_worker2": c,
        f"sampler_cpu_s_per_episode_chains{FEW}": e1,
        f"sampler_cpu_s_per_episode_chains{MANY}": e16,
        "sampler_cpu_s_per_generation": per_generation,
        "sampler_cpu_s_per_message": per_message,
    }


def saturation(r: dict, per_episode: float, episodes_per_s: float) -> float:
    """Worker pairs N at which the sampler needs a whole core: the idle cost a + b N + c N^2
    plus N pairs' episodes, N x episodes_per_s x per_episode, reach CORE."""
    a, b, c = (
        r[f"sampler_background.{k}"]
        for k in ("a_s_per_s", "b_s_per_s_per_worker", "c_s_per_s_per_worker2")
    )
    linear = b + episodes_per_s * per_episode
    if c == 0:
        return (CORE - a) / linear if linear > 0 else math.inf
    return (-linear + math.sqrt(linear**2 + 4 * c * (CORE - a))) / (2 * c)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench")
    ap.add_argument("--generations", type=int, default=16, help="generations of each training run")
    ap.add_argument("--domain", type=int, default=None, help="first ROS_DOMAIN_ID (default random)")
    ap.add_argument("--idle-s", type=float, default=15.0, help="seconds of each idle reading")
    args = ap.parse_args()
    global DOMAINS
    first = args.domain if args.domain is not None else graph.pick_domain_id()
    DOMAINS = (1 + (first - 1 + i) % 200 for i in range(1000))
    out = Path(args.out).resolve()
    logs = out / "logs" / "sampler"
    logs.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()[0]
    print(f"[bench-sampler] idle sampler with {IDLE_WORKERS} worker pairs ...", flush=True)
    idle = [idle_run(logs, n, args.idle_s) for n in IDLE_WORKERS]
    runs = {}
    for chains in (FEW, MANY):
        print(f"[bench-sampler] {chains} chains, batch 128 ...", flush=True)
        episodes = 2 * chains * args.generations
        runs[f"chains{chains}"] = training_run(logs, f"chains{chains}", 1, 128, chains, episodes)
    print("[bench-sampler] 1 chain, batch 1, recorder with step topics ...", flush=True)
    runs["lockstep"] = training_run(logs, "lockstep", 1, 1, 1, 40, record=True)
    f = fit(runs, idle)
    lock = runs["lockstep"]
    steps_per_episode = lock["steps_per_episode"]
    rig_episodes_per_s = 1.0 / (steps_per_episode * RIG_PERIOD_S)
    sim_episodes_per_s = lock["episodes"] / lock["training_wall_s"]
    recorder_per_message = lock["recorder_cpu_s"] / max(1, lock["recorded_messages"])
    step_messages_per_episode = lock["recorded_step_messages"] / max(1, lock["episodes"])
    r = {
        "machine.cpus": os.cpu_count(),
        "machine.date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine.load_1min": load_before,
        "idle": idle,
        "runs": runs,
        **f,
        "steps_per_episode": steps_per_episode,
        "rig_episodes_per_s": rig_episodes_per_s,
        "sim_episodes_per_s": sim_episodes_per_s,
        "recorder_cpu_s_per_message": recorder_per_message,
    }
    for label, rate in (("rig", rig_episodes_per_s), ("sim", sim_episodes_per_s)):
        for chains in (FEW, MANY):
            r[f"saturation.{label}.chains{chains}"] = saturation(
                r, f[f"sampler_cpu_s_per_episode_chains{chains}"], rate
            )
        # the recorder with the step topics: every step is 2 messages (state, action)
        r[f"recorder_saturation.{label}.steps"] = CORE / (
            rate * (step_messages_per_episode + 2) * recorder_per_message
        )
        r[f"recorder_saturation.{label}.no_steps"] = CORE / (rate * 2 * recorder_per_message)
    (out / "sampler.json").write_text(json.dumps(r, indent=2) + "\n")
    (out / "sampler.md").write_text(report(r, args) + "\n")
    print(report(r, args))
    return 0


def advice(r: dict, rigs: int) -> str:
    """What a user with `rigs` real-time rigs should run, from the measured saturation."""
    chains = max(1, math.ceil(rigs / 2))  # 2 x chains training episodes per generation
    n_sat = r[f"saturation.rig.chains{MANY if chains > FEW else FEW}"]
    rec = r["recorder_saturation.rig.steps"]
    samplers = max(1, math.ceil(rigs / n_sat))
    line = (
        f"**{rigs} rigs**: `chains:={chains}` (2 × {chains} = {2 * chains} training episodes per "
        f"generation, at least one per rig), `min_workers:={rigs}`; "
    )
    if samplers == 1 and n_sat >= 2 * rigs:
        line += f"one sampler is enough (it would saturate at about {n_sat:,.0f} rigs)"
    elif samplers == 1:
        line += (
            f"one sampler would saturate at about {n_sat:,.0f} rigs, less than twice as many, "
            f"and that figure is carried on from at most {max(IDLE_WORKERS)} pairs: run one "
            f"sampler and watch its CPU, or split the rigs into 2 runs (a sampler each, its "
            f"own ROS_DOMAIN_ID and seed)"
        )
    else:
        line += (
            f"one sampler saturates at about {n_sat:,.0f} rigs: split them into {samplers} runs "
            f"(a sampler each, its own ROS_DOMAIN_ID and seed)"
        )
    if rigs > rec:
        line += (
            f"; record with `RECORD_STEPS=0` (with the step topics one recorder saturates at "
            f"about {rec:,.0f} rigs)"
        )
    return line + "."


def report(r: dict, args) -> str:
    runs = r["runs"]
    ms = 1000.0
    lines = [
        "# One sampler: cost and saturation (`make bench-sampler`, generated)",
        "",
        f"{r['machine.cpus']} CPUs, {r['machine.date']}, 1-min load {r['machine.load_1min']:.1f} "
        "at the start (a shared machine: CPU times, not wall times, are what counts here). "
        f"CartPole-v1, seed {SEED}, no validation, no early stop; the launcher's `train` on "
        "loopback; CPU time of the mh_sampler_node process from /proc.",
        "",
        "| run | workers | batch | chains | training episodes | generations | training wall "
        "time | sampler CPU | sampler CPU per episode (1st half / 2nd half) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, x in runs.items():
        halves = " / ".join(
            f"{x[k] * 1:.2f} ms"
            for k in (
                "sampler_cpu_ms_per_episode_first_half",
                "sampler_cpu_ms_per_episode_second_half",
            )
            if k in x
        )
        lines.append(
            f"| {name} | {x['workers']} | {x['batch']} | {x['chains']} | {x['episodes']} | "
            f"{x['generations']:.1f} | {x['training_wall_s']:.1f} s | {x['sampler_cpu_s']:.2f} s | "
            f"{ms * x['sampler_cpu_s'] / x['episodes']:.2f} ms ({halves}) |"
        )
    idle = ", ".join(
        f"{i['workers']} pair(s): {ms * i['sampler_cpu_s'] / i['seconds']:.1f} ms/s"
        for i in r["idle"]
    )
    many = runs[f"chains{MANY}"]
    growth = (
        many["sampler_cpu_ms_per_episode_second_half"]
        / many["sampler_cpu_ms_per_episode_first_half"]
    )
    lines += [
        "",
        f"Idle sampler (workers ready, nothing to run): {idle}. In the {MANY}-chain run an "
        f"episode of the second half cost {growth:.1f}× one of the first: the checkpoint, "
        "written after every generation, holds the whole episode log, so a longer run costs "
        "more per episode.",
        "",
        "| cost of the sampler | CPU |",
        "|---|---|",
        f"| per episode, {FEW} chains (background removed) | "
        f"{ms * r[f'sampler_cpu_s_per_episode_chains{FEW}']:.2f} ms |",
        f"| per episode, {MANY} chains (background removed) | "
        f"{ms * r[f'sampler_cpu_s_per_episode_chains{MANY}']:.2f} ms |",
        f"| per generation (chain step, checkpoint) | "
        f"{ms * r['sampler_cpu_s_per_generation']:.2f} ms |",
        f"| per contract message (a request or a result; 2 per episode) | "
        f"{ms * r['sampler_cpu_s_per_message']:.2f} ms |",
        f"| idle, with N pairs (discovery, graph checks, /diagnostics): a + b N + c N² | "
        f"a = {ms * r['sampler_background.a_s_per_s']:.1f} ms/s, "
        f"b = {ms * r['sampler_background.b_s_per_s_per_worker']:.2f} ms/s, "
        f"c = {ms * r['sampler_background.c_s_per_s_per_worker2']:.3f} ms/s |",
        f"| recorder, per recorded message | {ms * r['recorder_cpu_s_per_message']:.3f} ms |",
        "",
        "## Where one sampler saturates",
        "",
        f"A worker pair that runs one episode at a time delivers episodes at a rate r; with N "
        f"pairs the sampler needs a + b N + c N² + N r × (CPU per episode) of a core, and it "
        f"saturates where that reaches 1. A real-time rig at 50 Hz with the "
        f"{r['steps_per_episode']:.0f} steps per episode measured in the lockstep run delivers "
        f"r = {r['rig_episodes_per_s']:.3f} episodes/s; a simulated pair (gym_bridge B = 1, on "
        f"this machine) r = {r['sim_episodes_per_s']:.2f} episodes/s. The idle cost is the "
        f"least-squares quadratic through the readings with "
        f"{', '.join(map(str, IDLE_WORKERS))} pairs, carried on to N: an extrapolation, not a "
        "run with that many pairs.",
        "",
        f"| worker pair | episodes/s | sampler saturates at, {FEW} chains | ... {MANY} chains | "
        "recorder saturates at, with step topics | ... `RECORD_STEPS=0` |",
        "|---|---|---|---|---|---|",
    ]
    for label, name, rate in (
        ("rig", "real-time rig, 50 Hz", r["rig_episodes_per_s"]),
        ("sim", "simulated, B = 1", r["sim_episodes_per_s"]),
    ):
        lines.append(
            f"| {name} | {rate:.3f} | {r[f'saturation.{label}.chains{FEW}']:,.0f} pairs | "
            f"{r[f'saturation.{label}.chains{MANY}']:,.0f} pairs | "
            f"{r[f'recorder_saturation.{label}.steps']:,.0f} pairs | "
            f"{r[f'recorder_saturation.{label}.no_steps']:,.0f} pairs |"
        )
    lines += [
        "",
        "A generation has 2 × chains × evals_per_iteration training episodes and waits for "
        "all of them, so with N pairs use at least N / 2 chains (evals 1) or every generation "
        "leaves pairs idle. Worker pairs beyond one sampler's saturation need more samplers, "
        "i.e. more runs: each sampler is one run with its own ROS_DOMAIN_ID (and seed).",
        "",
        "## What to run",
        "",
        f"- {advice(r, 10)}",
        f"- {advice(r, 100)}",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
