"""The layering: a ROS-free core, nodes that depend on core + contract only, no import circle
within a package, no pickle."""

import ast
import os
import pkgutil
import re
import shutil
import subprocess
import sys
from pathlib import Path

import snn_mh_core

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "ros_ws" / "src"
NO_RCLPY = "import sys; sys.modules['rclpy'] = None; "  # any `import rclpy` now fails


def core_modules() -> list[str]:
    return [f"snn_mh_core.{m.name}" for m in pkgutil.iter_modules(snn_mh_core.__path__)]


def test_every_core_module_imports_without_rclpy():
    modules = core_modules()
    assert {
        "snn_mh_core.lif",
        "snn_mh_core.mh",
        "snn_mh_core.trainer",
        "snn_mh_core.chains",
        "snn_mh_core.checkpoint",
        "snn_mh_core.inprocess",
    } <= set(modules)
    code = NO_RCLPY + "; ".join(f"import {m}" for m in modules)
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_package_index_names_every_core_module():
    """snn_mh_core's docstring lists its modules, one a line: all of them, and no other."""
    listed = set(re.findall(r"^    (\w+)  ", snn_mh_core.__doc__, re.MULTILINE))
    assert listed == {m.removeprefix("snn_mh_core.") for m in core_modules()}


def test_the_core_installs_and_trains_alone(tmp_path):
    """pip-installed on its own (no workspace on the path, rclpy unimportable), the in-process
    command trains and writes a run folder."""
    target = tmp_path / "site"
    source = shutil.copytree(SRC / "snn_mh_core", tmp_path / "src")  # pip builds in place
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation"]
    subprocess.run(
        [*pip, "--disable-pip-version-check", "--target", str(target), str(source)],
        check=True,
        cwd=tmp_path,
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")}
    env["PYTHONPATH"] = str(target)
    out = tmp_path / "run"
    code = NO_RCLPY + (
        "from snn_mh_core.inprocess import main; import snn_mh_core; "
        f"assert snn_mh_core.__file__.startswith({str(target)!r}); "
        f"sys.exit(main(['--seed', '1', '--episodes', '8', '--out', {str(out)!r}, "
        "'test_episodes:=2']))"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, env=env, cwd=tmp_path, capture_output=True
    )
    assert (out / "summary.json").is_file() and (out / "episodes.csv").is_file()


def depends(package: str) -> set[str]:
    xml = (SRC / package / "package.xml").read_text()
    return set(re.findall(r"<(?:exec_|build_)?depend>([^<]+)</", xml))


FRONT_DOOR = "snn_mh_launch"  # the graphs: it starts every node package, none depends on it


def test_ros_packages_depend_on_core_and_contract_only():
    ours = {p.name for p in SRC.iterdir() if (p / "package.xml").is_file()}
    assert "gym_bridge" not in depends("mh_sampler") and "snn_policy" not in depends("mh_sampler")
    assert depends("snn_mh_core") & ours == set()
    for package in ours - {"snn_mh_core", "snn_mh_contract", FRONT_DOOR}:
        assert depends(package) & ours <= {"snn_mh_core", "snn_mh_contract"}, package
    assert depends(FRONT_DOOR) & ours == ours - {FRONT_DOOR}  # it starts them all


def test_no_package_imports_the_tools_or_the_tests():
    """tools/ holds the study, the benchmarks and the doc generators; no installed package (the
    launcher included) imports them, nor the tests' helpers."""
    outside = {p.stem for d in ("tools", "tests", "examples") for p in (REPO / d).rglob("*.py")}
    outside -= {"__init__", "conftest"}
    hits = []
    for path in SRC.rglob("*.py"):
        for line in path.read_text().splitlines():
            match = re.match(r"\s*(?:from|import)\s+([A-Za-z_][A-Za-z0-9_]*)", line)
            if match and match.group(1) in outside:
                hits.append(f"{path.relative_to(REPO)}: {line.strip()}")
    assert hits == []


def test_no_pickle_in_the_workspace_sources():
    hits = [str(p) for p in SRC.rglob("*") if p.is_file() and b"pickle" in p.read_bytes()]
    assert hits == []


def imported_modules(package: Path) -> dict[str, set[str]]:
    """Module -> the modules of its own package it imports (any import statement, at any depth:
    function-level and TYPE_CHECKING imports count too)."""
    modules = {f.stem: f for f in package.glob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
                parts = node.module.split(".")
                if parts[0] == package.name:
                    found |= set(parts[1:2]) or {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                found.add(node.module.split(".")[0])  # from .module import ...
            elif isinstance(node, ast.ImportFrom) and node.level == 1:
                found |= {a.name for a in node.names}  # from . import module
            elif isinstance(node, ast.Import):
                prefix = package.name + "."
                found |= {a.name.split(".")[1] for a in node.names if a.name.startswith(prefix)}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of a module graph: its strongly connected components of two or more
    modules (each sorted)."""
    reach = {m: set() for m in graph}
    for start in graph:
        todo = list(graph[start])
        while todo:
            m = todo.pop()
            if m not in reach[start]:
                reach[start].add(m)
                todo.extend(graph[m])
    found = {tuple(sorted({m} | {n for n in reach[m] if m in reach[n]})) for m in graph}
    return sorted(list(c) for c in found if len(c) > 1)


def test_the_circle_finder_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_within_any_package():
    packages = [p for p in SRC.glob("*/*") if (p / "__init__.py").is_file()]
    assert {p.name for p in packages} >= {"snn_mh_core", "snn_mh_contract", "mh_sampler"}
    found = {p.name: circles(imported_modules(p)) for p in packages}
    assert {name: c for name, c in found.items() if c} == {}
