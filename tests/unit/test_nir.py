"""NIR export (snn_mh_core.nir_export) and the project's own NIR interpreter (snn_mh_core.nir_sim):
the file reads back with nir.read, and the interpreter, knowing only the graph, acts as the
policy does on real Gymnasium episodes; `export_nir` works on a real run folder."""

import json
import subprocess

import gymnasium as gym
import nir
import nir_agreement
import numpy as np
import pytest

from snn_mh_core.inprocess import main as train_inprocess_main
from snn_mh_core.lif import (
    LAYOUT_KIND,
    DeviceModel,
    LifNetwork,
    LifShape,
    pack,
    policy_settings,
    unpack,
)
from snn_mh_core.nir_export import (
    DEFAULT_DT,
    HIDDEN_METADATA_KEYS,
    METADATA_KEYS,
    NIR_FILE,
    graph_from_best_params,
    graph_from_params,
)
from snn_mh_core.nir_export import main as export_main
from snn_mh_core.nir_sim import NirPolicy
from snn_mh_core.task_defaults import input_scale_for
from snn_mh_launch import graph


def best_params_of(shape: LifShape, theta, sim_steps=8, input_scale=1.0) -> dict:
    """A best_params.json payload as the run folder writes it."""
    layout = shape.layout()
    layout["settings"] = policy_settings(sim_steps, input_scale, DeviceModel())
    return {
        "env_id": "test",
        "proposal_id": 1,
        "score": None,
        "layout": layout,
        "theta": [float(x) for x in theta],
        "settings": layout["settings"],
    }


def write_and_read(g, path):
    nir.write(str(path), g)
    return nir.read(str(path))


def test_the_graph_reads_back_with_nir_read(tmp_path):
    rng = np.random.default_rng(3)
    W_in, W_lat = rng.normal(size=(3, 4)), rng.normal(size=(3, 3))
    alpha, mu = np.array([0.2, 0.5, 0.9]), np.array([0.5, 1.0, 3.0])
    scale = np.array([1.0, 0.5, 2.0, 1.0])
    g = write_and_read(
        graph_from_params(W_in, W_lat, alpha, mu, sim_steps=6, input_scale=scale),
        tmp_path / "g.nir",
    )
    kinds = {name: type(node).__name__ for name, node in g.nodes.items()}
    assert kinds == {
        "input": "Input",
        "scale": "Scale",
        "w_in": "Linear",
        "lif": "LIF",
        "w_lateral": "Linear",
        "output": "Output",
    }
    assert set(g.edges) == {
        ("input", "scale"),
        ("scale", "w_in"),
        ("w_in", "lif"),
        ("lif", "w_lateral"),
        ("w_lateral", "lif"),
        ("lif", "output"),
    }
    assert np.array_equal(g.nodes["w_in"].weight, W_in)
    assert np.array_equal(g.nodes["w_lateral"].weight, W_lat)
    assert np.array_equal(g.nodes["scale"].scale, scale)
    lif = g.nodes["lif"]
    # forward Euler with dt: dt / tau = 1 - alpha, r = 1, v_leak = v_reset = 0
    assert np.allclose(DEFAULT_DT / lif.tau, 1 - alpha, rtol=1e-15, atol=0)
    assert np.all(lif.r == 1) and np.all(lif.v_leak == 0) and np.all(lif.v_reset == 0)
    # v > v_threshold on float64 is V >= mu
    assert np.all(lif.v_threshold < mu) and np.array_equal(np.nextafter(lif.v_threshold, 1e9), mu)
    assert set(g.metadata) == set(METADATA_KEYS)
    assert float(g.metadata["dt"]) == DEFAULT_DT and int(g.metadata["sim_steps"]) == 6
    assert np.array_equal(g.metadata["alpha"], alpha) and np.array_equal(g.metadata["mu"], mu)
    assert g.metadata["format"] == LAYOUT_KIND and g.metadata["nir_version"] == "1.0.8"
    # input_scale all ones: no Scale node, the observation goes straight to w_in
    plain = graph_from_params(W_in, W_lat, alpha, mu, sim_steps=6)
    assert "scale" not in plain.nodes and ("input", "w_in") in plain.edges


def test_a_hidden_layer_is_a_second_lif_node(tmp_path):
    """hidden_neurons > 0: input -> w_in -> lif_hidden -> w_out -> lif -> output, the lateral
    cycle on lif; both LIF nodes carry the mapping of their own alpha and mu."""
    shape = LifShape(4, 2, 5)
    theta = np.random.default_rng(9).normal(0, 1, shape.n_params)
    p = unpack(shape, theta)
    g = write_and_read(
        graph_from_best_params(best_params_of(shape, theta, 6, 1.0)), tmp_path / "h.nir"
    )
    kinds = {name: type(node).__name__ for name, node in g.nodes.items()}
    assert kinds == {
        "input": "Input",
        "w_in": "Linear",
        "lif_hidden": "LIF",
        "w_out": "Linear",
        "lif": "LIF",
        "w_lateral": "Linear",
        "output": "Output",
    }
    assert set(g.edges) == {
        ("input", "w_in"),
        ("w_in", "lif_hidden"),
        ("lif_hidden", "w_out"),
        ("w_out", "lif"),
        ("lif", "w_lateral"),
        ("w_lateral", "lif"),
        ("lif", "output"),
    }
    assert np.array_equal(g.nodes["w_in"].weight, p.W_in[0])  # (5, 4)
    assert np.array_equal(g.nodes["w_out"].weight, p.W_out[0])  # (2, 5)
    hidden = g.nodes["lif_hidden"]
    assert np.allclose(DEFAULT_DT / hidden.tau, 1 - p.alpha_hidden[0], rtol=1e-15, atol=0)
    assert np.array_equal(np.nextafter(hidden.v_threshold, 1e9), p.mu_hidden[0])
    assert set(g.metadata) == set(METADATA_KEYS) | set(HIDDEN_METADATA_KEYS)
    assert g.metadata["format"] == "snn_policy/lif-2layer/v1"
    assert int(g.metadata["hidden_neurons"]) == 5
    assert np.array_equal(g.metadata["mu_hidden"], p.mu_hidden[0])


def test_the_skip_path_is_a_third_edge_into_the_output_lif_node(tmp_path):
    """hidden_skip: w_skip (W_skip, (A, O)) takes the scaled input straight into lif, which
    sums its incoming edges in the network's order: w_out, w_skip, w_lateral; the kind is the
    skip layout's, and the file's edges read back in that order."""
    shape = LifShape(4, 2, 5, hidden_skip=True)
    theta = np.random.default_rng(9).normal(0, 1, shape.n_params)
    p = unpack(shape, theta)
    g = write_and_read(
        graph_from_best_params(best_params_of(shape, theta, 6, [1.0, 0.5, 2.0, 1.0])),
        tmp_path / "s.nir",
    )
    assert type(g.nodes["w_skip"]).__name__ == "Linear"
    assert np.array_equal(g.nodes["w_skip"].weight, p.W_skip[0])  # (2, 4)
    assert {("scale", "w_in"), ("scale", "w_skip"), ("w_skip", "lif")} <= set(g.edges)
    assert [a for a, b in g.edges if b == "lif"] == ["w_out", "w_skip", "w_lateral"]
    assert g.metadata["format"] == "snn_policy/lif-2layer-skip/v1"
    assert "W_out h[m] + W_skip s + W_lateral u[m-1]" in g.metadata["discrete_update"]
    plain = graph_from_best_params(best_params_of(LifShape(4, 2, 5), theta[: -2 * 4], 6))
    assert "w_skip" not in plain.nodes  # (and the network without it is what it was)
    with pytest.raises(ValueError, match="needs the hidden layer"):
        graph_from_params(p.W_skip[0], p.W_lateral[0], p.alpha[0], p.mu[0], sim_steps=2,
                          W_skip=p.W_skip[0])  # fmt: skip


def test_a_membrane_exactly_at_threshold_fires_in_both():
    """V[1] = (1 - 0.5) * 2 = 1.0 = mu exactly: the network fires (V >= mu); NIR's v > v_thr
    must too.  Neuron 1 ends one ulp below its threshold and stays silent in both."""
    shape = LifShape(1, 2)
    mu = np.array([1.0, 1.0])
    theta = pack(shape, [[2.0], [np.nextafter(2.0, 0)]], np.zeros((2, 2)), [0.5, 0.5], mu)
    net = LifNetwork(shape, theta, sim_steps=1)
    actions, counts = net.step(np.array([[1.0]]))
    assert counts.tolist() == [[1.0, 0.0]] and actions.tolist() == [0]
    p = unpack(shape, theta)
    policy = NirPolicy(
        graph_from_params(p.W_in[0], p.W_lateral[0], p.alpha[0], p.mu[0], sim_steps=1)
    )
    nir_actions, nir_counts = policy.act(np.array([[1.0]]))
    assert nir_counts.tolist() == [[1.0, 0.0]] and nir_actions.tolist() == [0]
    assert policy.v.tolist() == net.V.tolist()


def trained_looking_thetas(env_id: str, shape: LifShape, n: int, seed: int, input_scale=1.0):
    """Random thetas that behave like controllers: an episode of >= 40 steps that uses every
    action on >= 5 % of its steps, with spikes on >= 20 % of them (most random draws sit on
    one action, or drop the pole at once)."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    found = []
    for k in range(400):
        theta = rng.normal(0.0, 1.0, shape.n_params)
        net = LifNetwork(shape, theta, sim_steps=8, input_scale=input_scale)
        obs, _ = env.reset(seed=k)
        actions, spiking, done = [], 0, False
        while not done:
            a, counts = net.step(obs[None])
            actions.append(int(a[0]))
            spiking += counts.sum() > 0
            obs, _, term, trunc, _ = env.step(int(a[0]))
            done = term or trunc
        share = np.bincount(actions, minlength=shape.n_actions) / len(actions)
        if len(actions) >= 40 and share.min() >= 0.05 and spiking >= 0.2 * len(actions):
            found.append(theta)
            if len(found) == n:
                env.close()
                return found
    raise AssertionError(f"no controller-like theta for {env_id}")


def record_episodes(env_id, shape, theta, seeds, sim_steps=8, input_scale=1.0):
    """Real episodes run by LifPool (what snn_policy runs): [(observations, actions)]."""
    return nir_agreement.record(env_id, shape, theta, seeds, sim_steps, input_scale)


def replay(policy: NirPolicy, observations):
    """The interpreter's actions and spike counts on an episode's observations."""
    policy.reset()
    steps = [policy.act(o[None]) for o in observations]
    return np.array([int(a[0]) for a, _ in steps]), np.array([c[0] for _, c in steps])


@pytest.mark.parametrize(
    "env_id, input_scale, hidden, skip",
    [
        ("CartPole-v1", [1.0, 0.5, 2.0, 1.0], 0, False),
        ("Acrobot-v1", 1.0, 0, False),
        ("CartPole-v1", 0.5, 8, False),  # a hidden layer: two LIF layers in the graph
        ("Acrobot-v1", [0.5, 0.5, 0.5, 0.5, 2.0, 2.0], 4, False),
        ("CartPole-v1", 0.5, 8, True),  # and the skip path: a third edge into lif
        ("Acrobot-v1", [0.5, 0.5, 0.5, 0.5, 2.0, 2.0], 4, True),
    ],
)
def test_the_interpreter_acts_as_the_policy_on_recorded_episodes(
    tmp_path, env_id, input_scale, hidden, skip
):
    env = gym.make(env_id)
    shape = LifShape(env.observation_space.shape[0], int(env.action_space.n), hidden, skip)
    env.close()
    total, ties, spiking = 0, 0, 0
    thetas = trained_looking_thetas(env_id, shape, 1 if hidden and not skip else 2, 11, input_scale)
    for i, theta in enumerate(thetas):
        episodes = record_episodes(env_id, shape, theta, [100 + i, 200 + i], 8, input_scale)
        g = write_and_read(
            graph_from_best_params(best_params_of(shape, theta, 8, input_scale)),
            tmp_path / f"{i}.nir",
        )
        policy = NirPolicy(g)  # knows the graph only
        net = LifNetwork(shape, theta, sim_steps=8, input_scale=input_scale)
        for observations, actions in episodes:
            mine, counts = replay(policy, observations)
            assert mine.tolist() == actions.tolist()  # 100 % of the steps
            net.reset()  # and LifNetwork (the trainer's runner) agrees with LifPool
            assert [int(net.step(o[None])[0][0]) for o in observations] == actions.tolist()
            total += len(actions)
            top = counts.max(axis=1, keepdims=True)
            ties += int(np.sum((counts == top).sum(axis=1) > 1))  # decided by v or index
            spiking += int(np.sum(counts.sum(axis=1) > 0))
    assert total > 200 and ties > 0 and spiking > 0


def run_export(run, env, *extra):
    exe = graph.resolve_executable("snn_mh_core", "export_nir", env)
    return subprocess.run(
        [str(exe), str(run), *extra], env=env, capture_output=True, text=True, timeout=60
    )


def test_export_nir_on_a_run_folder_written_by_train_inprocess(tmp_path, domain_id, capsys):
    run = tmp_path / "run"
    assert (
        train_inprocess_main(
            ["--seed", "2", "--episodes", "8", "--out", str(run), "test_episodes:=2"]
        )
        == 0
    )
    env = graph.workspace_env(domain_id)
    done = run_export(run, env)
    assert done.returncode == 0, done.stderr
    best = json.loads((run / "best_params.json").read_text())
    scale = best["settings"]["input_scale"]
    assert scale == input_scale_for("CartPole-v1")  # the task's default, recorded in the file
    # a Scale node only when the observation is scaled
    assert f"{run / NIR_FILE}" in done.stdout and f"{5 + (scale != 1)} nodes" in done.stdout
    g = nir.read(str(run / NIR_FILE))
    shape = LifShape(best["layout"]["obs_dim"], best["layout"]["n_actions"])
    p = unpack(shape, best["theta"])
    assert np.array_equal(g.nodes["w_in"].weight, p.W_in[0])
    assert np.array_equal(g.nodes["w_lateral"].weight, p.W_lateral[0])
    assert g.metadata["source"]["proposal_id"] == best["proposal_id"]
    # the exported best acts as the policy on one real episode
    (observations, actions) = record_episodes(
        "CartPole-v1", shape, best["theta"], [5], input_scale=scale
    )[0]
    assert replay(NirPolicy(g), observations)[0].tolist() == actions.tolist()
    # bad run folders: one error line, exit code 2 (through the command, and in-process)
    (tmp_path / "empty").mkdir()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "best_params.json").write_text('{"layout": ')
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    (wrong / "best_params.json").write_text(json.dumps({**best, "theta": best["theta"][:-1]}))
    cases = [
        (tmp_path / "missing", "no such run folder"),
        (wrong, f"theta has {shape.n_params - 1} values, the layout needs {shape.n_params}"),
        (tmp_path / "empty", "has no best_params.json"),
        (broken, "is not JSON"),
    ]
    for i, (bad, says) in enumerate(cases):
        if i < 2:
            done = run_export(bad, env)
            code, err = done.returncode, done.stderr
        else:
            code, err = export_main([str(bad)]), capsys.readouterr().err
        assert code == 2, (bad, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("export_nir: error:") and says in lines[0]


def test_a_chip_per_episode_exports_the_network_without_mismatch():
    """mismatch_per_episode means no one chip: the export is the unmismatched network, and
    the metadata says so."""
    shape = LifShape(4, 2)
    theta = np.random.default_rng(4).normal(size=shape.n_params)
    best = best_params_of(shape, theta)
    device = DeviceModel(mismatch_std=0.2, device_seed=3, mismatch_per_episode=True)
    best["settings"] = dict(best["settings"], device=device.as_dict())
    g = graph_from_best_params(best)
    plain = graph_from_best_params(best_params_of(shape, theta))
    np.testing.assert_array_equal(g.nodes["lif"].v_threshold, plain.nodes["lif"].v_threshold)
    assert "mismatch_per_episode" in g.metadata["device"]["not_represented"]


@pytest.mark.parametrize("skip", [False, True])
def test_export_of_a_run_with_a_hidden_layer_on_a_quantised_chip(tmp_path, capsys, skip):
    """make export of a network trained in-process with hidden_neurons:=6 (and hidden_skip:=
    true) on a 6-bit chip: two LIF layers (and the skip edge), the programmed (quantised)
    weights of every block, and the same action as the training network on every step of real
    CartPole episodes."""
    run = tmp_path / "run"
    argv = ["--env", "CartPole-v1", "--seed", "1", "--episodes", "6", "--out", str(run)]
    argv += ["test_episodes:=1", "hidden_neurons:=6"] + (["hidden_skip:=true"] if skip else [])
    assert train_inprocess_main(argv) == 0
    best = json.loads((run / "best_params.json").read_text())
    assert best["layout"]["hidden_neurons"] == 6 and "W_out" in best["values"]
    assert ("W_skip" in best["values"]) == skip
    assert json.loads((run / "summary.json").read_text())["hidden_skip"] == skip
    chip = DeviceModel(weight_bits=6)
    best["settings"]["device"] = chip.as_dict()
    (run / "best_params.json").write_text(json.dumps(best))
    assert export_main([str(run)]) == 0
    out = capsys.readouterr().out
    assert "6 hidden + 2 LIF neurons" in out and ("skip path" in out) == skip
    g = nir.read(str(run / NIR_FILE))
    shape = LifShape.of_layout(best["layout"])
    assert shape.hidden_skip == skip
    programmed = chip.apply(shape, unpack(shape, best["theta"]))
    assert np.array_equal(g.nodes["w_out"].weight, programmed.W_out[0])
    assert np.unique(g.nodes["w_in"].weight).size <= 2**5 - 1 + 2**5  # 6-bit levels
    if skip:
        assert np.array_equal(g.nodes["w_skip"].weight, programmed.W_skip[0])
        assert np.unique(g.nodes["w_skip"].weight).size <= 2**5 - 1 + 2**5
    scale = best["settings"]["input_scale"]
    # any controller-looking theta of this shape, on the same chip
    for theta in [best["theta"], *trained_looking_thetas("CartPole-v1", shape, 1, 5, scale)]:
        payload = best_params_of(shape, theta, 8, scale)
        payload["settings"]["device"] = chip.as_dict()
        policy = NirPolicy(graph_from_best_params(payload))
        net = LifNetwork(shape, theta, 8, scale, chip)
        for observations, actions in nir_agreement.record(
            "CartPole-v1", shape, theta, [31, 32], 8, scale, chip
        ):
            assert replay(policy, observations)[0].tolist() == actions.tolist()
            net.reset()
            assert [int(net.step(o[None])[0][0]) for o in observations] == actions.tolist()


@pytest.mark.parametrize("skip", [False, True])
def test_folding_the_scale_node_keeps_the_network_for_power_of_two_scales(skip):
    """nir_agreement.fold_scale (for Norse, which drops Scale nodes): the folded graph acts as
    the file does, bit for bit with the task's power-of-two input scales (the skip path's
    w_skip folded as w_in is, lif's edges in their order)."""
    shape = LifShape(6, 3, 5, skip)
    scale = input_scale_for("Acrobot-v1")
    (theta,) = trained_looking_thetas("Acrobot-v1", shape, 1, 3, scale)
    g = graph_from_best_params(best_params_of(shape, theta, 8, scale))
    folded = nir_agreement.fold_scale(g)
    assert "scale" not in folded.nodes and ("input", "w_in") in folded.edges
    if skip:
        assert [a for a, b in folded.edges if b == "lif"] == ["w_out", "w_skip", "w_lateral"]
    (observations, actions) = record_episodes("Acrobot-v1", shape, theta, [7], 8, scale)[0]
    assert replay(NirPolicy(folded), observations)[0].tolist() == actions.tolist()


@pytest.mark.parametrize("skip", [False, True])
def test_norse_reads_a_hidden_layer_network_back(tmp_path, skip):
    """Norse (only where it is installed: .venv-study) runs the exported two-layer graph (with
    the skip path: three edges into lif), its Scale node folded into w_in (and w_skip), to
    the same action on every step of real episodes."""
    pytest.importorskip("norse")
    shape = LifShape(4, 2, 8, skip)
    scale = input_scale_for("CartPole-v1")
    (theta,) = trained_looking_thetas("CartPole-v1", shape, 1, 21, scale)
    g = write_and_read(
        graph_from_best_params(best_params_of(shape, theta, 8, scale)), tmp_path / "n.nir"
    )
    norse, ours = nir_agreement.Norse(g, double=True), nir_agreement.Ours(g)
    episodes = record_episodes(
        "CartPole-v1", shape, theta, [3, 4, 5, 6] if skip else [3, 4], 8, scale
    )
    same, total, causes = nir_agreement.compare(
        norse, ours, episodes, 8, g.nodes["lif"].v_threshold
    )
    assert same == total > 50 and not causes
