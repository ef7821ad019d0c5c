#!/usr/bin/env python3
"""Run one training as containers (`make docker-train`): the sampler, N worker containers (a
plant and snn_policy each, in /w0 .. /w<N-1>) and the bag recorder, with docker compose.

Each container has its own network namespace on one compose network of its own: a bridge
with an explicit subnet and `internal: true` (no route out of it).  DDS discovery stays on
that network: every container gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (no multicast)
and ROS_STATIC_PEERS naming the other containers' fixed addresses, so participants find
each other by unicast to those addresses only (docs/distributed.md says why).  The run folder
is a bind mount at the same path as on the host, so the host reads the run and the bag as
they are written.

The order is `make train`'s: recorder and workers first, the sampler once the recorder has
matched every worker's contract topics.  A worker container that dies mid-run is not
restarted; the sampler re-runs its episodes on the others (the same chain).  A sampler that
dies leaves its checkpoint: the same command (same --out) resumes the run, into a new bag.
The compose project (containers and network) is removed at the end, also on failure or
Ctrl-C.  Exit code: the sampler's (2 bad parameter, 3 training failed, 137 killed, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import graph
import train_graph

from snn_mh_core.run_folder import budget_line

REPO = Path(__file__).resolve().parents[1]
PLANT = ("gym_bridge", "gym_bridge_node")
POLICY = ("snn_policy", "snn_policy_node")
SAMPLER = ("mh_sampler", "mh_sampler_node")
RECORDER = ("snn_mh_bag", "recorder_node")
START_TIMEOUT_S = 300.0  # containers of a loaded 2-core machine import rclpy slowly


def say(line: str) -> None:
    print(f"[docker-train] {line}", file=sys.stderr, flush=True)


def node(package: str, exe: str, params: dict, extra: list[str]) -> list[str]:
    """The image's `ros2 run`: docker/run-node.sh PACKAGE EXECUTABLE (the package's installed
    parameter file), then -p overrides (later wins), as train_graph does."""
    return [package, exe, *graph.param_args(params), *[a for x in extra for a in ("-p", x)]]


def subnet_of(domain: int) -> str:
    """Default compose subnet of a run: one /24 per ROS domain, so two runs never overlap."""
    return f"10.232.{domain}.0/24"


def addresses(subnet: str, workers: int) -> dict[str, str]:
    """Fixed container addresses: .2 recorder, .3 sampler, .10 + i worker i (.1 is the bridge)."""
    base = subnet.split("/")[0].rsplit(".", 1)[0]
    out = {"recorder": f"{base}.2", "sampler": f"{base}.3"}
    out.update({f"worker{i}": f"{base}.{10 + i}" for i in range(workers)})
    return out


def compose_file(args, out: Path, bag: Path | None, domain: int) -> dict:
    """The compose project of one run (written to <out>/logs/compose.yaml as JSON, which is
    YAML)."""
    ips = addresses(args.subnet, args.workers)
    environment = {
        "ROS_DOMAIN_ID": str(domain),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_STATIC_PEERS": ";".join(ips.values()),
    }
    volumes = [f"{out}:{out}"]
    if args.fastdds_profile:  # e.g. the tests' short DDS lease
        profile = Path(args.fastdds_profile).resolve()
        environment["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
        volumes.append(f"{profile}:{profile}:ro")

    def service(name: str, command: list[str]) -> dict:
        return {
            "image": args.image,
            "container_name": f"{args.project}-{name}",
            "hostname": name,
            "init": True,  # signals reach the nodes, children are reaped
            "user": f"{os.getuid()}:{os.getgid()}",  # the run folder stays the user's
            "environment": {**environment, "ROS_LOG_DIR": str(out / "logs" / "ros" / name)},
            "volumes": volumes,
            "networks": {"graph": {"ipv4_address": ips[name]}},
            "stop_grace_period": "30s" if name == "recorder" else "10s",
            "command": command,
        }

    services = {}
    if bag is not None:
        services["recorder"] = service(
            "recorder",
            [
                "run-node.sh",
                *node(
                    *RECORDER,
                    {
                        "output_dir": str(bag),
                        "storage": args.storage,
                        "record_steps": bool(args.record_steps),
                    },
                    [],
                ),
            ],
        )
    plant = {"env_id": args.env, "batch_size": args.batch}
    for i in range(args.workers):
        services[f"worker{i}"] = service(
            f"worker{i}",
            ["worker-pair.sh", f"/w{i}", *node(*PLANT, plant, args.plant_param), "--"]
            + node(*POLICY, {}, args.policy_param)[2:],
        )
    sampler = {
        "seed": args.seed,
        "episodes": args.episodes,
        "output_dir": str(out),
        "min_request_subscribers": 3 if bag is not None else 2,
        "workers": "auto",
        "min_workers": args.workers,  # every pair works from the first round
    }
    services["sampler"] = service(
        "sampler", ["run-node.sh", *node(*SAMPLER, sampler, args.sampler_param)]
    )
    return {
        "services": services,
        "networks": {
            "graph": {
                "name": f"{args.project}-graph",
                "driver": "bridge",
                "internal": True,  # no route out: the run's packets stay on this bridge
                "ipam": {"config": [{"subnet": args.subnet}]},
            }
        },
    }


def compose_command() -> list[str]:
    """`docker compose` where the plugin is there, else docker-compose (1.29 from Debian)."""
    if shutil.which("docker"):
        done = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if done.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise RuntimeError(
        "neither `docker compose` nor docker-compose is installed (make docker-engine)"
    )


class Project:
    """One run's compose project: up, logs, state, down."""

    def __init__(self, args, file: Path):
        self.args, self.file = args, file
        self.compose = compose_command() + ["-p", args.project, "-f", str(file)]
        self.followers: list[subprocess.Popen] = []

    def run(self, *words: str, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run([*self.compose, *words], capture_output=True, text=True)
        if check and done.returncode != 0:
            lines = [x for x in (done.stderr or done.stdout).splitlines() if x.strip()]
            raise RuntimeError(
                f"{' '.join(words[:1])}: {lines[-1] if lines else f'exit {done.returncode}'}"
            )
        return done

    def name(self, service: str) -> str:
        return f"{self.args.project}-{service}"

    def watch(self) -> None:
        """Follow the project's container exits (docker events: no polling) into self.died
        (service -> exit code) and self.exits (a queue of services, in order)."""
        self.died: dict[str, int] = {}
        self.exits: queue.Queue = queue.Queue()
        proc = subprocess.Popen(
            [
                "docker",
                "events",
                "--filter",
                "type=container",
                "--filter",
                "event=die",
                "--filter",
                f"label=com.docker.compose.project={self.args.project}",
                "--format",
                "{{.Actor.Attributes.name}} {{.Actor.Attributes.exitCode}}",
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        self.followers.append(proc)

        def pump():
            for line in proc.stdout:
                name, _, code = line.strip().rpartition(" ")
                service = name.removeprefix(f"{self.args.project}-")
                self.died[service] = int(code) if code.lstrip("-").isdigit() else -1
                self.exits.put(service)

        threading.Thread(target=pump, daemon=True).start()

    def next_exit(self) -> str:
        """The next service whose container exits (waits for it)."""
        while True:
            try:
                return self.exits.get(timeout=1.0)
            except queue.Empty:
                if self.followers[0].poll() is not None:
                    raise RuntimeError("docker events ended: the docker engine stopped") from None

    def follow(self, service: str, lines: queue.Queue | None, echo: bool) -> None:
        """A thread that follows a container's output: into `lines`, and/or to stdout."""
        proc = subprocess.Popen(
            ["docker", "logs", "-f", self.name(service)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.followers.append(proc)

        def pump():
            for line in proc.stdout:
                if lines is not None:
                    lines.put(line)
                if echo:
                    print(line, end="", flush=True)

        threading.Thread(target=pump, daemon=True).start()

    def save_logs(self, services: list[str], logs: Path) -> None:
        """Each container's whole output, appended to <run>/logs/<service>.log."""
        for service in services:
            done = subprocess.run(
                ["docker", "logs", self.name(service)], capture_output=True, text=True
            )
            if done.returncode == 0:
                with open(logs / f"{service}.log", "a") as fh:
                    fh.write(
                        f"----- {time.strftime('%Y-%m-%d %H:%M:%S')} [docker-train] {service}\n"
                    )
                    fh.write(done.stdout + done.stderr)

    def down(self) -> None:
        for proc in self.followers:
            if proc.poll() is None:
                proc.terminate()
        self.run("down", "--remove-orphans", "--timeout", "10", check=False)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="CartPole-v1", help="Gymnasium id (gym_bridge)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=400, help="training + validation budget")
    ap.add_argument("--out", required=True, help="run folder (an unfinished one is resumed)")
    ap.add_argument("--workers", type=int, default=1, help="worker containers (>= 1)")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (random 1..200)")
    ap.add_argument("--record", type=int, default=1, choices=(0, 1))
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    ap.add_argument("--record-steps", type=int, default=1, choices=(0, 1))
    ap.add_argument("--batch", type=train_graph.batch_arg, default="auto")
    ap.add_argument("--sampler-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--policy-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--plant-param", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--image", default="snn-mh:latest", help="the image (make docker-image)")
    ap.add_argument(
        "--subnet", default=None, help="the compose network's subnet (default 10.232.<domain>.0/24)"
    )
    ap.add_argument(
        "--project", default=None, help="compose project name (default snnmh-d<domain>)"
    )
    ap.add_argument(
        "--fastdds-profile",
        default=os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", ""),
        metavar="XML",
        help="a Fast DDS profile for every container (default $FASTRTPS_DEFAULT_PROFILES_FILE)",
    )
    return ap


def wait_until_recorder_matched(project: Project, lines: queue.Queue, args, services) -> None:
    """The recorder's "; ready", then "matched /wI/<topic>" for every worker's contract topics
    (train_graph's rule: every message of the run reaches the bag), while no container may
    exit."""
    wanted = {"; ready"}
    topics = ["plant/info", "policy/layout", "mh/episode_result"]
    topics += ["plant/state", "policy/action"] if args.record_steps else []
    wanted |= {f"matched /w{i}/{t}\n" for i in range(args.workers) for t in topics}
    seen = ""
    deadline = time.monotonic() + START_TIMEOUT_S
    while wanted:
        try:
            seen += lines.get(timeout=1.0)
        except queue.Empty:
            pass
        wanted = {w for w in wanted if w not in seen}
        for service in services:
            if service in project.died:
                raise RuntimeError(
                    f"{service} exited with code {project.died[service]} before training started"
                )
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"the recorder did not match every worker after {START_TIMEOUT_S:.0f} s "
                f"(missing: {sorted(w.strip() for w in wanted)})"
            )


def last_line(project: Project, service: str) -> str:
    done = subprocess.run(
        ["docker", "logs", "--tail", "20", project.name(service)], capture_output=True, text=True
    )
    text = [x.strip() for x in (done.stdout + done.stderr).splitlines() if x.strip()]
    errors = [x for x in text if "error" in x.lower()]
    return (errors or text or [""])[-1]


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        say("--workers must be >= 1")
        return 2
    args.batch = train_graph.resolve_batch(args.batch, "gym")
    domain = args.domain_id if args.domain_id is not None else graph.pick_domain_id()
    args.subnet = args.subnet or subnet_of(domain)
    args.project = args.project or f"snnmh-d{domain}"
    out = Path(args.out).resolve()
    try:
        note = train_graph.prepare_run_folder(out)
        logs = out / "logs"
        (logs / "ros").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        say(f"cannot use run folder {out}: {exc.strerror or exc}")
        return 2
    if note:
        say(note)
    if subprocess.run(["docker", "image", "inspect", args.image], capture_output=True).returncode:
        say(f"no image {args.image}: build it with make docker-image")
        return 2
    existing = subprocess.run(
        ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={args.project}"],
        capture_output=True,
        text=True,
    ).stdout.split()
    if existing:
        say(
            f"compose project {args.project} already has containers (another run on domain "
            f"{domain}?): pick another DOMAIN=, or remove them: docker rm -f $(docker ps -aq "
            f"--filter label=com.docker.compose.project={args.project})"
        )
        return 2
    bag = train_graph.next_bag(out) if args.record else None
    file = logs / "compose.yaml"
    file.write_text(json.dumps(compose_file(args, out, bag, domain), indent=2) + "\n")
    try:
        project = Project(args, file)
    except RuntimeError as exc:
        say(str(exc))
        return 2
    interrupted: list[int] = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    workers = [f"worker{i}" for i in range(args.workers)]
    first = (["recorder"] if bag else []) + workers
    say(
        f"project {args.project}: network {args.subnet} (internal), ROS_DOMAIN_ID={domain}, "
        f"{args.workers} worker container(s), run folder {out}"
    )
    started = time.monotonic()
    code = 1
    try:
        project.watch()
        project.run("up", "-d", "--no-color", *first)
        if bag is not None:
            lines: queue.Queue = queue.Queue()
            project.follow("recorder", lines, echo=False)
            wait_until_recorder_matched(project, lines, args, first)
        project.run("up", "-d", "--no-color", "--no-deps", "sampler")
        project.follow("sampler", None, echo=True)
        while (service := project.next_exit()) != "sampler":
            if service in workers:
                say(
                    f"{service} exited ({project.died[service]}); the sampler re-runs its "
                    "episodes on the others"
                )
            elif service == "recorder":
                say(f"the recorder exited ({project.died[service]}); the bag ends here")
        code = project.died["sampler"]
    except KeyboardInterrupt:
        code = 130
    except RuntimeError as exc:
        say(str(exc))
        for service in first:  # the container that ended the start, with its own line
            if service in project.died:
                say(f"{service}: {last_line(project, service)}")
                code = project.died[service] or 1
                break
    finally:
        # workers and sampler first, the recorder last, so it has every message
        project.run("stop", "--timeout", "10", "sampler", *workers, check=False)
        if bag is not None:
            project.run("stop", "--timeout", "30", "recorder", check=False)
        project.save_logs([*first, "sampler"], logs)
        project.down()
        say(f"removed the containers and network of {args.project}")
    if interrupted or code == 130:
        say("interrupted; all containers stopped")
        return 130
    summary = out / "summary.json"
    if code != 0 or not summary.is_file() or (out / "checkpoint.json").is_file():
        say(f"the sampler failed with exit code {code}; logs in {logs}")
        if (out / "checkpoint.json").is_file():
            say("the run stopped at its last complete checkpoint: the same command resumes it")
        return code or 1
    s = json.loads(summary.read_text())
    say(
        f"{s['env_id']}, seed {s['seed']}: {s['iterations']} iterations, solved on test="
        f"{s['solved']}, {time.monotonic() - started:.1f} s; run folder {out}"
    )
    if bag is not None:
        env = graph.workspace_env(domain)
        bags = train_graph.run_bags(out)
        excluded = [] if args.record_steps else ["/plant/state", "/policy/action"]
        check = subprocess.run(
            [str(graph.resolve_executable("snn_mh_bag", "bag_check", env)), *map(str, bags)]
            + [a for t in excluded for a in ("--exclude", t)],
            env=env,
        )
        if check.returncode != 0:
            say(f"warning: bag_check of {' '.join(map(str, bags))} exited {check.returncode}")
    print(f"[docker-train] {budget_line(s)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
