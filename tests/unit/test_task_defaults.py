"""The per-task input_scale: one table (snn_mh_core.task_defaults), read by every network
builder when no value is given, and carried in the run folder so a deployed network runs with
what it was trained with."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from snn_mh_core.best_params import BestParamsError, load_best_params
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.inprocess import main as train_inprocess_main
from snn_mh_core.lif import input_scale_setting
from snn_mh_core.nir_export import graph_from_best_params
from snn_mh_core.task_defaults import (
    GENERIC_INPUT_SCALE,
    INPUT_SCALE,
    input_scale_for,
    resolve_input_scale,
)
from snn_policy.settings import PARAMETERS, PolicySettings


def test_a_task_not_in_the_table_gets_the_generic_scale():
    assert input_scale_for("MountainCar-v0") == GENERIC_INPUT_SCALE == 1.0
    for env_id, scale in INPUT_SCALE.items():
        assert input_scale_for(env_id) == scale
        assert np.all(np.asarray(scale) > 0)
    # None and nan (a real number's auto) ask for the table; anything else is taken as given
    assert resolve_input_scale(None, "CartPole-v1") == input_scale_for("CartPole-v1")
    assert resolve_input_scale(math.nan, "CartPole-v1") == input_scale_for("CartPole-v1")
    assert resolve_input_scale(2.0, "CartPole-v1") == 2.0


def test_the_policy_parameter_takes_nan_for_the_tasks_scale_and_refuses_the_rest():
    assert math.isnan(PolicySettings().input_scale)
    assert PolicySettings(input_scale=0.3).input_scale == 0.3
    for bad in (-1.0, 0.0, float("inf")):  # 0, the old auto, only through the node (canonical)
        with pytest.raises(ValueError, match="input_scale"):
            PolicySettings(input_scale=bad)
    spec = next(s for s in PARAMETERS if s.name == "input_scale")
    value, note = spec.canonical(0)
    assert math.isnan(value) and "input_scale:=.nan" in note and "deprecated" in note


def per_input(scale, obs_dim: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(scale, dtype=np.float64), (obs_dim,))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_the_evaluator_runs_the_tasks_scale_unless_given_one(env_id):
    default = BatchEvaluator(env_id, 2)
    obs_dim = default.shape.obs_dim
    assert np.array_equal(default.pool.input_scale, per_input(input_scale_for(env_id), obs_dim))
    given = BatchEvaluator(env_id, 2, input_scale=2.0)
    assert np.array_equal(given.pool.input_scale, per_input(2.0, obs_dim))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_a_run_folder_records_the_scale_it_trained_with_and_deploys_with_it(tmp_path, env_id):
    run = tmp_path / "run"
    args = ["--env", env_id, "--seed", "1", "--episodes", "4", "test_episodes:=1"]
    assert train_inprocess_main([*args, "--out", str(run)]) == 0
    best = json.loads((run / "best_params.json").read_text())
    assert best["settings"]["input_scale"] == input_scale_setting(input_scale_for(env_id))
    net = load_best_params(run / "best_params.json")
    assert np.array_equal(np.asarray(net.input_scale), np.asarray(input_scale_for(env_id)))
    # the NIR file of that run scales as the policy did (a Scale node only when not all ones)
    scale = per_input(input_scale_for(env_id), net.shape.obs_dim)
    graph = graph_from_best_params(best)
    if np.all(scale == 1.0):
        assert "scale" not in graph.nodes
    else:
        assert np.array_equal(graph.nodes["scale"].scale, scale)
    # an explicit --input-scale wins over the table
    other = tmp_path / "other"
    assert train_inprocess_main([*args, "--out", str(other), "--input-scale", "2"]) == 0
    assert json.loads((other / "best_params.json").read_text())["settings"]["input_scale"] == 2.0


def test_the_old_auto_input_scale_still_trains_with_one_deprecation_line(tmp_path, capsys):
    args = ["--seed", "1", "--episodes", "4", "test_episodes:=1", "--input-scale", "0"]
    assert train_inprocess_main([*args, "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--input-scale 0 is deprecated" in err[0], err
    best = json.loads((tmp_path / "r" / "best_params.json").read_text())
    assert best["settings"]["input_scale"] == input_scale_setting(input_scale_for("CartPole-v1"))


def test_a_bad_input_scale_is_one_line_and_exit_2(tmp_path, capsys):
    args = ["--seed", "1", "--episodes", "4", "--out", str(tmp_path / "r"), "--input-scale", "-1"]
    assert train_inprocess_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input-scale" in err[0], err


def test_a_per_input_scale_must_give_one_positive_number_per_observation(tmp_path):
    run = tmp_path / "run"
    assert train_inprocess_main(["--seed", "1", "--episodes", "4", "--out", str(run)]) == 0
    best = json.loads((run / "best_params.json").read_text())
    cases = (
        ([0.5, 0.5, 1.0, 2.0], True),
        ([0.5, 0.5, 1.0], False),
        ([0.5, 0.5, 1.0, -2.0], False),
        ([0.5, 0.5, 1.0, True], False),
        ([], False),
        ("1", False),
    )
    for i, (scale, ok) in enumerate(cases):
        path = tmp_path / f"best-{i}.json"
        settings = {**best["settings"], "input_scale": scale}
        path.write_text(json.dumps({**best, "settings": settings}))
        if ok:
            assert load_best_params(path).input_scale == tuple(scale)
        else:
            with pytest.raises(BestParamsError, match="input_scale"):
                load_best_params(path)
