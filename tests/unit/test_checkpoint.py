"""The checkpoint: plain versioned JSON that resumes the same chain, and refuses anything else."""

import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from tests_support import drive, fake_return

from snn_mh_core import checkpoint
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.mh import BlockScales, MHConfig

LAYOUT = {
    "n_params": 3,
    "blocks": [
        {"name": "a", "offset": 0, "size": 2, "shape": [2]},
        {"name": "b", "offset": 2, "size": 1, "shape": [1]},
    ],
}


def scales_of(cfg):
    """The per-block factors of the config over LAYOUT (what a front end passes)."""
    return BlockScales.of(cfg.mh, LAYOUT)


def crash_after(cfg, generations, path):
    """Run `generations` generations with a checkpoint after each, then half a generation."""
    run = ChainSet(cfg, 3, 11, 95.0, scales=scales_of(cfg))
    for _ in range(generations):
        for job in run.next_jobs():
            run.record_result(job.episode_id, fake_return(job), 10)
        checkpoint.save(path, run)
    jobs = run.next_jobs()
    run.record_result(jobs[0].episode_id, fake_return(jobs[0]), 10)
    with pytest.raises(RuntimeError):
        checkpoint.save(path, run)  # never half-way through a generation
    return run


CONFIGS = {
    "one chain": TrainConfig(episodes=60, evals_per_iteration=2, test_episodes=3),
    "two chains": TrainConfig(episodes=60, evals_per_iteration=2, test_episodes=3, chains=2),
    "ram": TrainConfig(episodes=40, test_episodes=3, mh=MHConfig(adaptation="ram")),
    "gated": TrainConfig(episodes=80, test_episodes=3, candidate_min_episodes=3, candidate_z=1.0),
    "scale, shifted": TrainConfig(
        episodes=40,
        test_episodes=3,
        mh=MHConfig(adaptation="scale", acceptance="shifted", reward_shift=501.0),
    ),
    "block scales": TrainConfig(
        episodes=40,
        test_episodes=3,
        mh=MHConfig(prior_scales=("b=3",), proposal_scales=("a=0.2", "b=2")),
    ),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_resume_gives_the_uninterrupted_chain(tmp_path, name):
    cfg = CONFIGS[name]
    whole = drive(ChainSet(cfg, 3, 11, 95.0, scales=scales_of(cfg)))
    path = str(tmp_path / checkpoint.FILE_NAME)
    crash_after(cfg, 2, path)
    resumed = drive(checkpoint.load(path, cfg, 3, 11, scales=scales_of(cfg)))

    def rows(run):
        return [
            (
                r.episode,
                r.iteration,
                r.proposal_id,
                r.role,
                r.seed,
                r.episode_return,
                r.accepted,
            )
            for r in run.rows
        ]

    assert rows(resumed) == rows(whole)
    assert resumed.final_eval == whole.final_eval
    assert resumed.episodes_to_solve == whole.episodes_to_solve
    assert [d.record for d in resumed.decisions] == [d.record for d in whole.decisions]
    np.testing.assert_array_equal(resumed.best_chain.best_theta, whole.best_chain.best_theta)
    assert not (tmp_path / (checkpoint.FILE_NAME + ".tmp")).exists()


def test_the_file_is_plain_json_with_a_version(tmp_path):
    path = tmp_path / checkpoint.FILE_NAME
    crash_after(CONFIGS["one chain"], 2, str(path))
    doc = json.loads(path.read_text())
    assert doc["format"] == "snn_mh_checkpoint" and doc["version"] == checkpoint.VERSION
    assert doc["state"]["chain_set"]["trainers"][0]["chain"]["rng"]["bit_generator"] == "PCG64"
    # docs/faults.md names the version the files have (it said 5 when they were 6: issue #34)
    faults = (Path(__file__).resolve().parents[2] / "docs" / "faults.md").read_text()
    assert re.findall(r"format version (\d+)", faults) == [str(checkpoint.VERSION)]


def refused(path, cfg=CONFIGS["one chain"], seed=11, n_params=3) -> str:
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.load(str(path), cfg, n_params, seed)
    return str(info.value)


def test_a_tampered_checkpoint_is_refused(tmp_path):
    path = tmp_path / checkpoint.FILE_NAME
    crash_after(CONFIGS["one chain"], 3, str(path))
    doc = json.loads(path.read_text())
    doc["state"]["chain_set"]["rows"][0]["episode_return"] += 1.0  # a "better" return
    path.write_text(json.dumps(doc))
    assert "sha256" in refused(path)


def test_a_truncated_or_foreign_file_is_refused(tmp_path):
    path = tmp_path / checkpoint.FILE_NAME
    crash_after(CONFIGS["one chain"], 3, str(path))
    good = path.read_text()
    path.write_text(good[: len(good) // 2])
    assert "not a JSON checkpoint" in refused(path)
    path.write_text(json.dumps({"some": "other file"}))
    assert "not a checkpoint of this project" in refused(path)
    path.write_text(json.dumps({**json.loads(good), "version": 3}))
    assert "version 3" in refused(path)
    path.write_text(good)
    assert "another config, seed or parameter count" in refused(path, seed=12)
    assert "another config" in refused(
        path, cfg=TrainConfig(episodes=61, evals_per_iteration=2, test_episodes=3)
    )
    assert "another config" in refused(path, n_params=4)


def test_a_pickle_checkpoint_is_never_loaded(tmp_path):
    """Versions 1-3 wrote checkpoint.pkl; reading one could run code, so it is only reported."""
    legacy = tmp_path / "checkpoint.pkl"
    legacy.write_bytes(pickle.dumps({"version": 3, "state": None}))
    assert checkpoint.legacy_checkpoint(str(tmp_path)) == str(legacy)
    assert "not a JSON checkpoint" in refused(legacy)
