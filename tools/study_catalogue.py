"""The study's catalogue: every method it compares, each with its label, how to build it and the
text that describes its config (docs/results.md's "Configs"), and the project default that
`make train` runs.

The methods themselves (MH through make train's ChainSet, random search, hill climber, CMA-ES,
DQN) and the protocol they all follow are in study_methods.py; tools/study_run.py runs the
catalogue, tools/study_report.py reports it.
"""

from __future__ import annotations

import study_methods as sm

from snn_mh_core.lif import DeviceModel, LifShape
from snn_mh_core.mh import MHConfig
from snn_mh_core.task_defaults import GENERIC_INPUT_SCALE, input_scale_for
from snn_mh_core.validation import CheckConfig


# -- the project default (make train's config) -----------------------------------------------
def project_default_config(env_id: str) -> dict:
    """The config chosen by this study for `make train` (docs/results.md gives the evidence)."""
    return {
        "kind": "mh",
        "common_random_numbers": True,
        "evals_per_iteration": 1,
        "mh": MHConfig(**PROJECT_DEFAULT_MH),
    }


PROJECT_DEFAULT_MH = dict(
    proposal_std=0.6,
    prior_std=1.0,
    acceptance="tempered",
    temperature=10.0,
    best="sample_mean",
    best_min_episodes=1,
    independence_prob=0.2,
)


def ablation(**change):
    """The project default with one lever set back (evidence for each choice, from the same run)."""

    def make(env_id):
        cfg = project_default_config(env_id)
        cfg["mh"] = MHConfig(**{**PROJECT_DEFAULT_MH, **change})
        return cfg

    return make


def check_variant(
    futility_episodes: int, gate_episodes: int = 1, gate_z: float = 0.0, futility_z: float = 1.0
):
    """The project default with another futility rule (validation_futility_episodes, 0 = off;
    validation_futility_z) and candidate gate (candidate_min_episodes, candidate_z; 1 and 0 =
    off)."""

    def make(env_id):
        return {
            **project_default_config(env_id),
            "check": CheckConfig(
                validation_futility_episodes=futility_episodes, validation_futility_z=futility_z
            ),
            "candidate_min_episodes": gate_episodes,
            "candidate_z": gate_z,
        }

    return make


def _describe_check(cfg: dict) -> str:
    """The futility rule and the candidate gate of an MH method, as make train would run them."""
    t = sm.train_config(cfg, 1000, 1)  # any budget that fits every chain count
    first = t.check.validation_futility_episodes
    futility = (
        f"futility after {first} episodes (z {t.check.validation_futility_z:g})"
        if first
        else "no futility"
    )
    gated = t.candidate_min_episodes > 1 or t.candidate_z > 0
    gate = (
        f"candidate gate {t.candidate_min_episodes} episodes, z {t.candidate_z:g}"
        if gated
        else "no candidate gate"
    )
    return f"{futility}, {gate}, candidate margin {t.candidate_margin:g}"


def _describe_mh(cfg: dict) -> str:
    mh = cfg["mh"]
    base = MHConfig(
        **sm.PREVIOUS_DEFAULT_MH
    )  # configs are described as changes from the pre-#6 default
    parts = [
        f"{k}={getattr(mh, k)!r}"
        for k in MHConfig.__dataclass_fields__
        if getattr(mh, k) != getattr(base, k)
    ]
    parts += [
        f"evals_per_iteration={cfg.get('evals_per_iteration', 1)}",
        f"common_random_numbers={cfg.get('common_random_numbers', True)}",
        _describe_check(cfg),
    ]
    return ", ".join(parts) or "MHConfig() defaults"


# -- methods of the study -----------------------------------------------------------------------
METHODS = {
    "mh_paper": {
        "label": "MH, paper-faithful (Algorithm 1)",
        "kind": "snn",
        "make": sm.paper_config,
    },
    "mh_default": {"label": "MH, project default", "kind": "snn", "make": project_default_config},
    "mh_previous": {
        "label": "MH, previous default (before #6)",
        "kind": "snn",
        "make": sm.current_default_config,
    },
    "ablation_no_independence": {
        "label": "default without independence proposals (independence_prob 0)",
        "kind": "snn",
        "make": ablation(independence_prob=0.0),
    },
    "ablation_sigma_0.3": {
        "label": "default with the previous proposal_std 0.3",
        "kind": "snn",
        "make": ablation(proposal_std=0.3),
    },
    "ablation_min_episodes_3": {
        "label": "default with the previous best_min_episodes 3",
        "kind": "snn",
        "make": ablation(best_min_episodes=3),
    },
    "ablation_adaptive_scale": {
        "label": "default + adaptive proposal scale (target acceptance 0.234)",
        "kind": "snn",
        "make": ablation(adaptation="scale"),
    },
    "ablation_ram": {
        "label": "default + robust adaptive Metropolis (adaptation ram)",
        "kind": "snn",
        "make": ablation(adaptation="ram"),
    },
    "ablation_no_futility": {
        "label": "default with the previous check (no futility rule, no candidate gate)",
        "kind": "snn",
        "make": check_variant(0),
    },
    "ablation_input_scale_1": {
        "label": "default with the generic input_scale 1.0",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "input_scale": GENERIC_INPUT_SCALE},
    },
    "ablation_candidate_margin_0": {
        "label": "default with candidate_margin 0 (a best is checked once it reaches the "
        "threshold)",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "candidate_margin": 0.0},
    },
    "ablation_candidate_gate": {
        "label": "default + candidate gate (2 training episodes, z 0)",
        "kind": "snn",
        "make": check_variant(CheckConfig().validation_futility_episodes, 2, 0.0),
    },
    "mh_2chains": {
        "label": "MH, project default with 2 chains",
        "kind": "snn",
        "make": lambda env: {**project_default_config(env), "chains": 2},
    },
    "random_search": {
        "label": "random search",
        "kind": "snn",
        "make": lambda env: {"kind": "random_search", "prior_std": 1.0, "evals": 1},
    },
    "hill_climber": {
        "label": "hill-climber (1+1)",
        "kind": "snn",
        "make": lambda env: {"kind": "hill_climber", "proposal_std": 0.3, "evals": 1},
    },
    "cmaes": {
        "label": "CMA-ES (pycma)",
        "kind": "snn",
        "needs": "cma",
        "make": lambda env: {"kind": "cmaes", "sigma0": 1.0, "prior_std": 1.0},
    },
    "dqn_small": {
        "label": "SB3 DQN, 1 hidden layer of the SNN's size",
        "kind": "dqn",
        "needs": "stable_baselines3",
        "arch": lambda env: [sm.ENVS[env]["neurons"]],
    },
    "dqn_zoo": {
        "label": "SB3 DQN, zoo [256, 256]",
        "kind": "dqn",
        "needs": "stable_baselines3",
        "arch": lambda env: [256, 256],
    },
}
# A hidden LIF layer of H neurons between the inputs and the outputs (issue #36), the project
# default otherwise: the class beyond the paper's one layer.
HIDDEN = (4, 8, 16)
for _h in HIDDEN:
    METHODS[f"hidden_{_h}"] = {
        "label": f"MH, project default with a hidden layer of {_h} LIF neurons",
        "kind": "snn",
        "make": (lambda h: lambda env: {**project_default_config(env), "hidden_neurons": h})(_h),
    }
    # the same with the skip path (hidden_skip: W_skip · s straight into the outputs, so the
    # network contains the one-layer one), which the tuning seeds preferred for every H > 0
    METHODS[f"hidden_{_h}_skip"] = {
        "label": f"MH, project default with a hidden layer of {_h} LIF neurons and the skip path",
        "kind": "snn",
        "make": (
            lambda h: (
                lambda env: {
                    **project_default_config(env),
                    "hidden_neurons": h,
                    "hidden_skip": True,
                }
            )
        )(_h),
    }
# Opt-in levers of the hidden layer, tried on the tuning seeds (--first-seed 100): the smaller
# step of before #6, half the step in the hidden layer's blocks only (proposal_scales), a
# fan-in prior on W_out (prior_scales: 1/sqrt(8), so the output current of 8 hidden spikes has
# the spread of one input's), the adaptive step per direction (ram: a proposal scale of its own
# for every block, learnt), and ternary weights (a chip's 2-bit weights {-w, 0, +w} per matrix,
# trained on).
HIDDEN_BLOCKS = ("W_in", "W_out", "alpha_hidden", "mu_hidden")
HIDDEN_LEVERS = {
    "hidden_8_sigma_0.3": ("proposal_std 0.3", {"proposal_std": 0.3}, None),
    "hidden_8_hidden_step_0.5": (
        "half the step in the hidden layer (proposal_scales)",
        {"proposal_scales": tuple(f"{b}=0.5" for b in HIDDEN_BLOCKS)},
        None,
    ),
    "hidden_8_fan_in_prior": (
        "a fan-in prior on W_out (prior_scales W_out=0.354)",
        {"prior_scales": ("W_out=0.354",)},
        None,
    ),
    "hidden_8_ram": ("robust adaptive Metropolis (adaptation ram)", {"adaptation": "ram"}, None),
    "hidden_8_ternary": (
        "ternary weights (an emulated chip, weight_bits 2)",
        {},
        DeviceModel(weight_bits=2),
    ),
}


def hidden_lever(h: int, mh: dict, device):
    def make(env_id):
        cfg = {**project_default_config(env_id), "hidden_neurons": h}
        cfg["mh"] = MHConfig(**{**PROJECT_DEFAULT_MH, **mh})
        return {**cfg, "device": device} if device is not None else cfg

    return make


for _name, (_what, _mh, _device) in HIDDEN_LEVERS.items():
    METHODS[_name] = {
        "label": f"hidden layer of 8 + {_what}",
        "kind": "snn",
        "make": hidden_lever(8, _mh, _device),
    }
# Opt-in (--methods): not in the default run.  temperature 3 looked better on the tuning seeds
# 100.. but was worse on the study seeds 0..19 (see the report of issue #6).
METHODS["ablation_temperature_3"] = {
    "label": "default with temperature 3",
    "kind": "snn",
    "make": ablation(temperature=3.0),
}
# Opt-in tuning variants of the futility rule and the candidate gate (issue #25; measured on the
# tuning seeds, --first-seed 100): tune_f<futility episodes>[z<futility z>]_g<gate episodes>
# [_z<gate z>].
TUNING = {
    "tune_f0_g1": (0, 1, 0.0, 1.0),
    "tune_f4_g1": (4, 1, 0.0, 1.0),
    "tune_f2_g1": (2, 1, 0.0, 1.0),
    "tune_f4_g2": (4, 2, 0.0, 1.0),
    "tune_f4_g3": (4, 3, 0.0, 1.0),
    "tune_f2_g2": (2, 2, 0.0, 1.0),
    "tune_f0_g2": (0, 2, 0.0, 1.0),
    "tune_f4_g3_z1": (4, 3, 1.0, 1.0),
    "tune_f4z0.5_g1": (4, 1, 0.0, 0.5),
    "tune_f4z2_g1": (4, 1, 0.0, 2.0),
}
for _name, (_f, _g, _z, _fz) in TUNING.items():
    METHODS[_name] = {
        "label": f"default with futility {_f} (z {_fz:g}), candidate gate {_g} (z {_z:g})",
        "kind": "snn",
        "make": check_variant(_f, _g, _z, _fz),
    }
DEFAULT_METHODS = [
    m
    for m in METHODS
    if m != "ablation_temperature_3" and m not in TUNING and m not in HIDDEN_LEVERS
]


def available(method: str) -> bool:
    need = METHODS[method].get("needs")
    if not need:
        return True
    try:
        __import__(need)
        return True
    except ImportError:
        return False


def network_size(method: str, env_id: str) -> tuple[int, int]:
    """(neurons, parameters) of the network a method trains: the SNN's inputs + hidden LIF
    neurons + outputs and its theta; DQN's inputs + hidden units + outputs and its weights and
    biases (the paper's headline is the few neurons)."""
    env = sm.ENVS[env_id]
    obs, actions = env["obs_dim"], env["n_actions"]
    m = METHODS[method]
    if m["kind"] == "dqn":
        sizes = [obs, *m["arch"](env_id), actions]
        params = sum(a * b + b for a, b in zip(sizes, sizes[1:]))
        return sum(sizes), params
    cfg = m["make"](env_id)
    shape = LifShape(
        obs, actions, int(cfg.get("hidden_neurons", 0)), bool(cfg.get("hidden_skip", False))
    )
    return shape.n_neurons, shape.n_params


def method_config_text(method: str, env_id: str) -> str:
    m = METHODS[method]
    if m["kind"] == "dqn":
        zoo = ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in sm.ZOO_DQN[env_id].items()
        )
        return f"net_arch={m['arch'](env_id)}, rl-zoo: {zoo}"
    cfg = m["make"](env_id)
    scale = f"input_scale={cfg.get('input_scale', input_scale_for(env_id))}"
    if cfg["kind"] == "mh":
        chains = f", chains={cfg['chains']}" if cfg.get("chains", 1) > 1 else ""
        hidden = f", hidden_neurons={cfg['hidden_neurons']}" if cfg.get("hidden_neurons") else ""
        hidden += ", hidden_skip=True" if cfg.get("hidden_skip") else ""
        chip = f", device={cfg['device'].as_dict()}" if cfg.get("device") is not None else ""
        return f"{_describe_mh(cfg)}{chains}{hidden}{chip}, {scale}"
    return ", ".join(
        [f"{k}={v}" for k, v in cfg.items() if k not in ("kind", "input_scale")] + [scale]
    )
