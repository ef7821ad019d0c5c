"""Start, watch and stop a graph's node processes, the way `ros2 run` and `ros2 launch` would.

ros2cli and launch are not installable on pip-only machines, so this module does what
`ros2 run PKG EXE` does: find PKG's prefix through the ament index on AMENT_PREFIX_PATH (the
sourced workspace) and execute `<prefix>/lib/PKG/EXE`; and what launch's `respawn` does: the
Supervisor restarts a node that dies mid-run.  Used by the front doors (train, evaluate,
deploy), the benchmarks and the tests.

Every process gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and an explicit ROS_DOMAIN_ID.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import time
from pathlib import Path

from snn_mh_contract.node_support import EXIT_CODES, EXIT_CONFIG_ERROR, EXIT_WRITE_FAILED
from snn_mh_launch.tables import param_args, pick_domain_id  # noqa: F401  (this module's API)

PR_SET_PDEATHSIG = 1


def workspace_env(domain_id: int, base: dict | None = None) -> dict:
    """The environment of the sourced workspace (`. ros_ws/install/setup.sh`, as this process
    runs in) for a node, confined to loopback on `domain_id`."""
    env = dict(os.environ if base is None else base)
    package_share("snn_mh_core", env)  # FileNotFoundError: not a sourced workspace
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def package_share(package: str, env: dict) -> Path:
    """`ros2 pkg prefix PKG`/share/PKG, through the same ament index lookup."""
    for prefix in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if (
            prefix
            and (
                Path(prefix) / "share" / "ament_index" / "resource_index" / "packages" / package
            ).is_file()
        ):
            return Path(prefix) / "share" / package
    raise FileNotFoundError(
        f"package {package!r} not found on AMENT_PREFIX_PATH: run `make setup`, then "
        f"`. ros_ws/install/setup.sh`"
    )


def default_params_file(package: str, env: dict) -> Path:
    """The parameter file a package installs as share/<package>/config/<package>.yaml."""
    return package_share(package, env) / "config" / f"{package}.yaml"


def resolve_executable(package: str, executable: str, env: dict) -> Path:
    """`ros2 run` resolution: package prefix from the ament index, then lib/<package>/<exe>."""
    prefix = package_share(package, env).parents[1]
    path = prefix / "lib" / package / executable
    if path.is_file() and os.access(path, os.X_OK):
        return path
    raise FileNotFoundError(f"package {package!r} found at {prefix}, but no executable {path}")


def _die_with_parent():
    """In the child: get SIGTERM if the launcher dies (even by SIGKILL), so no orphans remain."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def start_node(
    package: str,
    executable: str,
    env: dict,
    ros_args: list[str] = (),
    stdout=None,
    stderr=None,
    prefix: list[str] = (),
    command: list[str] | None = None,
) -> subprocess.Popen:
    """Start `ros2 run package executable --ros-args ...`; prefix (e.g. ["ip", "netns", "exec",
    "h1"]) runs it through another command that execs it (same process).  `command` (argv)
    starts that program instead of the package's executable (a plant of your own)."""
    program = command or [str(resolve_executable(package, executable, env))]
    ros = (["--ros-args"] if "--ros-args" not in program else []) + list(ros_args)
    cmd = [*prefix, *program] + (ros if ros_args else [])
    return subprocess.Popen(
        cmd,
        env=env,
        stdout=stdout,
        stderr=stderr,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=_die_with_parent,
    )


def stop(procs, sig=signal.SIGINT, timeout: float = 10.0) -> None:
    """Signal every live process, wait, and SIGKILL whatever is left after timeout."""
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def wait_for_line(path: Path, text: str, proc, timeout: float = 30.0) -> None:
    """Wait until `text` appears in a node's log file; RuntimeError if the node exits first or
    the text does not come within `timeout` (the error carries the log's tail)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text():
            return
        if proc.poll() is not None:
            raise RuntimeError(
                f"{path.stem} exited with {proc.returncode}: {path.read_text()[-2000:]}"
            )
        time.sleep(0.05)
    raise RuntimeError(
        f"{path.stem} not ready after {timeout} s (no {text.strip()!r} in its log): "
        f"{path.read_text()[-2000:]}"
    )


class InProcessNode:
    """An rclpy node inside this process, on its own context and domain, with one executor:
    spun in a background thread (`background=True`) or in the foreground by spin_until()."""

    def __init__(self, domain_id: int, name: str, background: bool = False):
        import threading

        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = None
        if background:
            self.thread = threading.Thread(target=self._spin, daemon=True)
            self.thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # context shut down at close()
            pass

    def spin_until(self, predicate, timeout: float, what: str = "the peer to answer"):
        """Spin in this thread until predicate() holds; TimeoutError after `timeout` s."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        import rclpy

        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        if self.thread is not None:
            self.thread.join(5)


def read_log(log: Path, start: int = 0) -> str:
    """A node's log from byte `start` on (where the launcher's current process of it began);
    "" if it cannot be read."""
    try:
        with open(log, "rb") as fh:
            fh.seek(start)
            return fh.read().decode(errors="replace")
    except OSError:
        return ""


def error_line(log: Path, start: int = 0) -> str:
    """The line of a node's log (from byte `start`: what its current process printed) that says
    why it stopped: its last error, else its last line."""
    lines = [x.strip() for x in read_log(log, start).splitlines() if x.strip()]
    for line in reversed(lines):
        if "[ERROR]" in line or "error" in line.lower():
            return line
    return lines[-1] if lines else ""


# exit codes that no restart can mend: a configuration error, files that cannot be written
FINAL_EXIT_CODES = {code: EXIT_CODES[code] for code in (EXIT_CONFIG_ERROR, EXIT_WRITE_FAILED)}


class NodeFailed(RuntimeError):
    """A node the launcher started exited when it must not have."""

    def __init__(self, node: "SupervisedNode"):
        self.node = node
        # on a full disk the node's own line may not have reached its log: say what the code means
        line = node.error_line() or FINAL_EXIT_CODES.get(node.proc.returncode, "")
        super().__init__(
            f"{node.name} exited with code {node.proc.returncode}"
            + (f": {line}" if line else "")
            + f" (log: {node.log})"
        )


class SupervisedNode:
    """One node process of a run: how to start it, where it logs, whether it may be restarted.
    `ros_args()` is called at every start, so a restarted recorder can pick a new bag."""

    def __init__(
        self,
        name: str,
        package: str,
        executable: str,
        ros_args,
        log: Path | None,
        respawn: bool,
        command: list[str] | None = None,
    ):
        self.name, self.package, self.executable = name, package, executable
        self.command = command  # argv of a program to run instead of the package's executable
        self.ros_args, self.log, self.respawn = ros_args, log, respawn
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        # where the current process's output begins in the log: logs are appended to (a resumed
        # run, a restarted node), and only what this process printed may answer a wait
        self.log_start = 0

    @classmethod
    def of(cls, start, env: dict, log: Path | None, ros_args=None) -> "SupervisedNode":
        """The node of a plan's tables.NodeStart; `ros_args` (a callable, called at every start)
        defaults to its arguments as they are now."""
        fixed = start.ros_args(lambda package: package_share(package, env))
        spec = start.node
        return cls(
            start.name,
            spec.package if spec else None,
            spec.executable if spec else None,
            ros_args or (lambda: fixed),
            log,
            respawn=start.respawn,
            command=start.command,
        )

    def output(self) -> str:
        """What the node's current process has printed so far ("" without a log)."""
        return read_log(self.log, self.log_start) if self.log else ""

    def error_line(self) -> str:
        """The line of the current process's output that says why it stopped ("" if none)."""
        return error_line(self.log, self.log_start) if self.log else ""


class Supervisor:
    """Starts the run's nodes and watches every one of them (launch's `respawn` for ROS-less
    machines).  Before the run is under way any exit is fatal (NodeFailed, with the node's own
    error line); afterwards a node with `respawn` is restarted, up to `max_restarts` times."""

    def __init__(self, env: dict, restart: bool = True, max_restarts: int = 5, say=print):
        self.env, self.restart, self.max_restarts, self.say = env, restart, max_restarts, say
        self.nodes: list[SupervisedNode] = []
        self.running = False  # the run is under way: respawn allowed

    def start(self, node: SupervisedNode) -> SupervisedNode:
        out = None
        if node.log:
            out = open(node.log, "a")
            # a header for whoever reads the log; the process's own output starts after it
            now = time.strftime("%Y-%m-%d %H:%M:%S")
            out.write(f"----- {now} [launcher] starting {node.name}\n")
            out.flush()
            node.log_start = out.tell()
        node.proc = start_node(
            node.package,
            node.executable,
            self.env,
            node.ros_args(),
            stdout=out,
            stderr=subprocess.STDOUT if out else None,
            command=node.command,
        )
        if out:
            out.close()  # the child holds its own copy
        if node not in self.nodes:
            self.nodes.append(node)
        return node

    def check(self, ignore=()) -> None:
        """Restart or fail on every node that exited (nodes in `ignore` are left alone)."""
        for node in self.nodes:
            if node in ignore or node.proc.poll() is None:
                continue
            final = node.proc.returncode in FINAL_EXIT_CODES  # a restart would fail the same way
            if final or not (
                self.running and self.restart and node.respawn and node.restarts < self.max_restarts
            ):
                raise NodeFailed(node)
            node.restarts += 1
            line = node.error_line()
            self.say(
                f"[train] {node.name} exited with code {node.proc.returncode}"
                + (f" ({line})" if line else "")
                + f"; restarting it ({node.restarts} of {self.max_restarts})"
            )
            self.start(node)

    def wait_for_line(self, node: SupervisedNode, text: str, timeout: float = 30.0) -> None:
        """Wait for `text` in what the node's current process printed (never in an earlier
        process's lines of the same log: a resumed run's recorder.log holds the first run's
        "ready" too) while watching every node."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.check()
            if text in node.output():
                return
            time.sleep(0.05)
        raise RuntimeError(
            f"{node.name} not ready after {timeout} s (no {text.strip()!r} in {node.log})"
        )

    def stop(self, nodes=None, sig=signal.SIGTERM, timeout: float = 10.0) -> None:
        # SIGTERM, not SIGINT: a node still importing when the run ends (another node failed at
        # start) dies quietly instead of printing a KeyboardInterrupt traceback; a running node
        # shuts down the same way on either (node_support.run_node)
        stop([n.proc for n in (self.nodes if nodes is None else nodes) if n.proc], sig, timeout)
