"""Deploying a trained controller: read best_params.json, check it against a plant, and
summarise an evaluation into evaluation.json and a histogram.

Plain Python/numpy (matplotlib for the plot), no ROS.  Used by snn_policy (`params_file`),
the evaluator node (mh_sampler's `evaluator_node`) and tools/evaluate_graph.py.

best_params.json (written by run_folder.best_params) holds everything the network needs:

    layout     the LIF layout the policy announced (kind, obs_dim, n_actions, blocks)
    theta      the unconstrained parameter vector, n_params values
    settings   sim_steps M, input_scale, readout, membrane_state, device (the emulated chip)
    env_id     the task it was trained on
    values     the constrained values by block name (optional: a check of theta)

The file is the truth: a deployed policy takes M, input_scale and the chip from it, whatever
its own parameters say, so the network runs exactly as it was trained and tested.

Evaluation figures (per episode i with return R_i, n episodes):

    mean = (1/n) Σ R_i,   std = sqrt((1/n) Σ (R_i - mean)²)   (population std, as summary.json)
    failures = #{i : R_i < reward_threshold}   (the env's own bar applied to each episode)
    falls    = #{i : terminated_i}             (CartPole / the rig: the pole fell or the cart
                                                left the track; not a step-limit truncation)
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from snn_mh_core.lif import LAYOUT_KIND, READOUT, DeviceModel, LifShape, policy_settings, scale_text
from snn_mh_core.run_folder import constrained_values, test_interval
from snn_mh_core.seeds import SEED_RULES, STREAM_SIZE, TEST_SEED_BASE

EVALUATION_JSON = "evaluation.json"
EVALUATION_PNG = "evaluation.png"
SIM_STEPS_RANGE = (1, 1000)  # as snn_policy's sim_steps parameter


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
            f"{self.shape.obs_dim} inputs, {self.shape.n_actions} actions, "
            f"{self.shape.n_params} parameters, sim_steps={self.sim_steps}, "
            f"input_scale={scale_text(self.input_scale)}"
            + ("" if self.device.ideal else f", device {self.device.as_dict()}")
        )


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


def from_payload(payload, path: str = "best_params.json") -> DeployedNetwork:
    """The DeployedNetwork of a decoded best_params.json (or of a deployed policy's layout)."""

    def bad(why):
        return BestParamsError(f"{path}: {why}")

    if not isinstance(payload, dict):
        raise bad("not a JSON object")
    layout = payload.get("layout")
    if not isinstance(layout, dict):
        raise bad("no 'layout' object")
    if layout.get("kind") != LAYOUT_KIND:
        raise bad(f"layout kind {layout.get('kind')!r} is not {LAYOUT_KIND!r}")
    obs_dim, n_actions = layout.get("obs_dim"), layout.get("n_actions")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (obs_dim, n_actions)):
        raise bad(f"layout obs_dim/n_actions must be integers, got {obs_dim!r}, {n_actions!r}")
    try:
        shape = LifShape(obs_dim, n_actions)
    except ValueError as exc:
        raise bad(str(exc)) from exc
    expected = shape.layout()
    for key in ("n_neurons", "n_params", "blocks"):
        if layout.get(key) != expected[key]:
            raise bad(
                f"layout {key} is not that of the LIF network with {obs_dim} inputs and "
                f"{n_actions} actions (got {layout.get(key)!r}, expected {expected[key]!r})"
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
    for key in ("kind", "obs_dim", "n_actions", "n_params", "blocks"):
        if layout.get(key) != expected[key]:
            return (
                f"the policy announces a layout with {key}={layout.get(key)!r}; "
                f"{net.path} needs {expected[key]!r}"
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


# -- evaluation ---------------------------------------------------------------------------------
def evaluation_seed(i: int) -> int:
    """Env seed of evaluation episode i (from 0): the run's test stream, 4.1e9 + i (wrapping
    after 10^8 episodes), the seeds of its final test -- on a seeded plant an evaluation of
    test_episodes episodes repeats that test exactly."""
    return TEST_SEED_BASE + i % STREAM_SIZE


@dataclass(frozen=True)
class EvaluatedEpisode:
    """One scored episode of an evaluation (from a completed mh/episode_result)."""

    episode_id: int
    seed: int
    episode_return: float
    steps: int
    terminated: bool
    truncated: bool
    deadline_misses: int = 0
    seeded: bool = True


def evaluation_report(
    net: DeployedNetwork,
    plant: dict,
    episodes: list[EvaluatedEpisode],
    wall_time_s: float,
    counters: dict | None = None,
    continuous: dict | None = None,
) -> dict:
    """evaluation.json.  `continuous` (the episodes=0 mode, stopped by a signal) adds the
    uptime: {"unfinished_steps": steps of the episode running at the stop, "stopped_by": ...}.
    Plant time is steps x the plant's control_period_s (None if it announced none)."""
    episodes = sorted(episodes, key=lambda e: e.episode_id)  # arrival order never matters
    returns = np.array([e.episode_return for e in episodes], dtype=np.float64)
    steps = np.array([e.steps for e in episodes], dtype=np.int64)
    n = int(returns.size)
    threshold = plant.get("reward_threshold")
    period = plant.get("control_period_s")
    misses = int(sum(e.deadline_misses for e in episodes))
    total_steps = int(steps.sum())

    def stat(f):
        return float(f(returns)) if n else None

    report = {
        "params_file": net.path,
        "proposal_id": net.proposal_id,
        "trained_on": net.env_id,
        "env_id": plant.get("env_id"),
        "plant": plant.get("plant"),
        "mode": "continuous" if continuous is not None else "episodes",
        "episodes": n,
        "mean": stat(np.mean),
        "std": stat(np.std),
        "min": stat(np.min),
        "max": stat(np.max),
        "mean_interval": test_interval(returns, plant.get("return_bounds")),
        "returns": returns.tolist(),  # in episode order: episode i ran on seed 4.1e9 + i
        "reward_threshold": threshold,
        "failures": None if threshold is None else int(np.sum(returns < threshold)),
        "failure_rule": (
            None if threshold is None else f"episode return < reward_threshold ({threshold:g})"
        ),
        "solved": None if threshold is None or not n else bool(returns.mean() >= threshold),
        "terminated": int(sum(e.terminated for e in episodes)),
        "truncated": int(sum(e.truncated for e in episodes)),
        "deadline_misses": misses,
        "deadline_miss_rate": misses / total_steps if total_steps else 0.0,
        "steps": total_steps,
        "plant_time_s": total_steps * period if period else None,
        "seeds": {
            "first": min((e.seed for e in episodes), default=None),
            "last": max((e.seed for e in episodes), default=None),
            "rule": SEED_RULES["test"].replace("test_episodes", "episodes"),
            "seeded": all(e.seeded for e in episodes),  # False on a rig: seeds only label
        },
        "wall_time_s": wall_time_s,
        "policy_settings": net.settings(),
        "plant_info": plant,
        "counters": counters or {},
    }
    if continuous is not None:
        unfinished = int(continuous.get("unfinished_steps", 0))
        up_steps = total_steps + unfinished
        report.update(
            {
                "falls": report["terminated"],
                "mean_steps": float(steps.mean()) if n else None,
                "longest_steps": int(max(steps.max() if n else 0, unfinished)),
                "unfinished_steps": unfinished,
                "uptime": {
                    "plant_s": up_steps * period if period else None,
                    "wall_s": wall_time_s,
                    "steps": up_steps,
                },
                "stopped_by": continuous.get("stopped_by", "signal"),
            }
        )
    return report


def summary_line(report: dict) -> str:
    """The evaluation in one console line."""
    where = f"{report['env_id']} on {report['plant']}"
    if report["mode"] == "continuous":
        up = report["uptime"]
        plant_s = f"{up['plant_s']:.1f} s of plant time, " if up["plant_s"] is not None else ""
        return (
            f"{where}: up {plant_s}{up['wall_s']:.1f} s wall, {up['steps']} steps; "
            f"{report['episodes']} episodes ended, {report['falls']} falls, mean "
            f"{report['mean_steps'] or 0:.1f} steps; {report['deadline_misses']} deadline misses"
        )
    if not report["episodes"]:
        return f"{where}: no episodes"
    failures = "" if report["failures"] is None else f", {report['failures']} failures"
    return (
        f"{where}: {report['episodes']} episodes, mean {report['mean']:.1f} ± "
        f"{report['std']:.1f} (min {report['min']:.1f}){failures}, "
        f"{report['deadline_misses']} deadline misses"
    )


def write_evaluation(out_dir, report: dict, episodes: list[EvaluatedEpisode]) -> tuple[str, str]:
    """Write out_dir/evaluation.json and out_dir/evaluation.png (histogram of the returns);
    returns both paths.  OSError if the folder cannot be written."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, EVALUATION_JSON)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(report, fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)
    png = os.path.join(out_dir, EVALUATION_PNG)
    plot_histogram(png, [e.episode_return for e in episodes], report)
    return path, png


def plot_histogram(path, returns, report: dict) -> None:
    """Histogram of the episode returns, with their mean and the reward threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    values = np.asarray(returns, dtype=np.float64)
    if values.size:
        lo, hi = float(values.min()), float(values.max())
        bins = np.linspace(lo - 0.5, hi + 0.5, min(25, max(2, int(hi - lo) + 2)))
        ax.hist(values, bins=bins, color="tab:blue", alpha=0.8, label="episodes")
        ax.axvline(values.mean(), color="tab:orange", lw=2, label=f"mean {values.mean():.1f}")
    if report.get("reward_threshold") is not None:
        ax.axvline(
            report["reward_threshold"],
            color="tab:green",
            ls="--",
            label=f"threshold {report['reward_threshold']:g}",
        )
    ax.set_xlabel("episode return")
    ax.set_ylabel("episodes")
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_title(
        f"{report['env_id']} on {report['plant']}: {values.size} episodes "
        f"(proposal {report['proposal_id']})"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
