"""Warm start (`make train INIT=`): every chain starts at a finished run's best theta, with its
adapted proposal scale; the summary names the source; a source that does not fit is refused."""

import csv
import json

import numpy as np
import pytest
from tests_support import drive, fake_return

from snn_mh_core import checkpoint, warm_start
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.inprocess import main as train_main
from snn_mh_core.inprocess import train_inprocess
from snn_mh_core.lif import LifShape
from snn_mh_core.mh import MHConfig

# a tiny source: 16 CartPole episodes in one process, B = 16
SOURCE_ARGS = ["--episodes", "16", "--batch-size", "16", "test_episodes:=2"]


def train(out, *args) -> int:
    """train_inprocess's command line; NAME:=VALUE parameters go last, as argparse needs."""
    argv = ["--out", str(out), *SOURCE_ARGS, *args]
    return train_main([a for a in argv if ":=" not in a] + [a for a in argv if ":=" in a])


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A finished run that adapted its proposal scale."""
    out = tmp_path_factory.mktemp("source") / "run"
    assert train(out, "--seed", "2", "adaptation:=scale") == 0
    return out


@pytest.fixture(scope="module")
def warm(source, tmp_path_factory):
    """A run warm-started from `source`, with two chains."""
    out = tmp_path_factory.mktemp("warm") / "run"
    assert train(out, "--seed", "5", "--init", str(source), "--episodes", "8", "chains:=2") == 0
    return out


def read(path):
    return json.loads(path.read_text())


def test_every_chain_starts_at_the_sources_theta_with_its_scale(source):
    init = warm_start.load(str(source))
    params = read(source / "best_params.json")
    assert params["proposal"]["adaptation"] == "scale"
    assert init.theta == tuple(params["theta"])
    assert init.proposal_scale == params["proposal"]["scale"] != MHConfig().proposal_std
    config = TrainConfig(episodes=16, test_episodes=2, chains=2)
    chains = ChainSet(config, init.n_params, 3, 475.0, init=init)
    jobs = chains.next_jobs()
    current = [j for j in jobs if j.role == "current"]
    assert [j.proposal_id for j in current] == [0, 1]  # each chain's W_0, scored as any current
    for job in current:
        np.testing.assert_array_equal(job.theta, np.asarray(params["theta"]))
    assert [t.chain.proposal_scale for t in chains.trainers] == [init.proposal_scale] * 2


def test_a_source_that_did_not_adapt_leaves_the_runs_own_proposal_std(tmp_path, source):
    plain = tmp_path / "plain"
    assert train(plain, "--seed", "1") == 0
    init = warm_start.load(str(plain))
    assert read(plain / "best_params.json")["proposal"]["adaptation"] == "none"
    assert init.proposal_scale is None
    chain = init.chain(MHConfig(proposal_std=0.3), 0)
    assert chain.proposal_scale == 0.3
    # an older best_params.json without the entry: the same
    params = read(plain / "best_params.json")
    del params["proposal"]
    (plain / "best_params.json").write_text(json.dumps(params))
    assert warm_start.load(str(plain)).proposal_scale is None


def test_a_ram_source_hands_on_its_cholesky_factor(tmp_path):
    ram = tmp_path / "ram"
    assert train(ram, "--seed", "1", "adaptation:=ram") == 0
    init = warm_start.load(str(ram))
    chol = np.asarray(read(ram / "best_params.json")["proposal"]["chol"])
    assert chol.shape == (16, 16) and not np.allclose(chol, chol[0, 0] * np.eye(16))
    np.testing.assert_array_equal(init.chain(MHConfig(adaptation="ram"), 0).proposal_chol, chol)
    # a scalar-adapting run takes the factor's RMS step per coordinate
    assert init.chain(MHConfig(adaptation="scale"), 0).proposal_scale == pytest.approx(
        np.linalg.norm(chol) / 4.0
    )


def test_the_summary_names_the_source_beside_its_own_figures(source, warm):
    src, s = read(source / "summary.json"), read(warm / "summary.json")
    init = s["init"]
    assert init["run"] == str(source.resolve()) and init["plant"] == "inprocess"
    for key in ("env_id", "plant_episodes", "plant_steps", "test_mean_return"):
        assert init[key] == src[key], key
    e = s["plant_episodes"]  # the new plant's episodes only
    assert (
        e["training"] + e["validation"] <= 40
        and e["total"] == e["training"] + e["validation"] + e["test"]
    )
    with open(warm / "episodes.csv") as fh:
        assert sum(1 for _ in csv.DictReader(fh)) == e["training"]
    assert s["config"]["init"]["theta"] == read(source / "best_params.json")["theta"]


def test_the_run_folder_alone_rebuilds_the_warm_started_chain(warm):
    """What a bag replay and tests/conftest.py assert_true_chain do: config.init is the start."""
    s = read(warm / "summary.json")
    ref = train_inprocess(
        s["env_id"],
        s["seed"],
        TrainConfig.from_flat(s["config"]),
        batch_size=16,
        init=warm_start.from_run_config(s["config"]),
    )
    with open(warm / "episodes.csv") as fh:
        rows = [(int(r["episode"]), r["role"], float(r["return"])) for r in csv.DictReader(fh)]
    assert rows == [(r.episode, r.role, r.episode_return) for r in ref.rows]
    assert ref.final_eval["mean"] == s["test_mean_return"]
    cold = train_inprocess(s["env_id"], s["seed"], TrainConfig.from_flat(s["config"]))
    assert [r.episode_return for r in cold.rows] != [r.episode_return for r in ref.rows]


def test_a_source_that_does_not_fit_the_plant_is_refused(tmp_path, source, capsys):
    code = train(tmp_path / "new", "--init", str(source), "--env", "Acrobot-v1")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"configuration error: cannot warm-start from {source.resolve()}: ")
    assert "holds a network for CartPole-v1 (4 observations, 2 actions)" in err
    # the policy's layout must be the network's; its settings (M, the chip) may differ
    init, plant = warm_start.load(str(source)), read(source / "summary.json")["config"]["plant"]
    layout = LifShape(4, 2).layout()
    assert init.mismatch(plant, {**layout, "settings": {"sim_steps": 4}}) is None
    assert "n_params" in init.mismatch(plant, {**layout, "n_params": 17})


def test_a_folder_without_best_params_is_refused(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for folder, why in (("empty", "has no best_params.json"), ("missing", "no such run folder")):
        assert train(tmp_path / "new", "--init", str(tmp_path / folder)) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and why in err, err


def test_a_resumed_warm_start_goes_on_as_the_unbroken_run(tmp_path, source):
    init = warm_start.load(str(source))
    cfg = TrainConfig(episodes=40, test_episodes=3, chains=2, mh=MHConfig(adaptation="scale"))
    whole = drive(ChainSet(cfg, 16, 7, 95.0, init=init))
    run = ChainSet(cfg, 16, 7, 95.0, init=init)
    path = str(tmp_path / checkpoint.FILE_NAME)
    for _ in range(3):
        for job in run.next_jobs():
            run.record_result(job.episode_id, fake_return(job), 10)
        checkpoint.save(path, run)
    resumed = drive(checkpoint.load(path, cfg, 16, 7, init))
    assert [(r.episode, r.seed, r.episode_return) for r in resumed.rows] == [
        (r.episode, r.seed, r.episode_return) for r in whole.rows
    ]
    assert resumed.final_eval == whole.final_eval and resumed.init == init
    # resumed without the warm start (or from another source), the file is refused
    with pytest.raises(checkpoint.CheckpointError, match="warm-started from .*from the prior"):
        checkpoint.load(path, cfg, 16, 7)


def test_a_skip_network_warm_starts_only_a_skip_network(tmp_path, capsys):
    """hidden_skip:=true: a warm start from a run with the skip path starts every chain at its
    theta (W_skip included) when the new run has the skip path too; a run with the same hidden
    layer but no skip path is refused (the layout kinds differ), and so is hidden_skip:=true
    without a hidden layer."""
    src = tmp_path / "skip"
    assert train(src, "--seed", "3", "hidden_neurons:=2", "hidden_skip:=true") == 0
    best = read(src / "best_params.json")
    assert best["layout"]["kind"] == "snn_policy/lif-2layer-skip/v1" and "W_skip" in best["values"]
    new = tmp_path / "new"
    skip = ("hidden_neurons:=2", "hidden_skip:=true")
    assert train(new, "--seed", "4", "--init", str(src), "--episodes", "4", *skip) == 0
    s = read(new / "summary.json")
    assert s["hidden_skip"] and s["config"]["init"]["theta"] == best["theta"]
    capsys.readouterr()
    for argv, says in (
        (("--init", str(src), "hidden_neurons:=2"), "kind='snn_policy/lif-2layer/v1'"),
        (("hidden_skip:=true",), "hidden_skip must be false unless hidden_neurons > 0"),
    ):
        assert train(tmp_path / "refused", *argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("configuration error:") and says in err
