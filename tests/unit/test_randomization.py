"""Domain randomisation of CartPole-v1: the spec parser, the per-episode draws, the batch."""

import json
import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from rig_emulator.cartpole_rig import CartPoleRig, RigConfig
from snn_mh_core.batches import make_batch
from snn_mh_core.episode_runner import EnvSpecError
from snn_mh_core.evaluator import BatchEvaluator
from snn_mh_core.randomization import (
    PROFILES,
    Randomization,
    RandomizedCartPoleBatch,
    parse_randomize,
)

RIG = PROFILES["rig"]


def policy(obs):
    """A deterministic rule of the readings: holds some rigs for 200 steps, drops others."""
    return int(obs[2] + 0.02 * obs[3] > 0)


def run(batch, seeds, slots, order=None, max_steps=10**6):
    """Each seed's episode in its slot (all at once), stepping the slots in `order`;
    returns seed -> (readings of every step, return, steps)."""
    traces = {s: [batch.begin(slot, s)] for s, slot in zip(seeds, slots)}
    active = dict(zip(slots, seeds))
    order = list(order if order is not None else slots)
    while active:
        stepping = [sl for sl in order if sl in active]
        obs, done = batch.step(stepping, [policy(traces[active[sl]][-1]) for sl in stepping])
        for i, sl in enumerate(stepping):
            traces[active[sl]].append(obs[i])
            if done[i] or len(traces[active[sl]]) > max_steps:
                out = batch.outcome(sl)
                traces[active[sl]] = (np.array(traces[active[sl]]), out.episode_return, out.steps)
                del active[sl]
    return traces


def test_an_episode_depends_on_its_seed_only():
    """Bit for bit the same readings and returns for B = 1, 2, 7, 64, any slot, any order of
    the slots within a step, whatever the other slots run."""
    seeds = [3, 11, 4_100_000_007, 2**31 + 5, 17, 99, 123456]
    alone = {s: run(RandomizedCartPoleBatch(1, RIG, 200), [s], [0])[s] for s in seeds}
    assert len({v[1] for v in alone.values()}) > 3  # the rigs differ
    rng = np.random.default_rng(0)
    for B in (2, 7, 64):
        batch = RandomizedCartPoleBatch(B, RIG, 200)
        for start in range(0, len(seeds), B):
            chunk = seeds[start : start + B]
            slots = rng.permutation(B)[: len(chunk)].tolist()
            got = run(batch, chunk, slots, order=rng.permutation(slots).tolist())
            for s in chunk:
                np.testing.assert_array_equal(got[s][0], alone[s][0])
                assert got[s][1:] == alone[s][1:]


def test_draws_come_from_the_seed_and_stay_in_their_ranges():
    batch = RandomizedCartPoleBatch(2, RIG)
    draws = [batch.draw(s) for s in range(200)]
    again = batch.draw(7)
    np.testing.assert_array_equal(again[0], draws[7][0])
    assert again[1] == draws[7][1]
    np.testing.assert_array_equal(again[2], draws[7][2])
    # the initial state is Gymnasium's for that seed
    env = gym.make("CartPole-v1")
    env.reset(seed=7)
    np.testing.assert_array_equal(np.asarray(env.unwrapped.state), draws[7][0])
    for name in RIG.ranges:
        lo, hi = getattr(RIG, name)
        values = np.array([d[1][name] for d in draws])
        assert np.all((values >= lo) & (values <= hi)), name
        assert values.std() > 0.2 * (hi - lo), name  # they really vary
    # narrowing one range leaves the others' draws alone
    fixed = RandomizedCartPoleBatch(1, replace(RIG, force_n=(10.0, 10.0))).draw(7)
    assert fixed[1]["force_n"] == 10.0
    assert fixed[1]["cart_mass_kg"] == draws[7][1]["cart_mass_kg"]


def test_the_batch_is_the_rig_emulator_for_fixed_constants():
    """With every range fixed and no noise the batch is rig_emulator's CartPoleRig (an
    independent implementation with a command queue): the same mechanics, sub-steps,
    quantisation, finite differences and delays, also beyond one period."""
    for delay in (0.0, 0.007, 0.03, 0.045):
        r = replace(
            RIG,
            cart_mass_kg=(1.3, 1.3),
            pole_mass_kg=(0.08, 0.08),
            pole_half_length_m=(0.6, 0.6),
            force_n=(9.0, 9.0),
            actuation_delay_s=(delay, delay),
            position_noise_std_m=(0.0, 0.0),
            angle_noise_std_rad=(0.0, 0.0),
            position_resolution_m=(0.0002, 0.0002),
            angle_resolution_rad=(0.002, 0.002),
        )
        cfg = RigConfig(
            physics_dt_s=0.02 / r.substeps,
            cart_mass_kg=1.3,
            pole_mass_kg=0.08,
            pole_half_length_m=0.6,
            force_mag_n=9.0,
            actuation_delay_s=delay,
            position_noise_std_m=0.0,
            angle_noise_std_rad=0.0,
            position_resolution_m=0.0002,
            angle_resolution_rad=0.002,
        )
        batch = RandomizedCartPoleBatch(3, r)
        obs = batch.begin(1, 42)
        rig = CartPoleRig(cfg, rng=np.random.default_rng(0))
        rig.reset()
        rig.state[0] = batch.state[1]  # the same start; no noise, so the readings agree
        rig.last_reading = rig._read_encoders(
            rig.state[:, 0] - 0.02 * rig.state[:, 1], rig.state[:, 2] - 0.02 * rig.state[:, 3]
        )
        np.testing.assert_array_equal(rig._observe()[0], obs)
        for k in range(300):
            action = policy(obs)
            rig.command(0, action, arrival_s=0.0)
            out = rig.advance()
            got, done = batch.step([1], [action])
            obs = got[0]
            np.testing.assert_array_equal(out.obs[0], obs)
            assert bool(done[0]) == bool(out.terminated[0] or out.truncated[0])
            if done[0]:
                break
        assert k > 20, delay


def test_nominal_with_one_substep_and_true_velocities_is_gymnasium_semi_implicit():
    nominal = replace(PROFILES["nominal"], substeps=1)
    batch = RandomizedCartPoleBatch(2, nominal)
    env = gym.make("CartPole-v1")
    env.unwrapped.kinematics_integrator = "semi-implicit euler"
    env.reset(seed=5)
    obs = batch.begin(0, 5)
    np.testing.assert_array_equal(obs, np.asarray(env.unwrapped.state))
    for _ in range(500):
        action = policy(obs)
        _, reward, terminated, truncated, _ = env.step(action)
        got, done = batch.step([0], [action])
        obs = got[0]
        np.testing.assert_array_equal(obs, np.asarray(env.unwrapped.state))
        assert bool(done[0]) == (terminated or truncated)
        if done[0]:
            break
    assert batch.outcome(0).episode_return == batch.outcome(0).steps > 10


def test_readings_velocities_delay_and_termination():
    r = replace(RIG, actuation_delay_s=(0.025, 0.025), substeps=10)
    batch = RandomizedCartPoleBatch(1, r)
    prev = batch.begin(0, 9)
    res_x, res_theta = batch.sensors[0, 2:]
    forces = []
    while True:
        obs, done = batch.step([0], [1])
        obs = obs[0]
        forces.append(batch.force[0])
        # quantised readings; velocities are the differences of successive readings over T
        for i, res in ((0, res_x), (2, res_theta)):
            if res > 0:
                assert abs(obs[i] / res - round(obs[i] / res)) < 1e-6
            assert obs[i + 1] == pytest.approx((obs[i] - prev[i]) / 0.02, abs=1e-9)
        # termination is on the true state, not the readings
        x, theta = batch.state[0, 0], batch.state[0, 2]
        assert bool(done[0]) == (abs(x) > 2.4 or abs(theta) > 12 * 2 * math.pi / 360)
        prev = obs
        if done[0]:
            break
    # 25 ms delay: the motor is still off after the first period, pushing after the second
    assert forces[0] == 0.0 and forces[1] > 0


@pytest.mark.parametrize(
    "spec, check",
    [
        ("", lambda r: r is None),
        ("none", lambda r: r is None),
        ("rig", lambda r: r == RIG),
        (
            "rig:force_n=8..12",
            lambda r: r.force_n == (8.0, 12.0) and r.cart_mass_kg == RIG.cart_mass_kg,
        ),
        (
            " rig : actuation_delay_s=0.01 , substeps=5, finite_difference_velocities=false",
            lambda r: (
                r.actuation_delay_s == (0.01, 0.01)
                and r.substeps == 5
                and not r.finite_difference_velocities
            ),
        ),
        ("nominal:angle_noise_std_rad=0..0.002", lambda r: r.angle_noise_std_rad == (0.0, 0.002)),
    ],
)
def test_randomize_specs(spec, check):
    assert check(parse_randomize(spec))


@pytest.mark.parametrize(
    "spec, message",
    [
        ("rigg", "unknown profile 'rigg'"),
        ("rig:force_n", "is not NAME=VALUE"),
        ("rig:mass=1", "unknown setting 'mass'"),
        ("rig:force_n=12..8", "force_n must be a range low..high"),
        ("rig:force_n=a..b", "force_n='a..b' is not a number or LOW..HIGH"),
        ("rig:force_n=1..inf", "is not finite"),
        ("rig:actuation_delay_s=0..5", "actuation_delay_s must be a range"),
        ("rig:substeps=0", "substeps must be in [1, 1000]"),
        ("rig:substeps=1.5", "is not a whole number"),
        ("rig:force_n=9,force_n=10", "force_n given twice"),
        ("rig:finite_difference_velocities=maybe", "is not true or false"),
        ("rig:initial_x_m=-3..3", "initial_x_m must be a range"),
        ("rig:truncation_penalty=1..2", "is one number, not a range"),
        ("rig:truncation_penalty=-1", "truncation_penalty must be in"),
        ("rig:angle_penalty=1.5", "angle_penalty must be in"),
    ],
)
def test_bad_randomize_specs_say_what_is_wrong_in_one_line(spec, message):
    with pytest.raises(ValueError) as err:
        parse_randomize(spec)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_make_batch_evaluator_and_details():
    batch = make_batch("CartPole-v1", 4, randomization=RIG)
    assert isinstance(batch, RandomizedCartPoleBatch)
    details = batch.info["details"]["randomization"]
    assert details["randomize"] == "rig" and details["force_n"] == list(RIG.force_n)
    json.dumps(batch.info)  # plant/info carries it as JSON
    with pytest.raises(EnvSpecError, match="CartPole-v1 only, not Acrobot-v1"):
        make_batch("Acrobot-v1", 4, randomization=RIG)
    evaluator = BatchEvaluator("CartPole-v1", 3, randomization=RIG)
    assert isinstance(evaluator.envs, RandomizedCartPoleBatch)
    with pytest.raises(ValueError, match="profile must be one of"):
        Randomization(profile="lab")


def test_train_inprocess_command_records_the_randomization(tmp_path, capsys):
    from snn_mh_core.inprocess import main

    out = tmp_path / "run"
    args = ["--seed", "1", "--episodes", "8", "--out", str(out), "test_episodes:=2"]
    assert main([*args, "--randomize", "rig:force_n=9..11"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    details = summary["config"]["plant"]["details"]["randomization"]
    assert details["randomize"] == "rig:force_n=9..11" and details["force_n"] == [9.0, 11.0]
    assert main([*args, "--randomize", "rig:force_n=x"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "configuration error: randomize: force_n='x' is not a number or LOW..HIGH"
    ]
    assert main([*args, "--env", "Acrobot-v1", "--randomize", "rig"]) == 2


def test_initial_states_across_a_region_leave_every_other_draw_alone():
    """initial_* ranges move the start (drawn from default_rng(seed) as Gymnasium draws it)
    and nothing else: the rig's constants and its noise are the same episode's."""
    wide = parse_randomize("rig:initial_x_m=-1..1,initial_x_dot_m_s=-0.1..0.1")
    a, b = RandomizedCartPoleBatch(1, RIG), RandomizedCartPoleBatch(1, wide)
    for seed in (3, 4_000_000_001):
        (sa, ca, na), (sb, cb, nb) = a.draw(seed), b.draw(seed)
        assert ca == cb and np.array_equal(na, nb)
        u = np.random.default_rng(seed).uniform(size=4)
        np.testing.assert_allclose(sb, [-1 + 2 * u[0], -0.1 + 0.2 * u[1], *sa[2:]], rtol=1e-12)
    starts = np.array([b.draw(s)[0] for s in range(400)])
    assert starts[:, 0].min() < -0.9 and starts[:, 0].max() > 0.9
    assert np.abs(starts[:, 2]).max() <= 0.05


def test_a_truncation_penalty_sees_where_the_cart_was_left():
    """c: a truncated episode's return is steps - c min(|x| / 2.4, 1); a fall keeps its steps."""
    penal = parse_randomize("rig:truncation_penalty=30")
    plain, cut = RandomizedCartPoleBatch(2, RIG, 60), RandomizedCartPoleBatch(2, penal, 60)
    seeds = [11, 12]
    ra, rb = run(plain, seeds, [0, 1]), run(cut, seeds, [0, 1])
    for slot, seed in enumerate(seeds):
        np.testing.assert_array_equal(ra[seed][0], rb[seed][0])  # the same episode
        if cut.truncated[slot] and not cut.terminated[slot]:
            x = abs(cut.state[slot, 0])
            assert rb[seed][1] == pytest.approx(60 - 30 * min(x / 2.4, 1.0))
        else:
            assert rb[seed][1] == ra[seed][1]
    assert any(cut.truncated) and RIG.truncation_penalty == 0.0


def test_an_angle_penalty_sees_how_far_the_pole_leans():
    """k: every step's reward is 1 - k min(|θ| / 12°, 1)², θ the true angle at the step's end;
    the episode is the same one, step for step."""
    k = 0.4
    plain = RandomizedCartPoleBatch(1, RIG, 80)
    leaning = RandomizedCartPoleBatch(1, parse_randomize(f"rig:angle_penalty={k}"), 80)
    for seed in (5, 6, 7):
        a, b = plain.begin(0, seed), leaning.begin(0, seed)
        expected, done = 0.0, False
        while not done:
            np.testing.assert_array_equal(a, b)
            action = [policy(a)]
            (a,), _ = plain.step([0], action)
            (b,), (done,) = leaning.step([0], action)
            np.testing.assert_array_equal(plain.state, leaning.state)
            lean = min(abs(leaning.state[0, 2]) / leaning.theta_limit, 1.0)
            expected += 1.0 - k * lean**2
        assert leaning.outcome(0).episode_return == pytest.approx(expected, rel=1e-12)
        assert plain.outcome(0).episode_return - expected > 1e-3  # the pole leant
    assert RIG.angle_penalty == 0.0


def test_a_test_seed_runs_the_task_s_own_start_and_score_on_the_drawn_rig():
    """rig_hold's off-centre starts, truncation penalty and angle penalty are training's and
    validation's: a test-stream seed starts where CartPole-v1 starts and returns its steps, on
    the same rig (constants and noise) that the seed draws under the plain `rig` profile."""
    from snn_mh_core.seeds import TEST_SEED_BASE, seeds_for_test, validation_seed

    hold, plain = PROFILES["rig_hold"], RandomizedCartPoleBatch(2, RIG, 60)
    assert hold.truncation_penalty > 0 and hold.angle_penalty > 0
    batch = RandomizedCartPoleBatch(2, hold, 60)
    test_seeds = seeds_for_test(6)
    for seed in test_seeds:
        (sa, ca, na), (sb, cb, nb) = plain.draw(seed), batch.draw(seed)
        assert np.array_equal(sa, sb) and ca == cb and np.array_equal(na, nb)
        np.testing.assert_array_equal(sb, np.random.default_rng(seed).uniform(-0.05, 0.05, 4))
    ra, rb = run(plain, test_seeds[:2], [0, 1]), run(batch, test_seeds[:2], [0, 1])
    assert ra.keys() == rb.keys()
    for seed in ra:  # the same episode and CartPole-v1's return: steps, no penalty
        np.testing.assert_array_equal(ra[seed][0], rb[seed][0])
        assert rb[seed][1] == ra[seed][1] == rb[seed][2]
    # a validation or training seed keeps the profile's start and penalty, in any slot after
    # a test episode ran there
    for seed in (validation_seed(3), 17):
        assert abs(batch.draw(seed)[0][0]) != abs(plain.draw(seed)[0][0])
    off = run(batch, [validation_seed(3), 17], [0, 1])
    for seed, (_, ret, steps) in off.items():
        if steps == 60:  # truncated: the cart's place counts
            assert ret < steps
    assert TEST_SEED_BASE - 1 not in test_seeds  # the stream's edge: an ordinary seed
    assert abs(batch.draw(TEST_SEED_BASE - 1)[0][0]) != abs(plain.draw(TEST_SEED_BASE - 1)[0][0])
