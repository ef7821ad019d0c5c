"""The methods and the evaluation protocol of the sample-efficiency study (tools/study.py).

Everything SNN-based (MH, random search, hill-climber, CMA-ES) runs through one
`Engine` per env: the project's `BatchEvaluator` (the same LifPool SNN and episode runners as
`make train`), driven asynchronously so that the chains of all seeds and the held-out checks
share one batch of env slots.  Each run only ever sees its own returns, so its result does not
depend on what else runs in the batch (every slot is computed bit for bit independently).

Protocol (issue #6), applied identically to every method:

* every training episode a method runs is counted (re-evaluations, several episodes per
  candidate, CMA-ES populations); training episode k of run seed S uses env seed S*10^6 + k;
* held-out evaluation: 100 episodes on seeds 10^12 + i (disjoint from every training seed);
* solved: held-out mean >= the env's Gymnasium reward_threshold;
* episodes-to-solve: the first training episode count after which the then-best parameters
  (what the method would return if stopped there) pass.  Every distinct then-best is checked
  (SNN methods: each time it changes; DQN: every `dqn_eval_every` episodes).  A check runs in
  chunks of 25 episodes and stops early only once the mean can no longer reach the threshold
  (the per-episode maximum is known: 500 for CartPole, 0 for Acrobot), so pass/fail is exact;
* methods run their whole budget (no held-out information ever reaches a method); the final
  held-out mean is that of the parameters returned at the end of the budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from snn_mh_core import seeds as seed_rules
from snn_mh_core.episode_runner import make_batch
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.mh import MHChain, MHConfig
from snn_mh_core.seeds import train_seed  # the trainer's seed rule, one definition

HELDOUT_EPISODES = 100
CHECK_CHUNK = 25

ENVS = {
    "CartPole-v1": {
        "budget": 400,
        "threshold": 475.0,
        "episode_max": 500.0,
        "shift": 0.0,
        "neurons": 6,
    },
    "Acrobot-v1": {
        "budget": 500,
        "threshold": -100.0,
        "episode_max": 0.0,
        "shift": 501.0,
        "neurons": 9,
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


def heldout_seeds(n: int | None = None) -> list[int]:
    """The trainer's held-out seeds (10^12 + i), 100 unless told."""
    return seed_rules.heldout_seeds(HELDOUT_EPISODES if n is None else n)


# -- the asynchronous engine ---------------------------------------------------------------------
class _Group:
    __slots__ = ("returns", "left", "callback")

    def __init__(self, n, callback):
        self.returns = [None] * n
        self.left = n
        self.callback = callback


class _Episode:
    __slots__ = ("group", "index", "theta", "seed")

    def __init__(self, group, index, theta, seed):
        self.group, self.index, self.theta, self.seed = group, index, theta, seed


class Engine:
    """Episodes of many independent runs in one BatchEvaluator (its LifPool and env slots).

    submit(jobs, callback): jobs = [(theta, seed), ...]; callback(returns) once all are done
    (it may submit more).  run() steps until no job is left."""

    def __init__(self, env_id: str, batch_size: int = 64, sim_steps: int = 8, input_scale=1.0):
        # the numpy CartPole / Acrobot batches at any size (bit-exact with Gymnasium)
        self.evaluator = BatchEvaluator(env_id, batch_size, sim_steps, input_scale, vectorised=True)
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
            callback([])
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

    def _finished(self, episode: _Episode, episode_return: float, _steps: int):
        group = episode.group
        group.returns[episode.index] = episode_return
        group.left -= 1
        self.episodes += 1
        if group.left == 0:
            group.callback(group.returns)

    def close(self):
        self.evaluator.close()


# -- runs: a method on one env and seed -----------------------------------------------------------
@dataclass
class RunState:
    """What a method exposes: training episodes run, its then-best (key, theta), its curve."""

    episodes: int = 0
    best_key: object = None
    best_theta: np.ndarray | None = None
    train_returns: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def mh_method(cfg: dict):
    """MH on MHChain (mh.py), with the Trainer's seed and CRN rules (training.py):
    cfg = {"mh": MHConfig, "evals_per_iteration": K, "common_random_numbers": bool}."""
    mh: MHConfig = cfg["mh"]
    K = int(cfg.get("evals_per_iteration", 1))
    crn = bool(cfg.get("common_random_numbers", True))

    def gen(state: RunState, n_params: int, seed: int, budget: int):
        chain = MHChain.from_prior(mh, n_params, seed)
        state.best_key, state.best_theta = 0, chain.best_theta.copy()
        used = 0
        while state.episodes + 2 * K <= budget:
            pid, proposal, current = chain.next_iteration()
            seeds_p = [train_seed(seed, used + k) for k in range(K)]
            seeds_c = seeds_p if crn else [train_seed(seed, used + K + k) for k in range(K)]
            used += K if crn else 2 * K
            returns = yield [(proposal, s) for s in seeds_p] + [(current, s) for s in seeds_c]
            chain.complete_iteration(returns[:K], returns[K:])
            state.episodes += 2 * K
            state.train_returns.extend(returns)
            bid = chain.best_proposal_id if chain.best_proposal_id is not None else 0
            state.best_key, state.best_theta = bid, chain.best_theta
        state.extra.update(
            acceptance_rate=chain.acceptance_rate,
            clamped=chain.clamped_likelihoods,
            final_proposal_std=float(getattr(chain, "proposal_scale", mh.proposal_std)),
        )

    return gen


def random_search_method(cfg: dict):
    """theta ~ N(0, prior_std^2 I), each scored on `evals` episodes; best = highest mean (first
    wins)."""
    std, evals = float(cfg.get("prior_std", 1.0)), int(cfg.get("evals", 1))

    def gen(state, n_params, seed, budget):
        rng = np.random.default_rng([seed, 0x8A5D])
        best, k = -math.inf, 0
        while state.episodes + evals <= budget:
            theta = rng.normal(0.0, std, n_params)
            returns = yield [(theta, train_seed(seed, k + j)) for j in range(evals)]
            k += evals
            state.episodes += evals
            state.train_returns.extend(returns)
            if np.mean(returns) > best:
                best = float(np.mean(returns))
                state.best_key, state.best_theta = k, theta

    return gen


def hill_climber_method(cfg: dict):
    """(1+1) hill-climber: theta' = theta + sigma N(0, I); theta and theta' both scored on the
    same `evals` fresh seeds each iteration; theta' replaces theta iff R(theta') >= R(theta).
    Best = the current theta."""
    sigma, evals = float(cfg.get("proposal_std", 0.3)), int(cfg.get("evals", 1))
    prior_std = float(cfg.get("prior_std", 1.0))

    def gen(state, n_params, seed, budget):
        rng = np.random.default_rng([seed, 0x4C1B])
        theta = np.random.default_rng([seed, 0x5EED]).normal(0.0, prior_std, n_params)
        state.best_key, state.best_theta, k, key = 0, theta, 0, 0
        while state.episodes + 2 * evals <= budget:
            prop = theta + rng.normal(0.0, sigma, n_params)
            seeds = [train_seed(seed, k + j) for j in range(evals)]
            k += evals
            returns = yield [(prop, s) for s in seeds] + [(theta, s) for s in seeds]
            state.episodes += 2 * evals
            state.train_returns.extend(returns)
            if np.mean(returns[:evals]) >= np.mean(returns[evals:]):
                theta, key = prop, k
            state.best_key, state.best_theta = key, theta

    return gen


def cmaes_method(cfg: dict):
    """pycma CMA-ES: x0 = a prior draw, sigma0, default population 4 + 3 ln n; every candidate
    scored on one fresh episode (all counted).  Best = the distribution mean (xfavorite),
    which changes every generation."""
    sigma0 = float(cfg.get("sigma0", 0.5))
    prior_std = float(cfg.get("prior_std", 1.0))
    popsize = cfg.get("popsize")

    def gen(state, n_params, seed, budget):
        import cma

        x0 = np.random.default_rng([seed, 0x5EED]).normal(0.0, prior_std, n_params)
        opts = {"seed": seed + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0}
        if popsize:
            opts["popsize"] = int(popsize)
        es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
        state.best_key, state.best_theta, k, gen_no = 0, np.array(es.mean), 0, 0
        while state.episodes + es.popsize <= budget:
            xs = es.ask()
            returns = yield [(x, train_seed(seed, k + j)) for j, x in enumerate(xs)]
            k += len(xs)
            state.episodes += len(xs)
            state.train_returns.extend(returns)
            es.tell(xs, [-r for r in returns])
            gen_no += 1
            state.best_key, state.best_theta = gen_no, np.array(es.result.xfavorite)

    return gen


METHOD_KINDS = {
    "mh": mh_method,
    "random_search": random_search_method,
    "hill_climber": hill_climber_method,
    "cmaes": cmaes_method,
}


# -- protocol: held-out checks of every distinct then-best ----------------------------------------
class HeldoutCheck:
    """100 held-out episodes in chunks; exact early rejection once the threshold is out of reach."""

    def __init__(self, env: dict, full: bool):
        self.env, self.full = env, full
        self.returns: list[float] = []
        self.next = 0
        self.verdict: bool | None = None

    def chunk(self):
        seeds = heldout_seeds()[self.next : self.next + CHECK_CHUNK]
        self.next += len(seeds)
        return seeds

    def add(self, returns) -> bool:
        """Add a chunk's returns; True when the check is complete."""
        self.returns.extend(returns)
        n = len(self.returns)
        if n >= HELDOUT_EPISODES:
            self.verdict = float(np.mean(self.returns)) >= self.env["threshold"]
            return True
        best_possible = (
            sum(self.returns) + self.env["episode_max"] * (HELDOUT_EPISODES - n)
        ) / HELDOUT_EPISODES
        if not self.full and best_possible < self.env["threshold"]:
            self.verdict = False
            return True
        return False

    @property
    def mean(self):
        return float(np.mean(self.returns)) if self.returns else math.nan


class ProtocolRun:
    """One method on one env and seed, with its held-out checks, inside an Engine."""

    def __init__(
        self, engine: Engine, env_id: str, method_gen, seed: int, budget: int, check_every_best=True
    ):
        self.engine, self.env_id, self.env = engine, env_id, ENVS[env_id]
        self.seed, self.budget = seed, budget
        self.state = RunState()
        self.events: list[
            tuple[int, object]
        ] = []  # (training episodes run, best key) when it changed
        self.checks: dict[object, HeldoutCheck] = {}
        self.thetas: dict[object, np.ndarray] = {}
        self.passed_at: int | None = None
        self.final: HeldoutCheck | None = None
        self.check_every_best = check_every_best
        self.gen = method_gen(self.state, engine.n_params, seed, budget)
        self._advance(None)

    def _advance(self, returns):
        try:
            jobs = self.gen.send(returns) if returns is not None else next(self.gen)
        except StopIteration:
            self._note_best()
            self._start_final()
            return
        self._note_best()
        self.engine.submit(jobs, self._advance)

    def _note_best(self):
        key = self.state.best_key
        if self.state.best_theta is None or (self.events and self.events[-1][1] == key):
            return
        self.events.append((self.state.episodes, key))
        self.thetas[key] = np.array(self.state.best_theta)
        if self.check_every_best and key not in self.checks and self.passed_at is None:
            self._start_check(key, full=False)

    def _start_check(self, key, full):
        check = HeldoutCheck(self.env, full)
        if not full:
            self.checks[key] = check
        theta = self.thetas[key]

        def on_chunk(returns):
            if not check.add(returns):
                self.engine.submit([(theta, s) for s in check.chunk()], on_chunk)
            elif not full and check.verdict:
                self.passed_at = self.state.episodes  # no more checks needed for episodes_to_solve

        self.engine.submit([(theta, s) for s in check.chunk()], on_chunk)
        return check

    def _start_final(self):
        key = self.events[-1][1]
        done = self.checks.get(key)
        if done is not None and len(done.returns) >= HELDOUT_EPISODES:
            self.final = done  # that best was already run on all 100 seeds
        else:
            self.final = self._start_check(key, full=True)

    def result(self) -> dict:
        # episodes_to_solve: first event (in training order) whose best passed; every event
        # before it was checked and failed (checks stop only after a confirmed pass).
        ets = None
        for episodes, key in self.events:
            c = self.checks.get(key)
            if c is None:
                break
            if c.verdict:
                ets = episodes
                break
        final_mean = self.final.mean
        solved_final = bool(final_mean >= self.env["threshold"])
        tr = self.state.train_returns
        return {
            "seed": self.seed,
            "episodes": self.state.episodes,
            "episodes_to_solve": ets,
            "solved": ets is not None,
            "heldout_mean": final_mean,
            "heldout_std": float(np.std(self.final.returns)),
            "final_solved": solved_final,
            "best_train_episode": float(max(tr)) if tr else math.nan,
            "first_train_episode_at_threshold": next(
                (i + 1 for i, r in enumerate(tr) if r >= self.env["threshold"]), None
            ),
            "best_changes": len(self.events),
            "checks_run": len(self.checks),
            "train_returns": [float(r) for r in tr],
            **self.state.extra,
        }


def run_snn_method(
    env_id: str,
    method: dict,
    seeds,
    budget: int | None = None,
    batch_size: int = 64,
    input_scale=None,
) -> list[dict]:
    """All seeds of one SNN method on one env, together in one Engine."""
    budget = budget or ENVS[env_id]["budget"]
    scale = method.get("input_scale", 1.0) if input_scale is None else input_scale
    engine = Engine(env_id, batch_size, input_scale=scale)
    try:
        make = METHOD_KINDS[method["kind"]](method)
        runs = [ProtocolRun(engine, env_id, make, s, budget) for s in seeds]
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
    one episode per role, independent episodes for W' and W_{n-1}; sigma 0.3, prior N(0, 1)."""
    return {
        "kind": "mh",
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
DQN_EVAL_EVERY = 10  # held-out check of the greedy policy every this many training episodes


def evaluate_policy_heldout(env_id: str, act, seeds) -> list[float]:
    """Returns of the batch policy act(obs (R, O)) -> actions (R,) on the given seeds, all at once
    in the study's numpy env batch (the same envs and seeds as the SNN methods' held-out runs)."""
    envs = make_batch(env_id, len(seeds), vectorised=True)
    obs = np.stack([envs.begin(i, s) for i, s in enumerate(seeds)])
    active = np.arange(len(seeds))
    returns = [None] * len(seeds)
    while active.size:
        o, done = envs.step(active, act(obs[active]))
        obs[active] = o
        for slot in active[done].tolist():
            returns[slot] = envs.outcome(slot).episode_return
        active = active[~done]
    envs.close()
    return returns


def run_dqn(
    env_id: str,
    seed: int,
    net_arch,
    budget: int | None = None,
    eval_every: int | None = None,
    heldout_n: int | None = None,
) -> dict:
    """SB3 DQN with the zoo's hyperparameters and `net_arch`, trained for `budget` episodes
    (episode k on seed S*10^6 + k).  The exploration schedule is the zoo's in env steps
    (fraction rescaled to our step cap).  The greedy policy is evaluated on the held-out seeds
    every `eval_every` episodes and at the end; the final network is what DQN returns."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    eval_every = eval_every or DQN_EVAL_EVERY
    env_cfg = ENVS[env_id]
    budget = budget or env_cfg["budget"]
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
    seeds = heldout_seeds(heldout_n)

    def act(obs):
        with torch.no_grad():
            q = model.q_net(torch.as_tensor(obs, dtype=torch.float32))
        return q.argmax(dim=1).numpy()

    evals: list[tuple[int, float]] = []

    class Stop(BaseCallback):
        def _on_step(self) -> bool:
            n = env.episodes
            if n and n % eval_every == 0 and (not evals or evals[-1][0] != n):
                evals.append((n, float(np.mean(evaluate_policy_heldout(env_id, act, seeds)))))
            return n < budget

    model.learn(total_timesteps=max_steps, callback=Stop())
    final = evaluate_policy_heldout(env_id, act, seeds)
    if not evals or evals[-1][0] != env.episodes:
        evals.append((env.episodes, float(np.mean(final))))
    ets = next((n for n, m in evals if m >= env_cfg["threshold"]), None)
    tr = env.returns
    return {
        "seed": seed,
        "episodes": env.episodes,
        "episodes_to_solve": ets,
        "solved": ets is not None,
        "heldout_mean": float(np.mean(final)),
        "heldout_std": float(np.std(final)),
        "final_solved": bool(np.mean(final) >= env_cfg["threshold"]),
        "best_train_episode": float(max(tr)) if tr else math.nan,
        "first_train_episode_at_threshold": next(
            (i + 1 for i, r in enumerate(tr) if r >= env_cfg["threshold"]), None
        ),
        "env_steps": int(model.num_timesteps),
        "eval_every": eval_every,
        "heldout_curve": evals,
        "train_returns": [float(r) for r in tr],
    }
