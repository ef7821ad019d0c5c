"""Third-party check of the NIR export (docs/nir.md; not part of `make test`).

Loads a run's policy.nir with third-party NIR importers (Norse, snnTorch; both in the optional
study environment .venv-study) and runs it on the observations of recorded episodes: real
Gymnasium episodes that LifPool (what snn_policy runs) played with the run's best parameters.
Prints, per consumer, the fraction of steps whose action equals the recorded one, and for every
episode where they part, the first cause: which neuron crossed (or missed) its threshold at
which simulation step and by how much, or which tie the readout broke the other way.

    . ros_ws/install/setup.sh
    .venv-study/bin/python tools/nir_agreement.py --run runs/<run folder> [--run ...] \\
        [--episodes 10] [--random 2] [--out agreement.json]

Consumers (each one reads the same file; the readout, which NIR has no node for, is applied
to what each returns: output spikes summed over sim_steps, ties by the LIF node's v):
  ours      snn_mh_core.nir_sim (float64), the reference interpreter
  norse     norse.torch.from_nir(graph, dt=<metadata dt>), as shipped (float32)
  norse64   the same importer with its tensor conversion kept at float64
  snntorch  snntorch.import_nir.import_from_nir(graph), as shipped
  snntorch_direct  snnTorch's node map under nirtorch.nir_to_torch, without import_from_nir's
            RNN-subgraph rewrite (see SnnTorch)
`--random K` adds K controller-like random parameter sets per env of the runs (and a
controlled graph with one alpha and one mu for all neurons, the only kind snnTorch imports).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import traceback
from pathlib import Path

import gymnasium as gym
import nir
import numpy as np

from snn_mh_core.lif import DeviceModel, LifNetwork, LifPool, pack, unpack
from snn_mh_core.nir_export import NIR_FILE, export_run, graph_from_params, load_network
from snn_mh_core.nir_sim import NirPolicy, schedule
from snn_mh_core.seeds import seeds_for_test


# -- recorded episodes ------------------------------------------------------------------------
def record(env_id, shape, theta, seeds, sim_steps, input_scale, device=None):
    """Episodes played by LifPool: [(observations (T, O), actions (T,))]."""
    env = gym.make(env_id)
    pool = LifPool(shape, 1, sim_steps=sim_steps, input_scale=input_scale, device=device)
    out = []
    for seed in seeds:
        pool.load(0, theta)
        obs, _ = env.reset(seed=int(seed))
        observations, actions, done = [], [], False
        while not done:
            a = int(pool.step([0], obs[None])[0])
            observations.append(obs)
            actions.append(a)
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
        out.append((np.array(observations), np.array(actions)))
    env.close()
    return out


def controller_like(env_id, shape, rng, shared=False, tries=2000):
    """A random theta whose episode lasts >= 40 steps and uses every action on >= 5 % of them
    (shared=True: one alpha and one mu for all neurons)."""
    env = gym.make(env_id)
    for k in range(tries):
        theta = rng.normal(0.0, 1.0, shape.n_params)
        if shared:  # every layer's neurons share the first output neuron's alpha and mu
            values = unpack(shape, theta).as_dict(0)
            alpha, mu = values["alpha"][0], values["mu"][0]
            for name, value in (("alpha", alpha), ("alpha_hidden", alpha), ("mu", mu)):
                if name in values:
                    values[name] = [value] * len(values[name])
            if "mu_hidden" in values:
                values["mu_hidden"] = [mu] * len(values["mu_hidden"])
            theta = pack(shape, **values)
        net = LifNetwork(shape, theta, sim_steps=8)
        obs, _ = env.reset(seed=10_000 + k)
        actions, done = [], False
        while not done:
            a = int(net.step(obs[None])[0][0])
            actions.append(a)
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
        share = np.bincount(actions, minlength=shape.n_actions) / len(actions)
        if len(actions) >= 40 and share.min() >= 0.05:
            env.close()
            return theta
    raise RuntimeError(f"no controller-like theta for {env_id}")


# -- consumers: reset(); step(obs) -> spikes (A,) of one simulation step; v (A,) ------------------
def feeding_node(graph) -> str:
    out = [n for n, node in graph.nodes.items() if isinstance(node, nir.Output)]
    src = [a for a, b in graph.edges if b == out[0]]
    return src[0]


class Ours:
    name = "ours"

    def __init__(self, graph):
        self.policy = NirPolicy(graph)
        self.sim = self.policy.sim

    def reset(self):
        self.policy.reset()

    def step(self, obs):
        spikes = self.sim.step({self.policy.input: obs[None]})[self.policy.output][0]
        return spikes, self.policy.v[0].copy()

    def integrated(self):
        return self.policy.neuron.integrated[0]


def fold_scale(graph):
    """The graph with every Scale node folded into the Linears it feeds (W diag(s); w_in, and
    w_skip of a network with the skip path): what Norse needs, whose importer (1.1.0) has no
    Scale mapping and drops the node without a word (the observation then reaches w_in
    unscaled).  Exact for the power-of-two scales of the task
    defaults (snn_mh_core.task_defaults), within rounding otherwise."""
    nodes, edges = dict(graph.nodes), list(graph.edges)
    for name in [n for n, node in nodes.items() if isinstance(node, nir.Scale)]:
        into = [b for a, b in edges if a == name]
        if not into or not all(isinstance(nodes[b], nir.Linear) for b in into):
            raise ValueError(f"Scale node {name!r} does not feed Linear nodes only")
        sources = [a for a, b in edges if b == name]
        for target in into:
            nodes[target] = nir.Linear(weight=nodes[target].weight * nodes[name].scale[None, :])
        # each (scale, target) edge becomes (source, target), in its place (the order of sums)
        edges = [
            new
            for a, b in edges
            if b != name
            for new in ([(s, b) for s in sources] if a == name else [(a, b)])
        ]
        del nodes[name]
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata=graph.metadata)


class Norse:
    """norse.torch.from_nir on the graph with its Scale node folded into w_in (fold_scale),
    run in the graph's topological order (nir_sim.schedule).  The importer's executor
    (nirtorch 2.6 GraphExecutor) lists the nodes depth-first in pre-order from the input, so a
    node with two feed-forward inputs (lif of a network with the skip path: w_out and w_skip)
    runs before its second branch and gets that branch's output of the previous step (zero at
    the start): a one-step delay the graph does not have.  Every other graph of the export
    runs in the same order either way (its Output node last: the executor returns the last
    node's output)."""

    def __init__(self, graph, double=False):
        import torch
        from norse.torch import from_nir
        from norse.torch.utils import import_nir

        self.torch, self.name = torch, "norse64" if double else "norse"
        self.dtype = torch.float64 if double else torch.float32
        original = import_nir._to_tensor
        if double:  # keep the file's float64 (the shipped importer calls .float())
            import_nir._to_tensor = lambda t: (
                torch.from_numpy(np.asarray(t, np.float64))
                if isinstance(t, np.ndarray)
                else original(t).to(torch.float64)
            )
        folded = fold_scale(graph)
        try:
            self.module = from_nir(folded, dt=float(graph.metadata["dt"]))
        finally:
            import_nir._to_tensor = original
        # (the executor returns what its last node returns: the Output node stays last)
        rank = {name: i for i, name in enumerate(schedule(folded.nodes, list(folded.edges))[0])}
        outputs = {n for n, node in folded.nodes.items() if isinstance(node, nir.Output)}
        self.module.execution_order.sort(key=lambda n: (n.name in outputs, rank[n.name]))
        self.neuron = feeding_node(graph)

    def reset(self):
        self.state = None

    def step(self, obs):
        x = self.torch.as_tensor(obs[None], dtype=self.dtype)
        with self.torch.no_grad():
            z, self.state = self.module(x, self.state)
        v = self.state.state[self.neuron][0].v
        return z[0].double().numpy(), v[0].double().numpy()


class SnnTorch:
    """snntorch.import_nir.import_from_nir; direct=True: snnTorch's own node map
    (_nir_to_snntorch_module) under nirtorch.nir_to_torch, without import_from_nir's rewrite of
    a LIF <-> Linear cycle into an RNN subgraph (whose input edge goes into the recurrent
    Linear: I = W_lateral (W_in s + u[m-1]))."""

    def __init__(self, graph, direct=False):
        import copy

        import nirtorch
        import torch
        from snntorch import utils
        from snntorch.import_nir import _nir_to_snntorch_module, import_from_nir

        self.torch, self.utils = torch, utils
        self.name = "snntorch_direct" if direct else "snntorch"
        self.neuron = feeding_node(graph)
        if direct:
            mapped = lambda n: _nir_to_snntorch_module(n, init_hidden=True)  # noqa: E731
            kinds = (nir.Affine, nir.Linear, nir.LIF, nir.CubaLIF, nir.IF)
            self.module = nirtorch.nir_to_torch(graph, {k: mapped for k in kinds})
        else:
            self.module = import_from_nir(copy.deepcopy(graph))  # the importer edits the graph
        self.leaky = [m for m in self.module.modules() if type(m).__name__ in ("Leaky", "RLeaky")]
        if len(self.leaky) != 1:
            raise RuntimeError(f"expected one snnTorch neuron layer, got {len(self.leaky)}")

    def reset(self):
        self.utils.reset(self.module)
        self.state = None

    def step(self, obs):
        x = self.torch.as_tensor(obs[None], dtype=self.torch.float32)
        with self.torch.no_grad():
            z, self.state = self.module(x, self.state)
        mem = self.leaky[0].mem
        return z[0].double().numpy(), mem[0].double().numpy()


CONSUMERS = {
    "ours": Ours,
    "norse": lambda g: Norse(g, double=False),
    "norse64": lambda g: Norse(g, double=True),
    "snntorch": SnnTorch,
    "snntorch_direct": lambda g: SnnTorch(g, direct=True),
}


# -- comparison -------------------------------------------------------------------------------
def readout(counts, v):
    top = counts.max()
    return int(np.argmax(np.where(counts == top, v, -np.inf)))


def compare(consumer, ref: Ours, episodes, sim_steps, v_threshold):
    """Fraction of steps whose action equals the recorded one, and the first cause per episode."""
    same = total = 0
    causes = []
    for e, (observations, actions) in enumerate(episodes):
        consumer.reset()
        ref.reset()
        parted = None
        for t, obs in enumerate(observations):
            counts_c, counts_r = 0.0, 0.0
            for m in range(sim_steps):
                z_c, v_c = consumer.step(obs)
                z_r, v_r = ref.step(obs)
                counts_c, counts_r = counts_c + z_c, counts_r + z_r
                if parted is None and not np.array_equal(z_c > 0.5, z_r > 0.5):
                    i = int(np.flatnonzero((z_c > 0.5) != (z_r > 0.5))[0])
                    pre = float(ref.integrated()[i])
                    parted = {
                        "episode": e,
                        "env_step": t,
                        "sim_step": m,
                        "kind": "threshold",
                        "neuron": i,
                        "ours_fired": bool(z_r[i] > 0.5),
                        "ours_v_minus_threshold": pre - float(v_threshold[i]),
                        "relative_margin": abs(pre - float(v_threshold[i]))
                        / max(abs(float(v_threshold[i])), 1e-300),
                    }
            a_c = readout(counts_c, v_c)
            a_r = readout(counts_r, v_r)
            if a_r != actions[t]:
                raise AssertionError(f"our interpreter left the recorded episode at step {t}")
            same += a_c == actions[t]
            total += 1
            if parted is None and a_c != a_r:
                tied = np.flatnonzero(counts_r == counts_r.max())
                parted = {
                    "episode": e,
                    "env_step": t,
                    "kind": "tie-break",
                    "tied_neurons": tied.tolist(),
                    "ours_v": v_r[tied].tolist(),
                    "theirs_v": v_c[tied].tolist(),
                }
        if parted is not None:
            causes.append(parted)
    return same, total, causes


def sources(args, tmp: Path):
    """(label, nir path, env_id, shape, theta, settings, seeds) of every graph to check."""
    out, envs = [], []
    for run in args.run:
        net = load_network(run)
        path = Path(run) / NIR_FILE
        if not path.is_file() or args.reexport:
            export_run(run)
        seeds = seeds_for_test(args.episodes)
        out.append(
            (f"run {run}", path, net.env_id, net.shape, list(net.theta), net.settings(), seeds)
        )
        envs.append((net.env_id, net.shape))
    rng = np.random.default_rng(args.seed)
    for env_id, shape in dict(envs).items():  # each env once
        # --random K: K random controllers, and one with a single alpha and mu (what snnTorch's
        # importer accepts)
        for k in range(args.random + 1 if args.random else 0):
            shared = k == args.random
            theta = controller_like(env_id, shape, rng, shared=shared)
            p = unpack(shape, theta)
            g = graph_from_params(**p.as_dict(0), sim_steps=8)
            path = tmp / f"{env_id}-{k}.nir"
            nir.write(str(path), g)
            label = f"{env_id} random {k}" + (" (shared alpha, mu)" if shared else "")
            settings = {"sim_steps": 8, "input_scale": 1.0, "device": DeviceModel().as_dict()}
            seeds = [20_000 + 100 * k + i for i in range(args.episodes)]
            out.append((label, path, env_id, shape, theta, settings, seeds))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", default=[], help="run folder (repeatable)")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per graph (test seeds)")
    ap.add_argument(
        "--random",
        type=int,
        default=0,
        help="K random controllers per env, plus one with shared alpha and mu",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--consumers", nargs="+", default=list(CONSUMERS), choices=list(CONSUMERS))
    ap.add_argument("--reexport", action="store_true", help="write policy.nir even if present")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    if not args.run:
        ap.error("give at least one --run <run folder>")
    report = {"graphs": []}
    totals = {name: [0, 0] for name in args.consumers}
    with tempfile.TemporaryDirectory() as tmp:
        for label, path, env_id, shape, theta, settings, seeds in sources(args, Path(tmp)):
            g = nir.read(str(path))
            device = DeviceModel(**settings.get("device", {}))
            episodes = record(
                env_id, shape, theta, seeds, settings["sim_steps"], settings["input_scale"], device
            )
            steps = sum(len(a) for _, a in episodes)
            entry = {"graph": label, "env_id": env_id, "episodes": len(episodes), "steps": steps}
            print(f"== {label}: {len(episodes)} episodes, {steps} steps")
            ref = Ours(g)
            for name in args.consumers:
                try:
                    consumer = CONSUMERS[name](g)
                except Exception as exc:  # an importer that refuses the file: say why
                    where = traceback.extract_tb(exc.__traceback__)[-1]
                    why = (
                        f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"
                    )
                    entry[name] = {"imported": False, "error": why}
                    print(f"   {name:9s} import failed: {why}")
                    continue
                same, total, causes = compare(
                    consumer,
                    ref,
                    episodes,
                    int(g.metadata["sim_steps"]),
                    g.nodes[ref.policy.sim.sources[ref.policy.output][0]].v_threshold,
                )
                totals[name][0] += same
                totals[name][1] += total
                entry[name] = {
                    "imported": True,
                    "same_action": same,
                    "steps": total,
                    "fraction": same / total,
                    "episodes_parted": len(causes),
                    "first_causes": causes,
                }
                print(
                    f"   {name:9s} {same}/{total} = {100 * same / total:.2f} % same action; "
                    f"{len(causes)} of {len(episodes)} episodes part"
                )
                for c in causes:
                    print(f"      {json.dumps(c)}")
            report["graphs"].append(entry)
    report["totals"] = {
        n: {"same_action": s, "steps": t, "fraction": (s / t if t else None)}
        for n, (s, t) in totals.items()
    }
    print("== all graphs that imported:")
    for n, (s, t) in totals.items():
        print(f"   {n:9s} " + (f"{s}/{t} = {100 * s / t:.2f} %" if t else "never imported"))
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
