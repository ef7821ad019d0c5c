"""LIF equations against hand-computed values, readout tie-breaks, constraints, batching."""

import numpy as np
import pytest

from snn_mh_core.lif import (
    DeviceModel,
    LifNetwork,
    LifShape,
    LifSingle,
    logit,
    pack,
    readout,
    unpack,
)


def net_of(W_in, W_lat, alpha, mu, M):
    W_in = np.asarray(W_in, float)
    shape = LifShape(obs_dim=W_in.shape[1], n_actions=W_in.shape[0])
    return LifNetwork(shape, pack(shape, W_in, W_lat, alpha, mu), sim_steps=M)


def test_integration_spike_and_reset_by_hand():
    # J = W_in s = [1.0, 0.5]; alpha = 0.5, mu = 0.6, no lateral weights.
    # neuron 0: V1 = 0.5*0 + 0.5*1.0 = 0.5; V2 = 0.25 + 0.5 = 0.75 >= 0.6 -> spike, V2 <- 0;
    #           V3 = 0.5
    # neuron 1: V1 = 0.25; V2 = 0.375; V3 = 0.4375 (never fires)
    net = net_of([[1.0], [0.5]], np.zeros((2, 2)), [0.5, 0.5], [0.6, 0.6], M=3)
    action, counts = net.step([[1.0]])
    np.testing.assert_allclose(counts, [[1.0, 0.0]])
    np.testing.assert_allclose(net.V, [[0.5, 0.4375]])
    assert action.tolist() == [0]


def test_lateral_weights_feed_previous_spikes():
    # neuron 0 fires at m=1 (V1 = 0.5*2 = 1.0 >= 0.9, reset) and again at m=2 (same input).
    # Neuron 1 has no input drive; at m=2 it gets J = 4 * u0[1] = 4 from the lateral weight:
    # V2 = 0.5*0 + 0.5*4 = 2.0 >= 0.9 -> fires.  Without the lateral weight it stays at 0.
    W_in = [[2.0], [0.0]]
    lateral = [[0.0, 0.0], [4.0, 0.0]]
    net = net_of(W_in, lateral, [0.5, 0.5], [0.9, 0.9], M=2)
    _, counts = net.step([[1.0]])
    np.testing.assert_allclose(counts, [[2.0, 1.0]])
    quiet = net_of(W_in, np.zeros((2, 2)), [0.5, 0.5], [0.9, 0.9], M=2)
    _, counts = quiet.step([[1.0]])
    np.testing.assert_allclose(counts, [[2.0, 0.0]])


def test_membrane_state_persists_across_env_steps_until_reset():
    net = net_of([[1.0], [0.0]], np.zeros((2, 2)), [0.5, 0.5], [10.0, 10.0], M=1)
    net.step([[1.0]])
    net.step([[1.0]])
    np.testing.assert_allclose(net.V[0, 0], 0.75)  # 0.5 -> 0.5*0.5 + 0.5 = 0.75
    net.reset()
    np.testing.assert_allclose(net.V, 0.0)


def test_readout_tie_breaks():
    counts = np.array([[2.0, 2.0, 1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    V = np.array([[0.1, 0.3, 9.0], [0.2, 0.2, 0.1], [0.5, 0.5, 0.0]])
    # row 0: tie on 2 spikes -> larger V wins (index 1, not the 9.0 of a loser);
    # row 1: no spikes -> larger V (indices 0/1 tie) -> lowest index; row 2: full tie -> index 0
    assert readout(counts, V).tolist() == [1, 0, 0]


def test_constraint_transforms_and_round_trip():
    shape = LifShape(4, 2)
    assert (shape.n_neurons, shape.n_params) == (6, 16)
    assert LifShape(6, 3).n_neurons == 9
    theta = np.random.default_rng(0).normal(0, 30, size=(5, shape.n_params))  # extreme values
    p = unpack(shape, theta)
    assert np.all((p.alpha > 0) & (p.alpha < 1)) and np.all(p.mu > 0)
    q = unpack(
        shape, pack(shape, [[1, 2, 3, 4], [5, 6, 7, 8]], [[0, 1], [1, 0]], [0.2, 0.9], [0.5, 3.0])
    )
    np.testing.assert_allclose(q.alpha[0], [0.2, 0.9])
    np.testing.assert_allclose(q.mu[0], [0.5, 3.0])
    np.testing.assert_allclose(q.W_in[0], [[1, 2, 3, 4], [5, 6, 7, 8]])
    np.testing.assert_allclose(logit(0.5), 0.0)
    with pytest.raises(ValueError):
        pack(shape, np.zeros((2, 4)), np.zeros((2, 2)), [0.5, 1.0], [1, 1])
    with pytest.raises(ValueError):
        pack(shape, np.zeros((2, 4)), np.zeros((2, 2)), [0.5, 0.5], [1, 0])
    with pytest.raises(ValueError):
        unpack(shape, np.zeros(15))


def test_layout_describes_theta():
    layout = LifShape(6, 3).layout()
    assert layout["n_params"] == 33 and layout["n_neurons"] == 9
    assert [b["name"] for b in layout["blocks"]] == ["W_in", "W_lateral", "alpha", "mu"]
    assert sum(b["size"] for b in layout["blocks"]) == 33
    assert layout["blocks"][2]["offset"] == 18 + 9


def test_batch_rows_are_independent_networks():
    shape = LifShape(4, 2)
    rng = np.random.default_rng(1)
    thetas = rng.normal(0, 1, (8, shape.n_params))
    obs = rng.normal(0, 1, (8, 4))
    batched = LifNetwork(shape, thetas, sim_steps=5)
    a_batch, c_batch = batched.step(obs)
    for b in range(8):
        single = LifNetwork(shape, thetas[b], sim_steps=5)
        a, c = single.step(obs[b : b + 1])
        assert a[0] == a_batch[b]
        np.testing.assert_allclose(c[0], c_batch[b])


def test_device_model_quantizes_mismatches_and_adds_noise():
    from snn_mh_core.lif import DeviceModel, quantize

    W = np.array([[[0.4, -1.0, 0.9]]])
    np.testing.assert_allclose(quantize(W, 3), [[[1 / 3, -1.0, 1.0]]])  # levels k/3, k = -3..3
    shape = LifShape(4, 2)
    theta = np.random.default_rng(2).normal(0, 1, shape.n_params)
    ideal = LifNetwork(shape, theta)
    chip = DeviceModel(mismatch_std=0.2, device_seed=5)
    a, b = LifNetwork(shape, theta, device=chip), LifNetwork(shape, theta, device=chip)
    np.testing.assert_array_equal(a.params.W_in, b.params.W_in)  # one device, one pattern
    other = LifNetwork(shape, theta, device=DeviceModel(mismatch_std=0.2, device_seed=6))
    assert not np.array_equal(a.params.W_in, other.params.W_in)
    assert not np.allclose(a.params.mu, ideal.params.mu) and np.all(
        (a.params.alpha > 0) & (a.params.alpha < 1)
    )
    noisy = [
        LifNetwork(
            shape, theta, sim_steps=4, device=DeviceModel(membrane_noise_std=0.5), noise_seed=s
        )
        for s in (1, 1, 2)
    ]
    obs = np.ones((1, 4))
    outs = [n.step(obs) and n.V.copy() for n in noisy]
    np.testing.assert_array_equal(outs[0], outs[1])  # seeded noise repeats
    assert not np.array_equal(outs[0], outs[2])
    for bad in (
        dict(weight_bits=1),
        dict(mismatch_std=-0.1),
        dict(membrane_noise_std=float("inf")),
    ):
        with pytest.raises(ValueError):
            DeviceModel(**bad)


def test_chip_randomisation_draws_a_chip_per_episode_seed():
    """mismatch_per_episode: the mismatch pattern comes from (device_seed, episode seed): the
    same episode meets the same chip, another episode another chip, none of them the
    one-per-device_seed chip; without an episode seed no mismatch is applied."""
    from snn_mh_core.lif import DeviceModel

    shape = LifShape(4, 2)
    theta = np.random.default_rng(3).normal(0, 1, shape.n_params)
    per_episode = DeviceModel(mismatch_std=0.2, device_seed=5, mismatch_per_episode=True)
    chips = [LifNetwork(shape, theta, device=per_episode, noise_seed=s).params for s in (8, 8, 9)]
    np.testing.assert_array_equal(chips[0].W_in, chips[1].W_in)
    assert not np.array_equal(chips[0].W_in, chips[2].W_in)
    fixed = LifNetwork(shape, theta, device=DeviceModel(mismatch_std=0.2, device_seed=5)).params
    assert not np.array_equal(chips[0].W_in, fixed.W_in)
    nominal = per_episode.apply(shape, LifNetwork(shape, theta).params)
    np.testing.assert_array_equal(nominal.W_in, LifNetwork(shape, theta).params.W_in)
    assert per_episode.as_dict()["mismatch_per_episode"] is True
    assert "mismatch_per_episode" not in DeviceModel().as_dict()  # one-chip records unchanged


@pytest.mark.parametrize(
    "device",
    [
        DeviceModel(),
        DeviceModel(weight_bits=6, mismatch_std=0.2, membrane_noise_std=0.05, device_seed=3),
        DeviceModel(mismatch_std=0.2, device_seed=3, mismatch_per_episode=True),
    ],
)
def test_pool_steps_many_episodes_exactly_like_one_network_each(device):
    """The vectorised pool (one call for every row of a batched state message) gives each
    episode bit for bit what a network of its own gives, whichever slots step together."""
    from snn_mh_core.lif import LifPool

    shape = LifShape(4, 2)
    rng = np.random.default_rng(8)
    thetas = rng.standard_normal((5, shape.n_params))
    singles = [
        LifNetwork(shape, thetas[i], sim_steps=8, device=device, noise_seed=100 + i)
        for i in range(5)
    ]
    pool = LifPool(shape, capacity=7, sim_steps=8, device=device)
    slot_of = [6, 0, 3, 1, 5]
    for i in range(5):
        pool.load(slot_of[i], thetas[i], noise_seed=100 + i)
    for step in range(30):
        active = [
            i for i in range(5) if not (i == 2 and step % 3 == 0)
        ]  # ragged: episode 2 skips steps
        obs = rng.standard_normal((len(active), 4))
        got = pool.step([slot_of[i] for i in active], obs)
        want = [int(singles[i].step(obs[k][None, :])[0][0]) for k, i in enumerate(active)]
        assert got.tolist() == want


def random_network(rng, device=None):
    """A network of random size, weights strong enough to spike, random sim_steps and scale."""
    shape = LifShape(int(rng.integers(1, 7)), int(rng.integers(2, LifSingle.MAX_ACTIONS + 1)))
    theta = rng.normal(0.0, float(rng.choice([0.3, 1.0, 3.0, 10.0])), shape.n_params)
    scale, sim_steps = rng.uniform(0.5, 2.0, shape.obs_dim), int(rng.integers(1, 12))
    return lambda: LifNetwork(shape, theta, sim_steps, scale, device)


@pytest.mark.parametrize(
    "device", [None, DeviceModel(weight_bits=4), DeviceModel(mismatch_std=0.1, device_seed=3)]
)
def test_the_single_network_step_is_simulate_bit_for_bit(device):
    """LifSingle (the controller's per-state step) against LifNetwork.step on many random
    networks and observations: the same action, and the same V and u to the last bit, step
    after step (the membrane carried over), across a reset, on a device's programmed weights."""
    rng = np.random.default_rng(11)
    spikes = actions = 0
    for _ in range(120):
        make = random_network(rng, device)
        ref, single = make(), LifSingle(make())
        for k in range(40):
            if k == 25:
                ref.reset()
                single.reset()
            obs = rng.normal(0.0, 1.0, ref.shape.obs_dim) * 10.0 ** rng.integers(-2, 3)
            want, counts = ref.step(obs[None])
            got = single.act(obs.tolist() if k % 2 else obs)  # a list (the reader's) or an array
            assert got == int(want[0])
            assert np.array(single.V).tobytes() == ref.V[0].tobytes()
            assert np.array(single.u).tobytes() == ref.u[0].tobytes()
            spikes += int(counts.sum())
            actions += got
    assert spikes > 1000 and actions > 100  # the comparison saw spiking, deciding networks


def test_the_single_network_step_takes_over_a_running_network_and_knows_its_limits():
    rng = np.random.default_rng(2)
    make = random_network(rng)
    ref, net = make(), make()
    for _ in range(5):  # some membrane state to take over
        obs = rng.normal(size=ref.shape.obs_dim)[None] * 5.0
        ref.step(obs)
        net.step(obs)
    single = LifSingle(net)
    obs = rng.normal(size=ref.shape.obs_dim) * 5.0
    assert single.act(obs) == int(ref.step(obs[None])[0][0])
    assert np.array(single.V).tobytes() == ref.V[0].tobytes()
    shape = LifShape(4, 2)
    theta = np.zeros(shape.n_params)
    noisy = LifNetwork(shape, theta, device=DeviceModel(membrane_noise_std=0.1))
    big = LifNetwork(LifShape(2, LifSingle.MAX_ACTIONS + 1), np.zeros(LifShape(2, 9).n_params))
    batch = LifNetwork(shape, np.zeros((3, shape.n_params)))
    for general in (noisy, big, batch):  # these run through the general path
        assert not LifSingle.supports(general)
        with pytest.raises(ValueError, match="LifSingle runs one noise-free network"):
            LifSingle(general)


# -- a hidden layer (hidden_neurons > 0) ------------------------------------------------------
def test_hidden_layer_by_hand():
    """One input, two hidden neurons, two outputs, M = 2.  s = 1.
    hidden: W_in = [2, 0.5], alpha_h 0.5, mu_h 0.9:
        h0: Vh1 = 0.5*2 = 1.0 >= 0.9 -> spike, reset; Vh2 = 1.0 -> spike again
        h1: Vh1 = 0.25; Vh2 = 0.375 (silent)
    outputs: W_out = [[1, 0], [0, 5]], alpha 0.5, mu 0.4, no lateral weights:
        o0: J = W_out·h = 1 at m = 1 and 2: V1 = 0.5 >= 0.4 -> spike, reset; V2 = 0.5 -> spike
        o1: J = 0 (h1 never fires): V stays 0
    The hidden spikes of step m drive the outputs in the same step m."""
    shape = LifShape(1, 2, hidden_neurons=2)
    theta = pack(
        shape,
        [[2.0], [0.5]],
        np.zeros((2, 2)),
        [0.5, 0.5],
        [0.4, 0.4],
        W_out=[[1.0, 0.0], [0.0, 5.0]],
        alpha_hidden=[0.5, 0.5],
        mu_hidden=[0.9, 0.9],
    )
    net = LifNetwork(shape, theta, sim_steps=2)
    action, counts = net.step([[1.0]])
    np.testing.assert_allclose(counts, [[2.0, 0.0]])
    np.testing.assert_allclose(net.Vh, [[0.0, 0.375]])
    np.testing.assert_allclose(net.V, [[0.0, 0.0]])
    assert action.tolist() == [0]
    net.reset()
    assert not net.Vh.any() and not net.V.any()


def test_hidden_layout_blocks_and_sizes():
    shape = LifShape(6, 3, 8)
    layout = shape.layout()
    assert layout["kind"] == "snn_policy/lif-2layer/v1" and layout["hidden_neurons"] == 8
    assert layout["n_neurons"] == 6 + 8 + 3
    assert [b["name"] for b in layout["blocks"]] == [
        "W_in", "W_out", "W_lateral", "alpha_hidden", "mu_hidden", "alpha", "mu"
    ]  # fmt: skip
    assert layout["n_params"] == 8 * 6 + 3 * 8 + 9 + 8 + 8 + 3 + 3 == shape.n_params
    assert LifShape.of_layout(layout) == shape
    one = LifShape(6, 3).layout()
    assert "hidden_neurons" not in one and LifShape.of_layout(one) == LifShape(6, 3)
    for bad in (
        {**layout, "hidden_neurons": 0},
        {**one, "hidden_neurons": 4},
        {**layout, "kind": "other"},
    ):
        with pytest.raises(ValueError):
            LifShape.of_layout(bad)
    with pytest.raises(ValueError, match="hidden_neurons"):
        LifShape(6, 3, -1)
    from snn_mh_core.lif import Architecture

    with pytest.raises(ValueError, match="hidden_neurons must be in"):
        Architecture(hidden_neurons=100000)
    theta = np.random.default_rng(0).normal(0, 3, size=(3, shape.n_params))
    p = unpack(shape, theta)
    assert p.W_in.shape == (3, 8, 6) and p.W_out.shape == (3, 3, 8)
    assert np.all((p.alpha_hidden > 0) & (p.alpha_hidden < 1)) and np.all(p.mu_hidden > 0)
    round_trip = pack(shape, **{k: np.asarray(v) for k, v in p.as_dict(1).items()})
    np.testing.assert_allclose(round_trip, theta[1], rtol=1e-9, atol=1e-9)


HIDDEN_DEVICES = [
    DeviceModel(),
    DeviceModel(weight_bits=5, mismatch_std=0.2, membrane_noise_std=0.05, device_seed=3),
    DeviceModel(mismatch_std=0.2, device_seed=3, mismatch_per_episode=True),
]


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("device", HIDDEN_DEVICES)
def test_hidden_pool_steps_each_slot_like_its_own_network(device, skip):
    from snn_mh_core.lif import LifPool

    shape = LifShape(4, 3, 6, hidden_skip=skip)
    rng = np.random.default_rng(4)
    thetas = rng.normal(0.0, 1.5, (4, shape.n_params))
    singles = [
        LifNetwork(shape, thetas[i], sim_steps=6, device=device, noise_seed=50 + i)
        for i in range(4)
    ]
    pool = LifPool(shape, capacity=5, sim_steps=6, device=device)
    for i in range(4):
        pool.load(4 - i, thetas[i], noise_seed=50 + i)
    spikes = 0
    for step in range(25):
        active = [i for i in range(4) if not (i == 1 and step % 4 == 0)]
        obs = rng.standard_normal((len(active), 4)) * 2.0
        got = pool.step([4 - i for i in active], obs)
        want = []
        for k, i in enumerate(active):
            a, c = singles[i].step(obs[k][None, :])
            want.append(int(a[0]))
            spikes += int(c.sum())
        assert got.tolist() == want
        for i in active:
            assert pool.Vh[4 - i].tobytes() == singles[i].Vh[0].tobytes()
    assert spikes > 100


@pytest.mark.parametrize("skip", [False, True])
def test_the_device_programs_every_layer(skip):
    shape = LifShape(4, 2, 5, hidden_skip=skip)
    theta = np.random.default_rng(6).normal(0, 1, shape.n_params)
    ideal = LifNetwork(shape, theta).params
    q = LifNetwork(shape, theta, device=DeviceModel(weight_bits=3)).params
    assert ("W_skip" in q.names()) == skip
    for name in ("W_in", "W_out", "W_lateral") + (("W_skip",) if skip else ()):  # 3 bits: <= 7
        # levels per matrix
        assert np.unique(getattr(q, name)).size <= 7
        assert not np.array_equal(getattr(q, name), getattr(ideal, name))
    m = LifNetwork(shape, theta, device=DeviceModel(mismatch_std=0.2, device_seed=1)).params
    for name in m.names():
        assert not np.array_equal(getattr(m, name), getattr(ideal, name)), name
    noisy = LifNetwork(shape, theta, 4, device=DeviceModel(membrane_noise_std=0.3), noise_seed=2)
    clean = LifNetwork(shape, theta, 4)
    obs = np.ones((1, 4))
    noisy.step(obs)
    clean.step(obs)
    assert not np.array_equal(noisy.Vh, clean.Vh)  # noise on the hidden membranes too


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("device", [None, DeviceModel(weight_bits=4)])
def test_the_single_network_step_is_simulate_bit_for_bit_with_a_hidden_layer(device, skip):
    rng = np.random.default_rng(12)
    spikes = hidden_spikes = 0
    for _ in range(60):
        shape = LifShape(
            int(rng.integers(1, 7)),
            int(rng.integers(2, LifSingle.MAX_ACTIONS + 1)),
            int(rng.integers(1, 17)),
            hidden_skip=skip,
        )
        theta = rng.normal(0.0, float(rng.choice([0.3, 1.0, 3.0])), shape.n_params)
        scale, sim_steps = rng.uniform(0.5, 2.0, shape.obs_dim), int(rng.integers(1, 12))
        ref = LifNetwork(shape, theta, sim_steps, scale, device)
        single = LifSingle(LifNetwork(shape, theta, sim_steps, scale, device))
        for k in range(30):
            if k == 20:
                ref.reset()
                single.reset()
            obs = rng.normal(0.0, 1.0, shape.obs_dim) * 10.0 ** rng.integers(-1, 2)
            before = ref.Vh.copy()
            want, counts = ref.step(obs[None])
            assert single.act(obs) == int(want[0])
            assert np.array(single.V).tobytes() == ref.V[0].tobytes()
            assert np.array(single.Vh).tobytes() == ref.Vh[0].tobytes()
            spikes += int(counts.sum())
            hidden_spikes += int(np.sum(ref.Vh == 0.0) - np.sum(before == 0.0) > 0)
    assert spikes > 500 and hidden_spikes > 50


# -- the skip path (hidden_skip) ----------------------------------------------------------------
def skip_network_of(one: LifShape, one_theta, H: int, rng, silent: bool):
    """The skip network (H hidden neurons) whose W_skip, W_lateral, alpha and mu are those of
    the one-layer network `one_theta` (its theta's very blocks, W_in as W_skip), and whose
    hidden layer drives the outputs with nothing: either W_out = 0 (the hidden layer spiking
    freely) or a random W_out behind a hidden layer that never fires (`silent`: mu_hidden far
    above any input current)."""
    shape = LifShape(one.obs_dim, one.n_actions, H, hidden_skip=True)
    theta = pack(
        shape,
        rng.normal(0.0, 2.0, (H, one.obs_dim)),
        np.zeros((one.n_actions, one.n_actions)),
        np.full(one.n_actions, 0.5),
        np.ones(one.n_actions),
        W_out=rng.normal(0.0, 2.0, (one.n_actions, H)) if silent else np.zeros((one.n_actions, H)),
        alpha_hidden=rng.uniform(0.1, 0.9, H),
        mu_hidden=np.full(H, 1e12) if silent else rng.uniform(0.05, 0.5, H),
        W_skip=np.zeros((one.n_actions, one.obs_dim)),
    )
    at = {b["name"]: b for b in shape.layout()["blocks"]}
    for b in one.layout()["blocks"]:  # the one-layer theta's blocks, copied (no round trip)
        to = at["W_skip" if b["name"] == "W_in" else b["name"]]
        theta[to["offset"] : to["offset"] + to["size"]] = one_theta[
            b["offset"] : b["offset"] + b["size"]
        ]
    return shape, theta


def s_h(net, obs):
    """The hidden layer's input current W_in · s (B, H) of LifNetwork `net` on obs."""
    return np.einsum("bao,bo->ba", net.params.W_in, obs * net.input_scale)


@pytest.mark.parametrize("silent", [False, True])
@pytest.mark.parametrize("device", [None, DeviceModel(weight_bits=5)])
def test_skip_with_a_mute_hidden_layer_is_the_one_layer_network(device, silent):
    """W_out = 0 (or a hidden layer that never fires): J = 0 + W_skip s + W_lateral u, the
    one-layer network's current with W_in := W_skip -- the same spikes, potentials and actions
    on every step, through LifNetwork, LifPool and the lean LifSingle (the chip quantises
    W_skip as the one-layer chip quantises W_in)."""
    from snn_mh_core.lif import LifPool

    rng = np.random.default_rng(21)
    spikes = hidden_spikes = 0
    for _ in range(20):
        one = LifShape(int(rng.integers(1, 7)), int(rng.integers(2, 5)))
        one_theta = rng.normal(0.0, 1.5, one.n_params)
        shape, theta = skip_network_of(one, one_theta, int(rng.integers(1, 9)), rng, silent)
        ref = LifNetwork(one, one_theta, 6, 1.5, device)
        net = LifNetwork(shape, theta, 6, 1.5, device)
        single = LifSingle(LifNetwork(shape, theta, 6, 1.5, device))
        pool = LifPool(shape, 2, 6, 1.5, device)
        pool.load(1, theta)
        for _ in range(25):
            obs = rng.normal(0.0, 1.0, (1, one.obs_dim))
            want, counts = ref.step(obs)
            got, got_counts = net.step(obs)
            assert got.tolist() == want.tolist() and np.array_equal(got_counts, counts)
            assert np.array_equal(net.V, ref.V) and np.array_equal(net.u, ref.u)
            assert single.act(obs[0]) == int(want[0]) and single.V == ref.V[0].tolist()
            assert pool.step([1], obs).tolist() == want.tolist()
            spikes += int(counts.sum())
            if not silent:  # (Vh = 0 despite a current: a reset, the neuron fired)
                hidden_spikes += int(np.sum((net.Vh == 0.0) & (np.abs(s_h(net, obs)) > 0)))
    assert spikes > 300
    assert silent or hidden_spikes > 100


def test_the_skip_path_adds_its_current_to_the_hidden_layers():
    """By hand, one input (s = 1), one hidden neuron that fires at every step (W_in 1, alpha_h
    0.5, mu_h 0.5: Vh1 = 0.5 -> spike, reset; Vh2 = 0.5 -> spike), M = 2,
    outputs alpha 0.5, mu 1, no lateral weights, W_out = [0.5, 0], W_skip = [1, 1.5]:
        o0: J = 0.5 + 1 = 1.5: V1 = 0.75; V2 = 0.375 + 0.75 = 1.125 >= 1 -> spike, reset
        o1: J = 0 + 1.5 = 1.5: the same, one spike
    then ties at one spike each and V = 0: the lowest index, action 0.  Without the skip path
    o0 gets J = 0.5 (V2 = 0.375, silent) and o1 nothing."""
    shape = LifShape(1, 2, 1, hidden_skip=True)
    kw = dict(W_out=[[0.5], [0.0]], alpha_hidden=[0.5], mu_hidden=[0.5])
    theta = pack(
        shape, [[1.0]], np.zeros((2, 2)), [0.5, 0.5], [1.0, 1.0], **kw, W_skip=[[1.0], [1.5]]
    )
    net = LifNetwork(shape, theta, sim_steps=2)
    action, counts = net.step([[1.0]])
    np.testing.assert_allclose(counts, [[1.0, 1.0]])
    np.testing.assert_allclose(net.V, [[0.0, 0.0]])
    assert action.tolist() == [0]
    plain = LifShape(1, 2, 1)
    net = LifNetwork(plain, pack(plain, [[1.0]], np.zeros((2, 2)), [0.5, 0.5], [1.0, 1.0], **kw), 2)
    action, counts = net.step([[1.0]])
    np.testing.assert_allclose(counts, [[0.0, 0.0]])
    np.testing.assert_allclose(net.V, [[0.375, 0.0]])


def test_skip_layout_is_a_kind_of_its_own():
    """hidden_skip: the H > 0 blocks and W_skip last, under its own kind, so a file of the
    one kind is never read as the other; hidden_skip needs a hidden layer."""
    from snn_mh_core.lif import HIDDEN_LAYOUT_KIND, SKIP_LAYOUT_KIND, Architecture

    plain, shape = LifShape(6, 3, 8), LifShape(6, 3, 8, hidden_skip=True)
    layout = shape.layout()
    assert layout["kind"] == SKIP_LAYOUT_KIND == "snn_policy/lif-2layer-skip/v1"
    assert plain.layout()["kind"] == HIDDEN_LAYOUT_KIND  # unchanged
    assert layout["blocks"][:-1] == plain.layout()["blocks"]  # same offsets, W_skip appended
    assert layout["blocks"][-1] == {
        "name": "W_skip",
        "shape": [3, 6],
        "offset": plain.n_params,
        "size": 18,
        "transform": "identity",
        "constraint": "real",
    }
    assert layout["n_params"] == plain.n_params + 18 and layout["n_neurons"] == 6 + 8 + 3
    assert LifShape.of_layout(layout) == shape != plain == LifShape.of_layout(plain.layout())
    with pytest.raises(ValueError, match="hidden_neurons >= 1"):
        LifShape.of_layout({**layout, "hidden_neurons": 0})
    for bad in (lambda: LifShape(6, 3, 0, True), lambda: Architecture(hidden_skip=True)):
        with pytest.raises(ValueError, match="hidden_skip must be false unless hidden_neurons > 0"):
            bad()
    assert Architecture(8, True).shape(6, 3) == shape
    p = unpack(shape, np.random.default_rng(1).normal(size=(2, shape.n_params)))
    assert p.names()[-1] == "W_skip" and p.W_skip.shape == (2, 3, 6)
    assert p.rows([1]).W_skip.shape == (1, 3, 6)
    theta = np.random.default_rng(1).normal(size=(2, shape.n_params))
    round_trip = pack(shape, **{k: np.asarray(v) for k, v in p.as_dict(1).items()})
    np.testing.assert_allclose(round_trip, theta[1], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="blocks are"):
        pack(plain, **{k: np.asarray(v) for k, v in p.as_dict(1).items()})
