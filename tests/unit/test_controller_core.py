"""The robot controller's core (snn_policy.controller_core) and the rig's robot mode core
(rig_emulator.robot_mode.RobotRig), without ROS: observations from joint states, finite
differences, limits and e-stops, membrane resets, the command table, latency percentiles;
holding, releasing, falls, re-homing and uptime on the rig."""

import json
import math

import numpy as np
import pytest

from rig_emulator.cartpole_rig import CartPoleRig, RigConfig
from rig_emulator.robot_mode import BALANCING, FALLEN, HOLDING, RobotRig
from rig_emulator.settings import RobotSettings
from snn_mh_contract.contract import DROP_REASONS
from snn_mh_core.lif import DeviceModel, LifNetwork, LifShape, policy_settings
from snn_mh_core.nir_export import export_run
from snn_policy.controller_core import (
    Controller,
    JointStateReader,
    LatencyHistogram,
    NetworkError,
    StateRejected,
    load_network,
    read_array,
    replay,
)
from snn_policy.controller_settings import ControllerSettings

CARTPOLE = (("cart", "cart", "pole", "pole"), ("position", "velocity", "position", "velocity"))


def write_run(folder, theta, sim_steps=8, hidden_neurons=0, hidden_skip=False):
    """A run folder with a best_params.json of a CartPole network."""
    shape = LifShape(4, 2, hidden_neurons, hidden_skip)
    folder.mkdir(parents=True, exist_ok=True)
    payload = {
        "env_id": "CartPole-v1",
        "proposal_id": 3,
        "layout": shape.layout(),
        "theta": [float(x) for x in theta],
        "settings": policy_settings(sim_steps, 1.0, DeviceModel()),
    }
    (folder / "best_params.json").write_text(json.dumps(payload))
    return folder


@pytest.fixture
def run(tmp_path):
    """A network that uses both actions on cart-pole-like observations."""
    theta = np.random.default_rng(7).normal(0.0, 1.0, LifShape(4, 2).n_params)
    theta[:8] *= 20.0  # strong input weights: the readings decide the action
    return write_run(tmp_path / "run", theta)


def reader():
    return JointStateReader(*CARTPOLE)


# -- observations ------------------------------------------------------------------------------
def test_entries_come_from_the_named_joints_and_fields_in_any_message_order():
    obs = reader().read(["pole", "wheel", "cart"], [0.1, 9.0, 1.5], [0.2, 9.0, -0.5], 1.0)
    np.testing.assert_array_equal(obs, [1.5, -0.5, 0.1, 0.2])


def test_velocities_a_joint_does_not_report_are_finite_differences_of_its_positions():
    r = reader()
    # no velocity array: 0 at the first message, then (p[k] - p[k-1]) / (t[k] - t[k-1])
    np.testing.assert_array_equal(r.read(["cart", "pole"], [1.0, 0.1], [], 10.0), [1, 0, 0.1, 0])
    obs = r.read(["cart", "pole"], [1.2, 0.05], [], 10.5)
    np.testing.assert_allclose(obs, [1.2, 0.4, 0.05, -0.1])
    # NaN for one joint (joint_state_broadcaster's value for a missing interface): that one
    obs = r.read(["cart", "pole"], [1.4, 0.0], [7.0, math.nan], 11.0)
    np.testing.assert_allclose(obs, [1.4, 7.0, 0.0, -0.1])
    # differentiate: every velocity from the positions, reported or not
    d = JointStateReader(*CARTPOLE, differentiate=True)
    d.read(["cart", "pole"], [0.0, 0.0], [5.0, 5.0], 0.0)
    np.testing.assert_allclose(
        d.read(["cart", "pole"], [0.1, 0.2], [5.0, 5.0], 0.02), [0.1, 5, 0.2, 10]
    )
    d.reset()  # forgets the positions: the estimate starts from 0 again
    np.testing.assert_allclose(
        d.read(["cart", "pole"], [0.3, 0.2], [5.0, 5.0], 0.04), [0.3, 0, 0.2, 0]
    )


@pytest.mark.parametrize(
    "names, positions, velocities, stamp, reason",
    [
        (["cart", "pole"], [0.1], [], 2.0, "wrong_size"),
        (["cart", "pole"], [0.1, 0.2], [0.3], 2.0, "wrong_size"),
        (["cart"], [0.1], [], 2.0, "bad_field"),
        (["cart", "pole", "cart"], [0.1, 0.2, 0.3], [], 2.0, "bad_field"),
        (["cart", "pole"], [math.nan, 0.2], [], 2.0, "non_finite"),
        (["cart", "pole"], [0.1, math.inf], [], 2.0, "non_finite"),
        (["cart", "pole"], [0.1, 0.2], [], 1.0, "stale_state"),  # not after the last one
    ],
)
def test_a_joint_state_that_cannot_be_used_is_rejected_with_its_drop_reason(
    names, positions, velocities, stamp, reason
):
    r = reader()
    r.read(["cart", "pole"], [0.0, 0.0], [0.0, 0.0], 1.0)
    with pytest.raises(StateRejected) as err:
        r.read(names, positions, velocities, stamp)
    assert err.value.reason == reason and reason in DROP_REASONS
    # a rejected message changes nothing: the next good one differentiates from t = 1
    np.testing.assert_allclose(r.read(["cart", "pole"], [0.5, 0.0], [], 1.5), [0.5, 1.0, 0, 0])


def test_a_state_array_is_the_observation():
    np.testing.assert_array_equal(read_array([1.0, 2.0, 3.0, 4.0], 4), [1, 2, 3, 4])
    for values, reason in (([1.0, 2.0], "wrong_size"), ([1.0, 2.0, math.nan, 4.0], "non_finite")):
        with pytest.raises(StateRejected) as err:
            read_array(values, 4)
        assert err.value.reason == reason and reason in DROP_REASONS


def test_bad_joints_or_fields_are_refused():
    with pytest.raises(ValueError, match="one joint and one field"):
        JointStateReader(["cart"], ["position", "velocity"])
    with pytest.raises(ValueError, match="position or velocity"):
        JointStateReader(["cart"], ["effort"])


# -- the network and the control law -------------------------------------------------------------
def observations(n=120, seed=0):
    """Cart-pole-like readings, a slow swing with noise."""
    t = np.arange(n) * 0.02
    rng = np.random.default_rng(seed)
    obs = np.stack(
        [0.3 * np.sin(t), 0.3 * np.cos(t), 0.05 * np.sin(3 * t), 0.15 * np.cos(3 * t)], 1
    )
    return obs + 0.01 * rng.standard_normal(obs.shape)


def test_the_network_is_the_trained_lif_with_its_membrane_carried_over(run):
    net = load_network(str(run))  # a run folder means its best_params.json
    assert (net.kind, net.obs_dim, net.n_actions) == ("best_params", 4, 2)
    best = json.loads((run / "best_params.json").read_text())
    ref = LifNetwork(LifShape(4, 2), best["theta"], sim_steps=8)
    actions = [net.act(o) for o in observations()]
    assert actions == [int(ref.step(o[None])[0][0]) for o in observations()]
    assert 0 < sum(actions) < len(actions)  # both actions: the test below can see a difference


def test_a_noisy_device_runs_through_the_general_path_and_a_plain_one_through_lif_single(
    tmp_path,
):
    """The node's per-state step is LifSingle where it is bit for bit LifNetwork.step (tested
    in test_lif.py), the batched general path with membrane noise."""
    theta = np.random.default_rng(7).normal(0.0, 3.0, LifShape(4, 2).n_params)
    plain = load_network(str(write_run(tmp_path / "plain", theta)))
    assert plain.single is not None
    noisy_run = write_run(tmp_path / "noisy", theta)
    best = json.loads((noisy_run / "best_params.json").read_text())
    best["settings"]["device"]["membrane_noise_std"] = 0.05
    (noisy_run / "best_params.json").write_text(json.dumps(best))
    noisy = load_network(str(noisy_run))
    assert noisy.single is None
    ref = LifNetwork(LifShape(4, 2), theta, 8, device=DeviceModel(membrane_noise_std=0.05))
    obs = observations()
    assert [noisy.act(o) for o in obs] == [int(ref.step(o[None])[0][0]) for o in obs]


def test_a_driver_that_reorders_its_joints_is_read_by_name_every_time():
    r = reader()
    assert r.read(["cart", "pole"], [1.0, 0.1], [2.0, 0.2], 1.0) == [1.0, 2.0, 0.1, 0.2]
    assert r.read(["pole", "cart"], [0.3, 1.5], [0.4, 2.5], 1.1) == [1.5, 2.5, 0.3, 0.4]
    with pytest.raises(StateRejected, match="lacks joint"):
        r.read(["pole", "wheel"], [0.3, 1.5], [0.4, 2.5], 1.2)
    assert r.read(["pole", "cart"], [0.5, 1.0], [0.6, 3.0], 1.3) == [1.0, 3.0, 0.5, 0.6]


def test_the_nir_file_gives_the_actions_of_best_params(run):
    export_run(run)
    net, nir_net = (
        load_network(str(run / "best_params.json")),
        load_network(str(run / "policy.nir")),
    )
    assert (nir_net.kind, nir_net.obs_dim, nir_net.n_actions) == ("nir", 4, 2)
    assert "CartPole-v1" in nir_net.describe()
    obs = observations(300, seed=1)
    assert [net.act(o) for o in obs] == [nir_net.act(o) for o in obs]


@pytest.mark.parametrize("skip", [False, True])
def test_a_network_with_a_hidden_layer_runs_the_lean_path_and_its_nir_file_agrees(tmp_path, skip):
    """hidden_neurons > 0 (and hidden_skip) on the controller: LifSingle (the lean path) from
    best_params.json, NirPolicy from the exported file, the same actions as the trained
    LifNetwork."""
    shape = LifShape(4, 2, 8, skip)
    theta = np.random.default_rng(5).normal(0.0, 2.0, shape.n_params)
    run = write_run(tmp_path / "hidden", theta, hidden_neurons=8, hidden_skip=skip)
    export_run(run)
    net, nir_net = load_network(str(run)), load_network(str(run / "policy.nir"))
    assert net.single is not None and "8 hidden" in net.describe()
    assert ("skip path" in net.describe()) == skip and (
        "w_skip" in nir_net.engine.sim.units
    ) == skip
    ref = LifNetwork(shape, theta, sim_steps=8)
    obs = observations(300, seed=2)
    actions = [net.act(o) for o in obs]
    assert actions == [int(ref.step(o[None])[0][0]) for o in obs]
    assert actions == [nir_net.act(o) for o in obs]
    assert 0 < sum(actions) < len(actions)


def test_a_network_file_that_cannot_be_run_is_one_line(tmp_path):
    for path, text in (
        (tmp_path / "none", "cannot read"),
        (tmp_path / "x.nir", "no such file"),
    ):
        with pytest.raises(NetworkError, match=text) as err:
            load_network(str(path))
        assert "\n" not in str(err.value)
    (tmp_path / "bad.nir").write_text("not hdf5")
    with pytest.raises(NetworkError, match="is not a NIR graph"):
        load_network(str(tmp_path / "bad.nir"))


def test_outside_the_limits_the_safe_command_and_one_estop_then_a_fresh_network(run):
    net = load_network(str(run))
    low, high = [-2.4, -math.inf, -0.2, -math.inf], [2.4, math.inf, 0.2, math.inf]
    ctl = Controller(net, [[-10.0], [10.0]], [0.0], low, high)
    obs = observations()
    out = [ctl.step(o) for o in obs[:40]]
    assert all(d.action is not None and d.command[0] == (10.0 if d.action else -10.0) for d in out)
    fallen = np.array([0.0, 0.0, 0.3, 0.0])
    first, second = ctl.step(fallen), ctl.step(fallen)
    assert (first.estop, second.estop) == ("entered", "")  # one event per excursion
    assert first.action is None and first.command.tolist() == [0.0] == second.command.tolist()
    back = [ctl.step(o) for o in obs[40:]]
    assert back[0].estop == "inside"
    fresh = load_network(str(run))  # back inside: the network starts from rest
    assert [d.action for d in back] == [fresh.act(o) for o in obs[40:]]


def test_the_watchdog_restart_starts_the_network_from_rest(run):
    ctl = Controller(load_network(str(run)), [[-1.0], [1.0]], [0.0])
    obs = observations()
    for o in obs[:60]:
        ctl.step(o)
    ctl.restart()
    fresh = load_network(str(run))
    assert [ctl.step(o).action for o in obs[60:]] == [fresh.act(o) for o in obs[60:]]


def test_the_command_table_must_fit_the_network(run):
    net = load_network(str(run))
    with pytest.raises(ValueError, match="2 actions; the command table has 3"):
        Controller(net, [[1.0], [2.0], [3.0]], [0.0])
    with pytest.raises(ValueError, match="safe_command has 2 values"):
        Controller(net, [[1.0], [2.0]], [0.0, 0.0])
    with pytest.raises(ValueError, match="obs_low has 2 values"):
        Controller(net, [[1.0], [2.0]], [0.0], [0.0, 0.0], [1.0, 1.0])


def test_replay_is_what_the_node_publishes(run):
    """replay() = reader + controller per message, rejected messages giving no command."""
    net = load_network(str(run))
    obs = observations(50)
    states = [
        (["cart", "pole"], [o[0], o[2]], [o[1], o[3]], 1.0 + 0.02 * k) for k, o in enumerate(obs)
    ]
    states.insert(10, (["cart"], [0.0], [], 1.5))  # rejected: bad_field
    cmds = replay(net, reader(), Controller(net, [[-10.0], [10.0]], [0.0]), states)
    ref = load_network(str(run))
    assert cmds == [[-10.0 if ref.act(o) == 0 else 10.0] for o in obs]


# -- settings ------------------------------------------------------------------------------------
def test_the_settings_table_checks_lengths_and_values():
    s = ControllerSettings()
    assert s.command_table == [[-10.0], [10.0]] and s.safe_command == (0.0,)
    for bad, text in (
        ({"fields": ("position",)}, "joints and fields"),
        ({"fields": ("position", "effort", "position", "velocity")}, "fields must be"),
        ({"commands": (1.0, 2.0, 3.0), "command_size": 2}, "not a multiple"),
        ({"safe_command": (0.0, 0.0)}, "safe_command has 2"),
        ({"obs_low": (0.0,), "obs_high": ()}, "obs_low has 1"),
        ({"obs_low": (1.0,), "obs_high": (0.0,)}, "<= its obs_high"),
        ({"commands": (math.inf, 1.0)}, "finite numbers"),
        ({"obs_low": (math.nan,), "obs_high": (1.0,)}, "±inf allowed"),
    ):
        with pytest.raises(ValueError, match=text):
            ControllerSettings(**bad)
    assert ControllerSettings(obs_low=(-math.inf,), obs_high=(math.inf,)).obs_high == (math.inf,)


def test_the_controller_and_the_robot_mode_rig_meet_on_the_same_topics_and_joints():
    from snn_mh_launch import tables

    c, r = ControllerSettings(), RobotSettings()
    assert c.state_topic == r.joint_state_topic == tables.STATE_TOPIC
    assert c.command_topic == r.command_topic == tables.COMMAND_TOPIC
    assert c.joints == (r.cart_joint, r.cart_joint, r.pole_joint, r.pole_joint)
    force = RigConfig().force_mag_n  # action 1 pushes with +force_mag_n, as in training
    assert list(c.commands) == [-force, force] and c.safe_command == (0.0,)


# -- latency -----------------------------------------------------------------------------------
def test_latency_percentiles_are_those_of_the_samples_to_a_microsecond():
    h = LatencyHistogram(max_s=0.1)
    assert h.percentile_us(99) is None
    samples = np.random.default_rng(3).exponential(0.0004, 5000)
    for s in samples:
        h.add(float(s))
    for q in (50, 99):
        exact = np.percentile(samples * 1e6, q, method="inverted_cdf")
        assert abs(h.percentile_us(q) - exact) <= 1.0, q
    h.add(0.5)  # beyond the last bin: reported as the largest value
    assert h.summary()["max_us"] == 500000.0 and h.percentile_us(100) == 500000.0


# -- the rig in robot mode -----------------------------------------------------------------------
def robot(seed=0, **config):
    return RobotRig(CartPoleRig(RigConfig(**config), rng=np.random.default_rng(seed)), 0.1)


def test_robot_mode_is_episode_mode_mechanics_without_episodes():
    """The same commands at the same times give the readings of CartPoleRig's episode."""
    bot = robot(5)
    rig = CartPoleRig(RigConfig(), rng=np.random.default_rng(5))
    first = rig.reset()[0]
    np.testing.assert_array_equal(bot.reading, first)
    forces = np.random.default_rng(1).choice([-10.0, 10.0], 200)
    for k, force in enumerate(forces):
        assert bot.command(float(force), 0.003)
        rig.command(0, int(force > 0), 0.0 if k == 0 else 0.003)  # the first one releases
        reading, out = bot.tick(), rig.advance()
        np.testing.assert_array_equal(reading, out.obs[0])
        if out.terminated[0]:
            assert bot.state == FALLEN and bot.falls == 1
            break
        assert bot.state == BALANCING
    assert k > 10


def test_holding_until_the_first_command_then_falls_rehoming_and_uptime():
    bot = robot(2, reset_range=0.0)
    held = bot.reading.copy()
    for _ in range(5):  # no controller: the pole is held, the reading stays, no uptime
        np.testing.assert_array_equal(bot.tick(), held)
    assert (bot.state, bot.uptime_s, bot.falls) == (HOLDING, 0.0, 0)
    bot.command(25.0, 0.0)  # releases; saturated at force_mag_n
    assert bot.state == BALANCING and bot.saturated == 1
    periods = 0
    while True:  # a constant push: the pole falls
        bot.tick()
        periods += 1
        if bot.state != BALANCING:
            break
        if periods % 2:  # a command in every other period (the force is held in between)
            bot.command(10.0, 0.001)
    assert bot.falls == 1 and bot.intervals == [pytest.approx(periods * 0.02)]
    assert bot.uptime_s == pytest.approx(periods * 0.02) and periods > 5
    assert bot.silent_periods == (periods - 1) // 2  # periods 3, 5, ... had no command
    assert not bot.command(10.0, 0.0) and bot.ignored == 1  # fallen: ignored
    x = bot.rig.state[0, 0]
    for _ in range(4):  # rehome_s 0.1 s = 5 periods: the pole lies on its stop meanwhile
        reading = bot.tick()
        assert bot.state == FALLEN and abs(reading[0] - x) < 0.005
        assert abs(abs(reading[2]) - math.pi / 2) < 0.01  # far outside any angle limit
    bot.tick()
    assert bot.state == HOLDING and bot.force == 0.0  # re-homed
    bot.command(-10.0, 0.0)
    bot.tick()
    figures = bot.figures()
    assert figures["falls"] == 1 and figures["state"] == "balancing"
    assert json.loads(figures["balances_s"]) == [round(periods * 0.02, 6)]
    assert figures["balance_s"] == pytest.approx(0.02) and figures["commands_ignored"] == 1
    assert figures["uptime_s"] == pytest.approx((periods + 1) * 0.02)


def test_the_deploy_report_reads_the_nodes_last_diagnostics():
    """snn_mh_launch.deploy's figures from /diagnostics values (strings), with and without
    a rig (ROBOT=none: the controller's only)."""
    from snn_mh_launch import deploy as deploy_graph

    rig_status = {
        "uptime_s": "7.5", "plant_time_s": "9.0", "falls": "2", "track_estops": "0",
        "balances_s": "[3.0, 4.0]", "balance_s": "0.5", "longest_balance_s": "4.0",
        "state": "balancing", "commands_received": "375", "commands_ignored": "50",
        "commands_saturated": "0", "periods_without_command": "1", "joint_states": "450",
        "dropped.total": "0",
    }  # fmt: skip
    ctl_status = {
        "commands": "449", "safe_commands": "50", "watchdog_events": "0", "estop_events": "2",
        "latency_p50_us": "400.0", "latency_p99_us": "1500.0", "latency_max_us": "2100.5",
        "compute_p50_us": "200.0", "compute_p99_us": "700.0", "compute_max_us": "900.0",
        "dropped.wrong_size": "1", "dropped.total": "1",
    }  # fmt: skip
    rig, ctl = deploy_graph.rig_figures(rig_status), deploy_graph.controller_figures(ctl_status)
    assert rig["balances_s"] == [3.0, 4.0] and rig["mean_balance_s"] == pytest.approx(2.5)
    assert ctl["latency_us"] == {"p50": 400.0, "p99": 1500.0, "max": 2100.5}
    assert ctl["dropped"] == {"wrong_size": 1, "total": 1} and ctl["states_outside_limits"] == 0
    lines = deploy_graph.summary_lines({"rig": rig, "controller": ctl})
    assert lines[0].startswith("up 7.5 s balancing of 9.0 s plant time; falls 2;")
    assert "uptime between falls 3.0, 4.0, 0.5 s (longest 4.0 s)" in lines[0]
    assert "p99 1.50 ms" in lines[1] and "watchdog events 0," in lines[1]
    assert deploy_graph.rig_figures(None) is None
    only = deploy_graph.summary_lines({"rig": None, "controller": ctl})
    assert len(only) == 1 and "449 commands" in only[0]
