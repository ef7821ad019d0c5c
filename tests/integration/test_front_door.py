"""The front door: `make train`'s launcher (tools/train_graph.py) with bad input, and with
nodes that die mid-run.  Every failure must say why in one line, at once, with no traceback;
a plant or recorder that dies mid-run is restarted and the run still computes the true chain."""

import json
import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO, assert_true_chain, launcher

from snn_mh_launch import graph

LAUNCHER = launcher("train")


def launch(tmp_path, domain_id, *args, out=None, timeout=120):
    out = out or tmp_path / "run"
    cmd = [*LAUNCHER, "--out", str(out), "--domain-id", str(domain_id), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def one_clear_line(proc):
    """The launcher failed with its reason on stderr and no Python traceback anywhere."""
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr[-3000:]
    return proc.stderr


@pytest.mark.parametrize(
    "args, reason",
    [
        (["--env", "NoSuchEnv-v0"], "cannot create Gymnasium environment 'NoSuchEnv-v0'"),
        (["--env", "Pendulum-v1"], "action space must be Discrete"),
        (["--randomize", "rig:mass=2"], "randomize: unknown setting 'mass' (known: "),
        (["--env", "Acrobot-v1", "--randomize", "rig"], "defined for CartPole-v1 only"),
    ],
)
def test_a_plant_that_cannot_start_ends_the_run_with_its_own_error(
    tmp_path, domain_id, args, reason
):
    started = time.monotonic()
    proc = launch(tmp_path, domain_id, *args)
    err = one_clear_line(proc)
    assert proc.returncode == 2 and "gym_bridge exited with code 2" in err and reason in err, err
    # the launcher did not sit out the recorder's 30 s start-up wait
    assert "not ready after" not in err and time.monotonic() - started < 30


@pytest.mark.parametrize(
    "param, reason",
    [
        ("no_such_param:=3", "unknown parameter(s) 'no_such_param'"),
        ("stop_when_sovled:=false", "unknown parameter(s) 'stop_when_sovled'"),
        ("proposal_std:=-1", "proposal_std must be > 0 and finite, got -1.0"),
        ("validation_alpha:=2", "validation_alpha must be in (0.0, 1.0), got 2.0"),
        ("init_from:=/no/such/run", "init_from /no/such/run: no such run folder"),
        ("init_from:=", "Couldn't parse parameter override rule: '-p init_from:='"),
    ],
)
def test_a_bad_sampler_parameter_is_refused_with_its_reason(tmp_path, domain_id, param, reason):
    proc = launch(tmp_path, domain_id, "--record", "0", "--sampler-param", param)
    err = one_clear_line(proc)
    assert proc.returncode == 2 and "mh_sampler failed with exit code 2" in err, err
    assert reason in err, err


def test_a_warm_start_that_does_not_fit_the_plant_is_refused_before_training(tmp_path, domain_id):
    from snn_mh_core.inprocess import main as train_inprocess

    source = tmp_path / "source"  # a CartPole network, 8 episodes in one process
    assert train_inprocess(["--out", str(source), "--episodes", "8", "test_episodes:=1"]) == 0
    proc = launch(
        tmp_path, domain_id, "--record", "0", "--env", "Acrobot-v1", "--sampler-param",
        f"init_from:={source}",
    )  # fmt: skip
    err = one_clear_line(proc)
    assert proc.returncode == 2 and "mh_sampler failed with exit code 2" in err, err
    assert f"configuration error: cannot warm-start from {source}: " in err, err
    assert "but plant gym_bridge runs Acrobot-v1 (6 observations, 3 actions)" in err, err
    assert not (tmp_path / "run" / "episodes.csv").exists()


def test_a_bad_plant_parameter_is_refused(tmp_path, domain_id):
    proc = launch(tmp_path, domain_id, "--record", "0", "--plant-param", "batchsize:=4")
    err = one_clear_line(proc)
    assert proc.returncode == 2 and "unknown parameter(s) 'batchsize'" in err, err


def test_a_run_folder_that_cannot_be_created_is_one_line(tmp_path, domain_id):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    proc = launch(tmp_path, domain_id, out=blocker / "run")
    err = one_clear_line(proc)
    reason, code = err.strip().splitlines()  # the reason, and the exit code it gives
    assert proc.returncode == 2 and code == EXIT_2, err
    assert "cannot use run folder" in reason and "Not a directory" in reason, err


EXIT_2 = "[train] exit code 2: configuration error (a bad argument or parameter)"


@pytest.mark.parametrize(
    "variables, reason",
    [
        (["SEED=abc"], "[train] argument --seed: invalid int value: 'abc'"),
        (["EPISODES=many"], "[train] argument --episodes: invalid int value: 'many'"),
        (["BATCH=0"], "[train] argument --batch: must be 'auto' or an integer >= 1, not '0'"),
        (["PLANT=robot"], "[train] argument --plant: invalid choice: 'robot'"),
        (["WORKERS=-1"], "[train] --workers must be >= 0, not -1"),
        (["RECORD=yes"], "[train] argument --record: invalid int value: 'yes'"),
    ],
)
def test_make_train_with_a_bad_variable_says_so_in_one_line_and_names_the_exit_code(
    tmp_path, domain_id, variables, reason
):
    """The front door through make, as a user types it: the reason on one line (never
    argparse's usage block), the exit code and its meaning on the next, and make's own line
    naming the same code last."""
    proc = subprocess.run(
        ["make", "--no-print-directory", "train", f"OUT={tmp_path / 'run'}", f"DOMAIN={domain_id}"]
        + variables,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = proc.stderr.strip().splitlines()  # (after colcon's, if make rebuilt first)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    said = [line for line in lines if line.startswith("[train]")]
    assert len(said) == 2 and said[0].startswith(reason) and said[1] == EXIT_2, lines
    assert lines[-2:] == said[1:] + [lines[-1]] and lines[-1].endswith("train] Error 2"), lines
    assert "usage:" not in proc.stdout + proc.stderr
    assert not (tmp_path / "run").exists()


def test_bridge_is_the_old_name_of_plant_and_still_works(tmp_path):
    proc = subprocess.run(
        ["make", "-n", "--no-print-directory", "train", "BRIDGE=emulator", f"OUT={tmp_path}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "--plant 'emulator'" in proc.stdout
    (note,) = proc.stderr.strip().splitlines()
    assert note.endswith("BRIDGE= is deprecated: use PLANT=emulator"), note


def pid_of(out, log_name):
    """Process id of a node the launcher started, found by its log's open file."""
    log = (out / "logs" / f"{log_name}.log").resolve()
    for fd_dir in __import__("pathlib").Path("/proc").glob("[0-9]*/fd"):
        try:
            if any(p.resolve() == log for p in fd_dir.iterdir()):
                return int(fd_dir.parent.name)
        except OSError:
            continue
    return None


def wait_until(predicate, proc, timeout=120, what="the launcher"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def wait_for_file(path, proc):
    wait_until(path.exists, proc, what=str(path))


def wait_for_file_text(path, text, proc):
    wait_until(
        lambda: path.is_file() and text in path.read_text(errors="replace"),
        proc,
        what=f"{text!r} in {path}",
    )


def test_a_plant_and_a_recorder_killed_mid_run_are_restarted(tmp_path, domain_id):
    """SIGKILL the plant, then the recorder, under the launcher: both come back (the recorder
    into bag.1), the run ends with exit 0 and the in-process chain, and the bag tools refuse
    to present the two bags, which have a gap, as the run."""
    out = tmp_path / "run"
    cmd = [
        *LAUNCHER,
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--seed",
        "3",
        "--episodes",
        "40",
        "--batch",
        "4",
        "--sampler-param",
        "test_episodes:=8",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
        "--plant-param",
        "action_timeout_s:=0.3",
        "--plant-param",
        "max_state_resends:=1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_file(out / "checkpoint.json", proc)  # training is under way
        subprocess.run(["kill", "-KILL", str(pid_of(out, "gym_bridge"))], check=True)
        plant_log = out / "logs" / "gym_bridge.log"
        wait_until(lambda: plant_log.read_text().count("plant CartPole-v1:") == 2, proc)
        subprocess.run(["kill", "-KILL", str(pid_of(out, "recorder"))], check=True)
        wait_for_file(out / "bag.1", proc)
        stdout, stderr = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr[-3000:]
    assert "gym_bridge exited with code -9" in stderr and "restarting it (1 of 5)" in stderr
    assert "recorder exited with code -9" in stderr
    # the launcher's bag check refuses the killed recorder's bag with the repair, no traceback
    assert "Traceback" not in stdout + stderr, stderr[-3000:]
    assert f"make recover BAG={out / 'bag'}" in stderr and "[train] warning" in stderr, stderr
    # the restarted plant cost its episodes, never an episode_timeout_s (60 s) wait
    assert "requesting it again" not in stderr + stdout, stderr[-3000:]
    summary = assert_true_chain(out)
    assert summary["counters"]["plant_announcements"] >= 1
    assert (out / "bag" / "metadata.yaml").exists() or (out / "bag").is_dir()
    assert (out / "bag.1").is_dir() and "the recorder was restarted" in stdout
    env = graph.workspace_env(domain_id)
    tool = lambda name: str(graph.resolve_executable("snn_mh_bag", name, env))  # noqa: E731
    recovered = subprocess.run(
        [tool("bag_recover"), str(out / "bag")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert recovered.returncode == 0, recovered.stderr
    # the repaired first bag and the second bag each hold part of the run only: refused with
    # the reason, never reported as the run
    for bags, reason in (
        ([out / "bag"], "ends before its run"),
        ([out / "bag.1"], "middle of its run"),
    ):
        report = subprocess.run(
            [tool("bag_report"), *map(str, bags), "--out", str(tmp_path / "report")],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert report.returncode == 2 and "Traceback" not in report.stderr, report.stderr
        assert reason in report.stderr and not (tmp_path / "report" / "summary.json").exists()
    # together they are the run if nothing was lost during the restart (the sampler may have
    # been paused then), else refused: never a report that differs from the run
    both = subprocess.run(
        [tool("bag_report"), str(out / "bag"), str(out / "bag.1"), "--out", str(tmp_path / "both")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "Traceback" not in both.stderr, both.stderr
    if both.returncode == 0:
        for name in ("episodes.csv", "validation.csv"):
            assert (tmp_path / "both" / name).read_bytes() == (out / name).read_bytes()
    else:
        assert both.returncode == 2 and "ends before its run" in both.stderr, both.stderr


def test_restart_0_ends_the_run_when_a_plant_dies(tmp_path, domain_id):
    out = tmp_path / "run"
    cmd = [
        *LAUNCHER,
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
        "--record",
        "0",
        "--restart",
        "0",
        "--episodes",
        "200",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_file_text(out / "logs" / "gym_bridge.log", "plant CartPole-v1", proc)
        time.sleep(2)
        subprocess.run(["kill", "-KILL", str(pid_of(out, "gym_bridge"))], check=True)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0 and "gym_bridge exited with code -9" in stderr, stderr
    assert "restarting" not in stderr and "Traceback" not in stderr
    assert not (out / "summary.json").exists() and (out / "checkpoint.json").is_file()


def test_a_new_run_in_a_finished_folder_moves_the_old_one_aside(tmp_path, domain_id):
    out = tmp_path / "run"
    args = [
        "--record",
        "1",
        "--record-steps",
        "0",
        "--episodes",
        "6",
        "--sampler-param",
        "test_episodes:=2",
        "--sampler-param",
        "stop_when_solved:=false",
        "--sampler-param",
        "validation:=false",  # no checks: this test is not about them
    ]
    first = launch(tmp_path, domain_id, *args, out=out, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    old = json.loads((out / "summary.json").read_text())["run_id"]
    second = launch(tmp_path, domain_id, *args, "--seed", "1", out=out, timeout=300)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "held a finished run; moved it to" in second.stdout
    aside = [p for p in out.iterdir() if p.name.startswith("previous-")]
    assert len(aside) == 1 and (aside[0] / "bag").is_dir()
    assert json.loads((aside[0] / "summary.json").read_text())["run_id"] == old
    assert not (out / "bag.1").exists()  # the new run's bag is `bag`, alone
    env = graph.workspace_env(domain_id)
    mixed = subprocess.run(
        [
            str(graph.resolve_executable("snn_mh_bag", "bag_report", env)),
            str(aside[0] / "bag"),
            str(out / "bag"),
            "--out",
            str(tmp_path / "mixed"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert mixed.returncode == 2 and "different runs" in mixed.stderr, mixed.stderr


def test_a_full_disk_mid_run_stops_cleanly_and_keeps_what_is_complete(tmp_path, domain_id):
    """The run folder on a 2 MB filesystem: the bag (B = 1, step topics recorded: written by
    the recorder's timed flushes, issue #23) fills it mid-run.  The recorder (or the sampler,
    if its checkpoint comes first) stops with exit code 4 and one line, and the launcher ends
    the run at once, never restarting a node into the full disk; the last complete
    checkpoint stays loadable, no partial file is left for a resume to trip on, and the bag
    can be repaired on a disk with space (bag_recover on the full disk says why it cannot,
    in one line, and leaves no scratch folder)."""
    small = tmp_path / "small"
    small.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(small)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        out = small / "run"
        proc = launch(
            tmp_path,
            domain_id,
            "--episodes",
            "400",
            "--batch",
            "1",
            "--sampler-param",
            "stop_when_solved:=false",
            out=out,
            timeout=400,
        )
        text = proc.stdout + proc.stderr
        assert proc.returncode == 4, text[-3000:]
        assert "restarting" not in text, text[-3000:]  # a restart would fail the same way
        assert "No space left on device" in proc.stderr and "Traceback" not in text, text[-3000:]
        assert (
            "recorder exited with code 4" in proc.stderr
            or "mh_sampler failed with exit code 4" in proc.stderr
        ), proc.stderr[-3000:]
        for log in (out / "logs").glob("*.log"):  # every node stopped with its line, if any
            assert "Traceback" not in log.read_text(errors="replace"), log
        assert list(out.rglob("*.tmp")) == []
        if (out / "checkpoint.json").exists():  # written before the disk filled: intact
            assert_loadable_checkpoint(out / "checkpoint.json")
            assert "same command resumes it" in proc.stderr
        env = graph.workspace_env(domain_id)
        recover = str(graph.resolve_executable("snn_mh_bag", "bag_recover", env))
        in_place = subprocess.run(
            [recover, str(out / "bag")], env=env, capture_output=True, text=True, timeout=60
        )
        assert in_place.returncode in (0, 2) and "Traceback" not in in_place.stderr
        assert [p.name for p in out.iterdir() if p.name.startswith(".recover-")] == []
        copy = tmp_path / "bag_copy"
        subprocess.run(["cp", "-r", str(out / "bag"), str(copy)], check=True)
        elsewhere = subprocess.run(
            [recover, str(copy)], env=env, capture_output=True, text=True, timeout=60
        )
        assert elsewhere.returncode == 0, elsewhere.stderr
        assert (copy / "metadata.yaml").is_file()
    finally:
        subprocess.run(["umount", "-l", str(small)], capture_output=True)


def assert_loadable_checkpoint(path):
    """The checkpoint is whole: the sampler's own loader accepts it (format, digest, state)."""
    from snn_mh_core import checkpoint
    from snn_mh_core.config import CheckConfig, MHConfig, TrainConfig

    state = json.loads(path.read_text())["state"]
    cfg = dict(state["config"])
    config = TrainConfig(check=CheckConfig(**cfg.pop("check")), mh=MHConfig(**cfg.pop("mh")), **cfg)
    chains = checkpoint.load(str(path), config, state["n_params"], state["seed"])
    assert chains.episodes_run > 0


def test_a_plant_of_your_own_trains_through_the_launcher(tmp_path, domain_id):
    """`make train PLANT_CMD=...`: the plant template (examples/plant_template.py) as the plant;
    the run folder names it, and a bad batch request with it is refused."""
    cmd = f"{sys.executable} {REPO / 'examples' / 'plant_template.py'}"
    args = ["--plant-cmd", cmd, "--record", "0", "--episodes", "12"]
    proc = launch(
        tmp_path,
        domain_id,
        *args,
        "--plant-param",
        "action_timeout_s:=0.5",
        "--sampler-param",
        "test_episodes:=2",
        "--sampler-param",
        "validation:=false",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["plant"]["plant"] == "plant_template"
    assert summary["plant_episodes"]["test"] == 2 and summary["episodes"] == 12
    refused = launch(tmp_path, domain_id, *args, "--batch", "4", out=tmp_path / "other")
    assert refused.returncode == 2 and "announces its own batch_size" in one_clear_line(refused)
