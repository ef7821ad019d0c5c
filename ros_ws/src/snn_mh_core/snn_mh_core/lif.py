"""Leaky integrate-and-fire (LIF) networks, batched over parameter sets: the paper's one layer
of LIF outputs, or (hidden_neurons H > 0) a hidden LIF layer between the inputs and them.

Plain numpy, no ROS.  Equations from the paper (Methods, "Spiking Neural Networks"), H = 0:

    J[m] = W_in · s + W_lateral · u[m-1]          input current of every output neuron
    V[m] = alpha · V[m-1] + (1 - alpha) · J[m]     leaky integration
    u[m] = 1 where V[m] >= mu, then V[m] <- 0      spike and reset to zero

With a hidden layer (H > 0; feed-forward, no lateral weights of its own), at step m:

    Vh[m] = alpha_hidden · Vh[m-1] + (1 - alpha_hidden) · W_in · s        hidden LIF layer
    h[m]  = 1 where Vh[m] >= mu_hidden, then Vh[m] <- 0
    J[m]  = W_out · h[m] + W_lateral · u[m-1]                             output neurons
    V[m], u[m] as above

The hidden spikes of step m drive the outputs in the same step m (a feed-forward edge has
no delay); the output's lateral weights carry the previous step's spikes, as for H = 0.

A skip path (hidden_skip, H > 0 only) adds a direct input -> output current, constant over the
M steps like W_in · s is for the hidden layer:

    J[m]  = W_out · h[m] + W_skip · s + W_lateral · u[m-1]                 (added in this order)

so a network with a silent hidden layer (or W_out = 0) is still the one-layer network with
W_in := W_skip.

The observation s is held constant for the M simulation steps of one environment step.
The network has obs_dim input neurons (the observation itself, as in the paper's
"6 neurons (4 input, 2 output)"), H hidden LIF neurons and one LIF output neuron per action.

Readout (one action per environment step): the output neuron with the most spikes over
the M steps wins; ties are broken by the larger membrane potential V[M] after the last
step (so a silent network still acts on sub-threshold evidence), then by the lowest index.

The learnable parameters live in an unconstrained vector theta (what MH samples):

    H = 0:  theta = [ W_in (A*O) | W_lateral (A*A) | alpha_raw (A) | mu_raw (A) ]
    H > 0:  theta = [ W_in (H*O) | W_out (A*H) | W_lateral (A*A) | alpha_hidden_raw (H) |
                      mu_hidden_raw (H) | alpha_raw (A) | mu_raw (A) ]
    skip:   theta = [ the H > 0 blocks | W_skip (A*O) ]   (its own layout kind)
    alpha = sigmoid(alpha_raw)  in (0, 1)        per neuron (alpha_hidden alike)
    mu    = exp(mu_raw)         in (0, inf)      per neuron (mu_hidden alike)

Every array carries a leading batch dimension B (one row per parameter set).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from snn_mh_core.params import in_range, param, validate

LAYOUT_KIND = "snn_policy/lif-1layer/v1"  # hidden_neurons 0: the paper's network
HIDDEN_LAYOUT_KIND = "snn_policy/lif-2layer/v1"  # hidden_neurons > 0
SKIP_LAYOUT_KIND = "snn_policy/lif-2layer-skip/v1"  # hidden_neurons > 0 and hidden_skip
LAYOUT_KINDS = (LAYOUT_KIND, HIDDEN_LAYOUT_KIND, SKIP_LAYOUT_KIND)
SKIP_RULE = "false unless hidden_neurons > 0"  # hidden_skip's constraint (a skip needs a layer)
MAX_HIDDEN = 256  # the largest hidden layer a layout may announce
READOUT = (
    "argmax spike count over sim_steps; ties: larger final membrane potential, then lowest index"
)
# the contractions of simulate(), named once (LifSingle calls the very same ones)
DRIVE = "bao,bo->ba"  # W_in · s (of the first LIF layer)
RECURRENT = "bak,bk->ba"  # W · spikes (W_lateral · u, W_out · h)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def logit(p):
    p = np.asarray(p, dtype=np.float64)
    return np.log(p) - np.log1p(-p)


def skip_problem(hidden_neurons: int, hidden_skip: bool) -> str | None:
    """Why hidden_skip cannot be set with hidden_neurons (SKIP_RULE), or None."""
    if hidden_skip and not hidden_neurons:
        return f"hidden_skip must be {SKIP_RULE}, got true with hidden_neurons {hidden_neurons}"
    return None


@dataclass(frozen=True)
class Architecture:
    """The network's shape beyond what the plant fixes (its inputs and actions): parameters
    of snn_policy and of the in-process trainer."""

    hidden_neurons: int = param(
        0,
        "LIF neurons of a hidden layer between the inputs and the output neurons "
        "(feed-forward; 0 = the paper's one-layer network)",
        in_range(0, MAX_HIDDEN),
    )
    hidden_skip: bool = param(
        False,
        "with a hidden layer, also a direct input -> output current W_skip · s (J = W_out h + "
        "W_skip s + W_lateral u; theta gets the block W_skip, the layout its own kind); "
        "recommended whenever hidden_neurons > 0 (docs/model.md)",
        (None, SKIP_RULE),
    )

    def __post_init__(self):
        validate(self)
        problem = skip_problem(self.hidden_neurons, self.hidden_skip)
        if problem:
            raise ValueError(problem)

    def shape(self, obs_dim: int, n_actions: int) -> "LifShape":
        """The network of this architecture for a plant's observation and action sizes."""
        return LifShape(obs_dim, n_actions, self.hidden_neurons, self.hidden_skip)


@dataclass(frozen=True)
class LifShape:
    """Sizes of the network (and whether it has the skip path); everything else follows."""

    obs_dim: int
    n_actions: int
    hidden_neurons: int = 0
    hidden_skip: bool = False  # W_skip · s into the outputs (H > 0 only; Architecture)

    def __post_init__(self):
        for name in ("obs_dim", "n_actions", "hidden_neurons"):  # (numpy integers too)
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "hidden_skip", bool(self.hidden_skip))
        if self.obs_dim < 1 or self.n_actions < 2:
            raise ValueError(
                f"need obs_dim >= 1 and n_actions >= 2, got {self.obs_dim}, {self.n_actions}"
            )
        if not 0 <= self.hidden_neurons <= MAX_HIDDEN:
            raise ValueError(
                f"hidden_neurons must be in [0, {MAX_HIDDEN}], got {self.hidden_neurons}"
            )
        problem = skip_problem(self.hidden_neurons, self.hidden_skip)
        if problem:
            raise ValueError(problem)

    @property
    def n_neurons(self) -> int:
        return self.obs_dim + self.hidden_neurons + self.n_actions

    @property
    def kind(self) -> str:
        if self.hidden_skip:
            return SKIP_LAYOUT_KIND
        return HIDDEN_LAYOUT_KIND if self.hidden_neurons else LAYOUT_KIND

    def blocks(self):
        """(name, shape, transform, constraint) of every block of theta, in order."""
        A, Ob, H = self.n_actions, self.obs_dim, self.hidden_neurons
        if not H:
            return (
                ("W_in", (A, Ob), "identity", "real"),
                ("W_lateral", (A, A), "identity", "real"),
                ("alpha", (A,), "sigmoid", "0 < alpha < 1"),
                ("mu", (A,), "exp", "mu > 0"),
            )
        return (
            ("W_in", (H, Ob), "identity", "real"),
            ("W_out", (A, H), "identity", "real"),
            ("W_lateral", (A, A), "identity", "real"),
            ("alpha_hidden", (H,), "sigmoid", "0 < alpha_hidden < 1"),
            ("mu_hidden", (H,), "exp", "mu_hidden > 0"),
            ("alpha", (A,), "sigmoid", "0 < alpha < 1"),
            ("mu", (A,), "exp", "mu > 0"),
        ) + ((("W_skip", (A, Ob), "identity", "real"),) if self.hidden_skip else ())

    @property
    def n_params(self) -> int:
        return sum(int(np.prod(shape)) for _, shape, _, _ in self.blocks())

    def layout(self) -> dict:
        """The parameter layout the policy announces, so the sampler needs no SNN knowledge."""
        blocks, offset = [], 0
        for name, shape, transform, constraint in self.blocks():
            size = int(np.prod(shape))
            blocks.append(
                {
                    "name": name,
                    "shape": list(shape),
                    "offset": offset,
                    "size": size,
                    "transform": transform,
                    "constraint": constraint,
                }
            )
            offset += size
        layout = {"kind": self.kind, "obs_dim": self.obs_dim, "n_actions": self.n_actions}
        if self.hidden_neurons:  # (a one-layer layout stays what it always was)
            layout["hidden_neurons"] = self.hidden_neurons
        return {**layout, "n_neurons": self.n_neurons, "n_params": offset, "blocks": blocks}

    @classmethod
    def of_layout(cls, layout) -> "LifShape":
        """The shape a layout announces (its kind and sizes; the blocks are not looked at);
        ValueError with one line if it is not a LIF layout."""
        if not isinstance(layout, dict):
            raise ValueError("the layout is not an object")
        kind = layout.get("kind")
        if kind not in LAYOUT_KINDS:
            raise ValueError(f"layout kind {kind!r} is not one of {', '.join(LAYOUT_KINDS)}")
        sizes = [layout.get("obs_dim"), layout.get("n_actions")]
        if kind in (HIDDEN_LAYOUT_KIND, SKIP_LAYOUT_KIND):
            sizes.append(layout.get("hidden_neurons"))
            if (
                not isinstance(sizes[2], numbers.Integral)
                or isinstance(sizes[2], bool)
                or sizes[2] < 1
            ):
                raise ValueError(f"a {kind} layout needs hidden_neurons >= 1, got {sizes[2]!r}")
        elif "hidden_neurons" in layout:
            raise ValueError(f"a {kind} layout has no hidden_neurons")
        if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in sizes):
            raise ValueError(f"layout obs_dim/n_actions must be integers, got {sizes[:2]!r}")
        return cls(*sizes, hidden_skip=kind == SKIP_LAYOUT_KIND)


@dataclass
class LifParams:
    """Constrained parameters of B networks (the hidden layer's: None when there is none)."""

    W_in: np.ndarray  # (B, A, O), or (B, H, O) into the hidden layer
    W_lateral: np.ndarray  # (B, A, A)
    alpha: np.ndarray  # (B, A)
    mu: np.ndarray  # (B, A)
    W_out: np.ndarray | None = None  # (B, A, H)
    alpha_hidden: np.ndarray | None = None  # (B, H)
    mu_hidden: np.ndarray | None = None  # (B, H)
    W_skip: np.ndarray | None = None  # (B, A, O): the skip path (hidden_skip)

    def names(self) -> tuple[str, ...]:
        """The fields this network has."""
        base = ("W_in", "W_lateral", "alpha", "mu")
        if self.W_out is not None:
            base += ("W_out", "alpha_hidden", "mu_hidden")
        return base if self.W_skip is None else base + ("W_skip",)

    def rows(self, rows) -> "LifParams":
        """The networks of `rows` (a slice or index array)."""
        if self.W_out is None:
            return LifParams(self.W_in[rows], self.W_lateral[rows], self.alpha[rows], self.mu[rows])
        return LifParams(**{name: getattr(self, name)[rows] for name in self.names()})

    def as_dict(self, index: int = 0) -> dict:
        return {name: getattr(self, name)[index].tolist() for name in self.names()}


TRANSFORMS = {"identity": lambda x: x, "sigmoid": sigmoid, "exp": np.exp}
INVERSES = {"identity": lambda x: x, "sigmoid": logit, "exp": np.log}


def unpack(shape: LifShape, theta) -> LifParams:
    """theta (B, n_params) or (n_params,) -> constrained LifParams with batch dimension."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    if theta.shape[1] != shape.n_params:
        raise ValueError(f"theta has {theta.shape[1]} values, layout needs {shape.n_params}")
    B, i, values = theta.shape[0], 0, {}
    for name, block, transform, _ in shape.blocks():
        size = int(np.prod(block))
        values[name] = TRANSFORMS[transform](theta[:, i : i + size].reshape((B, *block)))
        i += size
    return LifParams(**values)


def pack(shape: LifShape, W_in, W_lateral, alpha, mu, **hidden) -> np.ndarray:
    """Inverse of unpack for one network: constrained values -> theta (n_params,).  A network
    with a hidden layer also takes W_out, alpha_hidden and mu_hidden (keywords), and W_skip
    with the skip path."""
    values = {"W_in": W_in, "W_lateral": W_lateral, "alpha": alpha, "mu": mu, **hidden}
    names = [name for name, *_ in shape.blocks()]
    if set(values) != set(names):
        raise ValueError(f"this network's blocks are {names}, got {sorted(values)}")
    parts = []
    for name, block, transform, constraint in shape.blocks():
        v = np.broadcast_to(np.asarray(values[name], float), block)
        if (transform == "sigmoid" and np.any((v <= 0) | (v >= 1))) or (
            transform == "exp" and np.any(v <= 0)
        ):
            raise ValueError(f"constraints violated: need {constraint}")
        parts.append(INVERSES[transform](v).reshape(-1))
    return np.concatenate(parts)


@dataclass(frozen=True)
class DeviceModel:
    """Non-idealities of an analog neuromorphic chip running the network (all off by default).

    Every layer is on the chip: the hidden layer's weights and neurons (hidden_neurons > 0)
    and the skip path's weights (hidden_skip) get the same non-idealities as the output
    layer's.

    weight_bits         every weight matrix (W_in, W_out, W_lateral, W_skip) is programmed as signed
                        N-bit levels (per matrix, scale = max|w| / (2^(N-1) - 1)); 0 = exact.
    mismatch_std        fixed-pattern mismatch, drawn once per device (device_seed): every
                        weight, threshold mu and decay alpha is multiplied by
                        (1 + mismatch_std * n), n ~ N(0, 1) per synapse/neuron; alpha is kept
                        in (0, 1), mu > 0.
    mismatch_per_episode  chip randomisation: the mismatch pattern is drawn per episode from
                        (device_seed, the episode's seed) instead of once per device_seed, so
                        training sees a new chip every episode.  Without an episode seed
                        (e.g. the NIR export) no mismatch is applied: no one chip is meant.
    membrane_noise_std  Gaussian noise added to every membrane potential at every simulation step.
    """

    weight_bits: int = param(
        0,
        "program weights as signed N-bit levels (0 = exact)",
        (lambda v: v == 0 or 2 <= v <= 32, "0 (off) or in [2, 32]"),
    )
    mismatch_std: float = param(
        0.0,
        "relative fixed-pattern mismatch of weights, thresholds and "
        "decays, drawn once per device_seed (or per episode: mismatch_per_episode)",
        in_range(0.0, 1.0, hi_open=True),
    )
    membrane_noise_std: float = param(
        0.0, "membrane noise per simulation step", in_range(0.0, math.inf, hi_open=True)
    )
    device_seed: int = param(
        0, "which emulated chip (mismatch pattern, noise stream)", (lambda v: v >= 0, ">= 0")
    )
    mismatch_per_episode: bool = param(
        False,
        "draw the mismatch pattern per episode from (device_seed, episode seed): a new chip "
        "every episode (chip randomisation) instead of one per device_seed",
    )

    def __post_init__(self):
        validate(self)

    @property
    def ideal(self) -> bool:
        return self.weight_bits == 0 and self.mismatch_std == 0.0 and self.membrane_noise_std == 0.0

    def apply(self, shape: LifShape, p: LifParams, episode_seed: int | None = None) -> LifParams:
        """The network as this device runs it (in the episode with `episode_seed`)."""
        values = {name: getattr(p, name) for name in p.names()}
        weights = [w for w in ("W_in", "W_lateral", "W_out", "W_skip") if w in values]
        if self.weight_bits:
            for w in weights:
                values[w] = quantize(values[w], self.weight_bits)
        if self.mismatch_per_episode:  # a new chip per episode: two-word vs three-word seeds
            chip = None if episode_seed is None else [self.device_seed, int(episode_seed), 0xC41F]
        else:
            chip = [self.device_seed, 0xC41F]  # the same chip every time
        if self.mismatch_std and chip is not None:
            rng = np.random.default_rng(chip)
            gain = lambda x: 1.0 + self.mismatch_std * rng.standard_normal(x.shape[1:])  # noqa: E731
            # drawn in this order (the one-layer network's first, as it always was; then the
            # hidden layer's, then the skip path's)
            for w, alpha, mu in (
                (("W_in", None, None), ("W_lateral", "alpha", "mu"))
                + ((("W_out", "alpha_hidden", "mu_hidden"),) if "W_out" in values else ())
                + ((("W_skip", None, None),) if "W_skip" in values else ())
            ):
                values[w] = values[w] * gain(values[w])
                if alpha is not None:
                    values[alpha] = np.clip(values[alpha] * gain(values[alpha]), 1e-6, 1 - 1e-6)
                    values[mu] = np.maximum(values[mu] * gain(values[mu]), 1e-9)
        return LifParams(**values)

    def as_dict(self) -> dict:
        """The settings (mismatch_per_episode only when on, so one-chip records are unchanged)."""
        out = {
            "weight_bits": self.weight_bits,
            "mismatch_std": self.mismatch_std,
            "membrane_noise_std": self.membrane_noise_std,
            "device_seed": self.device_seed,
        }
        if self.mismatch_per_episode:
            out["mismatch_per_episode"] = True
        return out


def input_scale_setting(input_scale) -> float | list:
    """An input_scale as a settings entry: one number, or a list of one per observation."""
    scale = np.asarray(input_scale, dtype=np.float64)
    return float(scale) if scale.ndim == 0 else [float(v) for v in scale.ravel()]


def scale_text(input_scale) -> str:
    """An input_scale for a log line: '0.5' or '(1, 1, 1, 1, 2, 2)'."""
    scale = input_scale_setting(input_scale)
    return f"{scale:g}" if isinstance(scale, float) else f"({', '.join(f'{v:g}' for v in scale)})"


def policy_settings(sim_steps: int, input_scale, device: "DeviceModel") -> dict:
    """The settings a policy announces with its layout (and best_params.json stores)."""
    return {
        "sim_steps": int(sim_steps),
        "input_scale": input_scale_setting(input_scale),
        "readout": READOUT,
        "membrane_state": "reset at episode start",
        "device": device.as_dict(),
    }


def quantize(W: np.ndarray, bits: int) -> np.ndarray:
    """Round each (batch row's) matrix to 2^(bits-1) - 1 symmetric levels of its max |w|."""
    levels = 2 ** (bits - 1) - 1
    scale = (
        np.abs(W).reshape(W.shape[0], -1).max(axis=1).reshape((-1,) + (1,) * (W.ndim - 1)) / levels
    )
    scale = np.where(scale > 0, scale, 1.0)
    return np.round(W / scale) * scale


class LifNetwork:
    """B independent LIF networks stepped together; membrane state persists within an episode."""

    def __init__(
        self,
        shape: LifShape,
        theta,
        sim_steps: int = 8,
        input_scale=1.0,
        device: DeviceModel | None = None,
        noise_seed: int = 0,
    ):
        if sim_steps < 1:
            raise ValueError(f"sim_steps must be >= 1, got {sim_steps}")
        self.shape = shape
        self.sim_steps = int(sim_steps)
        self.input_scale = np.broadcast_to(
            np.asarray(input_scale, dtype=np.float64), (shape.obs_dim,)
        ).copy()
        self.params = unpack(shape, theta)
        self.device = device or DeviceModel()
        if not self.device.ideal:
            self.params = self.device.apply(shape, self.params, episode_seed=noise_seed)
        self.noise_std = self.device.membrane_noise_std
        self.noise_rng = np.random.default_rng([self.device.device_seed, int(noise_seed)])
        self.batch = self.params.W_in.shape[0]
        self.V = np.zeros((self.batch, shape.n_actions))
        self.u = np.zeros((self.batch, shape.n_actions))
        self.Vh = np.zeros((self.batch, shape.hidden_neurons))  # the hidden layer's (H > 0)

    def reset(self, rows=None):
        """Zero the membrane and spike state (all rows, or a boolean/index selection)."""
        rows = slice(None) if rows is None else rows
        self.V[rows] = 0.0
        self.u[rows] = 0.0
        self.Vh[rows] = 0.0

    def step(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """Run M LIF steps on obs (B, O); return (actions (B,), spike counts (B, A))."""
        s = (
            np.asarray(obs, dtype=np.float64).reshape(self.batch, self.shape.obs_dim)
            * self.input_scale
        )
        noise = (
            (lambda shape: self.noise_std * self.noise_rng.standard_normal(shape))
            if self.noise_std
            else None
        )
        actions, counts, self.V, self.u, self.Vh = simulate(
            self.params, self.V, self.u, s, self.sim_steps, noise, self.Vh
        )
        return actions, counts


def simulate(p: LifParams, V, u, s, sim_steps: int, noise=None, Vh=None):
    """M = sim_steps LIF steps of B networks on the (scaled) observations s (B, O).

    Returns (actions (B,), spike counts (B, A), V, u, Vh).  Every row is computed
    independently of the others, bit for bit, whatever B is: a batch gives exactly the B = 1
    results.  noise(shape) -> membrane noise added at every step (None: no noise), to the
    hidden layer's membranes first, then the outputs'.  Vh: the hidden layer's membranes
    (B, H) of a network with one (p.W_out set), else ignored.  p.W_skip set: the skip path's
    W_skip · s is added to W_out · h[m] at every step.
    """
    counts = np.zeros_like(V)
    leak = 1.0 - p.alpha
    hidden = p.W_out is not None
    skip = None if p.W_skip is None else np.einsum(DRIVE, p.W_skip, s)  # W_skip·s, constant
    if hidden:  # Vh[m] = αh Vh[m-1] + (1-αh) W_in·s;  h[m] = [Vh[m] >= μh];  drive = W_out·h[m]
        drive_h, leak_h = np.einsum(DRIVE, p.W_in, s), 1.0 - p.alpha_hidden
    else:
        drive = np.einsum(DRIVE, p.W_in, s)  # W_in · s, constant over the M steps
    for _ in range(sim_steps):
        if hidden:
            Vh = p.alpha_hidden * Vh + leak_h * drive_h
            if noise is not None:
                Vh = Vh + noise(Vh.shape)
            fired_h = Vh >= p.mu_hidden
            Vh = np.where(fired_h, 0.0, Vh)  # reset to 0 after a spike
            drive = np.einsum(RECURRENT, p.W_out, fired_h.astype(np.float64))  # W_out · h[m]
            if skip is not None:
                drive = drive + skip  # + W_skip · s
        J = drive + np.einsum(RECURRENT, p.W_lateral, u)  # J[m] = drive + W_lateral·u[m-1]
        V = p.alpha * V + leak * J  # V[m] = αV[m-1] + (1-α)J[m]
        if noise is not None:
            V = V + noise(V.shape)
        fired = V >= p.mu
        u = fired.astype(np.float64)
        counts += u
        V = np.where(fired, 0.0, V)  # reset to 0 after a spike
    return readout(counts, V), counts, V, u, Vh


class LifSingle:
    """One network of a LifNetwork (B = 1) stepped with Python floats: the same actions, V and
    u as LifNetwork.step / simulate, bit for bit, at a fraction of the cost for a small network
    (a deployed controller steps one network per state message; simulate's numpy calls cost
    more than the arithmetic they do).

    Bit for bit because every operation is the one simulate does, in its order, on the same
    doubles: the input current W_in · s is simulate's own einsum; the lateral current
    W_lateral · u[m-1] takes only 2^A values, one per spike pattern u in {0, 1}^A, each computed
    once by simulate's own einsum; so does the hidden layer's current into the outputs
    W_out · h[m], per hidden spike pattern h, computed (by simulate's einsum) the first time a
    pattern occurs and kept; the skip path's W_skip · s is simulate's einsum once per
    environment step; the rest is elementwise (one rounding per operation, in numpy as in
    Python):

        Vh = alpha_h · Vh + (1 - alpha_h) · drive_h      (hidden layer, H > 0)
        h = Vh >= mu_h;  Vh = 0 where h;  drive = out[h]  (+ skip, with the skip path)
        J = drive + lateral[u]        V = alpha · V + (1 - alpha) · J
        fired = V >= mu               V = 0 where fired;  counts += fired

    and the readout is readout()'s (ties: larger V; NaN wins, as argmax has it).  Membrane
    noise draws from a generator, so a device with membrane_noise_std runs through the general
    path (supports() says which networks qualify); so does a network of more than MAX_ACTIONS
    actions (2^A patterns).  V, u (and Vh) start from the LifNetwork's current state.
    """

    MAX_ACTIONS = 8
    MAX_PATTERNS = 4096  # hidden spike patterns kept (the table starts again when full)

    @classmethod
    def supports(cls, net: "LifNetwork") -> bool:
        """A single noise-free network of at most MAX_ACTIONS actions."""
        return net.batch == 1 and not net.noise_std and net.shape.n_actions <= cls.MAX_ACTIONS

    def __init__(self, net: "LifNetwork"):
        if not self.supports(net):
            raise ValueError(
                f"LifSingle runs one noise-free network of <= {self.MAX_ACTIONS} actions; got "
                f"batch {net.batch}, {net.shape.n_actions} actions, noise {net.noise_std}"
            )
        p, A = net.params, net.shape.n_actions
        self.W_in, self.sim_steps = p.W_in, net.sim_steps
        self.input_scale = net.input_scale.reshape(1, -1)
        self.s = np.zeros((1, net.shape.obs_dim))  # the scaled observation, (1, O) as simulate's
        self.alpha, self.mu = p.alpha[0].tolist(), p.mu[0].tolist()
        self.leak = (1.0 - p.alpha)[0].tolist()  # simulate's leak, the same doubles
        # the lateral current of spike pattern k (neuron a fired <=> bit a of k), by simulate's
        # einsum on simulate's shapes
        self.lateral = []
        for k in range(2**A):
            u = np.array([[float(k >> a & 1) for a in range(A)]])
            self.lateral.append(np.einsum(RECURRENT, p.W_lateral, u)[0].tolist())
        self.neurons = range(A)
        self.V = net.V[0].tolist()
        self.pattern = sum(1 << a for a in range(A) if net.u[0, a] != 0.0)
        self.hidden = p.W_out is not None
        if self.hidden:
            self.W_out, H = p.W_out, net.shape.hidden_neurons
            self.alpha_h, self.mu_h = p.alpha_hidden[0].tolist(), p.mu_hidden[0].tolist()
            self.leak_h = (1.0 - p.alpha_hidden)[0].tolist()
            self.hidden_neurons = range(H)
            self.Vh = net.Vh[0].tolist()
            self.out: dict[tuple, list] = {}  # hidden spike pattern -> W_out · h, simulate's
        self.W_skip = p.W_skip  # (None: no skip path)

    def reset(self) -> None:
        """Membrane potentials and spikes back to zero (the start of an episode)."""
        self.V = [0.0] * len(self.V)
        self.pattern = 0
        if self.hidden:
            self.Vh = [0.0] * len(self.Vh)

    @property
    def u(self) -> list[float]:
        """The spikes of the last simulation step (0.0 / 1.0 per neuron)."""
        return [float(self.pattern >> a & 1) for a in self.neurons]

    def _out(self, fired: tuple) -> list:
        """W_out · h of the hidden spike pattern `fired` (0/1 per hidden neuron)."""
        current = self.out.get(fired)
        if current is None:
            if len(self.out) >= self.MAX_PATTERNS:
                self.out.clear()
            h = np.array([fired], dtype=np.float64)
            current = self.out[fired] = np.einsum(RECURRENT, self.W_out, h)[0].tolist()
        return current

    def act(self, obs) -> int:
        """One environment step on obs (O,): M LIF steps, the readout's action."""
        s = self.s
        s[0] = obs
        np.multiply(s, self.input_scale, out=s)  # s = obs · input_scale
        drive = np.einsum(DRIVE, self.W_in, s)[0].tolist()  # W_in · s, simulate's
        alpha, leak, mu, lateral = self.alpha, self.leak, self.mu, self.lateral
        neurons = self.neurons
        V, pattern = self.V, self.pattern
        counts = [0] * len(V)
        hidden = self.hidden
        if hidden:
            drive_h, Vh, hidden_neurons = drive, self.Vh, self.hidden_neurons
            alpha_h, leak_h, mu_h = self.alpha_h, self.leak_h, self.mu_h
            skip = None if self.W_skip is None else np.einsum(DRIVE, self.W_skip, s)[0].tolist()
        for _ in range(self.sim_steps):
            if hidden:
                fired = [0] * len(Vh)
                for h in hidden_neurons:
                    v = alpha_h[h] * Vh[h] + leak_h[h] * drive_h[h]  # Vh[m]
                    if v >= mu_h[h]:
                        fired[h], v = 1, 0.0
                    Vh[h] = v
                drive = self._out(tuple(fired))  # W_out · h[m]
                if skip is not None:  # + W_skip · s
                    drive = [o + k for o, k in zip(drive, skip)]
            lat, pattern = lateral[pattern], 0
            for a in neurons:
                v = alpha[a] * V[a] + leak[a] * (drive[a] + lat[a])  # V[m] = αV[m-1] + (1-α)J[m]
                if v >= mu[a]:  # a spike, and the reset to 0
                    pattern |= 1 << a
                    counts[a] += 1
                    v = 0.0
                V[a] = v
        self.pattern = pattern
        # readout(): most spikes; ties -> larger V (argmax: the first maximum, NaN first)
        top = max(counts)
        best, best_score = 0, None
        for a in neurons:
            score = V[a] if counts[a] == top else -math.inf
            if score != score:  # NaN: argmax takes the first one
                return a
            if best_score is None or score > best_score:
                best, best_score = a, score
        return best


class LifPool:
    """The networks of many concurrent episodes in one set of arrays, stepped together.

    Slot i holds one episode's network (its parameters and membrane state).  `step(slots,
    obs)` advances only the given slots in one vectorised call, so a plant message with R
    rows costs one call, whatever R; each slot's result equals a LifNetwork of its own.
    """

    def __init__(
        self,
        shape: LifShape,
        capacity: int,
        sim_steps: int = 8,
        input_scale=1.0,
        device: DeviceModel | None = None,
    ):
        if sim_steps < 1 or capacity < 1:
            raise ValueError(f"need sim_steps >= 1 and capacity >= 1, got {sim_steps}, {capacity}")
        Ob = shape.obs_dim
        self.shape, self.capacity, self.sim_steps = shape, int(capacity), int(sim_steps)
        self.input_scale = np.broadcast_to(np.asarray(input_scale, dtype=np.float64), (Ob,)).copy()
        self.device = device or DeviceModel()
        # every slot starts as the network of theta = 0 (alpha 0.5, mu 1, no weights)
        self.params = unpack(shape, np.zeros((capacity, shape.n_params)))
        self.V = np.zeros((capacity, shape.n_actions))
        self.u = np.zeros((capacity, shape.n_actions))
        self.Vh = np.zeros((capacity, shape.hidden_neurons))
        self.noise_rngs: list[np.random.Generator | None] = [None] * capacity

    def load(self, slot: int, theta, noise_seed: int = 0):
        """Program slot `slot` with theta (n_params,) and zero its membrane state."""
        p = unpack(self.shape, theta)
        if not self.device.ideal:
            p = self.device.apply(self.shape, p, episode_seed=noise_seed)
        for name in p.names():
            getattr(self.params, name)[slot] = getattr(p, name)[0]
        self.V[slot] = 0.0
        self.u[slot] = 0.0
        self.Vh[slot] = 0.0
        self.noise_rngs[slot] = (
            np.random.default_rng([self.device.device_seed, int(noise_seed)])
            if self.device.membrane_noise_std
            else None
        )

    def step(self, slots, obs) -> np.ndarray:
        """One environment step for the networks in `slots` (R,) on obs (R, O); actions (R,)."""
        slots = np.asarray(slots, dtype=np.intp)
        s = (
            np.asarray(obs, dtype=np.float64).reshape(slots.size, self.shape.obs_dim)
            * self.input_scale
        )
        rows = (
            slice(int(slots[0]), int(slots[0]) + 1) if slots.size == 1 else slots
        )  # one slot: views, no gather
        sub = self.params.rows(rows)
        noise = None
        if self.device.membrane_noise_std:
            std, rngs = self.device.membrane_noise_std, [self.noise_rngs[i] for i in slots.tolist()]
            noise = lambda shape: std * np.stack([g.standard_normal(shape[1]) for g in rngs])  # noqa: E731
        hidden = self.shape.hidden_neurons
        actions, _, V, u, Vh = simulate(
            sub,
            self.V[rows],
            self.u[rows],
            s,
            self.sim_steps,
            noise,
            self.Vh[rows] if hidden else None,
        )
        self.V[rows], self.u[rows] = V, u
        if hidden:
            self.Vh[rows] = Vh
        return actions


def readout(counts: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Most spikes wins; ties -> larger final membrane potential; then lowest index."""
    top = counts.max(axis=1, keepdims=True)
    tie_score = np.where(counts == top, V, -np.inf)
    return np.argmax(tie_score, axis=1)  # argmax returns the lowest index among equals
