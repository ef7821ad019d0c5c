"""Every command the README and docs/ tell a user to run works as written, in a sourced
workspace: each shell block line is parsed, and

* `make TARGET VAR=...`: the target exists, every variable is one the Makefile reads, and
  `make -n` expands it; the tools and node executables its recipe runs get only flags and
  parameters they have;
* `.venv/bin/python tools/X.py ...`, `python -m snn_mh_core.inprocess ...`: the tool runs
  (`--help`) and has every flag given;
* `.venv/bin/python -m pytest PATH [-k EXPR]`: the path exists and the selection collects tests;
* `ros2 run PKG EXE --ros-args -p NAME:=...`: the executable is installed and NAME is one of
  that node's parameters; `ros2 launch PKG FILE NAME:=...`: the file is installed and declares
  NAME;
* `pip install PATH`: the path exists; `docker run ... snn-mh:TAG run-node.sh PKG EXE ARGS`
  (`worker-pair.sh` of two of those): the image's helper runs an installed node with
  parameters it has.

Lines that only prepare a shell (`. ros_ws/install/setup.sh`, `export`, `source`, `cd`, a
full ROS install's `colcon build`) are not checked; a placeholder package of the user's own
(`my_rig`) neither."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import param_table
import pytest
from conftest import REPO

from snn_mh_launch import graph, tables

# each launch file declares its front door's arguments that have a launch name
LAUNCH_FILES = {
    "train.launch.py": tables.TRAIN_ARGUMENTS,
    "controller.launch.py": tables.DEPLOY_ARGUMENTS,
}
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SETUP_WORDS = {".", "source", "export", "cd", "colcon", "rosdep"}
USER_PLACEHOLDERS = ("my_",)  # `ros2 run my_rig rig_node`: the user's own package


def shell_lines(doc: Path) -> list[tuple[int, str]]:
    """(line number, command) of every ```sh / ```bash block, continuations joined, comments
    and prompts' output left out."""
    out, block, start, pending = [], False, 0, ""
    for number, line in enumerate(doc.read_text().splitlines(), 1):
        if line.startswith("```"):
            block = line.strip() in ("```sh", "```bash") if not block else False
            continue
        if not block:
            continue
        text = re.sub(r"\s+#.*$", "", line).strip() if not line.lstrip().startswith("#") else ""
        if not text:
            continue
        if not pending:
            start = number
        if text.endswith("\\"):
            pending += text[:-1] + " "
            continue
        out.append((start, (pending + text).strip().rstrip("&").strip()))
        pending = ""
    return out


COMMANDS = [(doc, n, cmd) for doc in DOCS for n, cmd in shell_lines(doc)]


def words_of(command: str) -> list[str]:
    """The command's words, environment assignments in front removed (`VAR=$(...)` too)."""
    command = re.sub(r"^([A-Z_][A-Z0-9_]*=\$\([^)]*\)\S*\s+)+", "", command)
    words = shlex.split(command)
    while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):
        words.pop(0)
    return words


@cache
def workspace_env() -> dict:
    return graph.workspace_env(1)


@cache
def makefile_variables() -> set[str]:
    text = (REPO / "Makefile").read_text()
    return set(re.findall(r"^([A-Z_][A-Z0-9_]*)\s*[?:]?=", text, re.M)) | set(
        re.findall(r"\$\(([A-Z_][A-Z0-9_]*)\)", text)
    )


@cache
def make_targets() -> set[str]:
    text = (REPO / "Makefile").read_text()
    return set(re.findall(r"^([a-z][a-z0-9-]*):", text, re.M))


@cache
def help_of(program: tuple[str, ...]) -> str:
    done = subprocess.run(
        [*program, "--help"], env=workspace_env(), capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, f"{' '.join(program)} --help: {done.stderr[-2000:]}"
    return done.stdout


def check_flags(program: tuple[str, ...], args: list[str], where: str) -> None:
    text = help_of(program)
    for arg in args:
        flag = arg.split("=", 1)[0]
        if re.match(r"^--[a-z][a-z0-9-]*$", flag):
            assert re.search(rf"(^|[\s,\[]){re.escape(flag)}\b", text), f"{where}: no {flag}"


def node_table(package: str, executable: str):
    for p, e, _node, table in param_table.NODES:
        if (p, e) == (package, executable):
            return {spec.name for spec in table}
    return None


def check_ros_args(package: str, executable: str, args: list[str], where: str) -> None:
    graph.resolve_executable(package, executable, workspace_env())  # installed, or raises
    names = node_table(package, executable)
    if names is None:
        return
    for i, word in enumerate(args):
        if word == "-p" and i + 1 < len(args):
            name = args[i + 1].split(":=", 1)[0]
            assert name in names, f"{where}: {package}/{executable} has no parameter {name!r}"


def check_recipe(recipe: str, where: str) -> None:
    """The commands `make -n` prints: tools get only their flags, nodes their parameters."""
    for line in recipe.replace("\\\n", " ").splitlines():
        for part in re.split(r"&&|;", line):
            words = shlex.split(part.strip()) if part.strip() else []
            for i, word in enumerate(words):
                if re.match(r"^tools/[a-z_]+\.py$", word):
                    check_flags(
                        (str(REPO / ".venv/bin/python"), str(REPO / word)), words[i + 1 :], where
                    )
                    break
                match = re.match(r"^ros_ws/install/([a-z_]+)/lib/\1/([a-z_]+)$", word)
                if match:
                    check_flags((str(REPO / word),), words[i + 1 :], where)
                    break


def check(command: str, where: str) -> None:
    words = words_of(command)
    if not words or words[0] in SETUP_WORDS or command.startswith("pip install gymnasium"):
        return
    program, args = words[0], words[1:]
    if program == "make":
        target = args[0] if args and "=" not in args[0] else "train"
        assert target in make_targets(), f"{where}: no make target {target!r}"
        assigned = [a.split("=", 1)[0] for a in args if "=" in a]
        unknown = [v for v in assigned if v not in makefile_variables()]
        assert not unknown, f"{where}: the Makefile reads no {unknown}"
        if target in ("test", "check", "study", "clean", "setup"):
            return  # (what they run is checked by running them)
        done = subprocess.run(
            ["make", "-n", *args], cwd=REPO, capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 0, f"{where}: make -n: {done.stderr[-2000:]}"
        check_recipe(done.stdout, where)
    elif program in ("python", ".venv/bin/python", ".venv-study/bin/python"):
        if args[:2] == ["-m", "pytest"]:
            paths = [a for a in args[2:] if a.startswith("tests/")]
            assert paths and all((REPO / p.split("::")[0]).exists() for p in paths), where
            if "-k" in args:
                expr = args[args.index("-k") + 1]
                done = subprocess.run(
                    [sys.executable, "-m", "pytest", "--collect-only", "-q", *paths, "-k", expr],
                    cwd=REPO,
                    env=workspace_env(),
                    capture_output=True,
                    text=True,
                    timeout=300,
                )
                assert re.search(r"\b[1-9]\d* (tests? )?(selected|collected)", done.stdout), where
        elif args[:1] == ["-m"]:
            check_flags((str(REPO / ".venv/bin/python"), "-m", args[1]), args[2:], where)
        else:
            assert (REPO / args[0]).is_file(), f"{where}: no {args[0]}"
            check_flags((str(REPO / ".venv/bin/python"), str(REPO / args[0])), args[1:], where)
    elif program == "ros2" and args[0] == "run":
        if args[1].startswith(USER_PLACEHOLDERS):
            return
        if args[1] == "snn_mh_launch":  # a front door: its options
            exe = graph.resolve_executable(args[1], args[2], workspace_env())
            check_flags((str(exe),), args[3:], where)
            return
        check_ros_args(args[1], args[2], args[3:], where)
    elif program == "ros2" and args[0] == "launch":
        share = graph.package_share(args[1], workspace_env())
        assert (share / "launch" / args[2]).is_file(), f"{where}: no {args[2]} installed"
        declared = {a.launch for a in LAUNCH_FILES[args[2]] if a.launch}
        for arg in args[3:]:
            name = arg.split(":=", 1)[0]
            assert name in declared, f"{where}: {args[2]} declares no {name!r}"
    elif program == "pip":
        path = next(a for a in args[1:] if not a.startswith("-"))
        assert (REPO / path).exists(), f"{where}: no {path}"
    elif program == "docker" and args[:1] == ["run"]:
        image = next(i for i, a in enumerate(args) if a.startswith("snn-mh:"))
        words = args[image + 1 :]
        if words[0] == "worker-pair.sh":  # PLANT_COMMAND -- POLICY_COMMAND
            split = words.index("--")
            commands = [words[1:split], words[split + 1 :]]
        else:
            commands = [words]
        for helper, package, executable, *rest in commands:
            assert helper == "run-node.sh" and (REPO / "docker" / helper).is_file(), where
            check_ros_args(package, executable, rest, where)
    else:
        raise AssertionError(f"{where}: no rule to check {program!r}: {command}")


@pytest.mark.parametrize(
    "doc, line, command",
    COMMANDS,
    ids=[f"{doc.relative_to(REPO)}:{n}" for doc, n, _ in COMMANDS],
)
def test_the_command_works_as_written(doc, line, command):
    check(command, f"{doc.relative_to(REPO)}:{line}: {command}")


def test_the_docs_hold_commands_to_check():
    assert len(COMMANDS) >= 40
    assert {"make", "ros2", ".venv/bin/python"} <= {words_of(cmd)[0] for _, _, cmd in COMMANDS}
