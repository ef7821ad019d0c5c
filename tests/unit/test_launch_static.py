"""The launch files, checked without `launch` (not installable from PyPI here): mh_sampler's
train.launch.py and snn_policy's controller.launch.py parse, are installed, every package,
executable and parameter file they name exists in the built workspace, and their arguments
are the options of the tool they mirror (tools/train_graph.py, tools/deploy_graph.py), with
the same defaults (the mappings are each tool's LAUNCH_ARGUMENTS)."""

import ast
import os

import deploy_graph
import pytest
import train_graph
from conftest import REPO

SOURCE = REPO / "ros_ws" / "src" / "mh_sampler" / "launch" / "train.launch.py"
CONTROLLER_SOURCE = REPO / "ros_ws" / "src" / "snn_policy" / "launch" / "controller.launch.py"
INSTALL = REPO / "ros_ws" / "install"


@pytest.fixture(scope="module")
def tree():
    return ast.parse(SOURCE.read_text(), filename=str(SOURCE))


def literal(tree, name):
    """The value of a module-level `NAME = <literal>` of the launch file."""
    for node in tree.body:
        if isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == [
            name
        ]:
            return ast.literal_eval(node.value)
    raise AssertionError(f"the launch file has no literal {name}")


def calls(tree, func_name):
    return [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", None) == func_name
    ]


def test_it_is_installed_where_ros2_launch_finds_it():
    installed = INSTALL / "mh_sampler" / "share" / "mh_sampler" / "launch" / "train.launch.py"
    assert installed.is_file(), "run `make setup`"
    assert installed.read_bytes() == SOURCE.read_bytes()  # the build is current
    compile(SOURCE.read_text(), str(SOURCE), "exec")


def test_every_package_executable_and_parameter_file_exists_in_the_workspace(tree):
    started = [*literal(tree, "PLANTS").values()]
    started += [literal(tree, name) for name in ("POLICY", "SAMPLER", "RECORDER")]
    for package, executable in started:
        exe = INSTALL / package / "lib" / package / executable
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    files = literal(tree, "PARAM_FILES")
    assert set(files) == {package for package, _ in started}  # one per package started
    for package, relative in files.items():
        assert (INSTALL / package / "share" / package / relative).is_file(), (package, relative)
    # every Node(...) takes its package and executable from those tables, never a literal
    # that the checks above would miss
    nodes = calls(tree, "Node")
    assert len(nodes) == 3  # recorder, the plant / policy pair, sampler
    for node in nodes:
        kwargs = {k.arg: k.value for k in node.keywords}
        assert isinstance(kwargs["package"], ast.Name) and kwargs["package"].id == "package"
        assert isinstance(kwargs["executable"], ast.Name) and kwargs["executable"].id == (
            "executable"
        )
        assert "ros_arguments" in kwargs  # --params-file <share>/config/<pkg>.yaml -p ...


def test_the_same_plants_and_batch_rule_as_train_graph(tree):
    assert literal(tree, "PLANTS") == {
        k: (package, exe) for k, (package, exe, _log) in train_graph.PLANTS.items()
    }
    assert literal(tree, "AUTO_BATCH") == train_graph.AUTO_BATCH
    assert train_graph.resolve_batch("auto", "gym") == train_graph.AUTO_BATCH
    assert train_graph.resolve_batch("auto", "emulator") == 1  # a real-time plant: one rig
    assert train_graph.resolve_batch(8, "gym") == 8


def test_its_arguments_are_train_graphs_options_with_the_same_defaults(tree):
    arguments = literal(tree, "ARGUMENTS")
    names = [name for name, _default, _description in arguments]
    assert len(names) == len(set(names))
    assert set(names) == set(train_graph.LAUNCH_ARGUMENTS)
    # declared from that table, and nothing else
    (declare,) = calls(tree, "DeclareLaunchArgument")
    assert ast.unparse(declare.args[0]) == "name"
    options = {
        option: action
        for action in train_graph.build_parser()._actions
        for option in action.option_strings
    }
    for name, default, _description in arguments:
        action = options[train_graph.LAUNCH_ARGUMENTS[name]]
        if action.required or action.default in (None, []):
            expected = ""  # no value: the launch file derives it as train_graph does
        else:
            expected = str(action.default)
        assert default == expected, name
        if action.choices:
            assert default in [str(choice) for choice in action.choices], name
    # every argument the launch file reads is declared, and every declared one is read
    read = {
        c.args[0].value
        for c in calls(tree, "arg")
        if c.args and isinstance(c.args[0], ast.Constant)
    }
    assert read == set(names)


@pytest.mark.parametrize("argv", [["--out", "x"], ["--out", "x", "--plant", "emulator"]])
def test_the_default_batch_resolves_by_plant(argv):
    args = train_graph.parse_args(argv)
    assert args.batch_requested == "auto"
    assert args.batch == (1 if "emulator" in argv else train_graph.AUTO_BATCH)


@pytest.mark.parametrize("plant", [["--plant", "emulator"], ["--plant-cmd", "my_plant"]])
def test_randomize_is_refused_for_a_plant_that_is_not_gym_bridge(tmp_path, capsys, plant):
    out = tmp_path / "run"
    assert train_graph.main(["--out", str(out), "--randomize", "rig", *plant]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--randomize (RANDOMIZE)" in err[0] and "not randomised" in err[0]
    assert not out.exists()  # refused before anything started


def test_a_bad_batch_is_refused_by_the_launcher(capsys):
    for bad in ("0", "-3", "many"):
        with pytest.raises(SystemExit) as exit_:
            train_graph.parse_args(["--out", "x", "--batch", bad])
        assert exit_.value.code == 2
        assert "must be 'auto' or an integer >= 1" in capsys.readouterr().err


# -- snn_policy controller.launch.py (tools/deploy_graph.py, `make deploy`) ---------------------
@pytest.fixture(scope="module")
def controller_tree():
    return ast.parse(CONTROLLER_SOURCE.read_text(), filename=str(CONTROLLER_SOURCE))


def test_the_controller_launch_file_is_installed_where_ros2_launch_finds_it():
    installed = INSTALL / "snn_policy" / "share" / "snn_policy" / "launch" / "controller.launch.py"
    assert installed.is_file(), "run `make setup`"
    assert installed.read_bytes() == CONTROLLER_SOURCE.read_bytes()  # the build is current
    compile(CONTROLLER_SOURCE.read_text(), str(CONTROLLER_SOURCE), "exec")


def test_the_controller_launch_starts_deploy_graphs_nodes_with_their_files(controller_tree):
    tables = {name: literal(controller_tree, name) for name in ("RIG", "CONTROLLER", "RECORDER")}
    assert tables == {name: getattr(deploy_graph, name) for name in tables}
    files = literal(controller_tree, "PARAM_FILES")
    assert files == deploy_graph.PARAM_FILES
    assert set(files) == {node_name for _package, _exe, node_name in tables.values()}
    for package, executable, node_name in tables.values():
        exe = INSTALL / package / "lib" / package / executable
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        assert (INSTALL / package / "share" / package / files[node_name]).is_file(), node_name
    for name in ("ROBOTS", "STATE_TOPIC", "COMMAND_TOPIC", "REALTIME_PRIORITY"):
        assert literal(controller_tree, name) == getattr(deploy_graph, name), name
    # the one Node(...) takes its package and executable from those tables
    (node,) = calls(controller_tree, "Node")
    kwargs = {k.arg: k.value for k in node.keywords}
    assert ast.unparse(kwargs["package"]) == "package"
    assert ast.unparse(kwargs["executable"]) == "executable"
    assert "ros_arguments" in kwargs
    # the rig waits for the controller and the recorder, as deploy_graph starts it
    # and both ask for deploy_graph's real-time priority
    started = {ast.unparse(c.args[0]): c for c in calls(controller_tree, "node")}
    assert set(started) == {"RIG", "CONTROLLER", "RECORDER"}
    rig_params = next(
        a.value
        for a in ast.walk(controller_tree)
        if isinstance(a, ast.Assign) and ast.unparse(a.targets[0]) == "rig"
    )
    assert ast.unparse(started["RIG"].args[1]) == "rig"
    assert ast.unparse(rig_params) == (
        "{'mode': 'robot', 'min_subscribers': 2, 'realtime_priority': REALTIME_PRIORITY}"
    )
    assert "'realtime_priority': REALTIME_PRIORITY" in ast.unparse(started["CONTROLLER"].args[1])


def test_the_controller_launch_arguments_are_deploy_graphs_options(controller_tree):
    arguments = literal(controller_tree, "ARGUMENTS")
    names = [name for name, _default, _description in arguments]
    assert len(names) == len(set(names)) and set(names) == set(deploy_graph.LAUNCH_ARGUMENTS)
    (declare,) = calls(controller_tree, "DeclareLaunchArgument")
    assert ast.unparse(declare.args[0]) == "name"
    options = {
        option: action
        for action in deploy_graph.build_parser()._actions
        for option in action.option_strings
    }
    for name, default, _description in arguments:
        action = options[deploy_graph.LAUNCH_ARGUMENTS[name]]
        if action.required or action.default in (None, []):
            expected = ""
        else:
            expected = str(action.default)
        assert default == expected, name
        if action.choices:
            assert default in action.choices, name
    read = {
        c.args[0].value
        for c in calls(controller_tree, "arg")
        if c.args and isinstance(c.args[0], ast.Constant)
    }
    assert read == set(names)


def test_the_limits_are_the_rigs_fall_rule():
    import math

    from rig_emulator.cartpole_rig import RigConfig

    low, high = deploy_graph.cartpole_limits({})
    cfg = RigConfig()
    assert high == [cfg.track_limit_m, math.inf, cfg.angle_limit_rad, math.inf]
    assert low == [-v for v in high]
    assert deploy_graph.cartpole_limits({"angle_limit_rad": "0.1"})[1][2] == 0.1
    assert deploy_graph.ros_array(low) == f"[-2.4, -.inf, {-cfg.angle_limit_rad!r}, -.inf]"
