#!/usr/bin/env python3
"""From simulator to rig (issue #21): do controllers trained in simulation hold on a rig?

For N seeds (0..N-1), one row per training recipe, all in-process (the same cores as the
graph; the training config is TrainConfig's defaults of the code this runs with):

  gym         trained on Gymnasium's CartPole-v1;
  randomized  trained on CartPole-v1 randomised per episode (snn_mh_core.randomization,
              profile `rig` unless --randomize says otherwise);
  rig         trained on the default rig (its model in lockstep) from the prior;
  warm        trained on the default rig, every chain starting at the same seed's
              `randomized` controller (a warm start, as make train INIT= does): what the rig
              time to a rig-validated controller is once simulation has done its part;
  hold        trained to hold (issue #33): randomised per episode from starts across the
              recoverable region (profile HOLD_RANDOMIZE), budget HOLD_EPISODES;
  hold_warm   on the default rig, warm-started from the same seed's `hold` controller;

each seed's returned controller evaluated on
  * the gym test: plain CartPole-v1 on the 100 test seeds (snn_mh_core.seeds.seeds_for_test);
  * the default rig: the rig emulator's model in lockstep (rig_emulator.lockstep, RigConfig());
  * a second rig (RIG_2 below): heavier and longer pole, heavier cart, twice the sensor noise,
    a 10 ms actuation delay and a 10 % weaker motor;
  * a hold (issue #33): 10 episodes of 10 minutes (30,000 steps) on both rigs, and 3 on each
    of 24 rigs drawn from the profile's ranges (randomization.profile_rigs), max_episode_steps
    lifted: the falls, the time to each and the MTBF (snn_mh_core.hold);
plus the issue's hand-written linear rule run as this network's θ (REFERENCE_RULE, rule_theta)
on the same episodes: the figures of a controller nobody trained; the plant cost of the
training (episodes, steps, plant time = steps x 0.02 s) and a chip
row (tools/mismatch_experiment.py: one-chip against per-episode-chip training, tested on chips
neither saw).  Writes <out>/rig.md (generated), <out>/rig.json and <out>/img/rig_study.png.

    make rig-study                      (tools/rig_study.py --out docs, niced)
    .venv/bin/python tools/rig_study.py --out runs/rig [--seeds 10] [--first-seed 0] [--jobs 2]
        [--randomize rig] [--episodes N] [--rig-episodes 50] [--hold-episodes 10] [--hold-s 600]
        [--fleet-episodes 3] [--fleet-draws 15]
        [--chip-seeds 0,1,2] [--recipes gym randomized]
        [--hold-randomize rig_hold] [--sampler-param NAME:=VALUE ...]

--hold-randomize and --sampler-param (the names and values of `make train SAMPLER_PARAMS=`,
for every recipe's training but not the chip row's, tools/mismatch_experiment.py's own) measure
a lever on tuning seeds: docs/randomization.md has the command.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import mismatch_experiment  # noqa: E402

from rig_emulator.cartpole_rig import RigConfig  # noqa: E402
from rig_emulator.lockstep import (  # noqa: E402
    DEFAULT_COMMAND_LATENCY_S,
    RigLockstepBatch,
    profile_rig_config,
)
from snn_mh_core.chains import ChainSet  # noqa: E402
from snn_mh_core.config import TrainConfig, flat_defaults  # noqa: E402
from snn_mh_core.episode_runner import CartPoleBatch  # noqa: E402
from snn_mh_core.evaluator import BatchEvaluator  # noqa: E402
from snn_mh_core.hold import duration, episode_ends, hold_figure, hold_steps_of  # noqa: E402
from snn_mh_core.inprocess import param_value  # noqa: E402
from snn_mh_core.lif import DeviceModel, LifShape, pack, sigmoid  # noqa: E402
from snn_mh_core.mh import BlockScales  # noqa: E402
from snn_mh_core.randomization import (  # noqa: E402
    RandomizedCartPoleBatch,
    parse_randomize,
    profile_rigs,
)
from snn_mh_core.seeds import seeds_for_test  # noqa: E402
from snn_mh_core.task_defaults import input_scale_for  # noqa: E402
from snn_mh_core.warm_start import WarmStart  # noqa: E402

ENV_ID = "CartPole-v1"
PERIOD_S = 0.02  # CartPole-v1's τ and the rig's control period
THRESHOLD = 475.0
BATCH = 100  # episode slots in-process (results do not depend on it)

# The second rig: "differs moderately" (issue #21), set through the rig's own settings.
RIG_2 = RigConfig(
    cart_mass_kg=1.2,  # +20 %
    pole_mass_kg=0.12,  # +20 %
    pole_half_length_m=0.6,  # +20 %
    position_noise_std_m=2 * RigConfig.position_noise_std_m,
    angle_noise_std_rad=2 * RigConfig.angle_noise_std_rad,
    actuation_delay_s=0.010,
    force_mag_n=0.9 * RigConfig.force_mag_n,
)
RIGS = {"rig": RigConfig(), "rig_2": RIG_2}
# The recipe that holds (issue #33), chosen on tuning seeds 100+ (docs/randomization.md):
# episodes start across the recoverable region, with four times the default budget, and the
# chain searches the weights of the velocity readings (ẋ, θ̇: finite differences, noise / T)
# at HOLD_VELOCITY_FACTOR times the scale of the positions' (x, θ), in its prior and its step.
HOLD_RANDOMIZE = "rig_hold"
HOLD_EPISODES = 1600
HOLD_VELOCITY_FACTOR = 0.3
_PER_INPUT = f"W_in=1/{HOLD_VELOCITY_FACTOR}/1/{HOLD_VELOCITY_FACTOR}"  # CartPole: x ẋ θ θ̇
HOLD_SAMPLER_PARAMS = (("prior_scales", [_PER_INPUT]), ("proposal_scales", [_PER_INPUT]))
# The issue's hand-written rule (#33): push right when 0.1 x + 0.5 ẋ + 3 θ + θ̇ > 0 on the
# readings.  Nobody trains it; held on the same rigs and episodes as the trained controllers,
# it shows what the hold and fleet figures are for a rule this network can express.
REFERENCE_RULE = (0.1, 0.5, 3.0, 1.0)


@dataclass(frozen=True)
class Recipe:
    """How one row trains: on plain CartPole-v1 (randomize '') or randomised per episode."""

    name: str
    randomize: str = ""
    train_episode_steps: int = 500  # max_episode_steps of the training plant
    description: str = ""
    plant: str = "gym"  # gym: CartPole-v1 (randomised or not); rig: the default rig's model
    init_from: str = ""  # a recipe whose controller of the same seed starts every chain
    episodes: int | None = None  # its plant budget (None: the study's, --episodes)
    sampler_params: tuple = ()  # (name, value) pairs replacing TrainConfig defaults


def sampler_params(items) -> tuple:
    """((name, value), ...) of NAME:=VALUE items with make train SAMPLER_PARAMS= names and
    values (the last of a name wins); ValueError (one line) for a malformed item, an unknown
    name or a value the parameter's rule refuses.  The budget and the test have their own
    options (--episodes, --test-episodes)."""
    known = sorted(set(flat_defaults()) - {"episodes", "test_episodes"})
    params = {}
    for item in items:
        name, sep, text = item.partition(":=")
        if not sep or name not in known:
            raise ValueError(
                f"--sampler-param {item!r} is not NAME:=VALUE with a sampler parameter "
                f"(known: {', '.join(known)}; the budget and the test: --episodes, "
                "--test-episodes)"
            )
        params[name] = param_value(text)
    TrainConfig.from_flat(params)  # the parameters' own rules
    return tuple(params.items())


def recipes(
    randomize: str, hold_randomize: str = HOLD_RANDOMIZE, hold_episodes: int = HOLD_EPISODES
) -> dict[str, Recipe]:
    return {
        "gym": Recipe("gym", "", description="trained on Gymnasium CartPole-v1"),
        "randomized": Recipe(
            "randomized",
            randomize,
            description=f"trained on CartPole-v1 randomised per episode (`{randomize}`)",
        ),
        "rig": Recipe("rig", plant="rig", description="trained on the rig from the prior"),
        "warm": Recipe(
            "warm",
            plant="rig",
            init_from="randomized",
            description="trained on the rig, warm-started from the randomised controller",
        ),
        "hold": Recipe(
            "hold",
            hold_randomize,
            description=f"trained to hold: `{hold_randomize}`, velocity inputs' scale "
            f"{HOLD_VELOCITY_FACTOR}, budget {hold_episodes}",
            episodes=hold_episodes,
            sampler_params=HOLD_SAMPLER_PARAMS,
        ),
        "hold_warm": Recipe(
            "hold_warm",
            plant="rig",
            init_from="hold",
            description="trained on the rig, warm-started from the `hold` controller",
        ),
    }


def rule_theta(rule=REFERENCE_RULE) -> np.ndarray:
    """The one-layer LIF network (CartPole-v1's input scale s) that acts as the linear rule
    "push right (action 1) when rule · obs > 0, else left":

        W_in = [−rule / s, +rule / s]   so  J_left = −rule · obs,  J_right = +rule · obs
        α = sigmoid(−20) ≈ 2e−9           so  V[M] = J to 1e−8
        μ = exp(20) ≈ 5e8                 so  no neuron fires on any reading a cart-pole gives

    With no spike the readout's tie goes to the larger V[M], the sign of rule · obs (0: the
    lowest index, left).  W_lateral = 0."""
    shape = LifShape(4, 2)
    scale = np.broadcast_to(np.asarray(input_scale_for(ENV_ID), float), (4,))
    w = np.asarray(rule, float) / scale
    return pack(shape, np.stack([-w, w]), np.zeros((2, 2)), sigmoid(-20.0), np.exp(20.0))


@dataclass
class _Job:
    theta: np.ndarray
    seed: int


def run_episodes(theta, envs, seeds) -> tuple[np.ndarray, np.ndarray]:
    """(returns, steps) of theta on `envs` (a numpy batch), one episode per seed, in order."""
    evaluator = BatchEvaluator(ENV_ID, len(envs.seeds), envs=envs)
    out: dict[int, tuple[float, int]] = {}
    try:
        evaluator.run(
            [_Job(np.asarray(theta, dtype=float), s) for s in seeds],
            lambda job, ret, steps: out.__setitem__(job.seed, (ret, steps)),
        )
    finally:
        evaluator.close()
    return np.array([out[s][0] for s in seeds]), np.array([out[s][1] for s in seeds])


def train(
    recipe: Recipe,
    seed: int,
    episodes: int | None,
    test_episodes: int | None = None,
    init_theta=None,
):
    """One in-process run of the recipe (TrainConfig defaults but the recipe's sampler_params;
    `episodes`, `test_episodes` if given; every chain at `init_theta` if given, a warm start):
    the ChainSet, trained and tested.  On the rig (recipe.plant "rig") the runs are the rig's
    model in lockstep, so a step is 0.02 s of rig time."""
    changes = {"episodes": episodes, "test_episodes": test_episodes}
    config = TrainConfig.from_flat(
        {**dict(recipe.sampler_params), **{k: v for k, v in changes.items() if v is not None}}
    )
    randomization = parse_randomize(recipe.randomize)
    if recipe.plant == "rig":
        envs = RigLockstepBatch(BATCH, RIGS["rig"])
    elif randomization is None:
        envs = CartPoleBatch(BATCH, max_episode_steps=recipe.train_episode_steps)
    else:
        envs = RandomizedCartPoleBatch(
            BATCH, randomization, recipe.train_episode_steps, spec=recipe.randomize
        )
    info = envs.info
    threshold = THRESHOLD * recipe.train_episode_steps / 500  # 95 % of the episode, as 475/500
    evaluator = BatchEvaluator(ENV_ID, BATCH, envs=envs)
    init = None
    if init_theta is not None:  # as make train INIT= starts it (no proposal adapted by default)
        theta = tuple(float(v) for v in init_theta)
        init = WarmStart(f"{recipe.init_from} seed {seed}", theta, None, None, None, {})
    chains = ChainSet(
        config,
        evaluator.shape.n_params,
        seed,
        threshold,
        info["return_bounds"],
        init=init,
        scales=BlockScales.of(config.mh, evaluator.shape.layout()),
    )
    while not chains.done:
        evaluator.run(
            chains.next_jobs(),
            lambda job, ret, steps: chains.record_result(job.episode_id, ret, steps),
        )
    return chains


def evaluate(
    theta,
    rig_episodes: int,
    hold_episodes: int,
    hold_steps: int,
    gym_episodes: int = 100,
    fleet: list | None = None,
    fleet_episodes: int = 0,
) -> dict:
    """The gym test, both rigs, and the long hold of one controller: `hold_episodes` episodes
    of `hold_steps` on each rig and `fleet_episodes` on each rig of `fleet` [(name,
    RigConfig)], all in one lockstep batch (each episode seed on its own rig)."""
    test = seeds_for_test(max(gym_episodes, rig_episodes))
    gym, _ = run_episodes(theta, CartPoleBatch(BATCH), test[:gym_episodes])
    out = {"gym_test": {"mean": float(gym.mean()), "min": float(gym.min())}}
    for name, config in RIGS.items():
        returns, _ = run_episodes(theta, RigLockstepBatch(BATCH, config), test[:rig_episodes])
        out[name] = {
            "mean": float(returns.mean()),
            "min": float(returns.min()),
            "falls": int(np.sum(returns < config.max_episode_steps)),
        }
    groups = [(name, config, hold_episodes) for name, config in RIGS.items()]
    groups += [(name, config, fleet_episodes) for name, config in (fleet or [])]
    groups = [g for g in groups if g[2] > 0]
    if not groups:
        return out
    seeds = seeds_for_test(sum(n for _, _, n in groups))
    owner, configs, first = [], {}, 0
    for name, config, n in groups:
        for s in seeds[first : first + n]:
            configs[s] = replace(config, max_episode_steps=hold_steps)
        owner.append((name, seeds[first : first + n]))
        first += n
    envs = RigLockstepBatch(
        min(len(seeds), 4 * BATCH),
        replace(RigConfig(), max_episode_steps=hold_steps),
        seed_configs=configs,
    )
    ends = episode_ends(theta, envs, seeds)  # {seed: (steps, terminated)}
    figures = {
        name: hold_figure(
            [ends[s][0] for s in mine], [ends[s][1] for s in mine], hold_steps, PERIOD_S
        )
        for name, mine in owner
    }
    for name in RIGS:
        if name in figures:
            out[name]["hold"] = figures.pop(name)
    if figures:
        out["fleet"] = [
            {
                "rig": name,
                "episodes": f["episodes"],
                "falls": f["falls"],
                "first_fall_s": f["first_fall_s"],
                "plant_time_s": f["plant_time_s"],
            }
            for name, f in figures.items()
        ]
    return out


def evaluate_with(theta, options: dict) -> dict:
    """`evaluate` with the study's options (the dict main builds): every controller of the
    study, trained or not, is held on the same episodes."""
    return evaluate(
        theta,
        options["rig_episodes"],
        options["hold_episodes"],
        options["hold_steps"],
        options["gym_episodes"],
        options.get("fleet"),
        options.get("fleet_episodes", 0),
    )


def seed_task(recipe: Recipe, seed: int, args: dict, init_theta=None) -> dict:
    started = time.monotonic()
    budget = args["episodes"] if args["episodes"] is not None else recipe.episodes
    chains = train(recipe, seed, budget, args["test_episodes"], init_theta)
    theta = chains.chosen_best()[1]
    steps = chains.plant_steps()
    row = {
        "recipe": recipe.name,
        "seed": seed,
        "validated": chains.plant_episodes_to_solve is not None,
        "plant_episodes": {
            "training": chains.episodes_run,
            "validation": chains.validation_run,
            "total": chains.episodes_run + chains.validation_run,
        },
        "plant_steps": steps,
        "plant_time_s": {
            "training_validation": (steps["training"] + steps["validation"]) * PERIOD_S,
            "test": steps["test"] * PERIOD_S,
        },
        "plant": recipe.plant,
        "own_test_mean": chains.final_eval["mean"],  # on the plant it trained on
        "theta": [float(v) for v in theta],
        **evaluate_with(theta, args),
    }
    row["wall_time_s"] = time.monotonic() - started
    if args.get("rows_dir"):  # each row as it is done, for a look before the study ends
        Path(args["rows_dir"], f"{recipe.name}-{seed}.json").write_text(json.dumps(row))
    print(
        f"[rig-study] {recipe.name} seed {seed}: gym {row['gym_test']['mean']:.1f}, rig "
        f"{row['rig']['mean']:.1f}, rig_2 {row['rig_2']['mean']:.1f}, plant episodes "
        f"{row['plant_episodes']['total']}, {row['wall_time_s']:.0f} s",
        flush=True,
    )
    return row


def _median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def summarize(rows: list[dict], rig_episodes: int, hold: bool) -> dict:
    """Per recipe: how many seeds reach the threshold where, and what the training cost."""
    out = {}
    for name in dict.fromkeys(r["recipe"] for r in rows):
        mine = [r for r in rows if r["recipe"] == name]
        ok = {k: [r[k]["mean"] >= THRESHOLD for r in mine] for k in ("gym_test", "rig", "rig_2")}
        entry = {
            "seeds": len(mine),
            "validated": sum(r["validated"] for r in mine),
            **{f"{k}_ok": int(sum(v)) for k, v in ok.items()},
            "all_ok": int(sum(all(t) for t in zip(*ok.values()))),
            **{
                f"{k}_median": _median([r[k]["mean"] for r in mine])
                for k in ("gym_test", "rig", "rig_2")
            },
            **{f"{k}_min": min(r[k]["mean"] for r in mine) for k in ("gym_test", "rig", "rig_2")},
            "median_plant_episodes": _median([r["plant_episodes"]["total"] for r in mine]),
            "median_plant_time_s": _median(
                [r["plant_time_s"]["training_validation"] for r in mine]
            ),
            "total_plant_time_s": float(
                sum(r["plant_time_s"]["training_validation"] for r in mine)
            ),
            "max_plant_time_s": float(max(r["plant_time_s"]["training_validation"] for r in mine)),
        }
        if hold:
            for k in ("rig", "rig_2"):
                figs = [r[k]["hold"] for r in mine]
                falls = int(sum(f["falls"] for f in figs))
                up = float(sum(f["plant_time_s"] for f in figs))
                entry[f"{k}_hold_seeds"] = int(sum(f["falls"] == 0 for f in figs))
                entry[f"{k}_hold_falls"] = falls
                entry[f"{k}_hold_episodes"] = int(sum(f["episodes"] for f in figs))
                entry[f"{k}_hold_first_fall_median_s"] = _median([f["first_fall_s"] for f in figs])
                entry[f"{k}_hold_plant_time_s"] = up
                entry[f"{k}_mtbf_s"] = up / falls if falls else None
        if all("fleet" in r for r in mine):
            entry["fleet"] = fleet_summary(mine)
        out[name] = entry
    return out


FLEET_SHARE = 0.95  # issue #33: hold on at least 95 % of the profile's rigs, for every seed


def fleet_summary(rows: list[dict]) -> dict:
    """Of one recipe's seeds on the rigs drawn from the profile: rigs held (no fall in any of
    their episodes) per seed, the seeds holding on >= FLEET_SHARE of them, and the worst rig:
    held by the fewest seeds (ties: the most falls, then the first drawn)."""
    names = [f["rig"] for f in rows[0]["fleet"]]
    held = {r["seed"]: [f["falls"] == 0 for f in r["fleet"]] for r in rows}
    per_rig = {
        n: (
            sum(r["fleet"][i]["falls"] == 0 for r in rows),
            sum(r["fleet"][i]["falls"] for r in rows),
        )
        for i, n in enumerate(names)
    }
    worst = min(names, key=lambda n: (per_rig[n][0], -per_rig[n][1], names.index(n)))
    counts = [sum(v) for v in held.values()]
    return {
        "rigs": len(names),
        "held_per_seed": {str(seed): sum(v) for seed, v in held.items()},
        "min_held": min(counts),
        "median_held": _median(counts),
        "seeds_at_share": int(sum(c >= FLEET_SHARE * len(names) for c in counts)),
        "share": FLEET_SHARE,
        "falls": int(sum(f["falls"] for r in rows for f in r["fleet"])),
        "episodes": int(sum(f["episodes"] for r in rows for f in r["fleet"])),
        "worst_rig": {"rig": worst, "seeds_held": per_rig[worst][0], "falls": per_rig[worst][1]},
    }


SUBSTEPS = (1, 2, 5, 10, 20, 40)  # the last is the reference


def substep_table(controllers: dict, spec: str, episodes: int = 200) -> dict:
    """Cost and agreement of the randomised plant's integration per sub-step count: seconds per
    step of two slots (env only, best of 3 interleaved rounds), and for each controller the
    mean return and its paired difference to the finest count on the same episodes."""
    base = parse_randomize(spec)
    seeds = seeds_for_test(episodes)
    cost = {n: [] for n in SUBSTEPS}
    for _ in range(3):
        for n in SUBSTEPS:
            batch = RandomizedCartPoleBatch(2, replace(base, substeps=n))
            started = time.perf_counter()
            for k in range(150):
                if k % 50 == 0:
                    batch.begin(0, k)
                    batch.begin(1, k + 1)
                batch.step([0, 1], [k % 2, (k // 3) % 2])
            cost[n].append((time.perf_counter() - started) / 150)
    returns = {
        name: {
            n: run_episodes(
                theta, RandomizedCartPoleBatch(BATCH, replace(base, substeps=n)), seeds
            )[0]
            for n in SUBSTEPS
        }
        for name, theta in controllers.items()
    }
    finest = SUBSTEPS[-1]
    rows = []
    for n in SUBSTEPS:
        row = {"substeps": n, "step_cost_s": min(cost[n]), "controllers": {}}
        for name, by_n in returns.items():
            diff = by_n[n] - by_n[finest]
            row["controllers"][name] = {
                "mean": float(by_n[n].mean()),
                "paired_diff": float(diff.mean()),
                "paired_diff_se": float(diff.std(ddof=1) / np.sqrt(diff.size)),
            }
        rows.append(row)
    return {"episodes": episodes, "randomize": spec, "rows": rows}


def chip_rows(seeds: list[int], episodes: int, jobs: int) -> dict:
    chip = DeviceModel(**mismatch_experiment.DEFAULT_DEVICE)
    test_chips = list(mismatch_experiment.DEFAULT_TEST_CHIPS)
    work = [(ENV_ID, s, episodes, chip, test_chips) for s in seeds]
    with get_context("fork").Pool(max(1, jobs)) as pool:
        rows = pool.starmap(mismatch_experiment.seed_row, work)
    return {"device": chip.as_dict(), "test_chips": test_chips, "rows": rows}


# -- output ----------------------------------------------------------------------------------------
def _f(v, digits=1):
    return "—" if v is None else f"{v:.{digits}f}"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:g} min" if seconds >= 60 else f"{seconds:g} s"


def _seconds(v) -> str:
    return "—" if v is None else duration(v)


RECIPE, RECIPE_ON_RIG = "hold", "hold_warm"  # what README and docs/deploy.md recommend


def recipe_lines(doc: dict) -> list[str]:
    """The recommended recipe's figures in two lines (README and docs/deploy.md quote them)."""
    summary, meta = doc["summary"], doc["meta"]
    if RECIPE not in summary or not meta["hold_episodes"]:
        return []
    hold = _minutes(meta["hold_steps"] * PERIOD_S)
    out = []
    for name, where in ((RECIPE, "in simulation"), (RECIPE_ON_RIG, "then on the rig")):
        s = summary.get(name)
        if s is None:
            continue
        recipe = doc["recipes"][name]
        train = (
            f"make train RANDOMIZE={recipe['randomize']} EPISODES={recipe['episodes']}"
            if recipe["plant"] == "gym"
            else "make train PLANT=emulator INIT=<that run>"
        )
        if recipe.get("sampler_params"):
            train += f' SAMPLER_PARAMS="{sampler_params_text(recipe["sampler_params"])}"'
        train = f"`{train}`"
        kind = "simulated plant time" if recipe["plant"] == "gym" else "rig time"
        fleet = s.get("fleet")
        fleet_text = (
            f"; on {fleet['rigs']} rigs drawn from the profile, {fleet['seeds_at_share']} of "
            f"{s['seeds']} seeds hold {FLEET_SHARE:.0%} of them "
            f"(worst: {fleet['worst_rig']['rig']})"
            if fleet
            else ""
        )
        out.append(
            f"- {where}, {train}: validated on {s['validated']} of {s['seeds']} seeds, median "
            f"{_f(s['median_plant_time_s'] / 60)} min of {kind} (max "
            f"{_f(s['max_plant_time_s'] / 60)} min); {hold} holds with no fall in "
            f"{s['rig_hold_seeds']} / {s['rig_2_hold_seeds']} of {s['seeds']} seeds on the rig "
            f"/ the second rig, MTBF {mtbf_text(s, 'rig')} / {mtbf_text(s, 'rig_2')}; gym test "
            f"≥ {THRESHOLD:.0f} on {s['gym_test_ok']} of {s['seeds']} seeds{fleet_text}."
        )
    return out


def reference_lines(doc: dict) -> list[str]:
    """The paragraph on the issue's hand-written rule, held as the trained controllers are."""
    ref = doc.get("reference")
    if not ref:
        return []
    terms = " + ".join(
        f"{'' if v == 1 else f'{v:g} '}{name}" for v, name in zip(ref["rule"], ("x", "ẋ", "θ", "θ̇"))
    )
    text = (
        f"**Reference: a rule nobody trained.** The issue's rule, push right when {terms} > 0 "
        "on the readings, run as this network's θ "
        "(`rig_study.rule_theta`: no neuron fires, the readout's tie goes to the sign of the "
        f"rule) on the same episodes: gym test {ref['gym_test']['mean']:.1f} (min "
        f"{ref['gym_test']['min']:.1f}), rig {ref['rig']['mean']:.1f}, rig 2 "
        f"{ref['rig_2']['mean']:.1f}"
    )
    if "hold" in ref["rig"]:
        text += (
            f"; hold falls {ref['rig']['hold']['falls']} / {ref['rig_2']['hold']['falls']} "
            f"of {ref['rig']['hold']['episodes']} episodes on rig / rig 2"
        )
    if ref.get("fleet"):
        fell = [f["rig"] for f in ref["fleet"] if f["falls"]]
        text += f"; {len(ref['fleet']) - len(fell)} of {len(ref['fleet'])} profile rigs held" + (
            f" (falls on {'; '.join(fell)})" if fell else ""
        )
    return [text + ".", ""]


def mtbf_text(s: dict, rig: str) -> str:
    """A recipe's MTBF on one rig: plant time / falls, or > the plant time with no fall."""
    if s[f"{rig}_mtbf_s"] is not None:
        return _seconds(s[f"{rig}_mtbf_s"])
    return f"> {s[f'{rig}_hold_plant_time_s'] / 3600:.1f} h"


def param_text(value) -> str:
    """A sampler parameter's value as make train SAMPLER_PARAMS= takes it (param_value's
    inverse): [a,b] for a list, true / false, else the number or text."""
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value).lower() if isinstance(value, bool) else str(value)


def sampler_params_text(params) -> str:
    """((name, value), ...) as the words of make train SAMPLER_PARAMS="...": 'a:=1 b:=[x]'."""
    return " ".join(f"{k}:={param_text(v)}" for k, v in params)


def _but(params) -> str:
    """' but `a:=1`, `b:=x`' for the study's sampler parameters, '' without any."""
    return " but " + ", ".join(f"`{k}:={param_text(v)}`" for k, v in params) if params else ""


def render(doc: dict, image: str | None) -> str:
    meta, summary = doc["meta"], doc["summary"]
    n = meta["seeds"]
    L = [
        "# From simulator to rig",
        "",
        f"Generated by `make rig-study` (tools/rig_study.py) on {meta['date']}, "
        f"{meta['machine']}; do not edit by hand. Every figure below comes from the run "
        "that wrote this page ([rig.json](rig.json)).",
        "",
        f"Seeds {meta['first_seed']}..{meta['first_seed'] + n - 1}, in-process, "
        f"`TrainConfig` defaults{_but(meta.get('sampler_params'))} (budget {meta['episodes']} "
        "plant episodes). Each seed's "
        f"returned controller is evaluated on the gym test (CartPole-v1, the first "
        f"{meta['gym_episodes']} test seeds), on the default rig and on the second rig "
        f"({meta['rig_episodes']} episodes "
        "each, the rig emulator's model in lockstep: `rig_emulator.lockstep`, command "
        f"latency {meta['command_latency_s'] * 1000:.1f} ms). Randomised training: "
        f"`randomize={meta['randomize']}` ([randomization.md](randomization.md)). The rows "
        "trained on the rig train on the default rig's model in lockstep (its own test too), "
        "so their plant time is rig time; the warm-started rows start every chain at the "
        "same seed's randomised controller (`make train INIT=`), whose simulated cost is its "
        "own row's, not added to theirs. A passing check needs at least 24 full episodes "
        "(4 min of rig time).",
        "",
        "Second rig: " + ", ".join(f"`{k}` {v}" for k, v in meta["rig_2_changes"].items()) + ".",
        "",
        f"| training | seeds ≥ {THRESHOLD:.0f} on gym test / rig / rig 2 / all three | "
        "median (min) gym test | median (min) rig | median (min) rig 2 | validated | "
        "median plant episodes | median plant time (training + validation) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in summary.items():
        L.append(
            f"| {doc['recipes'][name]['description']} | {s['gym_test_ok']} / {s['rig_ok']} / "
            f"{s['rig_2_ok']} / **{s['all_ok']}** of {s['seeds']} | "
            f"{_f(s['gym_test_median'])} ({_f(s['gym_test_min'])}) | "
            f"{_f(s['rig_median'])} ({_f(s['rig_min'])}) | "
            f"{_f(s['rig_2_median'])} ({_f(s['rig_2_min'])}) | "
            f"{s['validated']}/{s['seeds']} | {_f(s['median_plant_episodes'], 0)} | "
            f"{_f(s['median_plant_time_s'] / 60 if s['median_plant_time_s'] else None)} min |"
        )
    L.append("")
    recipe = recipe_lines(doc)
    if recipe:
        L += ["**The recipe that holds** (README and docs/deploy.md recommend it):", ""]
        L += recipe + [""]
    if meta["hold_episodes"]:
        hold_s = meta["hold_steps"] * PERIOD_S
        L += [
            f"**Hold (issue #33).** {meta['hold_episodes']} episodes of {_minutes(hold_s)} "
            f"({meta['hold_steps']} steps) per seed on each rig, `max_episode_steps` lifted "
            "(`snn_mh_core.hold`): a fall is an episode that terminated (the pole fell or the "
            "cart reached the end of the track); MTBF = plant time / falls over every seed's "
            "episodes (no fall: longer than the plant time, shown as > …):",
            "",
            "| training | seeds with no fall: rig / rig 2 | falls (of episodes): rig / rig 2 | "
            "median time to the first fall: rig / rig 2 | MTBF: rig / rig 2 |",
            "|---|---|---|---|---|",
        ]
        for name, s in summary.items():
            L.append(
                f"| {doc['recipes'][name]['description']} | {s['rig_hold_seeds']} / "
                f"{s['rig_2_hold_seeds']} of {s['seeds']} | {s['rig_hold_falls']} / "
                f"{s['rig_2_hold_falls']} (of {s['rig_hold_episodes']}) | "
                f"{_seconds(s['rig_hold_first_fall_median_s'])} / "
                f"{_seconds(s['rig_2_hold_first_fall_median_s'])} | "
                f"{mtbf_text(s, 'rig')} / {mtbf_text(s, 'rig_2')} |"
            )
        L.append("")
    fleet = meta.get("fleet")
    if fleet:
        L += [
            f"**Rigs drawn from the profile's ranges.** {len(fleet['rigs'])} rigs inside the "
            f"`{fleet['profile']}` profile's ranges (`randomization.profile_rigs`, a fixed "
            "draw: every range at its low end, at its high end, the corners of cart mass, "
            "pole length and force with delay, noise and encoder counts at their hard end, "
            f"and {fleet['draws']} uniform draws), each the rig emulator's model in lockstep "
            f"(the draw's delay from the step's start to the force); {fleet['episodes']} "
            f"episodes of {_minutes(hold_s)} per rig and seed. A rig is held if none of its "
            f"episodes falls; the target is {FLEET_SHARE:.0%} of the rigs for every seed:",
            "",
            f"| training | seeds holding ≥ {FLEET_SHARE:.0%} of the rigs | rigs held per seed: "
            "min (median) | falls (of episodes) | worst rig (seeds holding it) |",
            "|---|---|---|---|---|",
        ]
        for name, s in summary.items():
            f = s.get("fleet")
            if not f:
                continue
            worst = f["worst_rig"]
            L.append(
                f"| {doc['recipes'][name]['description']} | {f['seeds_at_share']} of "
                f"{s['seeds']} | {f['min_held']} ({_f(f['median_held'], 0)}) of {f['rigs']} | "
                f"{f['falls']} (of {f['episodes']}) | {worst['rig']} ({worst['seeds_held']}) |"
            )
        L += [
            "",
            "The rigs (`cart_mass_kg`, `pole_mass_kg`, `pole_half_length_m`, `force_n`, "
            "`actuation_delay_s` in ms, noise std in mm / mrad, encoder counts in mm / "
            "counts per turn):",
            "",
            "| rig | m_c | m_p | l | F | delay | noise x / θ | count x / counts per turn |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for rig in fleet["rigs"]:
            v = rig["values"]
            turn = 2 * np.pi / v["angle_resolution_rad"] if v["angle_resolution_rad"] else 0
            L.append(
                f"| {rig['name']} | {v['cart_mass_kg']:.2f} | {v['pole_mass_kg']:.3f} | "
                f"{v['pole_half_length_m']:.2f} | {v['force_n']:.1f} | "
                f"{v['actuation_delay_s'] * 1000:.1f} | {v['position_noise_std_m'] * 1000:.2f} / "
                f"{v['angle_noise_std_rad'] * 1000:.2f} | "
                f"{v['position_resolution_m'] * 1000:.2f} / {turn:.0f} |"
            )
        L.append("")
    L += reference_lines(doc)
    L += [
        "Per seed (test means; hold: falls of the long episodes on rig / rig 2; profile rigs: "
        "rigs held of those drawn):",
        "",
        "| training | seed | gym test | rig | rig 2 | hold falls | profile rigs held | "
        "plant episodes | plant time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        hold = (
            f"{r['rig']['hold']['falls']} / {r['rig_2']['hold']['falls']}"
            if "hold" in r["rig"]
            else "—"
        )
        held = (
            f"{sum(f['falls'] == 0 for f in r['fleet'])} / {len(r['fleet'])}"
            if r.get("fleet")
            else "—"
        )
        L.append(
            f"| {r['recipe']} | {r['seed']} | {r['gym_test']['mean']:.1f} | "
            f"{r['rig']['mean']:.1f} | {r['rig_2']['mean']:.1f} | {hold} | {held} | "
            f"{r['plant_episodes']['total']} | "
            f"{r['plant_time_s']['training_validation'] / 60:.1f} min |"
        )
    L.append("")
    chip = doc.get("chip")
    if chip:
        rows = chip["rows"]
        d = chip["device"]
        L += [
            "**Chip randomisation.** The emulated chip of `tools/mismatch_experiment.py` "
            f"(weight_bits {d['weight_bits']}, mismatch_std {d['mismatch_std']}, "
            f"membrane_noise_std {d['membrane_noise_std']}), seeds "
            f"{', '.join(str(r['seed']) for r in rows)}; test means over 100 test episodes, on "
            f"chips no training saw (device_seed {', '.join(map(str, chip['test_chips']))}):",
            "",
            "| training | mean on unseen chips (per seed) | mean over seeds | on the training chip "
            "| ideal network |",
            "|---|---|---|---|---|",
        ]
        for key, label in (
            ("ideal", "ideal network"),
            ("one_chip", f"on chip {d['device_seed']}"),
            ("per_episode_chips", "a new chip per episode (`mismatch_per_episode`)"),
        ):
            per = [r[key]["test_unseen_mean"] for r in rows]
            L.append(
                f"| {label} | {', '.join(f'{v:.1f}' for v in per)} | {np.mean(per):.1f} | "
                f"{np.mean([r[key]['test_training_chip'] for r in rows]):.1f} | "
                f"{np.mean([r[key]['test_ideal'] for r in rows]):.1f} |"
            )
        L.append("")
    sub = doc.get("substeps")
    if sub:
        names = list(sub["rows"][0]["controllers"])
        finest = sub["rows"][-1]["substeps"]
        base = next(r["step_cost_s"] for r in sub["rows"] if r["substeps"] == 1)
        L += [
            "**Sub-steps of the randomised plant** (`randomize="
            f"{sub['randomize']}:substeps=N`): cost of one step of two episodes (the plant "
            "only, best of 3), and per controller the mean return over "
            f"{sub['episodes']} episodes and its paired difference (± standard error) to "
            f"{finest} sub-steps on the same episodes. The default is "
            f"{parse_randomize(sub['randomize']).substeps}.",
            "",
            "| sub-steps | step cost (× 1 sub-step) | "
            + " | ".join(f"{n}: mean, difference" for n in names)
            + " |",
            "|---|---|" + "---|" * len(names),
        ]
        for r in sub["rows"]:
            cells = [
                f"{c['mean']:.1f}, {c['paired_diff']:+.1f} ± {c['paired_diff_se']:.1f}"
                for c in r["controllers"].values()
            ]
            cost = f"{r['step_cost_s'] * 1e6:.0f} µs ({r['step_cost_s'] / base:.1f}×)"
            L.append(f"| {r['substeps']} | {cost} | " + " | ".join(cells) + " |")
        L.append("")
    if image:
        L += [f"![rig study](img/{Path(image).name})", ""]
    L += [f"Wall time of this study: {meta['wall_time_s'] / 60:.0f} min.", ""]
    return "\n".join(L)


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    names = list(doc["summary"])
    places = ("gym_test", "rig", "rig_2")
    for i, name in enumerate(names):
        mine = [r for r in doc["rows"] if r["recipe"] == name]
        for j, place in enumerate(places):
            x = j * (len(names) + 1) + i
            values = [r[place]["mean"] for r in mine]
            ax.scatter(np.full(len(values), x), values, s=14, alpha=0.7, color=f"C{i}")
    ax.axhline(THRESHOLD, color="k", lw=0.8, ls="--")
    ax.set_xticks([j * (len(names) + 1) + (len(names) - 1) / 2 for j in range(len(places))])
    ax.set_xticklabels(["gym test", "rig", "rig 2"])
    for i, name in enumerate(names):
        ax.scatter([], [], color=f"C{i}", label=doc["recipes"][name]["description"])
    ax.set(ylabel="mean return per seed", title="simulator-trained controllers on the rig")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs", help="folder for rig.md, rig.json, img/")
    ap.add_argument("--seeds", type=int, default=10, help="training seeds per recipe")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first..first+N-1")
    ap.add_argument(
        "--recipes", nargs="+", default=["gym", "randomized", "rig", "warm", "hold", "hold_warm"]
    )
    ap.add_argument("--randomize", default="rig", help="the randomized row's spec")
    ap.add_argument("--hold-randomize", default=HOLD_RANDOMIZE, help="the hold row's spec")
    ap.add_argument(
        "--sampler-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="a sampler parameter of every recipe's training (make train SAMPLER_PARAMS=)",
    )
    ap.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="plant budget of every recipe (default: the recipe's, else the config's)",
    )
    ap.add_argument(
        "--train-episode-steps",
        type=int,
        default=500,
        help="max_episode_steps of the randomized row's training episodes (threshold scaled)",
    )
    ap.add_argument("--rig-episodes", type=int, default=50, help="episodes on each rig")
    ap.add_argument("--gym-episodes", type=int, default=100, help="episodes of the gym test")
    ap.add_argument(
        "--test-episodes", type=int, default=None, help="the runs' own test (default: config's)"
    )
    ap.add_argument("--hold-episodes", type=int, default=10, help="per rig; 0: no hold")
    ap.add_argument("--hold-s", type=float, default=600.0, help="plant time of a hold episode")
    ap.add_argument(
        "--fleet-episodes",
        type=int,
        default=3,
        help="hold episodes on each rig drawn from the profile (0: no such rigs)",
    )
    ap.add_argument(
        "--fleet-draws", type=int, default=15, help="uniform draws among the profile's rigs"
    )
    ap.add_argument("--chip-seeds", default="0,1,2", help="'' for no chip row")
    ap.add_argument(
        "--substep-episodes",
        type=int,
        default=200,
        help="episodes per controller of the sub-step table (0: no table)",
    )
    ap.add_argument("--rows-dir", default="", help="also write each row there as it is done")
    ap.add_argument(
        "--render-only",
        action="store_true",
        help="rewrite rig.md from the folder's rig.json (no runs)",
    )
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 1)))
    args = ap.parse_args(argv)
    out = Path(args.out)
    image = out / "img" / "rig_study.png"
    if args.render_only:
        (out / "rig.md").write_text(render(json.loads((out / "rig.json").read_text()), str(image)))
        print(f"[rig-study] rewrote {out / 'rig.md'} from {out / 'rig.json'}")
        return 0
    try:
        parse_randomize(args.randomize)
        parse_randomize(args.hold_randomize)
        params = sampler_params(args.sampler_param)
    except ValueError as exc:
        ap.error(str(exc))
    table = {  # the options' parameters on top of the recipe's own (the same name: theirs)
        name: replace(
            recipe, sampler_params=tuple({**dict(recipe.sampler_params), **dict(params)}.items())
        )
        for name, recipe in recipes(
            args.randomize, args.hold_randomize, args.episodes or HOLD_EPISODES
        ).items()
    }
    table["randomized"] = replace(table["randomized"], train_episode_steps=args.train_episode_steps)
    unknown = [r for r in args.recipes if r not in table]
    if unknown:
        ap.error(f"unknown recipes {unknown} (known: {', '.join(table)})")
    (out / "img").mkdir(parents=True, exist_ok=True)
    if args.rows_dir:
        Path(args.rows_dir).mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    hold_steps = hold_steps_of(args.hold_s, PERIOD_S)
    profile = parse_randomize(args.randomize)
    fleet = profile_rigs(profile, args.fleet_draws) if args.fleet_episodes and profile else []
    options = {
        "episodes": args.episodes,
        "rig_episodes": args.rig_episodes,
        "gym_episodes": args.gym_episodes,
        "test_episodes": args.test_episodes,
        "rows_dir": args.rows_dir,
        "hold_episodes": args.hold_episodes,
        "hold_steps": hold_steps,
        "fleet": [(name, profile_rig_config(values)) for name, values in fleet],
        "fleet_episodes": args.fleet_episodes,
    }
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    missing = {table[r].init_from for r in args.recipes} - set(args.recipes) - {""}
    if missing:
        ap.error(f"recipes {sorted(missing)} must run too: others start from their controllers")
    independent = [r for r in args.recipes if not table[r].init_from]
    rows = []
    with get_context("fork").Pool(max(1, args.jobs)) as pool:
        work = [(table[n], s, options) for n in independent for s in seeds]
        rows += pool.starmap(seed_task, work)
        theta = {(r["recipe"], r["seed"]): r["theta"] for r in rows}
        then = [r for r in args.recipes if table[r].init_from]
        work = [(table[n], s, options, theta[(table[n].init_from, s)]) for n in then for s in seeds]
        rows += pool.starmap(seed_task, work)
    rows.sort(key=lambda r: (args.recipes.index(r["recipe"]), r["seed"]))
    controllers = {}
    for name in (r for r in args.recipes if table[r].plant == "gym"):  # first seed's, per recipe
        first = next(r for r in rows if r["recipe"] == name)
        controllers[f"{name} seed {first['seed']}"] = np.array(first["theta"])
    substeps = (
        substep_table(controllers, args.randomize, args.substep_episodes)
        if args.substep_episodes
        else None
    )
    chip_seeds = [int(s) for s in args.chip_seeds.split(",") if s.strip()]
    chip = (
        chip_rows(chip_seeds, args.episodes or TrainConfig().episodes, args.jobs)
        if chip_seeds
        else None
    )
    reference_theta = rule_theta()
    reference = {
        "rule": list(REFERENCE_RULE),
        "theta": reference_theta.tolist(),
        **evaluate_with(reference_theta, options),
    }
    base = RigConfig().as_dict()
    doc = {
        "meta": {
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
            "seeds": args.seeds,
            "first_seed": args.first_seed,
            "episodes": args.episodes or TrainConfig().episodes,
            "randomize": args.randomize,
            "sampler_params": params,
            "train_episode_steps": args.train_episode_steps,
            "rig_episodes": args.rig_episodes,
            "gym_episodes": args.gym_episodes,
            "hold_episodes": args.hold_episodes,
            "hold_steps": hold_steps,
            "fleet": {
                "profile": args.randomize,
                "draws": args.fleet_draws,
                "episodes": args.fleet_episodes,
                "rigs": [{"name": name, "values": values} for name, values in fleet],
            }
            if fleet
            else None,
            "command_latency_s": DEFAULT_COMMAND_LATENCY_S,
            "rig_2_changes": {k: v for k, v in RIG_2.as_dict().items() if v != base[k]},
            "wall_time_s": time.monotonic() - started,
        },
        "recipes": {name: table[name].__dict__ for name in args.recipes},
        "summary": summarize(rows, args.rig_episodes, bool(args.hold_episodes)),
        "rows": rows,
        "reference": reference,
        "chip": chip,
        "substeps": substeps,
    }
    plot(doc, image)
    (out / "rig.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    (out / "rig.md").write_text(render(doc, str(image)))
    for name, s in doc["summary"].items():
        print(f"[rig-study] {name}: {json.dumps(s)}")
    print(
        f"[rig-study] wrote {out / 'rig.md'}, rig.json, {image} in "
        f"{doc['meta']['wall_time_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
