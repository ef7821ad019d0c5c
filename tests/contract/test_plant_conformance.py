"""Plant conformance suite: checks any plant node against docs/topics.md from the outside.

By default it runs against both plants of this repository: gym_bridge (lockstep) and the
real-time cart-pole rig emulator.  To check your own plant (a hardware node, an emulator),
give the command that starts it; it is started once per test with ROS_DOMAIN_ID and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST set, and must speak the contract on the root
namespace:

    PLANT_CMD="ros2 run my_rig rig_node --ros-args -p port:=/dev/ttyUSB0" \\
        .venv/bin/python -m pytest tests/contract

PLANT_ACTION_TIMEOUT_S (default 2) bounds how long the suite waits for the plant to re-send
an unanswered state or abort the episode.  Only behaviour the contract requires is checked,
for the plant's announced timing: a lockstep plant must wait for each answer (and re-send),
a realtime plant must keep stepping without one.  A plant whose resets cannot be seeded
(plant/info seedable: false) skips the repeatability test.
"""

import os
import shlex
import signal
import subprocess
import time

import graph
import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_contract import contract as c

ACTION_TIMEOUT_S = float(os.environ.get("PLANT_ACTION_TIMEOUT_S", "2"))


# The plants of this repository, as (package, executable, parameters for a quick suite).
OWN_PLANTS = {
    "gym_bridge": (
        "gym_bridge",
        "gym_bridge_node",
        {"action_timeout_s": 0.3, "max_state_resends": 2},
    ),
    "cartpole_rig": ("rig_emulator", "cartpole_rig_node", {}),
    "gym_bridge_batch4": (
        "gym_bridge",
        "gym_bridge_node",
        {"action_timeout_s": 0.3, "max_state_resends": 2, "batch_size": 4},
    ),
}
PLANTS = ["PLANT_CMD"] if os.environ.get("PLANT_CMD") else sorted(OWN_PLANTS)


@pytest.fixture(params=PLANTS)
def plant(request, domain_id, tmp_path):
    env = graph.workspace_env(domain_id)
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_logs")
    log = open(tmp_path / "plant.log", "w")
    if request.param == "PLANT_CMD":
        proc = subprocess.Popen(
            shlex.split(os.environ["PLANT_CMD"]),
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    else:
        package, executable, params = OWN_PLANTS[request.param]
        proc = graph.start_node(
            package, executable, env, graph.param_args(params), stdout=log, stderr=subprocess.STDOUT
        )
    yield proc
    graph.stop([proc], signal.SIGINT)


class Client:
    """The probe playing sampler and policy for one plant."""

    def __init__(self, probe):
        self.probe = probe
        self.infos = probe.collect(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
        self.states = probe.collect(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        self.results = probe.collect(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
        self.requests = probe.publisher(String, c.TOPIC_EPISODE_REQUEST, c.CONTROL_QOS)
        self.actions = probe.publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)
        probe.wait_for(lambda: self.infos, timeout=30, what="plant/info")
        self.info = c.decode_plant_info(self.infos[-1])
        self.realtime = self.info.timing == "realtime"
        probe.wait_for_subscribers(self.requests)
        probe.wait_for_subscribers(self.actions)

    def rows(self):
        return [r for m in list(self.states) for r in c.decode_states(m, self.info.obs_dim)]

    def plant_drops(self):
        """dropped.total summed over every node reporting on /diagnostics (the plant is the only
        one)."""
        return sum(int(v.get("dropped.total", 0)) for v in self.probe.diagnostics.values())

    def request(self, episode_id, seed=3, role="proposal", attempt=0, proposal_id=1):
        self.requests.publish(
            c.encode_request(c.EpisodeRequest(episode_id, attempt, proposal_id, role, seed, [0.0]))
        )

    def wait_state(self, episode_id, step, attempt=0, count=1, timeout=10):
        def match():
            return [
                r
                for r in self.rows()
                if (r.episode_id, r.attempt, r.step) == (episode_id, attempt, step)
            ]

        self.probe.wait_for(
            lambda: len(match()) >= count,
            timeout=timeout,
            what=f"state ({episode_id},{attempt},{step}) x{count}",
        )
        return match()[-1]

    def act(self, episode_id, step, action, attempt=0):
        self.actions.publish(c.encode_actions([c.ActionRow(episode_id, attempt, step, action)]))

    def result(self, episode_id, timeout=30, index=0):
        def match():
            return [
                c.decode_result(m)
                for m in list(self.results)
                if c.decode_result(m).episode_id == episode_id
            ]

        self.probe.wait_for(
            lambda: len(match()) > index, timeout=timeout, what=f"result of {episode_id}"
        )
        return match()[index]

    def finished(self, episode_id):
        return any(c.decode_result(m).episode_id == episode_id for m in list(self.results))

    def answer_until_done(self, episode_id, policy, max_steps=10_000):
        """Answer every state of the episode with policy(obs) until its result arrives."""
        observations = []
        for step in range(max_steps):

            def state():
                return [r for r in self.rows() if (r.episode_id, r.step) == (episode_id, step)]

            self.probe.wait_for(
                lambda: state() or self.finished(episode_id),
                timeout=30,
                what=f"state {step} or result of episode {episode_id}",
            )
            if not state():
                break
            observations.append(state()[0].obs)
            self.act(episode_id, step, policy(observations[-1]))
        return self.result(episode_id), observations

    def answer_all_until_done(self, episode_ids, policy, timeout=60):
        """Answer every state of these episodes, whichever comes first (a batched plant runs
        several at once and waits for all of them), until all their results have arrived."""
        answered = set()
        deadline = time.monotonic() + timeout
        while not all(self.finished(e) for e in episode_ids):
            assert time.monotonic() < deadline, f"episodes {episode_ids} did not finish"
            with self.probe.lock:
                rows = [
                    r
                    for r in self.rows()
                    if r.episode_id in episode_ids
                    and (r.episode_id, r.attempt, r.step) not in answered
                ]
            for r in rows:
                answered.add((r.episode_id, r.attempt, r.step))
                self.act(r.episode_id, r.step, policy(r.obs), attempt=r.attempt)
            time.sleep(0.002)

    def play(self, episode_id, policy, seed=3):
        self.request(episode_id, seed=seed)
        return self.answer_until_done(episode_id, policy)


def push(obs):
    """Always action 0: ends a CartPole episode in ~10 steps (a rig would hit its track limit)."""
    return 0


def test_plant_info_and_offered_qos(plant, probe):
    client = Client(probe)
    info = client.info
    assert info.obs_dim >= 1 and info.n_actions >= 2 and info.contract_version == c.CONTRACT_VERSION
    assert info.timing in c.TIMINGS
    if client.realtime:
        assert info.control_period_s is not None and info.control_period_s > 0
    node = probe.node
    for topic, durability in (
        (c.TOPIC_PLANT_INFO, c.LATCHED_QOS.durability),
        (c.TOPIC_STATE, None),
        (c.TOPIC_EPISODE_RESULT, None),
    ):
        pubs = node.get_publishers_info_by_topic("/" + topic)
        assert len(pubs) == 1, topic
        assert pubs[0].qos_profile.reliability == c.CONTROL_QOS.reliability, topic  # reliable
        if durability is not None:
            assert pubs[0].qos_profile.durability == durability, topic
    subs = {s.topic_type for s in node.get_subscriptions_info_by_topic("/" + c.TOPIC_ACTION)}
    assert subs == {"std_msgs/msg/Int64MultiArray"}


def test_episode_semantics_and_result_fields(plant, probe):
    client = Client(probe)
    res, observations = client.play(11, push, seed=5)
    assert (res.episode_id, res.attempt, res.proposal_id, res.role, res.seed) == (
        11,
        0,
        1,
        "proposal",
        5,
    )
    assert res.status == "completed" and res.steps == len(observations) and res.steps >= 1
    assert res.terminated or res.truncated
    assert np.isfinite(res.episode_return)
    steps = [r.step for r in client.rows() if r.episode_id == 11]
    assert steps == list(range(len(observations)))  # one state per step, in order
    assert res.seeded == client.info.seedable  # an unseedable plant says so
    if res.initial_obs is not None:  # what the reset actually produced
        np.testing.assert_allclose(res.initial_obs, observations[0])
    if client.realtime:
        assert 0 <= res.deadline_misses <= res.steps


def test_realtime_plant_keeps_its_period(plant, probe):
    client = Client(probe)
    if not client.realtime:
        pytest.skip("lockstep plant: it waits for every action")
    stamps = {}

    def timed(msg):
        row = c.decode_states(msg, client.info.obs_dim)[0]
        stamps.setdefault(row.step, time.monotonic())

    probe.node.create_subscription(Float64MultiArray, c.TOPIC_STATE, timed, c.STEP_QOS)
    time.sleep(0.5)  # let the extra subscription match
    client.request(71)
    client.wait_state(71, 0)
    client.act(71, 0, 1)  # one answer, then silence:
    res = client.result(71, timeout=10 * ACTION_TIMEOUT_S)  # the plant must step on without waiting
    assert res.status == "aborted" and res.reason or res.status == "completed" and res.terminated
    steps = sorted(stamps)
    assert len(steps) >= 3 and res.steps >= 2, "a realtime plant must step without actions"
    assert res.deadline_misses >= 1
    wall_period = client.info.control_period_s / float(client.info.details.get("time_scale", 1.0))
    mean_interval = (stamps[steps[-1]] - stamps[steps[0]]) / (steps[-1] - steps[0])
    assert 0.7 * wall_period < mean_interval < 2.0 * wall_period


def test_seeded_episodes_repeat(plant, probe):
    client = Client(probe)
    if not client.info.seedable:
        pytest.skip("plant announces seedable: false")
    first, obs1 = client.play(21, push, seed=9)
    second, obs2 = client.play(22, push, seed=9)
    assert (first.episode_return, first.steps) == (second.episode_return, second.steps)
    np.testing.assert_array_equal(np.array(obs1), np.array(obs2))


def test_only_the_answering_action_is_applied(plant, probe):
    client = Client(probe)
    probe.watch_diagnostics()
    probe.wait_for(lambda: probe.diagnostics, timeout=5, what="a /diagnostics report of the plant")
    client.request(31)
    s0 = client.wait_state(31, 0)
    drops_before = client.plant_drops()
    client.act(31, 10**6, 0)  # answers no state
    client.act(32, 0, 0)  # another episode
    latest = max(r.step for r in client.rows() if r.episode_id == 31)
    client.act(31, latest, client.info.n_actions + 5)  # not an action
    bad = Int64MultiArray()
    bad.layout.dim = [
        MultiArrayDimension(label="rows", size=1, stride=3),
        MultiArrayDimension(label="f", size=3, stride=3),
    ]
    bad.data = [31, 0, 0]
    client.actions.publish(bad)  # malformed row
    probe.wait_for(
        lambda: client.plant_drops() >= drops_before + 4,
        timeout=5,
        what="the plant to count 4 dropped actions on /diagnostics",
    )
    assert plant.poll() is None
    if client.realtime:
        return  # it steps on regardless; the drops are the check
    assert not [r for r in client.rows() if r.step > 0], "a wrong action was applied"
    client.act(31, 0, 1)  # the right one
    client.wait_state(31, 1)
    client.act(31, 0, 1)  # stale duplicate: must not advance
    time.sleep(0.2)
    assert not [r for r in client.rows() if r.step > 1], "a stale action was applied"
    assert s0.step == 0 and plant.poll() is None


def test_unanswered_episode_is_aborted(plant, probe):
    client = Client(probe)
    client.request(41, seed=2)
    client.wait_state(41, 0)
    res = client.result(41, timeout=10 * ACTION_TIMEOUT_S)
    assert res.status == "aborted" and res.reason and (res.episode_id, res.seed) == (41, 2)
    if not client.realtime:  # a lockstep plant re-sends, at least once
        assert len([r for r in client.rows() if (r.episode_id, r.step) == (41, 0)]) >= 2
    client.request(41, seed=2, attempt=1)  # the sampler's re-run
    client.wait_state(41, 0, attempt=1)
    assert plant.poll() is None


def test_requests_queue_and_finished_results_are_resent(plant, probe):
    client = Client(probe)
    client.request(51, seed=1)
    client.request(52, seed=2)  # queued behind 51 (or beside it)
    client.answer_all_until_done([51, 52], push)
    first = client.result(51)
    assert client.result(52).status == "completed"
    client.request(51, seed=1)  # the sampler missed the result
    assert client.result(51, index=1) == first


def test_malformed_requests_are_dropped(plant, probe):
    client = Client(probe)
    junk = String()
    junk.data = "{not json"
    client.requests.publish(junk)
    junk.data = '{"episode_id": -4, "attempt": 0}'
    client.requests.publish(junk)
    client.request(61)
    client.wait_state(61, 0)
    assert plant.poll() is None
