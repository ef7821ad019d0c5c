"""The core of snn_controller_node: robot state in, effort command out, no ROS.

Plain numpy (and `nir` for a policy.nir file); the node only moves messages in and out, the
tests drive this module directly (and replay recorded bags through it).

One control step, for every state message (sensor_msgs/JointState or a state array):

    obs     = the observation the network was trained on, entry i from joint joints[i]'s
              field fields[i] (position or velocity); a velocity the joint does not report
              (no velocity array, or NaN for that joint), or every velocity with
              differentiate, is the finite difference of its positions:
                  v[k] = (p[k] - p[k-1]) / (t[k] - t[k-1])      (header stamps; 0 at start)
    limits  obs_low <= obs <= obs_high, entry by entry; outside: the safe command (an e-stop)
    action  a = the LIF network's readout on obs (membrane state carried over, as in training)
    command = commands[a]                                          (e.g. [-10.0] or [10.0] N)

Membrane state: the network's V and spikes carry over from one state to the next, as they
do over the steps of a training episode.  They are reset (and the finite differences start
again) when the robot comes back inside the limits after an e-stop -- it was re-homed: a new
"episode" -- and after a watchdog event (no state for state_timeout_s).

A message that cannot be used raises StateRejected with the contract's drop reason
(snn_mh_contract.contract.DROP_REASONS), in this order: bad_layout (bytes that are no such
message; the node checks that), wrong_size, bad_field, non_finite, stale_state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snn_mh_core.best_params import BestParamsError, load_best_params, resolve
from snn_mh_core.lif import LifNetwork, LifSingle

FIELDS = ("position", "velocity")


class StateRejected(ValueError):
    """A state message the controller cannot use; `reason` is a contract drop reason."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class NetworkError(ValueError):
    """A network file that cannot be run (one line naming the file and what is wrong)."""


# -- the network ------------------------------------------------------------------------------
class Network:
    """One trained network, stepped once per state: `act(obs)` -> action, `reset()`.

    From best_params.json it is snn_mh_core.lif.LifNetwork with the file's settings (what
    snn_policy runs); from policy.nir it is snn_mh_core.nir_sim.NirPolicy on the graph alone.
    Both give the same action on the same observations (tests/integration/test_controller.py).
    """

    def __init__(self, path: str, kind: str, engine, obs_dim: int, n_actions: int, about: str):
        self.path, self.kind, self.engine = path, kind, engine
        self.obs_dim, self.n_actions, self.about = obs_dim, n_actions, about
        # best_params.json: LifSingle, bit for bit LifNetwork.step and cheaper, when it can
        # (no membrane noise, at most LifSingle.MAX_ACTIONS actions); else the engine itself
        self.single = (
            LifSingle(engine) if kind == "best_params" and LifSingle.supports(engine) else None
        )

    def reset(self) -> None:
        """Membrane potentials and spikes back to zero (the start of an episode)."""
        if self.single is not None:
            self.single.reset()
        else:
            self.engine.reset()

    def act(self, obs) -> int:
        """One environment step: hold obs (O,) for sim_steps simulation steps, read out."""
        if self.single is not None:
            return self.single.act(obs)
        obs = np.asarray(obs, dtype=np.float64)[None]
        actions, _counts = self.engine.act(obs) if self.kind == "nir" else self.engine.step(obs)
        return int(actions[0])

    def describe(self) -> str:
        return f"{self.path} ({self.kind}): {self.about}"


def load_network(path: str) -> Network:
    """The network of a run folder (its best_params.json), a best_params.json or a policy.nir
    (by suffix); NetworkError with one line if it cannot be run."""
    target = Path(resolve(path))
    if target.suffix == ".nir":
        return _load_nir(str(target))
    try:
        net = load_best_params(target)
    except BestParamsError as exc:
        raise NetworkError(str(exc)) from None
    engine = LifNetwork(net.shape, net.theta_array, net.sim_steps, net.input_scale, net.device)
    return Network(
        str(target), "best_params", engine, net.shape.obs_dim, net.shape.n_actions, net.describe()
    )


def _load_nir(path: str) -> Network:
    import nir

    from snn_mh_core.nir_sim import NirError, NirPolicy

    if not Path(path).is_file():
        raise NetworkError(f"cannot read {path}: no such file (make export RUN=<run> writes it)")
    try:
        graph = nir.read(path)
    except Exception as exc:  # h5py raises OSError, KeyError, ... on a file that is not NIR
        raise NetworkError(f"{path} is not a NIR graph: {exc}") from None
    try:
        policy = NirPolicy(graph)
    except (NirError, ValueError, TypeError) as exc:
        raise NetworkError(f"{path}: {exc}") from None
    obs_dim = policy.sim.units[policy.input].size
    n_actions = policy.sim.units[policy.output].size
    source = (graph.metadata or {}).get("source", {})
    env_id = source.get("env_id") if isinstance(source, dict) else None
    env_id = env_id.decode() if isinstance(env_id, bytes) else env_id
    about = (
        f"NIR graph of {env_id or 'an unnamed task'}, {obs_dim} inputs, {n_actions} actions, "
        f"sim_steps={policy.sim_steps}, dt {policy.sim.dt:g} s"
    )
    return Network(path, "nir", policy, obs_dim, n_actions, about)


# -- observations -----------------------------------------------------------------------------
class JointStateReader:
    """The observation vector of a JointState: entry i is joints[i]'s fields[i].

    `read(names, positions, velocities, stamp_s)` checks the message (StateRejected) and
    returns obs (O,), a list of floats.  Velocities a joint does not report (an empty velocity
    array, or NaN for that joint; every one with `differentiate`) are finite differences of its
    positions between two accepted messages, over their header stamps; 0 on the first message
    after start or reset().
    """

    def __init__(self, joints, fields, differentiate: bool = False):
        joints, fields = tuple(joints), tuple(fields)
        if not joints or len(joints) != len(fields):
            raise ValueError(
                f"joints and fields name one joint and one field per observation entry; got "
                f"{len(joints)} joints and {len(fields)} fields"
            )
        bad = sorted(set(fields) - set(FIELDS))
        if bad:
            raise ValueError(f"fields must be {' or '.join(FIELDS)}, got {bad}")
        self.joints, self.fields, self.differentiate = joints, fields, bool(differentiate)
        self.used = tuple(dict.fromkeys(joints))  # each joint once, in first-use order
        self.entry_joint = [self.used.index(j) for j in joints]
        self.is_velocity = [f == "velocity" for f in fields]
        self.last_names, self.rows = None, []  # the last message's names and their used rows
        self.reset()

    @property
    def obs_dim(self) -> int:
        return len(self.joints)

    def reset(self) -> None:
        """Forget the previous positions: the next velocity estimates start from 0."""
        self.last_positions: list[float] | None = None
        self.last_stamp: float | None = None

    def read(self, names, positions, velocities, stamp_s: float) -> list[float]:
        """The observation (O,) as a list of floats, or StateRejected (nothing changes then).

        Plain Python floats, no numpy: a state is a handful of values, and the node reads one
        per control period (the arithmetic is numpy's elementwise one, the same doubles)."""
        n = len(names)
        if len(positions) != n or (len(velocities) and len(velocities) != n):
            raise StateRejected(
                "wrong_size",
                f"JointState with {n} names, {len(positions)} positions and {len(velocities)} "
                f"velocities (each must be one per name, velocities may be empty)",
            )
        names = tuple(names)
        if names != self.last_names:  # a driver sends the same joints in the same order
            self.rows, self.last_names = self._rows(names), names
        rows = self.rows
        p = [float(positions[i]) for i in rows]
        if not all(map(math.isfinite, p)):
            raise StateRejected("non_finite", f"JointState positions of {self.used}: {p}")
        last_stamp = self.last_stamp
        if not math.isfinite(stamp_s) or (last_stamp is not None and stamp_s <= last_stamp):
            raise StateRejected(
                "stale_state", f"JointState stamped {stamp_s:.6f} s, the last one {last_stamp}"
            )
        if self.last_positions is None:  # the first message: no estimate yet
            estimated = [0.0] * len(rows)
        else:  # v = (p[k] - p[k-1]) / (t[k] - t[k-1])
            dt = stamp_s - last_stamp
            estimated = [(x - x0) / dt for x, x0 in zip(p, self.last_positions)]
        if len(velocities) and not self.differentiate:  # NaN / ±inf: not reported
            reported = [float(velocities[i]) for i in rows]
            v = [r if math.isfinite(r) else e for r, e in zip(reported, estimated)]
        else:
            v = estimated
        self.last_positions, self.last_stamp = p, stamp_s
        return [v[j] if vel else p[j] for j, vel in zip(self.entry_joint, self.is_velocity)]

    def _rows(self, names: tuple) -> list[int]:
        """The row of every used joint in a message naming `names`; StateRejected (bad_field)
        for a joint named twice or missing."""
        index = {}
        for i, name in enumerate(names):
            if index.setdefault(name, i) != i:
                raise StateRejected("bad_field", f"JointState names joint {name!r} twice")
        missing = [j for j in self.used if j not in index]
        if missing:
            raise StateRejected(
                "bad_field", f"JointState lacks joint(s) {missing} (it has {list(names)})"
            )
        return [index[j] for j in self.used]


def read_array(values, obs_dim: int) -> np.ndarray:
    """The observation of a std_msgs/Float64MultiArray state: its data, obs_dim values."""
    obs = np.asarray(values, dtype=np.float64)
    if obs.shape != (obs_dim,):
        raise StateRejected(
            "wrong_size", f"state array of {obs.size} values, the network takes {obs_dim}"
        )
    if not np.isfinite(obs).all():
        raise StateRejected("non_finite", f"state array {obs.tolist()}")
    return obs


# -- the control law --------------------------------------------------------------------------
@dataclass
class Decision:
    """What one state gave: the command to publish and why."""

    command: np.ndarray  # (command_size,)
    action: int | None  # the network's action; None for the safe command
    estop: str = ""  # "entered": this state left the limits; "inside": came back (reset)


class Controller:
    """State -> command: limits, the network, the action -> command table.

    commands (A, C): the command of each action; safe (C,): sent outside the limits and by the
    watchdog; low, high (O,) or None: the observation limits.
    """

    def __init__(self, network: Network, commands, safe, low=None, high=None):
        self.network = network
        self.commands = np.asarray(commands, dtype=np.float64)
        self.command_rows = list(self.commands)  # row a: the command of action a (no indexing)
        self.safe = np.asarray(safe, dtype=np.float64)
        if self.commands.ndim != 2 or self.commands.shape[0] != network.n_actions:
            raise ValueError(
                f"the network has {network.n_actions} actions; the command table has "
                f"{self.commands.shape[0] if self.commands.ndim == 2 else '?'} rows"
            )
        if self.safe.shape != self.commands.shape[1:]:
            raise ValueError(
                f"safe_command has {self.safe.size} values, a command {self.commands.shape[1]}"
            )
        self.low = None if low is None else np.asarray(low, dtype=np.float64)
        self.high = None if high is None else np.asarray(high, dtype=np.float64)
        for name, lim in (("obs_low", self.low), ("obs_high", self.high)):
            if lim is not None and lim.shape != (network.obs_dim,):
                raise ValueError(
                    f"{name} has {lim.size} values, the network takes {network.obs_dim}"
                )
        self.outside = False  # the last state was outside the limits (an e-stop is on)
        # the limits as floats (±inf: none), for a check per state without numpy
        n = network.obs_dim
        self.bounds = list(
            zip(
                [-math.inf] * n if self.low is None else self.low.tolist(),
                [math.inf] * n if self.high is None else self.high.tolist(),
            )
        )

    def limits_problem(self, obs) -> str:
        """'' if obs is inside the limits, else which entries are outside."""
        bad = [i for i, (v, (lo, hi)) in enumerate(zip(obs, self.bounds)) if v < lo or v > hi]
        return ", ".join(f"obs[{i}] = {obs[i]:.4g}" for i in bad)

    def inside(self, obs) -> bool:
        """obs (O,) within the limits (NaN is: only the reader's non_finite refuses it)."""
        for v, (lo, hi) in zip(obs, self.bounds):
            if v < lo or v > hi:
                return False
        return True

    def step(self, obs) -> Decision:
        """The decision on obs (O,): a list of floats (JointStateReader) or an array."""
        if not self.inside(obs):
            entered, self.outside = not self.outside, True
            return Decision(self.safe, None, "entered" if entered else "")
        back = self.outside
        if back:  # re-homed: a new start for the network
            self.outside = False
            self.network.reset()
        action = self.network.act(obs)
        return Decision(self.command_rows[action], action, "inside" if back else "")

    def restart(self) -> None:
        """After a watchdog event: the network starts again from rest."""
        self.network.reset()
        self.outside = False


def replay(network: Network, reader: JointStateReader, controller: Controller, states):
    """Commands for recorded JointStates [(names, positions, velocities, stamp_s)], in order:
    what the node publishes for them (rejected states give none)."""
    out = []
    for names, positions, velocities, stamp in states:
        try:
            obs = reader.read(names, positions, velocities, stamp)
        except StateRejected:
            continue
        out.append(controller.step(obs).command.tolist())
    return out


# -- latency ------------------------------------------------------------------------------------
class LatencyHistogram:
    """Percentiles of a run's latencies in bounded memory: 1 µs bins up to `max_s`, one
    overflow bin above (a percentile that falls there is reported as the largest value).

    Plain lists, a fine level (1 µs) and a coarse one (BLOCK µs, the sums of the fine bins):
    `add` is a few list operations per state, and a percentile walks the coarse bins to its
    block, then that block's fine bins (a publish of /diagnostics, every second, would
    otherwise hold up the next state for a cumulative sum over every bin)."""

    BLOCK = 1000  # fine bins per coarse bin

    def __init__(self, max_s: float = 0.1):
        size = int(round(max_s * 1e6)) + 1
        self.bins = [0] * size
        self.blocks = [0] * (size // self.BLOCK + 1)
        self.last = size - 1  # the overflow bin
        self.n, self.max_us = 0, 0.0

    def add(self, seconds: float) -> None:
        us = seconds * 1e6
        if us < 0.0:
            us = 0.0
        k = int(us) if us < self.last else self.last
        self.bins[k] += 1
        self.blocks[k // self.BLOCK] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us

    def percentile_us(self, q: float) -> float | None:
        """The q-th percentile (0..100) in µs (upper edge of its bin); None without samples."""
        if not self.n:
            return None
        rank, seen = math.ceil(q / 100.0 * self.n), 0  # the rank-th smallest sample
        for b, count in enumerate(self.blocks):
            if seen + count >= rank:
                break
            seen += count
        k = b * self.BLOCK
        for k in range(b * self.BLOCK, min((b + 1) * self.BLOCK, len(self.bins))):
            seen += self.bins[k]
            if seen >= rank:
                break
        return self.max_us if k >= self.last else min(float(k + 1), self.max_us)

    def summary(self) -> dict:
        return {
            "n": self.n,
            "p50_us": self.percentile_us(50),
            "p99_us": self.percentile_us(99),
            "max_us": self.max_us if self.n else None,
        }
