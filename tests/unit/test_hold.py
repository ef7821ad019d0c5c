"""snn_mh_core.hold: falls, times to fall and MTBF of long episodes, on every numpy plant."""

import json

import numpy as np
import pytest

from snn_mh_core import hold
from snn_mh_core.batches import make_batch
from snn_mh_core.inprocess import main as train_main
from snn_mh_core.randomization import parse_randomize
from snn_mh_core.seeds import seeds_for_test


def test_hold_figure_by_hand():
    fig = hold.hold_figure([100, 40, 100, 7], [False, True, False, True], 100, 0.02)
    assert fig["episodes"] == 4 and fig["falls"] == 2 and fig["held"] == 2
    assert fig["fall_times_s"] == pytest.approx([0.8, 0.14])
    assert fig["first_fall_s"] == pytest.approx(0.14)
    assert fig["plant_time_s"] == pytest.approx(247 * 0.02)
    assert fig["mtbf_s"] == pytest.approx(247 * 0.02 / 2)
    assert fig["mtbf_more_than_s"] is None and not fig["all_held"]
    assert fig["hold_s"] == pytest.approx(2.0)


def test_no_fall_leaves_the_mtbf_unknown_but_bounded():
    fig = hold.hold_figure([50, 50], [False, False], 50, 0.02)
    assert fig["falls"] == 0 and fig["all_held"] and fig["mtbf_s"] is None
    assert fig["mtbf_more_than_s"] == pytest.approx(2.0)
    assert "no fall" in hold.describe(fig)


def test_termination_on_the_last_step_is_a_fall():
    fig = hold.hold_figure([50], [True], 50, 0.02)
    assert fig["falls"] == 1 and fig["fall_times_s"] == pytest.approx([1.0])


def test_balance_figure_of_a_robot_run():
    fig = hold.balance_figure([25.1, 25.5], 5.5, 56.1)
    assert fig["falls"] == 2 and fig["mtbf_s"] == pytest.approx(28.05)
    assert fig["fall_times_s"] == [25.1, 25.5]
    none = hold.balance_figure([], 600.0, 600.0)
    assert none["mtbf_s"] is None and none["mtbf_more_than_s"] == 600.0


def test_hold_steps_of():
    assert hold.hold_steps_of(600, 0.02) == 30000
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            hold.hold_steps_of(bad, 0.02)


@pytest.mark.parametrize("vectorised", [False, True])
def test_make_batch_lifts_the_limit_the_same_for_gymnasium_and_numpy(vectorised):
    envs = make_batch("CartPole-v1", 2, vectorised=vectorised, max_episode_steps=700)
    assert envs.info["max_episode_steps"] == 700
    assert envs.info["return_bounds"] == [0.0, 700.0]
    theta = np.array([0.3, 1.2, 2.0, 1.5, -0.3, -1.2, -2.0, -1.5, 0, 0, 0, 0, 1, 1, 0, 0.0])
    fig = hold.run_hold(theta, envs, seeds_for_test(2))
    ref = hold.run_hold(
        theta,
        make_batch("CartPole-v1", 2, vectorised=not vectorised, max_episode_steps=700),
        seeds_for_test(2),
    )
    assert fig == ref and fig["hold_steps"] == 700 and max(fig["steps"]) <= 700


def test_run_hold_on_the_randomised_plant_counts_what_the_episodes_did():
    envs = make_batch("CartPole-v1", 3, randomization=parse_randomize("rig"), max_episode_steps=300)
    theta = np.random.default_rng(1).normal(size=16)
    fig = hold.run_hold(theta, envs, seeds_for_test(3))
    assert fig["episodes"] == 3 and fig["falls"] + fig["held"] == 3
    assert fig["plant_time_s"] == pytest.approx(sum(fig["steps"]) * 0.02)
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_batch("CartPole-v1", 1, max_episode_steps=0)


@pytest.mark.parametrize("network", [(), ("hidden_neurons:=3", "hidden_skip:=true")])
def test_hold_command_writes_hold_json(tmp_path, capsys, network):
    """(the run's own network: the paper's, or one with a hidden layer and the skip path)"""
    run = tmp_path / "run"
    assert train_main(["--out", str(run), "--episodes", "6", "test_episodes:=2", *network]) == 0
    capsys.readouterr()
    assert hold.main([str(run), "--hold-s", "4", "--episodes", "3", "--randomize", "rig"]) == 0
    line = capsys.readouterr().out
    doc = json.loads((run / "hold.json").read_text())
    assert doc["hold_steps"] == 200 and doc["episodes"] == 3
    assert doc["plant"]["randomize"] == "rig"
    assert f"{doc['falls']} falls" in line
    assert hold.main([str(tmp_path / "nothing"), "--hold-s", "4"]) == 2
    assert "configuration error" in capsys.readouterr().err
