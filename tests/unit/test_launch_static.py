"""The front doors and the launch files, checked without `launch` (not installable from PyPI
here): both launch files are installed, parse, and build their graphs from snn_mh_launch.tables
as the launcher does; every node the table names exists in the built workspace with its
parameter file; a launch file's arguments, as text, give the same plan as the launcher's
options."""

import ast
import math
import os

import pytest
from conftest import REPO

from snn_mh_launch import deploy, tables, train

SRC = REPO / "ros_ws" / "src" / "snn_mh_launch" / "launch"
INSTALL = REPO / "ros_ws" / "install"
LAUNCH_FILES = {
    "train.launch.py": (tables.TRAIN_ARGUMENTS, "train_plan"),
    "controller.launch.py": (tables.DEPLOY_ARGUMENTS, "deploy_plan"),
}


def parsed(name):
    source = SRC / name
    return ast.parse(source.read_text(), filename=str(source))


@pytest.mark.parametrize("name", sorted(LAUNCH_FILES))
def test_the_launch_file_is_installed_where_ros2_launch_finds_it(name):
    installed = INSTALL / "snn_mh_launch" / "share" / "snn_mh_launch" / "launch" / name
    assert installed.is_file(), "run `make setup`"
    assert installed.read_bytes() == (SRC / name).read_bytes()  # the build is current
    compile((SRC / name).read_text(), name, "exec")


@pytest.mark.parametrize("name", sorted(LAUNCH_FILES))
def test_the_launch_file_takes_its_graph_and_arguments_from_the_table(name):
    arguments, plan = LAUNCH_FILES[name]
    tree = parsed(name)
    called = {
        ast.unparse(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)
    }  # what it calls, by name
    assert {f"tables.{plan}", "tables.launch_values", "tables.pick_domain_id"} <= called
    # no table of its own: every module-level literal is gone, a Node's package and executable
    # come from the plan's NodeSpec
    literals = [
        n.targets[0].id
        for n in tree.body
        if isinstance(n, ast.Assign) and isinstance(n.value, (ast.Dict, ast.List, ast.Tuple))
    ]
    assert literals == []
    for node in (n for n in ast.walk(tree) if isinstance(n, ast.Call)):
        if ast.unparse(node.func) == "Node":
            kwargs = {k.arg: ast.unparse(k.value) for k in node.keywords}
            assert kwargs["package"] == "start.node.package", kwargs
            assert kwargs["executable"] == "start.node.executable", kwargs
    assert any(a.launch for a in arguments)


def test_every_node_of_the_table_exists_in_the_workspace_with_its_parameter_file():
    specs = [p.node for p in tables.PLANTS.values()]
    specs += [tables.POLICY, tables.SAMPLER, tables.RECORDER, tables.EVALUATOR]
    specs += [tables.RIG, tables.CONTROLLER]
    for spec in specs:
        exe = INSTALL / spec.package / "lib" / spec.package / spec.executable
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        if spec.params_file:
            assert (INSTALL / spec.package / "share" / spec.package / spec.params_file).is_file()


def share(package):
    return INSTALL / package / "share" / package


def commands(plan) -> list:
    """Every node of a plan as what it starts with: package, executable, namespace, ros args."""
    return [
        (s.node and s.node.package, s.node and s.node.executable, s.namespace, s.ros_args(share))
        for s in plan.nodes
    ]


def launch_text(arguments, **given) -> dict:
    """A launch file's configuration: every declared argument's default, as text, and given."""
    text = {a.launch: a.default or "" for a in arguments if a.launch}
    return {**text, **given}


@pytest.mark.parametrize(
    "given, argv",
    [
        ({}, []),
        (
            {
                "plant": "emulator",
                "workers": "2",
                "seed": "7",
                "episodes": "30",
                "record": "0",
                "sampler_params": "chains:=2 test_episodes:=4",
                "plant_params": "time_scale:=4.0",
            },
            ["--plant", "emulator", "--workers", "2", "--seed", "7", "--episodes", "30"]
            + ["--record", "0", "--sampler-param", "chains:=2", "--sampler-param"]
            + ["test_episodes:=4", "--plant-param", "time_scale:=4.0"],
        ),
        (
            {"batch_size": "8", "randomize": "rig", "record_steps": "0", "storage": "sqlite3"},
            ["--batch", "8", "--randomize", "rig", "--record-steps", "0"]
            + ["--storage", "sqlite3"],
        ),
    ],
)
def test_the_launch_file_and_the_launcher_start_the_same_graph(tmp_path, given, argv):
    out = str(tmp_path / "run")
    values = tables.launch_values(
        tables.TRAIN_ARGUMENTS, launch_text(tables.TRAIN_ARGUMENTS, **given)
    )
    from_launch = tables.train_plan(values, out)
    from_launcher = tables.train_plan(vars(train.parse_args(argv)), out)
    assert commands(from_launch) == commands(from_launcher)
    assert from_launch.batch == from_launcher.batch


def test_the_default_batch_resolves_by_plant(tmp_path):
    out = str(tmp_path)
    for plant, batch in (("gym", tables.AUTO_BATCH), ("emulator", 1)):
        plan = tables.train_plan(vars(train.parse_args(["--plant", plant])), out)
        assert plan.batch == batch
    assert tables.resolve_batch(8, "gym") == 8
    assert tables.PLANTS["emulator"].timing == "realtime"


def test_the_episodes_default_is_the_samplers_own():
    """The budget's default is written once, in mh_sampler's settings: the front door passes
    `episodes` only when it is given."""
    plan = tables.train_plan(vars(train.parse_args([])), "x")
    assert "episodes" not in plan.sampler.params
    assert (
        tables.train_plan(vars(train.parse_args(["--episodes", "9"])), "x").sampler.params[
            "episodes"
        ]
        == 9
    )


@pytest.mark.parametrize("plant", [["--plant", "emulator"], ["--plant-cmd", "my_plant"]])
def test_randomize_is_refused_for_a_plant_that_is_not_gym_bridge(tmp_path, capsys, plant):
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--randomize", "rig", *plant]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--randomize (RANDOMIZE)" in err[0] and "not randomised" in err[0]
    assert err[1:] == ["[train] exit code 2: configuration error (a bad argument or parameter)"]
    assert not out.exists()  # refused before anything started
    with pytest.raises(ValueError, match="not randomised"):  # the launch file says the same
        tables.train_plan(
            tables.launch_values(
                tables.TRAIN_ARGUMENTS,
                launch_text(tables.TRAIN_ARGUMENTS, randomize="rig", plant="emulator"),
            ),
            str(out),
        )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batch", "0"], "must be 'auto' or an integer >= 1"),
        (["--batch", "many"], "must be 'auto' or an integer >= 1"),
        (["--seed", "abc"], "invalid int value: 'abc'"),
        (["--plant", "robot"], "invalid choice: 'robot'"),
        (["--record", "2"], "invalid choice: 2"),
        (["--nonsense"], "unrecognized arguments: --nonsense"),
    ],
)
def test_a_bad_argument_is_one_line_and_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        train.parse_args(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[train] ") and message in lines[0], lines
    assert lines[1] == "[train] exit code 2: configuration error (a bad argument or parameter)"
    assert captured.out == ""


def test_the_controller_launch_and_the_launcher_start_the_same_nodes(tmp_path):
    run = str(tmp_path / "run")
    bag = tmp_path / "run" / "deploy_bag"
    for given, argv in (
        ({}, []),
        (
            {"robot": "none", "controller_params": "state_topic:=/robot/js"},
            ["--robot", "none", "--controller-param", "state_topic:=/robot/js"],
        ),
        (
            {"rig_params": "track_limit_m:=1.5 rehome_s:=0.2"},
            ["--rig-param", "track_limit_m:=1.5", "--rig-param", "rehome_s:=0.2"],
        ),
    ):
        values = tables.launch_values(
            tables.DEPLOY_ARGUMENTS, launch_text(tables.DEPLOY_ARGUMENTS, run=run, **given)
        )
        args = deploy.parse_args(["--run", run, *argv])
        plans = [
            tables.deploy_plan(run, v["robot"], bag, v["rig_param"], v["controller_param"])
            for v in (values, vars(args))
        ]
        starts = [[p.recorder, p.controller, p.rig] for p in plans]
        assert [[s and s.ros_args(share) for s in x] for x in starts] == [
            [s and s.ros_args(share) for s in starts[0]]
        ] * 2
        assert (plans[0].rig is None) == (values["robot"] == "none")
    with pytest.raises(ValueError, match="run:=... is required"):
        tables.launch_values(tables.DEPLOY_ARGUMENTS, launch_text(tables.DEPLOY_ARGUMENTS))


def test_the_limits_are_the_rigs_fall_rule():
    from rig_emulator.cartpole_rig import RigConfig

    low, high = tables.cartpole_limits({})
    cfg = RigConfig()
    assert high == [cfg.track_limit_m, math.inf, cfg.angle_limit_rad, math.inf]
    assert low == [-v for v in high]
    assert tables.cartpole_limits({"angle_limit_rad": "0.1"})[1][2] == 0.1
    assert tables.ros_array(low) == f"[-2.4, -.inf, {-cfg.angle_limit_rad!r}, -.inf]"
    plan = tables.deploy_plan("net.json", "rig", "bag", [], [])
    assert plan.controller.params["realtime_priority"] == tables.REALTIME_PRIORITY
    assert plan.rig.params == {
        "mode": "robot",
        "min_subscribers": 2,  # the controller and the recorder
        "realtime_priority": tables.REALTIME_PRIORITY,
    }


def test_next_bag_keeps_every_earlier_bag(tmp_path):
    assert tables.next_bag(tmp_path) == tmp_path / "bag"
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag.1").mkdir()
    assert tables.next_bag(tmp_path) == tmp_path / "bag.2"
    assert tables.next_bag(tmp_path, "deploy_bag") == tmp_path / "deploy_bag"


# -- the launch files run: `launch` and `launch_ros` stood in by recorders of their actions -----
class Action:
    """What a launch action was made with (the stand-in for launch's classes)."""

    def __init__(self, *args, **kwargs):
        self.kind, self.args, self.kwargs = type(self).__name__, args, kwargs


def stand_in_launch(monkeypatch):
    import sys
    import types

    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": [
            "DeclareLaunchArgument", "EmitEvent", "LogInfo", "OpaqueFunction",
            "RegisterEventHandler", "SetEnvironmentVariable", "TimerAction",
        ],
        "launch.event_handlers": ["OnProcessExit"],
        "launch.events": ["Shutdown"],
        "launch_ros.actions": ["Node"],
    }  # fmt: skip
    for module, classes in names.items():
        stand_in = types.ModuleType(module)
        for name in classes:
            setattr(stand_in, name, type(name, (Action,), {}))
        monkeypatch.setitem(sys.modules, module, stand_in)
    monkeypatch.setitem(sys.modules, "launch_ros", types.ModuleType("launch_ros"))


def run_launch_file(monkeypatch, name, **given):
    """generate_launch_description() and its OpaqueFunction on the declared defaults + given:
    the actions the launch would take."""
    import importlib.util

    stand_in_launch(monkeypatch)
    spec = importlib.util.spec_from_file_location(name.split(".")[0], SRC / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    (entries,) = description.args
    declared = {a.args[0]: a.kwargs["default_value"] for a in entries[:-1]}
    context = types_namespace(launch_configurations={**declared, **given})
    return declared, entries[-1].kwargs["function"](context)


def types_namespace(**kwargs):
    import types

    return types.SimpleNamespace(**kwargs)


def test_the_training_launch_file_starts_the_launchers_nodes(monkeypatch, tmp_path):
    out = tmp_path / "run"
    declared, actions = run_launch_file(
        monkeypatch, "train.launch.py", output_dir=str(out), workers="2", domain_id="7"
    )
    assert set(declared) == {a.launch for a in tables.TRAIN_ARGUMENTS if a.launch}
    env = {a.args[0]: a.args[1] for a in actions if a.kind == "SetEnvironmentVariable"}
    assert env == {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "7"}
    nodes = [a.kwargs for a in actions if a.kind == "Node"]
    plan = tables.train_plan(
        vars(train.parse_args(["--out", str(out), "--workers", "2"])), str(out)
    )
    plan.recorder.params["output_dir"] = str(out / "bag")
    assert [
        (n["package"], n["executable"], n["namespace"] or "", n["ros_arguments"]) for n in nodes
    ] == [(s.node.package, s.node.executable, s.namespace, s.ros_args(share)) for s in plan.nodes]
    assert len(nodes) == len(plan.nodes) == 6  # recorder, 2 x (plant, policy), sampler
    assert [n["respawn"] for n in nodes] == [False, True, True, True, True, False]
    (handler,) = [a for a in actions if a.kind == "RegisterEventHandler"]
    assert handler.args[0].kwargs["target_action"].kwargs["executable"] == "mh_sampler_node"


def test_the_controller_launch_file_starts_the_launchers_nodes(monkeypatch, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    declared, actions = run_launch_file(monkeypatch, "controller.launch.py", run=str(run))
    assert set(declared) == {a.launch for a in tables.DEPLOY_ARGUMENTS if a.launch}
    nodes = [a.kwargs for a in actions if a.kind == "Node"]
    plan = tables.deploy_plan(str(run), "rig", run / "deploy_bag", [], [])
    assert [n["ros_arguments"] for n in nodes] == [
        s.ros_args(share) for s in (plan.recorder, plan.controller, plan.rig)
    ]
    (timer,) = [a for a in actions if a.kind == "TimerAction"]
    assert timer.kwargs["period"] == 60.0


def test_training_on_a_real_time_plant_asks_for_real_time_priority(tmp_path):
    """As make deploy does: the emulator and the policy ask for SCHED_FIFO, and the rig aborts
    an episode with more than TRAIN_MAX_DEADLINE_MISSES misses; a lockstep plant asks for
    neither; PLANT_PARAMS / POLICY_PARAMS come after, so they override."""
    emulator = tables.train_plan(vars(train.parse_args(["--plant", "emulator"])), str(tmp_path))
    plant, policy = emulator.workers
    assert plant.params["realtime_priority"] == policy.params["realtime_priority"] == 50
    assert plant.params["max_deadline_misses"] == tables.TRAIN_MAX_DEADLINE_MISSES
    argv = ["--plant", "emulator", "--plant-param", "realtime_priority:=0"]
    args = (
        tables.train_plan(vars(train.parse_args(argv)), str(tmp_path))
        .workers[0]
        .ros_args(lambda package: str(tmp_path))
    )
    assert args.index("realtime_priority:=0") > args.index("realtime_priority:=50")
    gym = tables.train_plan(vars(train.parse_args([])), str(tmp_path))
    assert all("realtime_priority" not in w.params for w in gym.workers)
