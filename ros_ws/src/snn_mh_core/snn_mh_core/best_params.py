"""best_params.json, the trained network's file: its one owner (reading, checking, the
constrained values, the payload the run folder writes).

Plain Python/numpy, no ROS.  Called by the run folder (writing), evaluation and the evaluator
node, warm start, snn_policy (`params_file`), the robot controller and the NIR export
(reading); each of them checks the file by calling this module, never by itself.

best_params.json (written by snn_mh_core.run_folder) holds everything the network needs:

    env_id     the task it was trained on
    proposal_id, score   which sample it is and its training score
    layout     the LIF layout the policy announced (kind, obs_dim, n_actions, hidden_neurons
               of a network with a hidden layer, blocks; the kind tells a network with the
               skip path, snn_mh_core.lif.SKIP_LAYOUT_KIND, from one without)
    theta      the unconstrained parameter vector, n_params values
    values     the constrained values by block name (optional: a check of theta)
    settings   sim_steps M, input_scale, readout, membrane_state, device (the emulated chip)
    proposal   the leading chain's final proposal (optional: what a warm start inherits)

The file is the truth: a deployed policy takes M, input_scale and the chip from it, whatever
its own parameters say, so the network runs exactly as it was trained and tested.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from snn_mh_core.lif import READOUT, DeviceModel, LifShape, policy_settings, scale_text

FILE_NAME = "best_params.json"
SIM_STEPS_RANGE = (1, 1000)  # as snn_policy's sim_steps parameter
# a layout block's transform: theta (unconstrained) -> the block's constrained values
TRANSFORMS = {"identity": lambda x: x, "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)), "exp": np.exp}


def constrained_values(layout: dict, theta) -> dict:
    """Map theta through the policy's announced layout: block name -> constrained values."""
    theta = np.asarray(theta, dtype=np.float64)
    out = {}
    for block in layout["blocks"]:
        raw = theta[block["offset"] : block["offset"] + block["size"]].reshape(block["shape"])
        out[block["name"]] = TRANSFORMS[block["transform"]](raw).tolist()
    return out


def to_payload(
    env_id: str, proposal_id, score, layout: dict, theta, proposal: dict | None = None
) -> dict:
    """The best_params.json of a trained network (what the run folder writes)."""
    return {
        "env_id": env_id,
        "proposal_id": proposal_id,
        "score": score,
        "layout": layout,
        "theta": [float(x) for x in theta],
        "values": constrained_values(layout, theta),
        "settings": layout.get("settings", {}),
        # the leading chain's final proposal, for a warm start from this run
        "proposal": proposal,
    }


class BestParamsError(ValueError):
    """A best_params.json that cannot be deployed (missing, not JSON, or inconsistent); the
    message is one line naming the file and what is wrong."""


@dataclass(frozen=True)
class DeployedNetwork:
    """A trained network read from best_params.json: shape, theta and the settings to run it."""

    path: str
    env_id: str | None  # the task it was trained on (None: the file does not say)
    proposal_id: int | None
    shape: LifShape
    theta: tuple  # n_params floats, exactly as stored
    sim_steps: int
    input_scale: float | tuple  # one factor for every observation, or one per observation
    device: DeviceModel
    score: float | None = field(default=None, compare=False)  # the training score, if given
    # the source chain's final proposal as the file holds it (unchecked: warm_start reads it)
    proposal: dict | None = field(default=None, compare=False, repr=False)

    @property
    def theta_array(self) -> np.ndarray:
        return np.asarray(self.theta, dtype=np.float64)

    def settings(self) -> dict:
        """The policy settings this network must run with (what a policy announces)."""
        return policy_settings(self.sim_steps, self.input_scale, self.device)

    def same_theta(self, theta) -> bool:
        """theta equals the file's, value for value (float64, no tolerance)."""
        theta = np.asarray(theta, dtype=np.float64)
        return theta.shape == (len(self.theta),) and bool(np.array_equal(theta, self.theta_array))

    def announcement(self) -> dict:
        """What a deployed policy adds to its policy/layout: where the network comes from and
        its theta, so an evaluator (or anyone) can see which network answers."""
        return {
            "params_file": self.path,
            "env_id": self.env_id,
            "proposal_id": self.proposal_id,
            "theta": list(self.theta),
        }

    def describe(self) -> str:
        return (
            f"{self.path}: proposal {self.proposal_id} of {self.env_id or 'an unnamed task'}, "
            f"{self.shape.obs_dim} inputs, "
            + (f"{self.shape.hidden_neurons} hidden, " if self.shape.hidden_neurons else "")
            + ("a skip path, " if self.shape.hidden_skip else "")
            + f"{self.shape.n_actions} actions, "
            f"{self.shape.n_params} parameters, sim_steps={self.sim_steps}, "
            f"input_scale={scale_text(self.input_scale)}"
            + ("" if self.device.ideal else f", device {self.device.as_dict()}")
        )


def in_run(run_folder) -> str:
    """The best_params.json of a finished run folder; BestParamsError (one line) if the folder
    or the file is missing."""
    run = str(run_folder)
    if not os.path.isdir(run):
        raise BestParamsError(f"{run}: no such run folder")
    path = os.path.join(run, FILE_NAME)
    if not os.path.isfile(path):
        raise BestParamsError(f"{run}: the folder has no {FILE_NAME} (not a finished run)")
    return path


def resolve(path) -> str:
    """`path` itself, or the best_params.json in it if it is a (run) folder."""
    path = str(path)
    return os.path.join(path, FILE_NAME) if os.path.isdir(path) else path


def load_best_params(path) -> DeployedNetwork:
    """Read and check a best_params.json; BestParamsError (one line) if it cannot be run."""
    path = str(path)
    try:
        with open(path) as fh:
            text = fh.read()
    except OSError as exc:
        raise BestParamsError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        payload = json.loads(text)
    except ValueError as exc:
        raise BestParamsError(f"{path} is not JSON: {exc}") from exc
    return from_payload(payload, path)


def from_payload(payload, path: str = FILE_NAME) -> DeployedNetwork:
    """The DeployedNetwork of a decoded best_params.json (or of a deployed policy's layout)."""

    def bad(why):
        return BestParamsError(f"{path}: {why}")

    if not isinstance(payload, dict):
        raise bad("not a JSON object")
    layout = payload.get("layout")
    if not isinstance(layout, dict):
        raise bad("no 'layout' object")
    try:
        shape = LifShape.of_layout(layout)
    except ValueError as exc:
        raise bad(str(exc)) from exc
    expected = shape.layout()
    for key in ("n_neurons", "n_params", "blocks"):
        if layout.get(key) != expected[key]:
            raise bad(
                f"layout {key} is not that of the LIF network with {shape.obs_dim} inputs, "
                f"{shape.hidden_neurons} hidden neurons"
                + (", the skip path" if shape.hidden_skip else "")
                + f" and {shape.n_actions} actions (got "
                f"{layout.get(key)!r}, expected {expected[key]!r})"
            )
    theta = payload.get("theta")
    if not isinstance(theta, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in theta
    ):
        raise bad("'theta' must be a list of numbers")
    if len(theta) != shape.n_params:
        raise bad(f"theta has {len(theta)} values, the layout needs {shape.n_params}")
    if not all(math.isfinite(x) for x in theta):
        raise bad("theta contains NaN/inf")
    theta = tuple(float(x) for x in theta)
    values = payload.get("values")
    if values is not None:  # written from theta by the run folder: a half-edited file is refused
        derived = constrained_values(expected, theta)
        if not isinstance(values, dict) or set(values) != set(derived):
            raise bad(f"'values' must name the blocks {sorted(derived)}")
        for name, v in derived.items():
            try:
                same = np.allclose(np.asarray(values[name], float), v, rtol=1e-12, atol=0.0)
            except (TypeError, ValueError):
                same = False
            if not same:
                raise bad(f"values.{name} does not follow from theta (an edited file?)")
    settings = payload.get("settings", layout.get("settings"))
    if not isinstance(settings, dict):
        raise bad("no 'settings' object (sim_steps, input_scale, ...)")
    sim_steps, input_scale = settings.get("sim_steps"), settings.get("input_scale")
    lo, hi = SIM_STEPS_RANGE
    if isinstance(sim_steps, bool) or not isinstance(sim_steps, int) or not lo <= sim_steps <= hi:
        raise bad(f"settings.sim_steps must be an integer in [{lo}, {hi}], got {sim_steps!r}")
    scales = input_scale if isinstance(input_scale, list) else [input_scale]
    if (
        not scales
        or (isinstance(input_scale, list) and len(scales) != shape.obs_dim)
        or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v < math.inf
            for v in scales
        )
    ):
        raise bad(
            "settings.input_scale must be a number > 0 and finite, or a list of one such "
            f"number per observation ({shape.obs_dim}), got {input_scale!r}"
        )
    readout = settings.get("readout", READOUT)
    if readout != READOUT:
        raise bad(f"settings.readout {readout!r} is not this policy's ({READOUT!r})")
    device = settings.get("device", {})  # no entry: written before chips were emulated (ideal)
    if not isinstance(device, dict):
        raise bad("settings.device must be an object")
    try:
        chip = DeviceModel(**device)
    except (TypeError, ValueError) as exc:
        raise bad(f"settings.device: {exc}") from exc
    env_id = payload.get("env_id")
    proposal_id = payload.get("proposal_id")
    score = payload.get("score")
    return DeployedNetwork(
        path=path,
        env_id=str(env_id) if env_id is not None else None,
        proposal_id=proposal_id if isinstance(proposal_id, int) else None,
        shape=shape,
        theta=theta,
        sim_steps=sim_steps,
        input_scale=float(input_scale)
        if not isinstance(input_scale, list)
        else tuple(float(v) for v in input_scale),
        device=chip,
        score=None if isinstance(score, bool) or not isinstance(score, (int, float)) else score,
        proposal=payload.get("proposal"),
    )


def check_against(net: DeployedNetwork, plant: dict) -> str | None:
    """Why `net` cannot control the plant that announced `plant` (a plant/info dict), or None.
    The observation and action sizes must be the network's, and the task its training task
    when both name one."""
    name = plant.get("plant", "?")
    env = plant.get("env_id")
    sizes = (plant.get("obs_dim"), plant.get("n_actions"))
    if sizes != (net.shape.obs_dim, net.shape.n_actions):
        return (
            f"{net.path} holds a network for {net.env_id or 'an unnamed task'} "
            f"({net.shape.obs_dim} observations, {net.shape.n_actions} actions), but plant "
            f"{name} runs {env} ({sizes[0]} observations, {sizes[1]} actions)"
        )
    if net.env_id and env and net.env_id != env:
        return f"{net.path} was trained on {net.env_id}, but plant {name} runs {env}"
    return None


def check_shape(net: DeployedNetwork, layout: dict) -> str | None:
    """Why `net`'s theta does not fit the parameters of the policy that announced `layout`
    (kind, sizes, blocks), or None; the settings may differ (a warm start may train on another
    chip than its source's)."""
    expected = net.shape.layout()
    for key in ("kind", "obs_dim", "n_actions", "hidden_neurons", "n_params", "blocks"):
        if layout.get(key) != expected.get(key):
            return (
                f"the policy announces a layout with {key}={layout.get(key)!r}; "
                f"{net.path} needs {expected.get(key)!r}"
            )
    return None


def check_layout(net: DeployedNetwork, layout: dict) -> str | None:
    """Why the policy that announced `layout` does not run `net` as the file says, or None:
    same layout, same settings (its capacity max_episodes aside) and, if it announces a
    deployed network, the same theta."""
    problem = check_shape(net, layout)
    if problem:
        return problem
    settings = {k: v for k, v in layout.get("settings", {}).items() if k != "max_episodes"}
    if settings != net.settings():
        return (
            f"the policy runs with settings {settings}, {net.path} with {net.settings()} "
            f"(start snn_policy with params_file:={net.path})"
        )
    deployed = layout.get("deployed")
    if isinstance(deployed, dict) and not net.same_theta(deployed.get("theta", [])):
        return (
            f"the policy deploys another network ({deployed.get('params_file')}, proposal "
            f"{deployed.get('proposal_id')}) than {net.path} (proposal {net.proposal_id})"
        )
    return None


def from_layout(layout: dict) -> DeployedNetwork:
    """The network a deployed policy announces in its policy/layout (`deployed`, see
    DeployedNetwork.announcement); BestParamsError if it announces none."""
    deployed = layout.get("deployed")
    if not isinstance(deployed, dict):
        raise BestParamsError(
            "no params_file given and the policy deploys no network (start snn_policy with "
            "params_file:=<run>/best_params.json, or give the evaluator params_file)"
        )
    payload = {
        "layout": layout,
        "theta": deployed.get("theta"),
        "settings": layout.get("settings"),
        "env_id": deployed.get("env_id"),
        "proposal_id": deployed.get("proposal_id"),
    }
    return from_payload(payload, str(deployed.get("params_file") or "the policy's network"))
