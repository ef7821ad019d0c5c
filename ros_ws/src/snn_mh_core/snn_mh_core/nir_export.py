"""Export a trained network to NIR (the Neuromorphic Intermediate Representation, `nir` 1.0.8).

Plain numpy + nir, no ROS.  `export_nir RUN` (`make export RUN=<run folder>`) reads
`<run>/best_params.json` and writes `<run>/policy.nir`; docs/nir.md tells the whole mapping.

The graph (node names are the keys of `graph.nodes`):

    input ──▶ [scale] ──▶ w_in ──▶ lif ──▶ output
                                  ▲   │
                                  └── w_lateral ◀┘

    input      nir.Input(obs_dim)                 the observation, held for M = sim_steps steps
    scale      nir.Scale(input_scale)             only if input_scale is not all ones
    w_in       nir.Linear(W_in)        (A, O)     J_in = W_in · s
    lif        nir.LIF(tau, r, v_leak, v_threshold, v_reset)   A neurons
    w_lateral  nir.Linear(W_lateral)   (A, A)     the recurrent lateral weights
    output     nir.Output(A)                      the spikes u[m]

With a hidden layer (hidden_neurons H > 0) w_in feeds H hidden LIF neurons instead, which feed
the output neurons through W_out (feed-forward edges, no delay: the same step m):

    input ──▶ [scale] ──▶ w_in ──▶ lif_hidden ──▶ w_out ──▶ lif ──▶ output
                                                            ▲   │
                                                            └── w_lateral ◀┘

    w_in        nir.Linear(W_in)       (H, O)     into the hidden layer
    lif_hidden  nir.LIF(...)                      H neurons, from alpha_hidden and mu_hidden
    w_out       nir.Linear(W_out)      (A, H)     J[m] = W_out · h[m] + W_lateral · u[m-1]

With the skip path as well (hidden_skip) a third edge into lif carries the input straight to
the outputs (NIR sums a node's incoming edges; the graph lists lif's in the order the network
adds them, w_out, w_skip, w_lateral):

    [scale] ──▶ w_skip ──▶ lif          w_skip  nir.Linear(W_skip)  (A, O)
                                        J[m] = W_out · h[m] + W_skip · s + W_lateral · u[m-1]

Our discrete update (snn_mh_core.lif) at simulation step m of one environment step:

    J[m] = W_in · s + W_lateral · u[m-1]
    V[m] = alpha · V[m-1] + (1 - alpha) · J[m]
    u[m] = [V[m] >= mu];   V[m] <- 0 where u[m] = 1

NIR's LIF,  tau dv/dt = (v_leak - v) + r I,  z = [v > v_threshold],  v <- v_reset on a spike,
discretised by forward Euler with step dt:

    v[m] = v[m-1] + (dt / tau) · (v_leak - v[m-1] + r · I[m])

equals ours with  tau = dt / (1 - alpha),  r = 1,  v_leak = 0,  v_reset = 0,  and the input
current I[m] = (sum of the LIF node's incoming edges) = W_in · s + W_lateral · u[m-1]: the
recurrent edge lif → w_lateral → lif carries the previous step's spikes (a one-step delay,
the usual reading of a cycle in a NIR graph, and nirtorch's).  NIR fires on v > v_threshold,
we on V >= mu: v_threshold = nextafter(mu, -inf) (the largest float64 below mu) makes the
two rules the same on float64.  Only dt / tau = 1 - alpha matters, so dt is a free unit;
DEFAULT_DT = 1e-4 s is snnTorch's fixed import step, so its beta = 1 - dt / tau is our alpha.

The readout is not a NIR node: per observation, count the output spikes over the M steps,
the most spikes wins, ties go to the larger lif.v after the last step, then to the lowest
index; v and spikes are zero at episode start and carried over between environment steps.
The graph's metadata states all of this (METADATA_KEYS).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

from snn_mh_core import best_params
from snn_mh_core.lif import READOUT, DeviceModel, LifShape, unpack

NIR_FILE = "policy.nir"
DEFAULT_DT = 1e-4  # s per simulation step; only dt / tau = 1 - alpha matters
EXIT_CONFIG_ERROR = 2  # as snn_mh_contract.node_support.EXIT_CONFIG_ERROR (core: no import)

# what the graph's metadata holds (docs/nir.md explains each)
METADATA_KEYS = (
    "format",
    "nir_version",
    "dt",
    "integration",
    "sim_steps",
    "input_scale",
    "input",
    "discrete_update",
    "lif_mapping",
    "threshold",
    "reset",
    "recurrence",
    "readout",
    "readout_rule",
    "membrane_state",
    "alpha",
    "mu",
    "device",
    "source",
)
HIDDEN_METADATA_KEYS = ("hidden_neurons", "alpha_hidden", "mu_hidden")  # H > 0 only


class ExportError(ValueError):
    """A run folder, best_params.json or network the exporter cannot use (exit code 2)."""


def lif_constants(alpha, mu, dt: float = DEFAULT_DT) -> dict:
    """NIR LIF parameters whose forward-Euler step of length dt is our update (module doc)."""
    alpha, mu = np.asarray(alpha, np.float64), np.asarray(mu, np.float64)
    if not (dt > 0 and math.isfinite(dt)):
        raise ExportError(f"dt must be a positive number, got {dt!r}")
    if np.any(alpha <= 0) or np.any(alpha >= 1) or np.any(mu <= 0):
        raise ExportError(
            f"need 0 < alpha < 1 and mu > 0 (a saturated sigmoid/exp of theta), got "
            f"alpha {alpha.tolist()}, mu {mu.tolist()}"
        )
    return {
        "tau": dt / (1.0 - alpha),  # dt / tau = 1 - alpha
        "r": np.ones_like(alpha),
        "v_leak": np.zeros_like(alpha),
        "v_threshold": np.nextafter(mu, -np.inf),  # v > nextafter(mu, -inf)  <=>  v >= mu
        "v_reset": np.zeros_like(alpha),
    }


def _metadata_value(value):
    """What h5py can store: None -> "null", tuples -> lists, nested dicts kept."""
    if value is None:
        return "null"
    if isinstance(value, dict):
        return {str(k): _metadata_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return np.asarray(value, dtype=np.float64)
    if isinstance(value, bool):
        return int(value)
    return value


def _checked(name, value, shape) -> np.ndarray:
    value = np.asarray(value, np.float64)
    if value.shape != shape:
        raise ExportError(f"{name} must have shape {shape}, got {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ExportError(f"{name} contains NaN/inf")
    return value


def graph_from_params(
    W_in,
    W_lateral,
    alpha,
    mu,
    *,
    sim_steps: int,
    input_scale=1.0,
    dt: float = DEFAULT_DT,
    device: dict | None = None,
    source: dict | None = None,
    W_out=None,
    alpha_hidden=None,
    mu_hidden=None,
    W_skip=None,
):
    """The NIR graph of one network (constrained values, no batch dimension); W_out,
    alpha_hidden and mu_hidden (all or none) give it the hidden layer, W_skip (with them)
    the skip path."""
    import nir

    W_in = np.asarray(W_in, np.float64)
    if W_in.ndim != 2:
        raise ExportError(f"W_in must be (first layer's neurons, obs_dim), got {W_in.shape}")
    hidden = W_out is not None or alpha_hidden is not None or mu_hidden is not None
    n_first, n_obs = W_in.shape
    if hidden:
        W_out = np.asarray(W_out if W_out is not None else [], np.float64)
        if W_out.ndim != 2:
            raise ExportError(f"W_out must be (n_actions, hidden_neurons), got {W_out.shape}")
        A = W_out.shape[0]
        W_out = _checked("W_out", W_out, (A, n_first))
        alpha_hidden = _checked("alpha_hidden", alpha_hidden, (n_first,))
        mu_hidden = _checked("mu_hidden", mu_hidden, (n_first,))
    else:
        A = n_first
    skip = W_skip is not None
    if skip and not hidden:
        raise ExportError("W_skip (the skip path) needs the hidden layer (W_out, ...)")
    if skip:
        W_skip = _checked("W_skip", W_skip, (A, n_obs))
    W_in = _checked("W_in", W_in, (n_first, n_obs))
    W_lateral = _checked("W_lateral", W_lateral, (A, A))
    alpha, mu = _checked("alpha", alpha, (A,)), _checked("mu", mu, (A,))
    if isinstance(sim_steps, bool) or not isinstance(sim_steps, (int, np.integer)) or sim_steps < 1:
        raise ExportError(f"sim_steps must be an integer >= 1, got {sim_steps!r}")
    scale = np.broadcast_to(np.asarray(input_scale, np.float64), (n_obs,)).copy()
    if not np.all(np.isfinite(scale)):
        raise ExportError("input_scale contains NaN/inf")
    lif = lif_constants(alpha, mu, dt)

    nodes = {"input": nir.Input(input_type={"input": np.array([n_obs])})}
    edges = []
    upstream = "input"
    if not np.all(scale == 1.0):  # s = input_scale ⊙ obs (an exact product, as in LifNetwork)
        nodes["scale"] = nir.Scale(scale=scale)
        edges.append(("input", "scale"))
        upstream = "scale"
    nodes["w_in"] = nir.Linear(weight=W_in.copy())
    edges.append((upstream, "w_in"))
    if hidden:  # w_in -> lif_hidden -> w_out -> lif, all in the same step
        nodes["lif_hidden"] = nir.LIF(**lif_constants(alpha_hidden, mu_hidden, dt))
        nodes["w_out"] = nir.Linear(weight=W_out.copy())
        edges += [("w_in", "lif_hidden"), ("lif_hidden", "w_out"), ("w_out", "lif")]
        if skip:  # the input straight into lif, after w_out (the network's order of the sum)
            nodes["w_skip"] = nir.Linear(weight=W_skip.copy())
            edges += [(upstream, "w_skip"), ("w_skip", "lif")]
    else:
        edges.append(("w_in", "lif"))
    nodes["lif"] = nir.LIF(**lif)
    nodes["w_lateral"] = nir.Linear(weight=W_lateral.copy())
    nodes["output"] = nir.Output(output_type={"output": np.array([A])})
    edges += [("lif", "w_lateral"), ("w_lateral", "lif"), ("lif", "output")]
    update = (
        "J[m] = W_in s + W_lateral u[m-1]"
        if not hidden
        else "Vh[m] = alpha_hidden Vh[m-1] + (1 - alpha_hidden) W_in s; h[m] = (Vh[m] >= "
        f"mu_hidden); Vh[m] <- 0 where h[m] = 1; J[m] = W_out h[m] + "
        f"{'W_skip s + ' if skip else ''}W_lateral u[m-1]"
    )
    metadata = {
        "format": LifShape(n_obs, A, n_first if hidden else 0, skip).kind,
        "nir_version": str(nir.version),
        "dt": float(dt),
        "integration": "forward Euler, one step of dt per simulation step: "
        "v[m] = v[m-1] + (dt/tau) * (v_leak - v[m-1] + r * I[m])",
        "sim_steps": int(sim_steps),
        "input_scale": scale,
        "input": "the observation obs (input node) is held constant for sim_steps steps of dt "
        "per environment step; s = input_scale * obs (the scale node, present only when "
        "input_scale is not all ones)",
        "discrete_update": f"{update}; V[m] = alpha V[m-1] + "
        "(1 - alpha) J[m]; u[m] = (V[m] >= mu); V[m] <- 0 where u[m] = 1",
        "lif_mapping": "tau = dt / (1 - alpha), r = 1, v_leak = 0, v_reset = 0, "
        "v_threshold = nextafter(mu, -inf); then the Euler step is exactly "
        "v[m] = alpha v[m-1] + (1 - alpha) I[m], I[m] = sum of the lif node's inputs"
        + ("; lif_hidden alike from alpha_hidden and mu_hidden" if hidden else ""),
        "threshold": "NIR fires on v > v_threshold, the trained network on V >= mu; "
        "v_threshold is the largest float64 below mu, so the two agree on float64",
        "reset": "reset to zero in the same step as the spike (v_reset = 0): the next step "
        "integrates from 0; no refractory period",
        "recurrence": "the cycle lif -> w_lateral -> lif carries the previous step's spikes "
        "u[m-1] (one-step delay, zero at episode start); w_in is instantaneous"
        + (
            ", and so are lif_hidden -> w_out -> lif (the hidden spikes of step m)"
            if hidden
            else ""
        )
        + (", and w_skip -> lif" if skip else ""),
        "readout": READOUT,
        "readout_rule": "per environment step: counts = output spikes summed over the "
        "sim_steps steps; action = argmax counts; ties: larger lif.v after the last step "
        "(after reset), then the lowest index",
        "membrane_state": "lif.v and the spikes are zero at episode start and carried over "
        "between environment steps (never reset within an episode)"
        + ("; lif_hidden.v alike" if hidden else ""),
        "alpha": alpha,
        "mu": mu,
        "device": _metadata_value(device or DeviceModel().as_dict()),
        "source": _metadata_value(source or {}),
    }
    if hidden:
        metadata.update(hidden_neurons=int(n_first), alpha_hidden=alpha_hidden, mu_hidden=mu_hidden)
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata=metadata)


def load_network(run_folder) -> best_params.DeployedNetwork:
    """The network of a run folder's best_params.json, checked by its reader
    (snn_mh_core.best_params); ExportError with one line if it cannot be exported."""
    try:
        return best_params.load_best_params(best_params.in_run(run_folder))
    except best_params.BestParamsError as exc:
        raise ExportError(str(exc)) from None


def graph_from_best_params(best: dict, dt: float = DEFAULT_DT):
    """The NIR graph of a best_params.json payload (what the policy node would run)."""
    try:
        net = best_params.from_payload(best)
    except best_params.BestParamsError as exc:
        raise ExportError(str(exc)) from None
    return graph_from_network(net, dt)


def graph_from_network(net: best_params.DeployedNetwork, dt: float = DEFAULT_DT):
    """The NIR graph of a checked network from best_params.json."""
    device = net.device
    p = unpack(net.shape, net.theta_array)  # the same map LifNetwork / LifPool apply
    if not device.ideal:  # the programmed chip: quantised / mismatched weights (noise: not)
        p = device.apply(net.shape, p)
    device_meta = device.as_dict()
    missing = []
    if device.membrane_noise_std:
        missing.append("membrane_noise_std: the exported network is the noise-free one")
    if device.mismatch_per_episode and device.mismatch_std:
        missing.append("mismatch_per_episode: a chip per episode; the export has no mismatch")
    if missing:
        device_meta["not_represented"] = "; ".join(missing)
    source = {
        "env_id": net.env_id,
        "proposal_id": net.proposal_id,
        "score": net.score,
        "layout_kind": net.shape.kind,
    }
    return graph_from_params(
        **p.as_dict(0),
        sim_steps=net.sim_steps,
        input_scale=net.input_scale,
        dt=dt,
        device=device_meta,
        source=source,
    )


def export_run(run_folder, dt: float = DEFAULT_DT, out=None) -> Path:
    """Write <run_folder>/policy.nir (or `out`) from its best_params.json; return the path."""
    import nir

    graph = graph_from_network(load_network(run_folder), dt)
    path = Path(out) if out is not None else Path(run_folder) / NIR_FILE
    tmp = path.with_name(path.name + ".tmp")
    nir.write(str(tmp), graph)
    os.replace(tmp, path)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="export_nir",
        description="write <run>/policy.nir (NIR graph of the run's best parameters)",
    )
    ap.add_argument("run", help="run folder (holds best_params.json)")
    ap.add_argument("--dt", type=float, default=DEFAULT_DT, help="s per simulation step")
    ap.add_argument("--out", default=None, help=f"output file (default <run>/{NIR_FILE})")
    args = ap.parse_args(argv)
    try:
        path = export_run(args.run, args.dt, args.out)
    except (ExportError, OSError) as exc:
        print(f"export_nir: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    import nir

    graph = nir.read(str(path))
    neurons = f"{graph.nodes['lif'].tau.size} LIF neurons"
    if "lif_hidden" in graph.nodes:
        neurons = f"{graph.nodes['lif_hidden'].tau.size} hidden + {neurons}"
    if "w_skip" in graph.nodes:
        neurons += " (and the skip path)"
    dropped = graph.metadata["device"].get("not_represented")
    if dropped:
        print(f"[export] note: not represented in the file: {dropped}", file=sys.stderr)
    print(
        f"[export] {path}: {len(graph.nodes)} nodes ({', '.join(graph.nodes)}), "
        f"{neurons}, dt {graph.metadata['dt']:g} s, "
        f"{int(graph.metadata['sim_steps'])} steps per observation"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
