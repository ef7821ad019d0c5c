"""Run one training as containers: the recorder, N worker containers (a plant and snn_policy
each, in /w0 .. /w<N-1>) and the sampler, with docker compose.

    make docker-train WORKERS=4 SEED=0      (ros2 run snn_mh_launch docker_train --workers 4 ...)

The nodes, their parameter files and values come from the launcher's table
(snn_mh_launch.tables.train_plan, the one `make train` and train.launch.py use), with the
image's install tree; the options are the launcher's, less what a container run does not have
(--restart, --plant-cmd), plus the docker ones below.

Each container has its own network namespace on one compose network of its own: a bridge with
an explicit subnet and `internal: true` (no route out of it).  DDS discovery stays on that
network: every container gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (no multicast) and
ROS_STATIC_PEERS naming the containers' fixed addresses, so participants find each other by
unicast to those addresses only (docs/distributed.md says why).  The run folder is a bind mount
at the same path as on the host, so the host reads the run and the bag as they are written.

The order is `make train`'s: recorder and workers first, the sampler once the recorder has
matched every worker's contract topics.  A worker container that dies mid-run is not restarted;
the sampler re-runs its episodes on the others (the same chain).  A sampler that dies leaves
its checkpoint: the same command (same --out) resumes the run, into a new bag.  The compose
project (containers and network) is removed at the end, also on failure or Ctrl-C.  Exit code:
the sampler's (2 bad parameter, 3 training failed, 137 killed, ...), 130 when interrupted.
"""

from __future__ import annotations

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

from snn_mh_contract.node_support import EXIT_CONFIG_ERROR, EXIT_INTERRUPTED
from snn_mh_core.run_folder import budget_line
from snn_mh_launch import cli, graph, tables, train

TOOL = "docker-train"
IMAGE_INSTALL = "/ws/install"  # the image's colcon install tree (docker/Dockerfile)
START_TIMEOUT_S = 300.0  # containers of a loaded 2-core machine import rclpy slowly
NOT_IN_CONTAINERS = ("--restart", "--plant-cmd")  # launcher options a container run lacks
DOCKER_ARGUMENTS = (
    tables.Argument("--image", "the image (make docker-image)", "snn-mh:latest"),
    tables.Argument("--subnet", "the compose network's subnet (default 10.232.<domain>.0/24)"),
    tables.Argument("--project", "compose project name (default snnmh-d<domain>)"),
    tables.Argument(
        "--fastdds-profile",
        "a Fast DDS profile file for every container (default $FASTRTPS_DEFAULT_PROFILES_FILE)",
        os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", ""),
        metavar="XML",
    ),
)


def say(line: str) -> None:
    print(f"[{TOOL}] {line}", file=sys.stderr, flush=True)


def build_parser():
    arguments = [a for a in tables.TRAIN_ARGUMENTS if a.option not in NOT_IN_CONTAINERS]
    for i, a in enumerate(arguments):  # a container run has worker containers: 1 or more
        if a.option == "--workers":
            arguments[i] = tables.Argument(
                "--workers", "N >= 1 worker containers, pairs in /w0 .. /w<N-1>", "1", int
            )
    return cli.parser(TOOL, [*arguments, *DOCKER_ARGUMENTS], __doc__)


def plan_of(args, out: Path) -> tables.TrainPlan:
    """The launcher's plan of this training (no restarts, no plant command in containers);
    raises ValueError with the reason the arguments cannot run."""
    return tables.train_plan({**vars(args), "restart": 0, "plant_cmd": ""}, str(out))


def subnet_of(domain: int) -> str:
    """Default compose subnet of a run: one /24 per ROS domain, so two runs never overlap."""
    return f"10.232.{domain}.0/24"


def addresses(subnet: str, workers: int) -> dict[str, str]:
    """Fixed container addresses: .2 recorder, .3 sampler, .10 + i worker i (.1 is the bridge)."""
    base = subnet.split("/")[0].rsplit(".", 1)[0]
    out = {"recorder": f"{base}.2", "sampler": f"{base}.3"}
    out.update({f"worker{i}": f"{base}.{10 + i}" for i in range(workers)})
    return out


def command(start: tables.NodeStart) -> list[str]:
    """A node of the plan as the image runs it: its executable in the image's install tree,
    --ros-args, the installed parameter file, the plan's values, the user's overrides."""
    spec = start.node
    exe = f"{IMAGE_INSTALL}/{spec.package}/lib/{spec.package}/{spec.executable}"
    return [exe, "--ros-args", *start.ros_args(lambda pkg: f"{IMAGE_INSTALL}/{pkg}/share/{pkg}")]


def compose_file(args, plan: tables.TrainPlan, out: Path, domain: int) -> dict:
    """The compose project of one run (written to <out>/logs/compose.yaml as JSON, which is
    YAML)."""
    ips = addresses(args.subnet, len(plan.namespaces))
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

    def service(name: str, argv: list[str]) -> dict:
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
            "command": argv,
        }

    services = {}
    if plan.recorder is not None:
        services["recorder"] = service("recorder", command(plan.recorder))
    for i, ns in enumerate(plan.namespaces):  # the plan's plant + policy of each namespace
        plant, policy = [w for w in plan.workers if w.namespace == ns]
        services[f"worker{i}"] = service(
            f"worker{i}", ["worker-pair.sh", *command(plant), "--", *command(policy)]
        )
    services["sampler"] = service("sampler", command(plan.sampler))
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


def wait_until_recorder_matched(project, lines: queue.Queue, plan, record_steps, services):
    """The recorder's "; ready", then "matched /wI/<topic>" for every worker's contract topics
    (the launcher's rule: every message of the run reaches the bag), while no container may
    exit."""
    topics = list(tables.RECORDED_TOPICS) + (list(tables.STEP_TOPICS) if record_steps else [])
    wanted = {"; ready"} | {f"matched {ns}/{t}\n" for ns in plan.namespaces for t in topics}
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


def run(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        say(f"--workers must be >= 1, not {args.workers}")
        return EXIT_CONFIG_ERROR
    out = Path(args.out or tables.default_run_folder(args.env, args.seed)).resolve()
    try:
        plan = plan_of(args, out)
    except ValueError as exc:
        say(str(exc))
        return EXIT_CONFIG_ERROR
    domain = tables.pick_domain_id(args.domain_id)
    args.subnet = args.subnet or subnet_of(domain)
    args.project = args.project or f"snnmh-d{domain}"
    try:
        note = train.prepare_run_folder(out)
        logs = out / "logs"
        (logs / "ros").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        say(f"cannot use run folder {out}: {exc.strerror or exc}")
        return EXIT_CONFIG_ERROR
    if note:
        say(note)
    if subprocess.run(["docker", "image", "inspect", args.image], capture_output=True).returncode:
        say(f"no image {args.image}: build it with make docker-image")
        return EXIT_CONFIG_ERROR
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
        return EXIT_CONFIG_ERROR
    bag = None
    if plan.recorder is not None:
        bag = tables.next_bag(out)
        plan.recorder.params["output_dir"] = str(bag)
    file = logs / "compose.yaml"
    file.write_text(json.dumps(compose_file(args, plan, out, domain), indent=2) + "\n")
    try:
        project = Project(args, file)
    except RuntimeError as exc:
        say(str(exc))
        return EXIT_CONFIG_ERROR
    interrupted: list[int] = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    workers = [f"worker{i}" for i in range(len(plan.namespaces))]
    first = (["recorder"] if bag else []) + workers
    say(
        f"project {args.project}: network {args.subnet} (internal), ROS_DOMAIN_ID={domain}, "
        f"{len(workers)} worker container(s), {plan.batch} episode(s) per state message, "
        f"run folder {out}"
    )
    started = time.monotonic()
    code = 1
    try:
        project.watch()
        project.run("up", "-d", "--no-color", *first)
        if bag is not None:
            lines: queue.Queue = queue.Queue()
            project.follow("recorder", lines, echo=False)
            wait_until_recorder_matched(project, lines, plan, args.record_steps, first)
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
        code = EXIT_INTERRUPTED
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
    if interrupted or code == EXIT_INTERRUPTED:
        say("interrupted; all containers stopped")
        return EXIT_INTERRUPTED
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
        train.check_bags(out, bool(args.record_steps), graph.workspace_env(domain))
    print(f"[{TOOL}] {budget_line(s)}", flush=True)
    return 0


def main(argv=None) -> int:
    return cli.finish(TOOL, run(argv))


if __name__ == "__main__":
    sys.exit(main())
