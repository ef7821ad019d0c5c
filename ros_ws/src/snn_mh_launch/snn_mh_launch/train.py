"""One training: a plant, snn_policy and mh_sampler (and the recorder) as processes over DDS.

    ros2 run snn_mh_launch train --out runs/x [--env CartPole-v1] [--seed 0] [--plant gym|emulator]

This is what `make train` calls (`ros2 launch snn_mh_launch train.launch.py` starts the same
graph on a full ROS install: both take it from tables.train_plan).  The plant is gym_bridge
(a Gymnasium env in lockstep, `--plant gym`), the real-time cart-pole rig emulator
(`--plant emulator`) or a command of your own (`--plant-cmd`); sampler and policy are the same
either way.

The steps, in order: check the arguments and that the run folder can be written; pick a
ROS_DOMAIN_ID and confine discovery to loopback; start the recorder and wait until it listens;
start one plant + policy pair per worker; start the sampler once the recorder has matched every
contract topic; watch every node until the sampler ends: a node that exits before training is
under way ends the run at once with that node's own error line and exit code; a plant, policy
or recorder that dies mid-run is restarted (`--restart 0`: the run ends instead), the recorder
into the next bag.N.  Then the others are stopped, the bags checked, and the run's budget line
printed.  Ctrl-C or SIGTERM stops all of them (exit 130); if this launcher is killed, the nodes
get SIGTERM from the kernel.  Exit codes: docs/faults.md (snn_mh_contract.node_support).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from snn_mh_contract.node_support import EXIT_CONFIG_ERROR, EXIT_INTERRUPTED
from snn_mh_core import run_folder
from snn_mh_core.run_folder import budget_line, deadline_line
from snn_mh_core.warm_start import summary_line
from snn_mh_launch import cli, graph, tables

TOOL = "train"
RUN_FILES = (*run_folder.RUN_FILES, "report", "logs")  # what a finished run leaves


def say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def parse_args(argv=None):
    args = cli.parser(TOOL, tables.TRAIN_ARGUMENTS, __doc__).parse_args(argv)
    args.batch_requested = args.batch
    return args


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


def check_bags(out: Path, record_steps: bool, env: dict) -> None:
    """bag_check on all bags of the run together, and one warning line if they do not hold
    every message the nodes published (or cannot be read): the run folder is complete either
    way, so the launcher's exit code stays 0; `make report` refuses bags that lack the run."""
    bags = run_bags(out)
    excluded = [] if record_steps else [f"/{t}" for t in tables.STEP_TOPICS]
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


class Training:
    """One training's graph, step by step (run() calls them in order)."""

    def __init__(self, args, plan: tables.TrainPlan, out: Path, env: dict):
        self.args, self.plan, self.out, self.env = args, plan, out, env
        self.logs = out / "logs"
        self.nodes = graph.Supervisor(env, restart=bool(args.restart), say=say)
        self.bags: list[Path] = []
        self.recorder: graph.SupervisedNode | None = None
        self.interrupted: list[int] = []
        self.failed = False  # a node other than the sampler ended the run (and said so)

    def supervised(self, start: tables.NodeStart, ros_args=None, log: bool = True):
        log_file = self.logs / f"{start.name}.log" if log else None
        return graph.SupervisedNode.of(start, self.env, log_file, ros_args)

    def on_signal(self, signum, _frame):
        self.interrupted.append(signum)
        self.nodes.stop()

    def start_recorder(self) -> None:
        """The recorder first, into the next bag at every (re)start; the plants wait until it
        listens (its own "ready": a resumed run's recorder.log holds the first run's lines too)."""
        start = self.plan.recorder

        def recorder_args():
            self.bags.append(tables.next_bag(self.out))
            start.params["output_dir"] = str(self.bags[-1])
            return start.ros_args(lambda package: graph.package_share(package, self.env))

        self.recorder = self.nodes.start(self.supervised(start, recorder_args))
        self.nodes.wait_for_line(self.recorder, "; ready")

    def start_workers(self) -> None:
        for start in self.plan.workers:  # one policy + plant pair per worker namespace
            self.nodes.start(self.supervised(start))

    def wait_until_recorded(self) -> None:
        """Every message of the run must reach the bag: the sampler starts once the recorder
        has matched every contract topic's publisher."""
        needed = list(tables.RECORDED_TOPICS)
        needed += list(tables.STEP_TOPICS) if self.args.record_steps else []
        for ns in self.plan.namespaces:
            for topic in needed:
                self.nodes.wait_for_line(self.recorder, f"matched {ns}/{topic}\n")

    def run_sampler(self) -> int:
        sampler = self.nodes.start(self.supervised(self.plan.sampler, log=False))
        self.nodes.running = True  # from here a plant, policy or recorder that dies is restarted
        while sampler.proc.poll() is None and not self.interrupted:
            self.nodes.check(ignore=(sampler,))
            time.sleep(0.2)
        return sampler.proc.wait()

    def stop_all(self) -> None:
        self.nodes.stop([n for n in self.nodes.nodes if n is not self.recorder])
        if self.recorder is not None:
            self.nodes.stop([self.recorder], timeout=30)  # last, so it has every message

    def say_how_to_resume(self, rc) -> None:
        """A node that could not write (exit 4: the sampler at a checkpoint, or the recorder)
        left the run at its last complete checkpoint."""
        if rc == graph.EXIT_WRITE_FAILED and (self.out / "checkpoint.json").is_file():
            say(
                "[train] the run stopped at its last complete checkpoint: with space on "
                "the disk, the same command resumes it"
                + (f" and make recover BAG={self.bags[-1]} repairs its bag" if self.bags else "")
            )

    def run(self) -> int:
        """Start the graph, watch it until the sampler ends; the sampler's exit code."""
        try:
            if self.plan.recorder:
                self.start_recorder()
            self.start_workers()
            if self.plan.recorder:
                self.wait_until_recorded()
            return self.run_sampler()
        except (graph.NodeFailed, RuntimeError) as exc:  # a node died, or did not come up
            self.nodes.stop()
            if self.interrupted:
                return EXIT_INTERRUPTED
            say(f"[train] {exc}")
            rc = exc.node.proc.returncode if isinstance(exc, graph.NodeFailed) else 1
            self.failed = True
            self.say_how_to_resume(rc)
            return rc if rc and rc > 0 else 1
        finally:
            self.stop_all()

    def report(self, started: float) -> None:
        """What the run gave: its figures, its bags, and the budget line."""
        s = json.loads((self.out / "summary.json").read_text())
        print(
            f"[train] {s['env_id']} on {s['plant']}, seed {s['seed']}: {s['iterations']} "
            f"iterations, acceptance {s['acceptance_rate']:.2f}, solved on test={s['solved']}, "
            f"{time.monotonic() - started:.1f} s",
            flush=True,
        )
        if self.plan.recorder:
            for bag in self.bags:
                print(f"[train] bag: {bag} ({self.args.storage})", flush=True)
            check_bags(self.out, bool(self.args.record_steps), self.env)
            if len(self.bags) > 1:
                print(
                    f"[train] the recorder was restarted: the run is in {len(self.bags)} bags, "
                    f"with a gap at each restart",
                    flush=True,
                )
        print(f"[train] run folder: {self.out}", flush=True)
        if summary_line(s):  # a warm start's source, beside (never in) this run's figures
            print(f"[train] {summary_line(s)}", flush=True)
        if line := deadline_line(s):  # a real-time plant that missed deadlines says so
            print(f"[train] {line}", flush=True)
        print(f"[train] {budget_line(s)}", flush=True)  # what the plant paid, and the test


def train(argv=None) -> int:
    args = parse_args(argv)
    plant_cmd = shlex.split(args.plant_cmd) if args.plant_cmd else None
    out = Path(args.out or tables.default_run_folder(args.env, args.seed)).resolve()
    try:
        plan = tables.train_plan(vars(args), str(out), plant_cmd)
    except ValueError as exc:
        say(f"[train] {exc}")
        return EXIT_CONFIG_ERROR
    try:
        note = prepare_run_folder(out)
        (out / "logs").mkdir(exist_ok=True)
    except OSError as exc:
        say(f"[train] cannot use run folder {out}: {exc.strerror or exc}")
        return EXIT_CONFIG_ERROR
    if note:
        print(f"[train] {note}", flush=True)
    domain = tables.pick_domain_id(args.domain_id)
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(out / "logs" / "ros")
    training = Training(args, plan, out, env)
    signal.signal(signal.SIGINT, training.on_signal)
    signal.signal(signal.SIGTERM, training.on_signal)
    print(
        f"[train] ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST run folder {out}",
        flush=True,
    )
    if plant_cmd:
        print(f"[train] plant: {' '.join(plant_cmd)}", flush=True)
    else:
        auto = " (auto)" if args.batch_requested == "auto" else ""
        name = tables.PLANTS[args.plant].node.name
        print(f"[train] plant {name}, {plan.batch} episode(s) per state message{auto}", flush=True)
    started = time.monotonic()
    code = training.run()
    if training.interrupted:
        say("[train] interrupted; all nodes stopped")
        return EXIT_INTERRUPTED
    if training.failed:
        return code
    if code != 0 or not (out / "summary.json").is_file():
        say(f"[train] mh_sampler failed with exit code {code}; logs in {training.logs}")
        training.say_how_to_resume(code)
        return code or 1
    training.report(started)
    return 0


def main(argv=None) -> int:
    return cli.finish(TOOL, train(argv))


if __name__ == "__main__":
    sys.exit(main())
