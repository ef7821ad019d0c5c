"""The methods and the evaluation protocol of the sample-efficiency study (tools/study.py).

Everything SNN-based (MH, random search, hill-climber, CMA-ES) runs through one `Engine` per
env: the project's `BatchEvaluator` (the same LifPool SNN and episode runners as `make train`),
driven asynchronously so that the runs of all seeds, their validation checks and their tests
share one batch of env slots.  Each run only ever sees its own returns, so its result does not
depend on what else runs in the batch (every slot is computed bit for bit independently).

Protocol ("Honest plant budget"), the one `make train` runs (snn_mh_core.trainer), applied
identically to every method:

* three disjoint seed streams (snn_mh_core.seeds): training episode k of run seed S on
  `train_seed(S, k)` = S*10^6 + k; validation episode j of the run on `validation_seed(j)` =
  4*10^9 + j (every check sees fresh seeds); test episode i on `seeds_for_test(n)[i]` =
  4.1*10^9 + i;
* the budget counts plant episodes: training + validation (re-evaluations, several episodes per
  candidate and CMA-ES populations included); a training step runs only if the budget left
  covers it, a validation block is cut to the budget left;
* a method exposes its then-best (what it would return if stopped now) and that best's
  training score.  After a training step, a then-best not checked before whose training score
  reaches the candidate bar (`snn_mh_core.trainer.candidate_bar`: the Trainer's own rule, with
  the default candidate_margin) becomes a candidate: the method is paused and a
  `snn_mh_core.validation.SequentialCheck` with the project default `CheckConfig()` runs it on
  validation seeds, block by block, until PASS or FAIL (or the budget ends).  The first PASS
  stops the run; plant episodes to solve = training + validation episodes run until it;
  training episodes to solve = training episodes run when the candidate became then-best;
* the run returns the passed candidate, else its final then-best; that is tested once on
  `test_episodes` (1000) test seeds, and no decision reads a test return (the test is issued
  only after the run has stopped).

MH runs are `snn_mh_core.chains.ChainSet` itself (make train's job queue, chains = 1) whose jobs
run in the Engine, so they play exactly the seeds, roles and decisions of `make train` with the
same config; the other methods run under `Protocol`, the same rule written once outside the
Trainer.  DQN (Stable-Baselines3, .venv-study only) runs the same `Protocol` synchronously.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from snn_mh_core.batches import make_batch
from snn_mh_core.chains import ChainSet
from snn_mh_core.config import TrainConfig
from snn_mh_core.episode_runner import env_info
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.mh import BlockScales, MHConfig
from snn_mh_core.seeds import seeds_for_test, train_seed, validation_seed
from snn_mh_core.trainer import candidate_bar
from snn_mh_core.validation import CheckConfig, SequentialCheck, Verdict

TEST_EPISODES = 1000

ENVS = {
    "CartPole-v1": {
        "budget": 400,
        "threshold": 475.0,
        "shift": 0.0,
        "neurons": 6,
        "obs_dim": 4,
        "n_actions": 2,
    },
    "Acrobot-v1": {
        "budget": 500,
        "threshold": -100.0,
        "shift": 501.0,
        "neurons": 9,
        "obs_dim": 6,
        "n_actions": 3,
    },
}


# make train's MH config before issue #6 (MHConfig's defaults then), pinned for the comparison
PREVIOUS_DEFAULT_MH = dict(
    proposal_std=0.3,
    prior_std=1.0,
    acceptance="tempered",
    temperature=10.0,
    best="sample_mean",
    best_min_episodes=3,
    independence_prob=0.0,
)


# -- the asynchronous engine ---------------------------------------------------------------------
class _Group:
    __slots__ = ("returns", "steps", "left", "callback")

    def __init__(self, n, callback):
        self.returns = [None] * n
        self.steps = [0] * n
        self.left = n
        self.callback = callback


class _Episode:
    __slots__ = ("group", "index", "theta", "seed")

    def __init__(self, group, index, theta, seed):
        self.group, self.index, self.theta, self.seed = group, index, theta, seed


class Engine:
    """Episodes of many independent runs in one BatchEvaluator (its LifPool and env slots).

    submit(jobs, callback): jobs = [(theta, seed), ...]; callback(returns, steps) once all are
    done, in job order (it may submit more).  run() steps until no job is left."""

    def __init__(
        self,
        env_id: str,
        batch_size: int = 64,
        sim_steps: int = 8,
        input_scale=None,
        hidden_neurons: int = 0,
        device=None,
        hidden_skip: bool = False,
    ):
        # the numpy CartPole / Acrobot batches at any size (bit-exact with Gymnasium); device:
        # the emulated chip every episode runs on (snn_mh_core.lif.DeviceModel; None: ideal)
        self.evaluator = BatchEvaluator(
            env_id,
            batch_size,
            sim_steps,
            input_scale,
            device,
            vectorised=True,
            hidden_neurons=hidden_neurons,
            hidden_skip=hidden_skip,
        )
        self.shape = self.evaluator.shape
        self.info = self.evaluator.info
        self.n_params = self.evaluator.shape.n_params
        self._waiting: list[_Episode] = []  # submitted before run()
        self._running = False
        self.episodes = 0

    @property
    def steps(self) -> int:
        return self.evaluator.steps

    def submit(self, jobs, callback):
        group = _Group(len(jobs), callback)
        if not jobs:
            callback([], [])
            return
        episodes = [
            _Episode(group, i, np.asarray(theta, dtype=np.float64), int(seed))
            for i, (theta, seed) in enumerate(jobs)
        ]
        if self._running:
            self.evaluator.submit(episodes)
        else:
            self._waiting += episodes

    def run(self):
        todo, self._waiting, self._running = self._waiting, [], True
        try:
            self.evaluator.run(todo, self._finished)
        finally:
            self._running = False

    def _finished(self, episode: _Episode, episode_return: float, steps: int):
        group = episode.group
        group.returns[episode.index] = episode_return
        group.steps[episode.index] = steps
        group.left -= 1
        self.episodes += 1
        if group.left == 0:
            group.callback(group.returns, group.steps)

    def close(self):
        self.evaluator.close()


# -- the protocol, for methods outside the Trainer ------------------------------------------------
@dataclass
class Candidate:
    """A then-best under validation."""

    number: int  # 1, 2, ... in the run
    key: object  # the method's name for it (JSON-able)
    theta: object
    found_at: int  # training episodes run when it became the then-best
    check: SequentialCheck


class Protocol:
    """The Trainer's validation rule and plant budget for a method that is not an MH chain.

    The caller alternates: trained(returns, best) after each training step; then, while
    next_block() gives seeds, run the candidate on them and validated_block(returns); train
    again only while can_train(cost).  The order of decisions is the Trainer's: a candidate is
    checked right after the training step that made it, the method paused meanwhile."""

    def __init__(self, threshold, bounds, budget: int, config: CheckConfig | None = None):
        self.threshold = None if threshold is None else float(threshold)
        self.bounds = None if bounds is None else tuple(bounds)
        self.budget = int(budget)
        self.config = CheckConfig() if config is None else config
        self.bar = candidate_bar(self.threshold, self.bounds, TrainConfig.candidate_margin)
        self.training = 0
        self.validation = 0
        self.best_key = None
        self.found_at = 0
        self.checked: set = set()
        self.candidate: Candidate | None = None
        self.validated: Candidate | None = None
        self.solved_after: tuple[int, int] | None = None  # (training, validation) at the pass
        self.checks: list[dict] = []
        self.validation_rows: list[tuple[int, int, float]] = []  # (check, seed, return)
        self._block: list[int] = []

    def left(self) -> int:
        """Plant episodes (training + validation) the budget still allows."""
        return self.budget - self.training - self.validation

    def can_train(self, cost: int) -> bool:
        """Whether the method may run a training step of `cost` episodes now."""
        return self.validated is None and self.candidate is None and self.left() >= cost

    def trained(self, returns, best=None) -> None:
        """Count a training step; best = (key, theta, training score) of the then-best after it
        (None: not a point where the method's then-best is read)."""
        self.training += len(returns)
        if best is None:
            return
        key, theta, score = best
        if key != self.best_key:
            self.best_key, self.found_at = key, self.training
        if (
            self.validated is None
            and self.threshold is not None
            and score is not None
            and score >= self.bar
            and key not in self.checked
        ):
            self.checked.add(key)
            theta = np.array(theta) if isinstance(theta, np.ndarray) else theta
            check = SequentialCheck(self.config, self.threshold, self.bounds)
            self.candidate = Candidate(len(self.checks) + 1, key, theta, self.found_at, check)
            self.checks.append(
                {
                    "check": self.candidate.number,
                    "key": key,
                    "after_training_episodes": self.training,
                    "episodes": 0,
                    "mean": None,
                    "verdict": None,
                }
            )

    def next_block(self) -> list[int]:
        """Validation seeds of the candidate's next block ([] if none is under check)."""
        cand = self.candidate
        if cand is None or self.validated is not None:
            return []
        size = min(cand.check.next_block(), self.left())
        if size <= 0:  # out of budget mid-check: not validated
            self.checks[-1]["verdict"] = "budget"
            self.candidate = None
            return []
        self._block = [validation_seed(self.validation + i) for i in range(size)]
        return list(self._block)

    def validated_block(self, returns) -> Verdict | None:
        cand = self.candidate
        verdict = cand.check.add(returns)
        self.validation += len(self._block)
        self.validation_rows += [(cand.number, s, float(r)) for s, r in zip(self._block, returns)]
        record = self.checks[-1]
        record.update(episodes=cand.check.n, mean=cand.check.mean)
        if verdict is not None:
            record["verdict"] = str(verdict)
            self.candidate = None
            if verdict == Verdict.PASS:
                self.validated = cand
                self.solved_after = (self.training, self.validation)
        return verdict

    def summary(self) -> dict:
        passed = self.validated
        return {
            "training_episodes": self.training,
            "validation_episodes": self.validation,
            "plant_episodes": self.training + self.validation,
            "validated": passed is not None,
            "plant_episodes_to_solve": None if passed is None else sum(self.solved_after),
            "training_episodes_to_solve": None if passed is None else passed.found_at,
            "checks": self.checks,
        }


def plant_time(training_steps: int, validation_steps: int, control_period_s) -> dict:
    """A run's plant steps and plant time (training + validation: what the budget pays) [s],
    with the env's control period (snn_mh_core.episode_runner.control_period_of)."""
    steps = {"training": int(training_steps), "validation": int(validation_steps)}
    total = steps["training"] + steps["validation"]
    return {
        "plant_steps": steps,
        "plant_time_s": total * control_period_s if control_period_s else None,
    }


def _result(seed, threshold, counts: dict, returned_key, train_returns, test_returns, extra):
    """One run's figures (the same keys for every method)."""
    test = np.asarray(test_returns, dtype=np.float64)
    mean = float(test.mean()) if test.size else None
    return {
        "seed": seed,
        **counts,
        "returned_best": returned_key,
        "test_episodes": int(test.size),
        "test_mean": mean,
        "test_std": float(test.std()) if test.size else None,
        "test_min": float(test.min()) if test.size else None,
        "solved": bool(mean is not None and mean >= threshold),
        "best_train_episode": float(max(train_returns)) if train_returns else None,
        "first_train_episode_at_threshold": next(
            (i + 1 for i, r in enumerate(train_returns) if r >= threshold), None
        ),
        "train_returns": [float(r) for r in train_returns],
        **extra,
    }


# -- MH: make train's own job queue in the Engine ---------------------------------------------
def train_config(cfg: dict, budget: int, test_episodes: int) -> TrainConfig:
    """make train's TrainConfig for an MH method of the study: the method's chain settings, the
    study's budget and test size; validation, stop_when_solved and the check are the project
    defaults (chains, the check and the candidate gate too, unless the method sets them)."""
    return TrainConfig(
        episodes=budget,
        evals_per_iteration=int(cfg.get("evals_per_iteration", 1)),
        common_random_numbers=bool(cfg.get("common_random_numbers", True)),
        test_episodes=test_episodes,
        chains=int(cfg.get("chains", 1)),
        candidate_min_episodes=int(
            cfg.get("candidate_min_episodes", TrainConfig.candidate_min_episodes)
        ),
        candidate_z=float(cfg.get("candidate_z", TrainConfig.candidate_z)),
        candidate_margin=float(cfg.get("candidate_margin", TrainConfig.candidate_margin)),
        check=cfg.get("check", CheckConfig()),
        mh=cfg["mh"],
    )


class TrainerRun:
    """One MH run: a ChainSet (as snn_mh_core.inprocess drives it) whose jobs run in the Engine."""

    def __init__(self, engine: Engine, cfg: dict, seed: int, budget: int, test_episodes: int):
        self.engine, self.seed = engine, seed
        info = engine.info
        self.threshold = info["reward_threshold"]
        self.control_period_s = info.get("control_period_s")
        config = train_config(cfg, budget, test_episodes)
        self.chains = ChainSet(
            config,
            engine.n_params,
            seed,
            self.threshold,
            info.get("return_bounds"),
            scales=BlockScales.of(
                config.mh, getattr(engine, "shape", None) and engine.shape.layout()
            ),
        )
        self._issue()

    def _issue(self):
        jobs = self.chains.next_jobs()
        if jobs:
            self.engine.submit(
                [(j.theta, j.seed) for j in jobs], lambda r, s: self._back(jobs, r, s)
            )

    def _back(self, jobs, returns, steps):
        for job, r, n in zip(jobs, returns, steps):
            self.chains.record_result(job.episode_id, r, n)
        self._issue()

    def result(self) -> dict:
        t = self.chains
        assert t.done, "run not finished"
        checks: dict[int, dict] = {}
        for _, row in t.validation_rows:
            rec = checks.setdefault(
                row.check,
                {
                    "check": row.check,
                    "key": row.proposal_id,
                    "after_training_episodes": row.after_training_episodes,
                    "returns": [],
                    "verdict": "budget",  # no verdict: cut by the budget
                },
            )
            rec["returns"].append(row.episode_return)
            if row.verdict:
                rec["verdict"] = row.verdict
        for rec in checks.values():
            returns = rec.pop("returns")
            rec["episodes"], rec["mean"] = len(returns), float(np.mean(returns))
        counts = {
            "training_episodes": t.episodes_run,
            "validation_episodes": t.validation_run,
            "plant_episodes": t.episodes_run + t.validation_run,
            "validated": t.plant_episodes_to_solve is not None,
            "plant_episodes_to_solve": t.plant_episodes_to_solve,
            "training_episodes_to_solve": t.episodes_to_solve,
            "checks": list(checks.values()),
        }
        steps = t.plant_steps()
        counts.update(plant_time(steps["training"], steps["validation"], self.control_period_s))
        chain = t.best_chain
        extra = {
            "acceptance_rate": t.acceptance_rate,
            "clamped": t.clamped_likelihoods,
            "final_proposal_std": float(chain.proposal_scale),
        }
        return _result(
            self.seed,
            self.threshold,
            counts,
            t.final_eval["proposal_id"],
            [r.episode_return for r in t.rows],
            t.final_eval["returns"],
            extra,
        )


# -- the other SNN methods: ask / tell, with their then-best ----------------------------------
class RandomSearch:
    """theta ~ N(0, prior_std^2 I), each scored on `evals` episodes; then-best = the highest
    mean (first wins), its training score that mean."""

    def __init__(self, cfg: dict, n_params: int, seed: int):
        self.std, self.evals = float(cfg.get("prior_std", 1.0)), int(cfg.get("evals", 1))
        self.n_params, self.seed = n_params, seed
        self.rng = np.random.default_rng([seed, 0x8A5D])
        self.k = 0
        self.best_key, self.best_theta, self.best_score = None, None, None

    def cost(self) -> int:
        return self.evals

    def ask(self):
        self._theta = self.rng.normal(0.0, self.std, self.n_params)
        seeds = [train_seed(self.seed, self.k + j) for j in range(self.evals)]
        self.k += self.evals
        return [(self._theta, s) for s in seeds]

    def tell(self, returns):
        mean = float(np.mean(returns))
        if self.best_score is None or mean > self.best_score:
            self.best_key, self.best_theta, self.best_score = self.k, self._theta, mean

    def extra(self) -> dict:
        return {}


class HillClimber:
    """(1+1) hill-climber: theta' = theta + sigma N(0, I); theta and theta' both scored on the
    same `evals` fresh seeds each iteration; theta' replaces theta iff R(theta') >= R(theta).
    Then-best = the current theta, its training score its mean return in the latest
    iteration."""

    def __init__(self, cfg: dict, n_params: int, seed: int):
        self.sigma, self.evals = float(cfg.get("proposal_std", 0.3)), int(cfg.get("evals", 1))
        prior_std = float(cfg.get("prior_std", 1.0))
        self.n_params, self.seed = n_params, seed
        self.rng = np.random.default_rng([seed, 0x4C1B])
        self.best_theta = np.random.default_rng([seed, 0x5EED]).normal(0.0, prior_std, n_params)
        self.best_key, self.best_score, self.k = 0, None, 0

    def cost(self) -> int:
        return 2 * self.evals

    def ask(self):
        self._prop = self.best_theta + self.rng.normal(0.0, self.sigma, self.n_params)
        seeds = [train_seed(self.seed, self.k + j) for j in range(self.evals)]
        self.k += self.evals
        return [(self._prop, s) for s in seeds] + [(self.best_theta, s) for s in seeds]

    def tell(self, returns):
        r_prop = float(np.mean(returns[: self.evals]))
        r_cur = float(np.mean(returns[self.evals :]))
        if r_prop >= r_cur:
            self.best_key, self.best_theta, self.best_score = self.k, self._prop, r_prop
        else:
            self.best_score = r_cur

    def extra(self) -> dict:
        return {}


class CMAES:
    """pycma CMA-ES: x0 = a prior draw, sigma0, default population 4 + 3 ln n; every candidate
    scored on one fresh episode (all counted).  Then-best = the distribution mean (xfavorite,
    a new one every generation), its training score the mean return of the latest generation
    (the evidence for that mean)."""

    def __init__(self, cfg: dict, n_params: int, seed: int):
        import cma

        prior_std = float(cfg.get("prior_std", 1.0))
        x0 = np.random.default_rng([seed, 0x5EED]).normal(0.0, prior_std, n_params)
        opts = {"seed": seed + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0}
        if cfg.get("popsize"):
            opts["popsize"] = int(cfg["popsize"])
        self.es = cma.CMAEvolutionStrategy(x0, float(cfg.get("sigma0", 0.5)), opts)
        self.seed, self.k, self.generation = seed, 0, 0
        self.best_key, self.best_theta, self.best_score = 0, np.array(self.es.mean), None

    def cost(self) -> int:
        return self.es.popsize

    def ask(self):
        self._xs = self.es.ask()
        jobs = [(x, train_seed(self.seed, self.k + j)) for j, x in enumerate(self._xs)]
        self.k += len(jobs)
        return jobs

    def tell(self, returns):
        self.es.tell(self._xs, [-r for r in returns])
        self.generation += 1
        self.best_key = self.generation
        self.best_theta = np.array(self.es.result.xfavorite)
        self.best_score = float(np.mean(returns))

    def extra(self) -> dict:
        return {"generations": self.generation}


METHOD_KINDS = {"random_search": RandomSearch, "hill_climber": HillClimber, "cmaes": CMAES}


class ProtocolRun:
    """One non-MH method on one env and seed, under `Protocol`, inside an Engine."""

    def __init__(
        self,
        engine: Engine,
        method,
        seed: int,
        budget: int,
        test_episodes: int = TEST_EPISODES,
        check_config: CheckConfig | None = None,
    ):
        self.engine, self.method, self.seed = engine, method, seed
        info = engine.info
        self.threshold = info["reward_threshold"]
        self.protocol = Protocol(self.threshold, info.get("return_bounds"), budget, check_config)
        self.control_period_s = info.get("control_period_s")
        self.steps = {"training": 0, "validation": 0}
        self.test_episodes = test_episodes
        self.train_returns: list[float] = []
        self.returned_key = None
        self.test_returns: list[float] | None = None
        self._step()

    def _step(self):
        p = self.protocol
        seeds = p.next_block()
        if seeds:
            theta = p.candidate.theta
            self.engine.submit([(theta, s) for s in seeds], self._validated)
        elif p.can_train(self.method.cost()):
            self.engine.submit(self.method.ask(), self._trained)
        else:
            self._test()

    def _trained(self, returns, steps):
        self.steps["training"] += sum(steps)
        m = self.method
        self.train_returns += returns
        m.tell(returns)
        self.protocol.trained(returns, (m.best_key, m.best_theta, m.best_score))
        self._step()

    def _validated(self, returns, steps):
        self.steps["validation"] += sum(steps)
        self.protocol.validated_block(returns)
        self._step()

    def _test(self):
        """The returned parameters on the test seeds; issued after the last decision."""
        passed = self.protocol.validated
        if passed is not None:
            self.returned_key, theta = passed.key, passed.theta
        else:
            self.returned_key, theta = self.method.best_key, self.method.best_theta
        if theta is None:
            raise RuntimeError("the budget allowed no training step")
        seeds = seeds_for_test(self.test_episodes)

        def done(returns, _steps):
            self.test_returns = list(returns)

        self.engine.submit([(theta, s) for s in seeds], done)

    def result(self) -> dict:
        assert self.test_returns is not None, "run not finished"
        return _result(
            self.seed,
            self.threshold,
            {
                **self.protocol.summary(),
                **plant_time(
                    self.steps["training"], self.steps["validation"], self.control_period_s
                ),
            },
            self.returned_key,
            self.train_returns,
            self.test_returns,
            self.method.extra(),
        )


def run_snn_method(
    env_id: str,
    method: dict,
    seeds,
    budget: int | None = None,
    test_episodes: int = TEST_EPISODES,
    batch_size: int = 64,
    input_scale=None,
    engine_factory=None,
) -> list[dict]:
    """All seeds of one SNN method on one env, together in one Engine."""
    budget = budget or ENVS[env_id]["budget"]
    scale = method.get("input_scale") if input_scale is None else input_scale  # None: the task's
    hidden = int(method.get("hidden_neurons", 0))  # the network's hidden layer (0: the paper's)
    extra = {"device": method["device"]} if method.get("device") is not None else {}
    if method.get("hidden_skip"):  # its skip path (snn_mh_core.lif.Architecture)
        extra["hidden_skip"] = True
    engine = (engine_factory or Engine)(
        env_id, batch_size, input_scale=scale, hidden_neurons=hidden, **extra
    )
    try:
        if method["kind"] == "mh":
            runs = [TrainerRun(engine, method, s, budget, test_episodes) for s in seeds]
        else:
            kind = METHOD_KINDS[method["kind"]]
            runs = [
                ProtocolRun(engine, kind(method, engine.n_params, s), s, budget, test_episodes)
                for s in seeds
            ]
        engine.run()
        out = [r.result() for r in runs]
        for o in out:
            o["env_steps_total"] = engine.steps
        return out
    finally:
        engine.close()


# -- configs ------------------------------------------------------------------------------------
def paper_config(env_id: str) -> dict:
    """Algorithm 1 as written: ratio R(W')/R(W_{n-1}) on shifted returns (c = 0 for CartPole, c =
    max_episode_steps + 1 = 501 for Acrobot), best = the proposal with the highest single return,
    one episode per role, independent episodes for W' and W_{n-1}; sigma 0.3, prior N(0, 1); the
    raw observation into W_in (input_scale 1: the paper scales nothing)."""
    return {
        "kind": "mh",
        "input_scale": 1.0,
        "common_random_numbers": False,
        "evals_per_iteration": 1,
        "mh": MHConfig(
            proposal_std=0.3,
            prior_std=1.0,
            acceptance="shifted",
            reward_shift=ENVS[env_id]["shift"],
            best="proposal_return",
            independence_prob=0.0,
            best_min_episodes=3,
        ),
    }


def current_default_config(env_id: str) -> dict:
    """config/mh_sampler.yaml as it was before the study (tempered T=10, sample_mean best)."""
    return {
        "kind": "mh",
        "common_random_numbers": True,
        "evals_per_iteration": 1,
        "mh": MHConfig(**PREVIOUS_DEFAULT_MH),
    }


# -- Stable-Baselines3 DQN (optional: .venv-study only) -------------------------------------------
# rl-baselines3-zoo hyperparams/dqn.yml (CartPole-v1 "almost tuned", Acrobot-v1 "tuned").
ZOO_DQN = {
    "CartPole-v1": dict(
        n_timesteps=5e4,
        learning_rate=2.3e-3,
        batch_size=64,
        buffer_size=100000,
        learning_starts=1000,
        gamma=0.99,
        target_update_interval=10,
        train_freq=256,
        gradient_steps=128,
        exploration_fraction=0.16,
        exploration_final_eps=0.04,
    ),
    "Acrobot-v1": dict(
        n_timesteps=1e5,
        learning_rate=6.3e-4,
        batch_size=128,
        buffer_size=50000,
        learning_starts=0,
        gamma=0.99,
        target_update_interval=250,
        train_freq=4,
        gradient_steps=-1,
        exploration_fraction=0.12,
        exploration_final_eps=0.1,
    ),
}
DQN_EVAL_EVERY = 10  # the greedy network is a then-best every this many training episodes


def evaluate_policy(env_id: str, act, seeds, steps: list | None = None) -> list[float]:
    """Returns of the batch policy act(obs (R, O)) -> actions (R,) on the given seeds, all at once
    in the study's numpy env batch (the same envs and seeds as the SNN methods' episodes); each
    episode's step count is appended to `steps` if given."""
    if not len(seeds):
        return []
    envs = make_batch(env_id, len(seeds), vectorised=True)
    obs = np.stack([envs.begin(i, s) for i, s in enumerate(seeds)])
    active = np.arange(len(seeds))
    outcomes = [None] * len(seeds)
    while active.size:
        o, done = envs.step(active, act(obs[active]))
        obs[active] = o
        for slot in active[done].tolist():
            outcomes[slot] = envs.outcome(slot)
        active = active[~done]
    envs.close()
    if steps is not None:
        steps.extend(o.steps for o in outcomes)
    return [o.episode_return for o in outcomes]


def run_dqn(
    env_id: str,
    seed: int,
    net_arch,
    budget: int | None = None,
    test_episodes: int = TEST_EPISODES,
    eval_every: int | None = None,
) -> dict:
    """SB3 DQN with the zoo's hyperparameters and `net_arch`, within `budget` plant episodes
    (training episode k on train_seed(seed, k)).  The exploration schedule is the zoo's in env
    steps (fraction rescaled to our step cap).  Every `eval_every` training episodes its
    then-best is the current greedy network, with the mean of the last `eval_every` training
    returns as its training score; the Protocol checks it (training paused) and the first pass
    stops training.  DQN returns the passed network, else its final one."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    eval_every = eval_every or DQN_EVAL_EVERY
    budget = budget or ENVS[env_id]["budget"]
    zoo = dict(ZOO_DQN[env_id])
    zoo_steps = zoo.pop("n_timesteps")

    class Seeded(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.k, self.episodes, self.returns, self._ret = 0, 0, [], 0.0

        def reset(self, **kwargs):
            kwargs["seed"] = train_seed(seed, self.k)
            self.k += 1
            self._ret = 0.0
            return self.env.reset(**kwargs)

        def step(self, action):
            out = self.env.step(action)
            self._ret += float(out[1])
            if out[2] or out[3]:
                self.episodes += 1
                self.returns.append(self._ret)
            return out

    env = Seeded(gym.make(env_id))
    info = env_info(env, env_id)
    threshold = info["reward_threshold"]
    protocol = Protocol(threshold, info["return_bounds"], budget)
    max_steps = budget * env.spec.max_episode_steps
    zoo["exploration_fraction"] = zoo["exploration_fraction"] * zoo_steps / max_steps
    model = DQN(
        "MlpPolicy",
        env,
        seed=seed,
        verbose=0,
        device="cpu",
        policy_kwargs={"net_arch": list(net_arch)},
        **zoo,
    )

    def act(obs):
        with torch.no_grad():
            q = model.q_net(torch.as_tensor(obs, dtype=torch.float32))
        return q.argmax(dim=1).numpy()

    passed: dict = {}
    validation_steps: list[int] = []

    class Step(BaseCallback):
        def _on_step(self) -> bool:
            n = env.episodes
            if n > protocol.training:  # a training episode ended
                best = None
                if n % eval_every == 0:
                    best = (n, None, float(np.mean(env.returns[-eval_every:])))
                protocol.trained(env.returns[protocol.training : n], best)
                while seeds := protocol.next_block():  # training paused meanwhile
                    protocol.validated_block(evaluate_policy(env_id, act, seeds, validation_steps))
                if protocol.validated is not None and not passed:
                    passed["q_net"] = copy.deepcopy(model.q_net.state_dict())
            return protocol.can_train(1)

    model.learn(total_timesteps=max_steps, callback=Step())
    if passed:  # what DQN returns: the network that passed (training stopped there)
        model.q_net.load_state_dict(passed["q_net"])
    returned = protocol.validated.key if passed else env.episodes
    test = evaluate_policy(env_id, act, seeds_for_test(test_episodes))
    counts = {
        **protocol.summary(),
        # training steps: SB3's own count of env steps
        **plant_time(model.num_timesteps, sum(validation_steps), info.get("control_period_s")),
    }
    return _result(
        seed,
        threshold,
        counts,
        returned,
        env.returns,
        test,
        {"env_steps": int(model.num_timesteps), "eval_every": eval_every},
    )
