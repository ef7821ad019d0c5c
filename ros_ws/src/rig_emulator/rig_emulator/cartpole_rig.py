"""An emulated cart-pole test rig: CartPole-v1's mechanics behind a rig's sensors and motor.

Plain numpy (no ROS): the rig node drives it from its control timer and the action topic,
the tests drive it directly.  Batched over rigs (first axis B) like the rest of the cores;
the node runs B = 1.

Mechanics -- the cart-pole of Barto, Sutton & Anderson (1983) with the corrected equations
of Florian (2007), the same constants as gymnasium.envs.classic_control.cartpole:

    temp = (F + m_p l θ̇² sin θ) / (m_c + m_p)
    θ̈    = (g sin θ − cos θ · temp) / (l (4/3 − m_p cos² θ / (m_c + m_p)))
    ẍ    = temp − m_p l θ̈ cos θ / (m_c + m_p)

integrated with semi-implicit Euler at physics_dt_s (1 ms), i.e. close to the continuous
system, where Gymnasium takes one explicit Euler step of τ = 20 ms per action.

What makes it a rig rather than a simulator, per control period T (0.02 s):
  sensors   x and θ come from encoders: true value + Gaussian noise, quantised to the
            encoder resolution.  ẋ and θ̇ are finite differences of successive readings
            over T (what rig firmware reports), so they carry noise/T and quantisation/T.
  actuator  action a commands F = +force_mag (a = 1) or −force_mag (a = 0); the force
            changes actuation_delay_s after the command arrives (driver + motor).  Until
            the first command of an episode the motor is off (F = 0); a missing command
            holds the last force (zero-order hold).
  limits    |x| > track_limit_m trips the end-of-track switch: an e-stop, and the episode
            terminates.  |θ| > 12° terminates the episode, as in CartPole-v1.
  reward    +1 for every control period of the episode including the terminating one,
            truncated after max_episode_steps: the return CartPole-v1 defines.
  resets    the rig homes the cart and sets the pole up by hand: the initial state is
            U(±reset_range) per component and cannot be chosen -- it comes from the rng the
            rig was built with (the node's is unseeded).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from snn_mh_core.params import in_range, param, validate

N_STATE = 4  # x, ẋ, θ, θ̇ (CartPole-v1's observation order)
N_ACTIONS = 2


def _period_rule():
    return in_range(0.001, 1.0)


@dataclass(frozen=True)
class RigConfig:
    """What the rig is: its mechanics, sensors, actuator and episodes (each field is also a
    parameter of the rig node, with its unit in the description)."""

    control_period_s: float = param(
        0.02, "control period T, one step of an episode [s]", _period_rule()
    )
    physics_dt_s: float = param(
        0.001,
        "integration step of the emulated mechanics [s]; T must be a whole multiple",
        in_range(0.0, 1.0, lo_open=True),
    )
    force_mag_n: float = param(
        10.0, "motor force of either action [N]", in_range(0.0, 1000.0, lo_open=True)
    )
    actuation_delay_s: float = param(
        0.005,
        "delay from command arrival to force at the cart [s] (at most 10 periods)",
        in_range(0.0, 1.0),
    )
    position_noise_std_m: float = param(
        0.0005, "cart position sensor noise, standard deviation [m]", in_range(0.0, 1.0)
    )
    angle_noise_std_rad: float = param(
        0.001, "pole angle sensor noise, standard deviation [rad]", in_range(0.0, 1.0)
    )
    position_resolution_m: float = param(
        0.0001, "linear encoder resolution, one count [m] (0: exact)", in_range(0.0, 1.0)
    )
    angle_resolution_rad: float = param(
        2 * math.pi / 4096,
        "rotary encoder resolution, one count [rad] (0: exact; default a 4096-count encoder)",
        in_range(0.0, 1.0),
    )
    track_limit_m: float = param(
        2.4,
        "end-of-track switches at ± this cart position [m]: e-stop",
        in_range(0.0, 100.0, lo_open=True),
    )
    angle_limit_rad: float = param(
        12 * 2 * math.pi / 360,
        "episode fails beyond ± this pole angle [rad] (default 12°)",
        in_range(0.0, math.pi, lo_open=True),
    )
    max_episode_steps: int = param(
        500, "steps after which an episode is truncated", in_range(1, 10**7)
    )
    reset_range: float = param(
        0.05,
        "initial state ~ U(± this) per component after homing [m, m/s, rad, rad/s]",
        in_range(0.0, 0.2),
    )
    gravity: float = param(
        9.8, "gravitational acceleration [m/s²]", in_range(0.0, 100.0, lo_open=True)
    )
    cart_mass_kg: float = param(1.0, "mass of the cart [kg]", in_range(0.0, 1000.0, lo_open=True))
    pole_mass_kg: float = param(0.1, "mass of the pole [kg]", in_range(0.0, 1000.0, lo_open=True))
    pole_half_length_m: float = param(
        0.5,
        "half the pole's length (pivot to centre of mass) [m]",
        in_range(0.0, 100.0, lo_open=True),
    )

    def __post_init__(self):
        self.validate()

    def validate(self) -> "RigConfig":
        """Every field's rule (ValueError naming the first broken one), and how they fit
        together."""
        validate(self)
        if self.physics_dt_s > self.control_period_s:
            raise ValueError("physics_dt_s must not exceed control_period_s")
        ratio = self.control_period_s / self.physics_dt_s
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("control_period_s must be a whole number of physics_dt_s")
        if self.actuation_delay_s > 10 * self.control_period_s:
            raise ValueError("actuation_delay_s must be at most 10 control periods")
        return self

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class RigStep:
    obs: np.ndarray  # (B, 4) readings at the end of the period
    reward: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) pole fell or track limit
    truncated: np.ndarray  # (B,) max_episode_steps reached
    estop: np.ndarray  # (B,) the end-of-track switch tripped


class CartPoleRig:
    """B cart-pole rigs; `reset()`, then per period `command(...)` (0 or more times) and
    `advance()`."""

    def __init__(
        self,
        config: RigConfig = RigConfig(),
        batch: int = 1,
        rng: np.random.Generator | None = None,
    ):
        self.config = config.validate()
        self.batch = int(batch)
        self.rng = rng if rng is not None else np.random.default_rng()  # unseeded: a rig's reality
        self.substeps = int(round(config.control_period_s / config.physics_dt_s))
        self.state = np.zeros((self.batch, N_STATE))
        self.force = np.zeros(self.batch)
        self.pending: list[list[tuple[float, float]]] = [
            [] for _ in range(self.batch)
        ]  # (due time, force)
        self.time_s = 0.0  # plant time at the start of the current period
        self.steps = np.zeros(self.batch, dtype=np.int64)
        self.last_reading = np.zeros((self.batch, 2))

    # -- sensors ---------------------------------------------------------------------------
    def _read_encoders(self, x, theta):
        cfg = self.config
        x = x + cfg.position_noise_std_m * self.rng.standard_normal(x.shape)
        theta = theta + cfg.angle_noise_std_rad * self.rng.standard_normal(theta.shape)
        if cfg.position_resolution_m > 0:
            x = np.round(x / cfg.position_resolution_m) * cfg.position_resolution_m
        if cfg.angle_resolution_rad > 0:
            theta = np.round(theta / cfg.angle_resolution_rad) * cfg.angle_resolution_rad
        return np.stack([x, theta], axis=1)

    def read(self) -> np.ndarray:
        """The readings (B, 4) of the rigs as they stand, without integrating (a rig at rest,
        e.g. a fallen pole on its stop in robot mode)."""
        return self._observe()

    def _observe(self) -> np.ndarray:
        reading = self._read_encoders(self.state[:, 0], self.state[:, 2])
        rates = (reading - self.last_reading) / self.config.control_period_s
        self.last_reading = reading
        return np.stack([reading[:, 0], rates[:, 0], reading[:, 1], rates[:, 1]], axis=1)

    # -- episode ---------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Home every rig; returns the first readings (B, 4).  The motor is off until commanded."""
        r = self.config.reset_range
        self.state = self.rng.uniform(-r, r, size=(self.batch, N_STATE))
        self.force[:] = 0.0
        self.pending = [[] for _ in range(self.batch)]
        self.time_s = 0.0
        self.steps[:] = 0
        # the firmware's differentiator has one reading from a period before the release
        period = self.config.control_period_s
        self.last_reading = self._read_encoders(
            self.state[:, 0] - period * self.state[:, 1],
            self.state[:, 2] - period * self.state[:, 3],
        )
        return self._observe()

    def command(self, rig: int, action: int, arrival_s: float):
        """Action `action` for rig `rig` arrived `arrival_s` into the current period (plant
        time)."""
        if not 0 <= int(action) < N_ACTIONS:
            raise ValueError(f"action {action} outside [0, {N_ACTIONS})")
        force = self.config.force_mag_n if int(action) == 1 else -self.config.force_mag_n
        self.command_force(rig, force, arrival_s)

    def command_force(self, rig: int, force_n: float, arrival_s: float):
        """A force command of force_n newtons for rig `rig` (robot mode: any force; the caller
        saturates it), arrived `arrival_s` into the current period (plant time): it acts
        actuation_delay_s after its arrival and is held until the next one."""
        due = self.time_s + max(0.0, float(arrival_s)) + self.config.actuation_delay_s
        self.pending[rig].append((due, float(force_n)))

    def advance(self) -> RigStep:
        """Integrate one control period, then read the sensors."""
        cfg = self.config
        total_mass = cfg.cart_mass_kg + cfg.pole_mass_kg
        ml = cfg.pole_mass_kg * cfg.pole_half_length_m
        dt = cfg.physics_dt_s
        x, x_dot, theta, theta_dot = (self.state[:, i].copy() for i in range(N_STATE))
        for k in range(self.substeps):
            now = self.time_s + k * dt
            for rig, queue in enumerate(self.pending):
                while queue and queue[0][0] <= now + 1e-12:  # commands take effect in arrival order
                    self.force[rig] = queue.pop(0)[1]
            sin, cos = np.sin(theta), np.cos(theta)
            temp = (self.force + ml * theta_dot**2 * sin) / total_mass
            theta_acc = (cfg.gravity * sin - cos * temp) / (
                cfg.pole_half_length_m * (4.0 / 3.0 - cfg.pole_mass_kg * cos**2 / total_mass)
            )
            x_acc = temp - ml * theta_acc * cos / total_mass
            x_dot = x_dot + dt * x_acc  # semi-implicit Euler: velocities first
            theta_dot = theta_dot + dt * theta_acc
            x = x + dt * x_dot
            theta = theta + dt * theta_dot
        self.state = np.stack([x, x_dot, theta, theta_dot], axis=1)
        self.time_s += cfg.control_period_s
        self.steps += 1
        estop = np.abs(x) > cfg.track_limit_m
        terminated = estop | (np.abs(theta) > cfg.angle_limit_rad)
        truncated = ~terminated & (self.steps >= cfg.max_episode_steps)
        return RigStep(self._observe(), np.ones(self.batch), terminated, truncated, estop)
