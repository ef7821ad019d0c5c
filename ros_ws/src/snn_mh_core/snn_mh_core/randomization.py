"""Domain randomisation of CartPole-v1: every episode on a different, unmeasured cart-pole rig.

Plain numpy (no ROS).  A controller trained on Gymnasium's CartPole-v1 sees exact states, an
instantaneous motor and one set of constants; a rig has encoders, a delayed motor and constants
nobody measured.  `RandomizedCartPoleBatch` runs CartPole-v1 with, per episode:

  sensors     the cart position x and pole angle θ are read as
                  reading = round((true + σ n) / q) q,      n ~ N(0, 1), q the encoder count
              and the velocities are finite differences of successive readings over the
              control period T (what rig firmware reports): ẋ_read = (x_k − x_{k−1}) / T.
  actuator    the command of step k reaches the cart d seconds after the step starts; before
              the first command of an episode the motor is off (F = 0).  d may exceed T: the
              commands queue up and take effect in order.
  physics     cart mass, pole mass, pole half-length and motor force drawn per episode.

The ranges come from a named profile (`PROFILES`) plus overrides, given as one string
(`parse_randomize`): ``rig``, ``rig:actuation_delay_s=0..0.03,force_n=8..12``, ``rig:substeps=10``.
docs/randomization.md gives the reasoning behind each range of the ``rig`` profile.

Every random draw of an episode comes from that episode's seed: the initial state exactly as
Gymnasium seeds CartPole (``default_rng(seed)``, U(±0.05)^4), the constants and the whole noise
sequence from ``default_rng([seed, RANDOMIZATION_TAG])`` at `begin`.  An episode's returns do
not depend on the batch size, its slot, or what else runs; so the ROS graph, the in-process mode
and a bag replay see the same episodes.

`CartPoleRigBatch` is the mechanics, sensors and motor queue shared with the rig emulator's
lockstep model (rig_emulator.lockstep): B slots, each with its own constants, vectorised over
the batch, written operation for operation as rig_emulator.cartpole_rig.CartPoleRig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from snn_mh_core.episode_runner import NumpyBatch
from snn_mh_core.params import in_range, one_of, param, validate
from snn_mh_core.seeds import is_test_seed

RANDOMIZATION_TAG = 0x52A4D  # second word of every episode's perturbation seed
N_STATE = 4  # x, ẋ, θ, θ̇ (CartPole-v1's observation order)
DELAY_TOLERANCE = 1e-9  # a command due within 1e-9 of a sub-step boundary acts from that sub-step


PROFILE_NAMES = ("nominal", "rig", "rig_hold")
INITIAL_STATE = ["initial_x_m", "initial_x_dot_m_s", "initial_theta_rad", "initial_theta_dot_rad_s"]


def range_rule(lo: float, hi: float):
    """A (low, high) pair with lo <= low <= high <= hi: the range a value is drawn from."""

    def check(value) -> bool:
        return (
            len(value) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            and all(math.isfinite(v) for v in value)
            and lo <= value[0] <= value[1] <= hi
        )

    return check, f"a range low..high with {lo} <= low <= high <= {hi}"


def _range(default, description, lo, hi):
    return param(default, description, range_rule(lo, hi), kind=tuple)


@dataclass(frozen=True)
class Randomization:
    """How each CartPole-v1 episode is perturbed.  Range fields are (low, high): a value is drawn
    uniformly from it per episode (low == high: fixed).  The defaults are no perturbation at
    all; profiles (`PROFILES`) set the ranges.  docs/randomization.md explains the `rig` ones."""

    profile: str = param(
        "nominal", "the profile these settings started from", one_of(PROFILE_NAMES)
    )
    cart_mass_kg: tuple = _range((1.0, 1.0), "cart mass m_c [kg]", 0.01, 100.0)
    pole_mass_kg: tuple = _range((0.1, 0.1), "pole mass m_p [kg]", 0.001, 10.0)
    pole_half_length_m: tuple = _range((0.5, 0.5), "pole half-length l [m]", 0.01, 10.0)
    force_n: tuple = _range((10.0, 10.0), "motor force |F| of either action [N]", 0.01, 1000.0)
    actuation_delay_s: tuple = _range(
        (0.0, 0.0), "step start -> force at the cart, may exceed T [s]", 0.0, 0.2
    )
    position_noise_std_m: tuple = _range((0.0, 0.0), "cart position noise, std [m]", 0.0, 1.0)
    angle_noise_std_rad: tuple = _range((0.0, 0.0), "pole angle noise, std [rad]", 0.0, 1.0)
    position_resolution_m: tuple = _range(
        (0.0, 0.0), "linear encoder count [m] (0: exact)", 0.0, 1.0
    )
    angle_resolution_rad: tuple = _range(
        (0.0, 0.0), "rotary encoder count [rad] (0: exact)", 0.0, 1.0
    )
    # The initial state, drawn per component from default_rng(seed) as Gymnasium draws it (the
    # defaults are Gymnasium's U(-0.05, 0.05)^4, bit for bit); not among `ranges`.
    initial_x_m: tuple = _range((-0.05, 0.05), "initial cart position x0 [m]", -2.4, 2.4)
    initial_x_dot_m_s: tuple = _range((-0.05, 0.05), "initial cart velocity [m/s]", -10.0, 10.0)
    initial_theta_rad: tuple = _range((-0.05, 0.05), "initial pole angle [rad]", -0.2, 0.2)
    initial_theta_dot_rad_s: tuple = _range(
        (-0.05, 0.05), "initial pole angular velocity [rad/s]", -10.0, 10.0
    )
    truncation_penalty: float = param(
        0.0,
        "c: a truncated episode's return loses c * min(|x| / 2.4 m, 1), where the cart was "
        "left (0: CartPole-v1's return)",
        in_range(0.0, 100.0),
    )
    angle_penalty: float = param(
        0.0,
        "k: every step's reward is 1 - k * min(|θ| / 12°, 1)², the pole's lean at the step's "
        "end (0: CartPole-v1's +1)",
        in_range(0.0, 1.0),
    )
    finite_difference_velocities: bool = param(
        False, "velocities are differences of successive readings over T (else the true ones)"
    )
    substeps: int = param(
        10, "physics sub-steps per control period (semi-implicit Euler)", in_range(1, 1000)
    )

    def __post_init__(self):
        validate(self)
        for name in self.ranges + INITIAL_STATE:  # (1, 2) and (1.0, 2.0) mean the same range
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))

    @property
    def ranges(self) -> list[str]:
        """The range fields of the plant, in the order their values are drawn."""
        return [
            f.name
            for f in fields(self)
            if f.type in ("tuple", tuple) and f.name not in INITIAL_STATE
        ]

    def initial_state(self, seed: int) -> np.ndarray:
        """The episode's initial state (x, ẋ, θ, θ̇): default_rng(seed).uniform(low, high) of
        the initial_* ranges, Gymnasium's draw for its default U(-0.05, 0.05)^4."""
        low, high = zip(*(getattr(self, n) for n in INITIAL_STATE))
        return np.random.default_rng(int(seed)).uniform(low=low, high=high, size=(4,))

    def details(self, spec: str | None = None) -> dict:
        """What a plant announces in plant/info `details` (summary.json `config.plant`)."""
        out = {"randomize": spec if spec is not None else self.profile}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


# The profiles.  `rig`: "a cart-pole rig nobody has measured yet" -- ranges centred on the
# task's nominal constants with the uncertainty of a rig built to CartPole's description; the
# reasoning for every number is in docs/randomization.md.  None of them is read from the rig
# emulator's settings.
PROFILES = {
    "nominal": Randomization(),
    "rig": Randomization(
        profile="rig",
        cart_mass_kg=(0.7, 1.5),
        pole_mass_kg=(0.07, 0.13),
        pole_half_length_m=(0.35, 0.65),
        force_n=(7.5, 12.5),
        actuation_delay_s=(0.0, 0.03),
        position_noise_std_m=(0.0, 0.001),
        angle_noise_std_rad=(0.0, 0.003),
        position_resolution_m=(0.0, 0.0005),
        angle_resolution_rad=(2 * math.pi / 8192, 2 * math.pi / 1024),
        finite_difference_velocities=True,
    ),
}
# `rig_hold` (issue #33): the `rig` profile's rigs, each episode starting across the region a
# controller must recover from -- the cart up to 1 m off-centre and moving at up to 0.1 m/s --
# so that a controller that lets the cart drift falls within the episode instead of after it,
# and a score that sees where a truncated episode left the cart (a cart left at the end of the
# track loses 100 of its 500) and how far the pole leans in every step (a step at the angle
# limit earns 0.8, upright 1).  Chosen on tuning seeds 100-123 (docs/randomization.md).
PROFILES["rig_hold"] = replace(
    PROFILES["rig"],
    profile="rig_hold",
    initial_x_m=(-1.0, 1.0),
    initial_x_dot_m_s=(-0.1, 0.1),
    truncation_penalty=100.0,
    angle_penalty=0.2,
)

# What a test episode's start and score are on every profile: CartPole-v1's own (Gymnasium's
# U(±0.05)⁴ start, no truncation penalty); only the rig is the profile's.
TASK_FORM = PROFILES["nominal"]

SPEC_SYNTAX = (
    "PROFILE[:NAME=VALUE,...] with PROFILE one of "
    + ", ".join(PROFILE_NAMES)
    + "; a range is LOW..HIGH or one number"
)


def _numbers(text: str, name: str) -> tuple[float, float]:
    """'LOW..HIGH' or 'VALUE' -> (low, high)."""
    low, dots, high = text.partition("..")
    try:
        values = (float(low), float(high if dots else low))
    except ValueError:
        raise ValueError(f"randomize: {name}={text!r} is not a number or LOW..HIGH") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"randomize: {name}={text!r} is not finite")
    return values


def parse_randomize(spec: str) -> Randomization | None:
    """The settings a `randomize` string names: '' or 'none' -> None (plain CartPole-v1),
    'rig' -> PROFILES['rig'], 'rig:force_n=8..12,actuation_delay_s=0.01' -> the profile with
    those fields replaced.  Anything else: ValueError with one line saying what is wrong."""
    spec = spec.strip()
    if spec in ("", "none"):
        return None
    name, _, overrides = spec.partition(":")
    name = name.strip()
    if name not in PROFILES:
        raise ValueError(f"randomize: unknown profile {name!r} ({SPEC_SYNTAX})")
    base = PROFILES[name]
    kinds = {f.name: f.type for f in fields(Randomization) if f.name != "profile"}
    changes: dict = {}
    for item in filter(None, (part.strip() for part in overrides.split(","))):
        field_name, sep, text = item.partition("=")
        field_name, text = field_name.strip(), text.strip()
        if not sep or not text:
            raise ValueError(f"randomize: {item!r} is not NAME=VALUE ({SPEC_SYNTAX})")
        if field_name not in kinds:
            raise ValueError(
                f"randomize: unknown setting {field_name!r} (known: {', '.join(kinds)})"
            )
        if field_name in changes:
            raise ValueError(f"randomize: {field_name} given twice")
        kind = kinds[field_name]
        if kind in ("tuple", tuple):
            changes[field_name] = _numbers(text, field_name)
        elif kind in ("bool", bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"randomize: {field_name}={text!r} is not true or false")
            changes[field_name] = text.lower() in ("true", "1")
        elif kind in ("float", float):
            low, high = _numbers(text, field_name)
            if ".." in text:
                raise ValueError(f"randomize: {field_name}={text!r} is one number, not a range")
            changes[field_name] = low
        else:
            if not text.isdigit():
                raise ValueError(f"randomize: {field_name}={text!r} is not a whole number")
            changes[field_name] = int(text)
    try:
        return replace(base, **changes)
    except ValueError as exc:
        raise ValueError(f"randomize: {exc}") from None


# -- rigs drawn from a profile (the rig study's fleet) --------------------------------------------
# Which end of each range is the hard one for a controller: a longer delay, more noise, a
# coarser encoder.  The mechanics have no hard end (a light cart with a strong motor overshoots,
# a heavy one with a weak motor is slow), so all 8 corners of them are drawn.
HARD_END = {
    "actuation_delay_s": 1,
    "position_noise_std_m": 1,
    "angle_noise_std_rad": 1,
    "position_resolution_m": 1,
    "angle_resolution_rad": 1,
    "pole_mass_kg": 1,
}
MECHANICS = ("cart_mass_kg", "pole_half_length_m", "force_n")
PROFILE_DRAW_SEED = 33  # the fleet's fixed draw (issue #33)


def profile_rigs(randomization: Randomization, draws: int = 15, seed: int = PROFILE_DRAW_SEED):
    """A fixed set of rigs inside the profile's ranges, as [(name, {field: value})]:

    * "all low", "all high": every range at its lower, at its upper end;
    * 8 corners: every combination of the ends of cart mass, pole half-length and motor force,
      with delay, sensor noise, encoder counts and pole mass at their hard end (HARD_END);
    * `draws` rigs drawn uniformly from the ranges by default_rng(seed), as training draws
      them (in `ranges` order).

    Fixed ranges (low == high) give the same value everywhere, so duplicates are dropped."""
    names = randomization.ranges
    low = {n: getattr(randomization, n)[0] for n in names}
    high = {n: getattr(randomization, n)[1] for n in names}
    rigs = [("all low", low), ("all high", high)]
    for ends in range(8):
        values = {n: getattr(randomization, n)[HARD_END.get(n, 0)] for n in names}
        for bit, name in enumerate(MECHANICS):
            values[name] = getattr(randomization, name)[(ends >> (2 - bit)) & 1]
        label = ", ".join(
            f"{short} {'high' if (ends >> (2 - b)) & 1 else 'low'}"
            for b, short in enumerate(("cart mass", "length", "force"))
        )
        rigs.append((f"corner: {label}", values))
    rng = np.random.default_rng(seed)
    for i in range(draws):
        rigs.append(
            (f"draw {i}", {n: float(rng.uniform(*getattr(randomization, n))) for n in names})
        )
    seen, out = set(), []
    for name, values in rigs:
        key = tuple(values[n] for n in names)
        if key not in seen:
            seen.add(key)
            out.append((name, {n: float(values[n]) for n in names}))
    return out


# -- the batch -----------------------------------------------------------------------------------
class CartPoleRigBatch(NumpyBatch):
    """B cart-poles with a rig's sensors and motor, each slot with its own constants.

    Mechanics (Barto, Sutton & Anderson 1983 with Florian's 2007 correction, as Gymnasium's
    CartPole), for cart mass m_c, pole mass m_p, half-length l, force F = ±force:

        temp = (F + m_p l θ̇² sin θ) / (m_c + m_p)
        θ̈    = (g sin θ − cos θ · temp) / (l (4/3 − m_p cos² θ / (m_c + m_p)))
        ẍ    = temp − m_p l θ̈ cos θ / (m_c + m_p)

    integrated with semi-implicit Euler over `substeps` sub-steps of dt = T / substeps per
    control period (velocities first:  ẋ ← ẋ + dt ẍ,  x ← x + dt ẋ, the same for θ), so a
    command can take effect inside a period.  Command i (of step i) acts from absolute sub-step
    i · substeps + L_i, L_i = ceil(delay_i / dt): the slot's `first_lag` for i = 0, its `lag`
    after.  A period holds at most one change of force (commands are T apart); until the first
    command acts the motor is off.

    Readings at `begin` and after every period: x and θ with noise and quantisation as above;
    the differentiator's first reading is of the state extrapolated one period back,
    (x − T ẋ, θ − T θ̇), as the rig emulator's firmware has it.  Termination on the true state
    (|x| > x_limit, |θ| > θ_limit), +1 per step including the terminating one, truncation at
    max_episode_steps (TimeLimit's rule).  Two per-slot weights change the score (both 0, the
    task's, unless a subclass sets them):

        r_k = 1 − k · min(|θ_k| / θ_limit, 1)²            the step's reward (angle_weight k)
        R   = Σ r_k − min(c · min(|x_T| / x_limit, 1), Σ r_k)  if truncated, not terminated
                                                            (penalty c: where the cart was left)

    Subclasses draw an episode in `begin` and hand it to `_load`.
    """

    def __init__(
        self,
        info: dict,
        batch_size: int,
        substeps: int,
        max_lag_periods: int,
        control_period_s: float = 0.02,
        physics_dt_s: float | None = None,
        gravity: float = 9.8,
        x_limit: float = 2.4,
        theta_limit: float = 12 * 2 * math.pi / 360,
        finite_difference_velocities: bool = True,
    ):
        super().__init__(dict(info, control_period_s=control_period_s), batch_size, N_STATE)
        self.substeps = int(substeps)
        self.period = float(control_period_s)
        self.dt = physics_dt_s if physics_dt_s is not None else self.period / self.substeps
        self.gravity, self.x_limit, self.theta_limit = gravity, x_limit, theta_limit
        self.finite_difference = bool(finite_difference_velocities)
        B = batch_size
        # Per slot, gathered once per step: [m_p, l, m_c + m_p, m_p l, |F|]
        self.physics = np.tile([0.1, 0.5, 1.1, 0.05, 10.0], (B, 1))
        self.sensors = np.zeros((B, 4))  # [σ_x, σ_θ, q_x, q_θ] (q = 0: exact)
        # Per slot: [lag // n, lag % n, first_lag // n, first_lag % n] of the motor queue
        self.schedule = np.zeros((B, 4), dtype=np.int64)
        self.history = np.zeros((B, max_lag_periods + 2), dtype=np.int64)  # commands, ring
        self.force = np.zeros(B)  # force at the cart now
        self.noise = np.zeros((B, self.max_episode_steps + 2, 2))  # per reading: x, θ
        self.penalty = np.zeros(B)  # c per slot: a truncated return loses c min(|x|/x_lim, 1)
        self.angle_weight = np.zeros(B)  # k per slot: a step's reward is 1 - k min(|θ|/θ_lim, 1)²
        self.last_reading = np.zeros((B, 2))

    def lag_of(self, delay_s: float) -> int:
        """Sub-steps from a command to its force: the first sub-step starting at or after it."""
        return max(0, math.ceil(float(delay_s) / self.dt - DELAY_TOLERANCE))

    # -- sensors ---------------------------------------------------------------------------
    def _read(self, slots, x, theta, index):
        """Encoder readings (R, 2) of x and θ with the noise of reading number `index` (R,)."""
        sensors = self.sensors[slots]
        reading = np.stack([x, theta], axis=1) + sensors[:, :2] * self.noise[slots, index]
        counts = sensors[:, 2:]
        quantised = np.round(reading / np.where(counts > 0, counts, 1.0)) * counts
        return np.where(counts > 0, quantised, reading)

    def _observe(self, slots, state, index) -> np.ndarray:
        reading = self._read(slots, state[:, 0], state[:, 2], index)
        if self.finite_difference:
            velocity = (reading - self.last_reading[slots]) / self.period
        else:
            velocity = state[:, 1::2]
        self.last_reading[slots] = reading
        return np.stack([reading[:, 0], velocity[:, 0], reading[:, 1], velocity[:, 1]], axis=1)

    # -- episodes --------------------------------------------------------------------------
    def _load(self, slot: int, seed: int, state, constants: dict, noise) -> np.ndarray:
        """Start slot `slot`'s episode from `state` (4,) with `constants` (cart_mass_kg,
        pole_mass_kg, pole_half_length_m, force_n, the sensors' settings, first_delay_s of the
        first command, delay_s of the others) and the noise of every reading
        (max_episode_steps + 2, 2); returns the first readings (4,)."""
        self._restart(slot, seed)
        self.state[slot] = state
        m_c, m_p = constants["cart_mass_kg"], constants["pole_mass_kg"]
        length = constants["pole_half_length_m"]
        self.physics[slot] = m_p, length, m_c + m_p, m_p * length, constants["force_n"]
        self.sensors[slot] = (
            constants["position_noise_std_m"],
            constants["angle_noise_std_rad"],
            constants["position_resolution_m"],
            constants["angle_resolution_rad"],
        )
        lag, first_lag, n = (
            self.lag_of(constants["delay_s"]),
            self.lag_of(constants["first_delay_s"]),
            self.substeps,
        )
        if lag // n >= self.history.shape[1] - 1 or first_lag > lag:
            raise ValueError(
                f"delays {constants['first_delay_s']} s, {constants['delay_s']} s do not fit "
                f"this batch's command queue"
            )
        self.schedule[slot] = lag // n, lag % n, first_lag // n, first_lag % n
        self.force[slot] = 0.0  # motor off until the first command acts
        self.noise[slot] = noise
        rows = np.array([slot])
        s = self.state[rows]
        before = s[:, 0::2] - self.period * s[:, 1::2]  # one period back, for the differentiator
        self.last_reading[slot] = self._read(rows, before[:, 0], before[:, 1], np.array([0]))[0]
        return self._observe(rows, s, np.array([1]))[0]

    def step(self, slots, actions) -> tuple[np.ndarray, np.ndarray]:
        """One control period of the given slots under `actions` (0: push left, 1: right)."""
        slots = np.asarray(slots, dtype=np.intp)
        actions = np.asarray(actions)
        if np.any((actions != 0) & (actions != 1)):
            raise ValueError("CartPole actions must be 0 or 1")
        n, k, H = self.substeps, self.steps[slots], self.history.shape[1]
        self.history[slots, k % H] = actions
        # The command that starts acting in this period and its sub-step (n: none): command
        # i >= 1 acts from sub-step i n + lag, command 0 from first_lag.
        lag_periods, lag_sub, first_period, first_sub = self.schedule[slots].T
        acting = k - lag_periods
        later = acting >= 1
        switch = np.where(later, lag_sub, np.where(k == first_period, first_sub, n))
        command = self.history[slots, np.where(later, acting, 0) % H]
        m_p, length, total_mass, ml, magnitude = self.physics[slots].T
        new_force = np.where(command == 1, magnitude, -magnitude)
        force = self.force[slots]
        g, dt = self.gravity, self.dt
        x, x_dot, theta, theta_dot = self.state[slots].T
        changes = set(switch[switch < n].tolist())
        for j in range(n):
            if j in changes:
                force = np.where(switch == j, new_force, force)
            sin, cos = np.sin(theta), np.cos(theta)
            temp = (force + ml * theta_dot**2 * sin) / total_mass
            theta_acc = (g * sin - cos * temp) / (length * (4.0 / 3.0 - m_p * cos**2 / total_mass))
            x_acc = temp - ml * theta_acc * cos / total_mass
            x_dot = x_dot + dt * x_acc  # semi-implicit Euler: velocities first
            theta_dot = theta_dot + dt * theta_acc
            x = x + dt * x_dot
            theta = theta + dt * theta_dot
        self.force[slots] = force
        new = np.stack([x, x_dot, theta, theta_dot], axis=1)
        self.state[slots] = new
        steps = self.steps[slots] + 1
        self.steps[slots] = steps
        self.returns[slots] += 1.0
        weight = self.angle_weight[slots]
        if weight.any():  # the score sees how far the pole leans (k = 0: the task's +1)
            self.returns[slots] -= weight * np.minimum(np.abs(theta) / self.theta_limit, 1.0) ** 2
        terminated = (np.abs(x) > self.x_limit) | (np.abs(theta) > self.theta_limit)
        truncated = steps >= self.max_episode_steps
        self.terminated[slots], self.truncated[slots] = terminated, truncated
        cut = truncated & ~terminated
        if cut.any():  # the score sees where the cart was left (penalty 0: the task's return)
            ended = slots[cut]
            self.returns[ended] -= np.minimum(
                self.penalty[ended] * np.minimum(np.abs(x[cut]) / self.x_limit, 1.0),
                self.returns[ended],  # a return stays >= 0
            )
        return self._observe(slots, new, steps + 1), terminated | truncated


class RandomizedCartPoleBatch(CartPoleRigBatch):
    """B CartPole-v1 episodes, each on a rig drawn from `randomization` by the episode's seed.

    begin(slot, seed): the initial state is ``default_rng(seed).uniform(low, high, 4)`` of the
    initial_* ranges (by default Gymnasium's U(-0.05, 0.05)^4, bit for bit); then
    ``default_rng([seed, RANDOMIZATION_TAG])`` draws one value per range field
    (in `Randomization.ranges` order, also for fixed ones, so narrowing one range leaves the
    other draws alone) and then the noise of every reading of the episode.  Gravity 9.8,
    T = 0.02 s, limits ±2.4 m and ±12°, +1 per step, truncated at max_episode_steps (500):
    CartPole-v1's task on a different plant each episode.  A profile's initial_* ranges,
    truncation_penalty and angle_penalty (what changes the score, e.g. `rig_hold`) apply to
    training and validation seeds only: a test-stream seed (snn_mh_core.seeds) runs
    CartPole-v1's own task, its start and its return, on the rig its seed draws, so the
    reported test stays the task's.
    """

    def __init__(
        self,
        batch_size: int,
        randomization: Randomization = PROFILES["rig"],
        max_episode_steps: int = 500,
        spec: str | None = None,
    ):
        self.randomization = randomization
        period = 0.02  # CartPole-v1's τ
        max_lag = int(math.ceil(randomization.actuation_delay_s[1] / period)) + 1
        super().__init__(
            {
                "env_id": "CartPole-v1",
                "obs_dim": 4,
                "n_actions": 2,
                "max_episode_steps": max_episode_steps,
                "reward_threshold": 475.0,
                "details": {"randomization": randomization.details(spec)},
            },
            batch_size,
            randomization.substeps,
            max_lag,
            control_period_s=period,
            finite_difference_velocities=randomization.finite_difference_velocities,
        )

    def draw(self, seed: int) -> tuple[np.ndarray, dict, np.ndarray]:
        """(initial state, constants, noise) of the episode with this seed.  A test seed
        starts where CartPole-v1 starts (TASK_FORM), whatever the profile's initial_* ranges."""
        state = (TASK_FORM if is_test_seed(seed) else self.randomization).initial_state(seed)
        rng = np.random.default_rng([int(seed), RANDOMIZATION_TAG])
        r = self.randomization
        constants = {name: float(rng.uniform(*getattr(r, name))) for name in r.ranges}
        constants["first_delay_s"] = constants["delay_s"] = constants["actuation_delay_s"]
        noise = rng.standard_normal((self.max_episode_steps + 2, 2))
        return state, constants, noise

    def begin(self, slot: int, seed: int) -> np.ndarray:
        test = is_test_seed(seed)  # the report's episode: CartPole-v1's start and score
        self.penalty[slot] = 0.0 if test else self.randomization.truncation_penalty
        self.angle_weight[slot] = 0.0 if test else self.randomization.angle_penalty
        return self._load(slot, seed, *self.draw(seed))
