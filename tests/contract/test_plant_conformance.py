"""Plant conformance suite: checks any plant node against docs/topics.md from the outside.

By default it runs against gym_bridge.  To check your own plant (a hardware node, an
emulator), give the command that starts it; it is started once per test with
ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST set, and must speak the contract
on the root namespace:

    PLANT_CMD="ros2 run my_rig rig_node --ros-args -p port:=/dev/ttyUSB0" \\
        .venv/bin/python -m pytest tests/contract

PLANT_ACTION_TIMEOUT_S (default 2) bounds how long the suite waits for the plant to re-send
an unanswered state or abort the episode.  Only behaviour the contract requires is checked;
a plant whose resets cannot be seeded (plant/info seedable: false) skips the repeatability test.
"""
import os
import shlex
import signal
import subprocess
import time

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

import graph
from snn_mh_contract import contract as c

ACTION_TIMEOUT_S = float(os.environ.get("PLANT_ACTION_TIMEOUT_S", "2"))


@pytest.fixture
def plant(domain_id, tmp_path):
    env = graph.workspace_env(domain_id)
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_logs")
    log = open(tmp_path / "plant.log", "w")
    if os.environ.get("PLANT_CMD"):
        proc = subprocess.Popen(shlex.split(os.environ["PLANT_CMD"]), env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    else:
        proc = graph.start_node("gym_bridge", "gym_bridge_node", env,
                                graph.param_args({"action_timeout_s": 0.3, "max_state_resends": 2}),
                                stdout=log, stderr=subprocess.STDOUT)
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
        probe.wait_for_subscribers(self.requests)
        probe.wait_for_subscribers(self.actions)

    def rows(self):
        return [r for m in list(self.states) for r in c.decode_states(m, self.info.obs_dim)]

    def request(self, episode_id, seed=3, role="proposal", attempt=0, proposal_id=1):
        self.requests.publish(c.encode_request(c.EpisodeRequest(episode_id, attempt, proposal_id, role, seed,
                                                                [0.0])))

    def wait_state(self, episode_id, step, attempt=0, count=1, timeout=10):
        match = lambda: [r for r in self.rows() if (r.episode_id, r.attempt, r.step) == (episode_id, attempt, step)]
        self.probe.wait_for(lambda: len(match()) >= count, timeout=timeout,
                            what=f"state ({episode_id},{attempt},{step}) x{count}")
        return match()[-1]

    def act(self, episode_id, step, action, attempt=0):
        self.actions.publish(c.encode_actions([c.ActionRow(episode_id, attempt, step, action)]))

    def result(self, episode_id, timeout=30, index=0):
        match = lambda: [c.decode_result(m) for m in list(self.results)
                         if c.decode_result(m).episode_id == episode_id]
        self.probe.wait_for(lambda: len(match()) > index, timeout=timeout, what=f"result of {episode_id}")
        return match()[index]

    def finished(self, episode_id):
        return any(c.decode_result(m).episode_id == episode_id for m in list(self.results))

    def answer_until_done(self, episode_id, policy, max_steps=10_000):
        """Answer every state of the episode with policy(obs) until its result arrives."""
        observations = []
        for step in range(max_steps):
            state = lambda: [r for r in self.rows() if (r.episode_id, r.step) == (episode_id, step)]
            self.probe.wait_for(lambda: state() or self.finished(episode_id), timeout=30,
                                what=f"state {step} or result of episode {episode_id}")
            if not state():
                break
            observations.append(state()[0].obs)
            self.act(episode_id, step, policy(observations[-1]))
        return self.result(episode_id), observations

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
    node = probe.node
    for topic, durability in ((c.TOPIC_PLANT_INFO, c.LATCHED_QOS.durability), (c.TOPIC_STATE, None),
                              (c.TOPIC_EPISODE_RESULT, None)):
        pubs = node.get_publishers_info_by_topic("/" + topic)
        assert len(pubs) == 1, topic
        assert pubs[0].qos_profile.reliability == c.CONTROL_QOS.reliability, topic     # reliable
        if durability is not None:
            assert pubs[0].qos_profile.durability == durability, topic
    subs = {s.topic_type for s in node.get_subscriptions_info_by_topic("/" + c.TOPIC_ACTION)}
    assert subs == {"std_msgs/msg/Int64MultiArray"}


def test_episode_semantics_and_result_fields(plant, probe):
    client = Client(probe)
    res, observations = client.play(11, push, seed=5)
    assert (res.episode_id, res.attempt, res.proposal_id, res.role, res.seed) == (11, 0, 1, "proposal", 5)
    assert res.status == "completed" and res.steps == len(observations) and res.steps >= 1
    assert res.terminated or res.truncated
    assert np.isfinite(res.episode_return)
    steps = [r.step for r in client.rows() if r.episode_id == 11]
    assert steps == list(range(len(observations)))            # one state per step, in order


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
    client.request(31)
    s0 = client.wait_state(31, 0)
    client.act(31, 3, 0)                                      # answers no state
    client.act(32, 0, 0)                                      # another episode
    client.act(31, 0, client.info.n_actions + 5)              # not an action
    bad = Int64MultiArray()
    bad.layout.dim = [MultiArrayDimension(label="rows", size=1, stride=3),
                      MultiArrayDimension(label="f", size=3, stride=3)]
    bad.data = [31, 0, 0]
    client.actions.publish(bad)                               # malformed row
    time.sleep(0.2)
    assert not [r for r in client.rows() if r.step > 0], "a wrong action was applied"
    client.act(31, 0, 1)                                      # the right one
    client.wait_state(31, 1)
    client.act(31, 0, 1)                                      # stale duplicate: must not advance
    time.sleep(0.2)
    assert not [r for r in client.rows() if r.step > 1], "a stale action was applied"
    assert s0.step == 0 and plant.poll() is None


def test_unanswered_state_is_resent_then_the_episode_aborted(plant, probe):
    client = Client(probe)
    client.request(41, seed=2)
    client.wait_state(41, 0)
    res = client.result(41, timeout=10 * ACTION_TIMEOUT_S)
    assert res.status == "aborted" and res.reason and (res.episode_id, res.seed) == (41, 2)
    assert len([r for r in client.rows() if (r.episode_id, r.step) == (41, 0)]) >= 2   # re-sent at least once
    client.request(41, seed=2, attempt=1)                     # the sampler's re-run
    client.wait_state(41, 0, attempt=1)
    assert plant.poll() is None


def test_requests_queue_and_finished_results_are_resent(plant, probe):
    client = Client(probe)
    client.request(51, seed=1)
    client.request(52, seed=2)                                # queued behind 51
    for eid in (51, 52):
        client.answer_until_done(eid, push)
    first = client.result(51)
    assert client.result(52).status == "completed"
    client.request(51, seed=1)                                # the sampler missed the result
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
