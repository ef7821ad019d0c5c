"""The policy conformance checks of docs/topics.md ("Policy rules", Q1..Q15), from the outside.

Each check plays plant and sampler against one running policy over DDS and raises
`conformance.Violation` (an AssertionError) naming the rule it found broken, with what was
sent and what came back.  test_policy_conformance.py runs every check against a policy;
test_broken_policies.py runs them against deliberately broken policies and requires each to
be caught.

A Client talks to the policy in a namespace ("" = the root namespace): the policy's topics are
<ns>/policy/layout etc., and its /diagnostics status is the one whose name starts with <ns>/.
The Client's plant announces itself as CartPole-v1 (4 observations, 2 actions) with the
batch_size it is given; the observations and thetas it sends are random numbers, drawn from
seeds of their own so that every run sends the same.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
from conformance import (
    RULE_BOOKS,
    Peer,
    Violation,
    check_diagnostics,
    expect,
    expect_graph,
    expect_latched,
    expect_running,
    malformed_requests,
    run_concurrently,  # noqa: F401  (the test modules run the checks with it)
    second_request_publisher,
    table,
)
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from snn_mh_contract import contract as c
from snn_mh_core.best_params import TRANSFORMS

# The longest a policy may hold a state whose request has not arrived (its orphan_timeout_s);
# the suite waits that long and Client.DROPS_TIMEOUT_S more for the drop.
ORPHAN_TIMEOUT_S = float(os.environ.get("POLICY_ORPHAN_TIMEOUT_S", "2"))
ANSWER_TIMEOUT_S = 5.0  # how long the suite waits for the answer to a state
QUIET_S = 0.3  # how long the suite listens for something that must not come
HOLD_S = 0.2  # how long after a state the suite sends its request (the policy must hold it)
RESEND_S = 1.0  # Client.play re-sends an unanswered state after this long, as a plant would

SECTION = 'docs/topics.md, "Policy rules"'
# rule id -> its title in docs/topics.md (a unit test checks both lists agree)
RULES = {
    "Q1": "announce the parameter layout on policy/layout, latched, sized from plant/info",
    "Q2": "offer the contract's QoS and types, one publisher per topic",
    "Q3": "drop requests and states that arrive before plant/info",
    "Q4": "validate every request; drop a bad one under its reason",
    "Q5": "ignore every request while more than one node publishes requests",
    "Q6": "answer every state row with the action for exactly its ids",
    "Q7": "answer a state message with one action message",
    "Q8": "answer a re-sent state with the same action again",
    "Q9": "hold a state whose request has not arrived, then drop it",
    "Q10": "drop stale, gapped and duplicate rows under their reasons",
    "Q11": "drop a malformed state message whole, under its reason",
    "Q12": "keep the network of every episode in flight",
    "Q13": "give the same actions for the same theta, seed and observations",
    "Q14": "report drop counters on /diagnostics",
    "Q15": "keep running and answering after any bad input",
}
RULE_BOOKS["Q"] = (SECTION, RULES)  # Violation("Q…") names these


class Client(Peer):
    """The probe playing plant and sampler for one policy (in namespace `ns`)."""

    DIAGNOSTICS_RULE, RUNNING_RULE, WHAT = "Q14", "Q15", "policy"
    DROPS_TIMEOUT_S = 8.0  # a loaded machine may delay a policy's 1 Hz report

    def __init__(
        self,
        probe,
        ns: str = "",
        batch_size: int = 1,
        orphan_timeout_s: float | None = None,
        start_timeout: float = 30.0,
    ):
        super().__init__(probe, ns)
        self.orphan_timeout_s = ORPHAN_TIMEOUT_S if orphan_timeout_s is None else orphan_timeout_s
        self.layouts = probe.collect(String, self.topic(c.TOPIC_POLICY_LAYOUT), c.LATCHED_QOS)
        self.actions = probe.collect(Int64MultiArray, self.topic(c.TOPIC_ACTION), c.STEP_QOS)
        self.info_pub = probe.publisher(String, self.topic(c.TOPIC_PLANT_INFO), c.LATCHED_QOS)
        self.states = probe.publisher(Float64MultiArray, self.topic(c.TOPIC_STATE), c.STEP_QOS)
        self.requests = probe.publisher(String, self.topic(c.TOPIC_EPISODE_REQUEST), c.CONTROL_QOS)
        self.info = c.PlantInfo(
            "CartPole-v1",
            obs_dim=4,
            n_actions=2,
            max_episode_steps=500,
            reward_threshold=475.0,
            plant="policy_conformance",
            batch_size=batch_size,
            return_bounds=[0.0, 500.0],
        )
        self.layout: dict | None = None  # the policy's layout for self.info's sizes
        self.sent: set = set()  # (episode_id, attempt, step) of every state row sent
        self._decoded: list[list] = []  # per action message received, its rows
        self._by_key: dict[tuple, list] = {}  # (episode_id, attempt, step) -> its answers
        for pub, topic in (
            (self.info_pub, c.TOPIC_PLANT_INFO),
            (self.states, c.TOPIC_STATE),
            (self.requests, c.TOPIC_EPISODE_REQUEST),
        ):
            try:
                probe.wait_for_subscribers(pub, timeout=start_timeout)
            except AssertionError:
                raise Violation(
                    "Q2",
                    f"a publisher on {self.topic(topic)} ({pub.qos_profile.durability.name})",
                    f"no subscription of the policy matched it in {start_timeout} s",
                ) from None

    # -- the plant's announcement and the policy's layout --------------------------------------
    def announce(self, obs_dim: int = 4, n_actions: int = 2, timeout: float = 10.0) -> dict:
        """Publish plant/info with these sizes; wait for the layout sized for them (Q1)."""
        self.info = dataclasses.replace(self.info, obs_dim=obs_dim, n_actions=n_actions)
        seen = len(self.layouts)
        self.info_pub.publish(c.encode_plant_info(self.info))
        sent = f"plant/info with obs_dim {obs_dim}, n_actions {n_actions}"

        def sized():  # the layouts announced since, for these sizes
            return [m for m in list(self.layouts)[seen:] if _sizes(m) == (obs_dim, n_actions)]

        try:
            self.wait(sized, timeout=timeout, what="policy/layout")
        except AssertionError:
            got = [m.data[:200] for m in list(self.layouts)[-2:]]
            topic = self.probe.node.resolve_topic_name(self.topic(c.TOPIC_POLICY_LAYOUT))
            offered = [
                f"{p.qos_profile.reliability.name}/{p.qos_profile.durability.name}"
                for p in self.probe.node.get_publishers_info_by_topic(topic)
            ]
            raise Violation(
                "Q1",
                sent,
                f"no layout for these sizes in {timeout} s (last ones: {got}; publishers on "
                f"{topic}: {offered or 'none'}, the suite subscribes RELIABLE/TRANSIENT_LOCAL)",
            ) from None
        self.layout = valid_layout(sized()[-1], self.info, sent)
        return self.layout

    def ready(self):
        """The policy knows the plant (CartPole sizes) and has announced its layout."""
        if self.layout is None or (self.info.obs_dim, self.info.n_actions) != (4, 2):
            self.announce()

    # -- what the suite sends ------------------------------------------------------------------
    def theta(self, key: int) -> list:
        """A theta of the layout's length, drawn from seed `key`."""
        return np.random.default_rng([7, key]).normal(0.0, 1.0, self.layout["n_params"]).tolist()

    def observations(self, key: int, steps: int) -> np.ndarray:
        """`steps` observations (steps, O), drawn from seed `key`.  Before the middle step and
        at the end comes a large one (-50 times the first), and the middle steps repeat the
        first: a network whose state is lost or kept by mistake there answers otherwise."""
        obs = np.random.default_rng([11, key]).normal(0.0, 2.0, (steps, self.info.obs_dim))
        middle = steps // 2
        if steps >= 4:
            obs[middle : middle + 3] = obs[0]
            obs[middle - 1] = -50.0 * obs[0]
        obs[-1] = -50.0 * obs[0]
        return obs

    def request(self, episode_id, theta=None, attempt=0, seed=3, role="proposal", proposal_id=1):
        theta = self.theta(episode_id) if theta is None else theta
        req = c.EpisodeRequest(episode_id, attempt, proposal_id, role, seed, list(theta))
        self.requests.publish(c.encode_request(req))
        return req

    def request_json(self, payload) -> None:
        msg = String()
        msg.data = payload if isinstance(payload, str) else json.dumps(payload)
        self.requests.publish(msg)

    def send(self, rows) -> list[tuple]:
        """One state message of rows (episode_id, attempt, step, obs); returns their keys."""
        keys = [(e, a, s) for e, a, s, _ in rows]
        self.sent.update(keys)
        self.states.publish(
            c.encode_states([c.StateRow(e, a, s, np.asarray(o, float)) for e, a, s, o in rows])
        )
        return keys

    # -- what the policy says ------------------------------------------------------------------
    def answer_rows(self) -> list[tuple]:
        """Every action row received so far, as (message index, ActionRow)."""
        self._decode_new()
        return [row for rows in self._decoded for row in rows]

    def answers(self, key) -> list:
        """(message index, ActionRow) of the answers to the state `key`."""
        self._decode_new()
        return list(self._by_key.get(tuple(key), ()))

    def _decode_new(self):
        """Decode the action messages that came since the last call (each once); one that is
        not a valid action table, or an action outside [0, n_actions), is a Q6 violation."""
        decoded = self._decoded
        for i, msg in enumerate(self.actions[len(decoded) :], start=len(decoded)):
            try:
                rows = c.decode_actions(msg)
            except c.ContractError as exc:
                raise Violation("Q6", "(listening)", f"a policy/action message: {exc}") from None
            for r in rows:
                expect(
                    0 <= r.action < self.info.n_actions,
                    "Q6",
                    f"a state ({r.episode_id},{r.attempt},{r.step})",
                    f"action {r.action}; n_actions is {self.info.n_actions}",
                )
            decoded.append([(i, r) for r in rows])
            for r in rows:
                self._by_key.setdefault((r.episode_id, r.attempt, r.step), []).append((i, r))

    def unsolicited(self) -> list:
        """Action rows for a state the suite never sent."""
        return [
            r for _, r in self.answer_rows() if (r.episode_id, r.attempt, r.step) not in self.sent
        ]

    def wait_answer(
        self, key, count=1, timeout=None, rule="Q6", sent="", resend=None
    ) -> c.ActionRow:
        """The latest of at least `count` answers to the state `key`.  resend: the state row,
        sent again every RESEND_S while no answer has come (as a lockstep plant re-sends a
        state after its action timeout: a late delivery costs a re-send, not the check)."""
        timeout = ANSWER_TIMEOUT_S if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                self.wait(
                    lambda: len(self.answers(key)) >= count,
                    timeout=max(0.0, min(left, RESEND_S if resend else left)),
                    what="an answer",
                )
                break
            except Violation:
                raise  # an invalid action message (Q6), found while waiting
            except AssertionError:
                if resend is not None and time.monotonic() < deadline:
                    self.send([resend])
                    continue
            n, strays = len(self.answers(key)), self.unsolicited()
            raise Violation(
                rule,
                sent or f"the state {key}",
                f"{n} answer(s) to {key} in {timeout} s; expected {count}"
                + (f" (actions for states never sent: {strays[-3:]})" if strays else ""),
            ) from None
        return self.answers(key)[-1][1]

    def expect_no_answer(self, keys, rule, sent, wait=QUIET_S, already=None):
        """No (new) answer to any state of `keys` comes within `wait` s; `already`: {key: n}
        answers each had before."""
        time.sleep(wait)
        already = already or {}
        for key in keys:
            n = len(self.answers(key))
            expect(n <= already.get(key, 0), rule, sent, f"an answer to {key} ({n} in all)")

    def play(self, episodes, together=True, resend_request_at=None) -> dict:
        """Run episodes step by step: episodes = [(episode_id, attempt, obs (steps, O))], each
        already requested.  Every round sends the next state of each (in one message if
        `together` and the plant's batch_size allows, else one message per row) and waits for
        the answers.  resend_request_at: {episode_id: (step, request)} re-sends that request
        just before that step.  Returns {episode_id: [actions]}."""
        actions = {e: [] for e, _, _ in episodes}
        steps = max(len(o) for _, _, o in episodes)
        per_message = self.info.batch_size if together else 1
        for s in range(steps):
            rows = [(e, a, s, o[s]) for e, a, o in episodes if s < len(o)]
            for e, _, _, _ in rows:
                again = (resend_request_at or {}).get(e)
                if again and again[0] == s:
                    self.requests.publish(c.encode_request(again[1]))
            for i in range(0, len(rows), per_message):
                self.send(rows[i : i + per_message])
            for row in rows:
                sent = f"the states of step {s} of {rows_of(rows)}"
                actions[row[0]].append(self.wait_answer(row[:3], sent=sent, resend=row).action)
        return actions


def _sizes(msg) -> tuple:
    try:
        payload = json.loads(msg.data)
        return payload.get("obs_dim"), payload.get("n_actions")
    except (ValueError, AttributeError):
        return None, None


def rows_of(rows) -> str:
    return ", ".join(f"({e},{a},{s})" for e, a, s, _ in rows)


def valid_layout(msg, info: c.PlantInfo, sent: str) -> dict:
    """Q1: a layout every consumer can use (docs/topics.md, policy/layout), for these sizes."""
    try:
        layout = c.decode_layout(msg)
    except c.ContractError as exc:
        raise Violation("Q1", sent, f"{msg.data[:300]} -> {exc}") from None

    def need(condition, what):
        expect(condition, "Q1", sent, f"a layout {what}: {msg.data[:300]}")

    need(isinstance(layout["kind"], str) and layout["kind"], "without a kind")
    need(
        (layout["obs_dim"], layout["n_actions"]) == (info.obs_dim, info.n_actions),
        f"for obs_dim {layout['obs_dim']}, n_actions {layout['n_actions']}",
    )
    n_neurons = layout.get("n_neurons")
    need(isinstance(n_neurons, int) and n_neurons >= 1, "whose n_neurons is not an integer >= 1")
    offset = 0
    for block in layout["blocks"]:
        shape = block.get("shape")
        need(isinstance(block.get("name"), str), "with a block without a name")
        need(
            isinstance(shape, list) and all(isinstance(n, int) and n >= 1 for n in shape),
            f"with a block of shape {shape!r}",
        )
        need(block.get("offset") == offset, f"whose block {block['name']} is not at {offset}")
        need(block.get("size") == int(np.prod(shape)), f"whose block {block['name']} size != shape")
        need(
            block.get("transform") in TRANSFORMS,
            f"with transform {block.get('transform')!r} (known: {sorted(TRANSFORMS)})",
        )
        offset += block["size"]
    settings = layout.get("settings", {})
    need(isinstance(settings, dict), "whose settings are not an object")
    capacity = settings.get("max_episodes", 1)
    need(isinstance(capacity, int) and capacity >= 1, f"with max_episodes {capacity!r}")
    return layout


def capacity(client) -> int:
    """Episodes the sampler keeps in flight on this pair: batch_size + 1, at most the
    policy's announced max_episodes."""
    announced = client.layout.get("settings", {}).get("max_episodes")
    return min(client.info.batch_size + 1, announced or 10**9)


def alive(client, episode_id, rule, sent):
    """Q15: after bad input the policy still takes a request and answers its states."""
    client.request(episode_id)
    obs = client.observations(episode_id, 3)
    try:
        client.play([(episode_id, 0, obs)])
    except Violation as exc:
        raise Violation(rule, f"{sent}, then a valid request and its states", str(exc)) from None


# -- the checks ----------------------------------------------------------------------------
def check_announcement(client, episode_id=1000):
    """Q3 (before plant/info; only while the policy has not had one), Q1 (a layout sized from
    plant/info, latched, again for other sizes), Q2 (QoS, types, one publisher), Q14."""
    if client.layout is None:
        client.wait_report(timeout=10)
        before = client.drops()
        client.request(episode_id, theta=[0.0] * 16)
        keys = client.send([(episode_id, 0, 0, np.zeros(4))])
        sent = f"a request of episode {episode_id} and its state {keys[0]}, before plant/info"
        client.expect_drops(before, {"no_layout": 2}, "Q3", sent)
        client.expect_no_answer(keys, "Q3", sent)
    client.announce()
    expect_latched(client, c.TOPIC_POLICY_LAYOUT, "Q1")
    client.announce(obs_dim=6, n_actions=3)  # another plant: Acrobot-v1's sizes
    client.announce()  # and back
    expect_graph(
        client,
        "Q2",
        published=(
            (c.TOPIC_POLICY_LAYOUT, "std_msgs/msg/String", True),
            (c.TOPIC_ACTION, "std_msgs/msg/Int64MultiArray", False),
        ),
        subscribed=(  # plant/info latched: a policy started after its plant still gets it
            (c.TOPIC_PLANT_INFO, "std_msgs/msg/String", True),
            (c.TOPIC_STATE, "std_msgs/msg/Float64MultiArray", False),
            (c.TOPIC_EPISODE_REQUEST, "std_msgs/msg/String", False),
        ),
    )
    check_diagnostics(client)


def check_bad_requests(client, episode_id=700):
    """Q4: each malformed request is dropped under its reason and programs nothing; Q15."""
    client.ready()
    client.wait_report()
    before = client.drops()
    n = client.layout["n_params"]
    base = dict(
        episode_id=episode_id, attempt=0, proposal_id=1, role="proposal", seed=3, theta=[0.5] * n
    )
    bad = malformed_requests(base) + [
        ("non_finite", json.dumps(base).replace("0.5]", "1e999]")),  # inf
        ("wrong_size", json.dumps({**base, "theta": [0.5] * (n + 1)})),
        ("wrong_size", json.dumps({**base, "theta": []})),
    ]
    for _, text in bad:
        client.request_json(text)
    wanted = {}
    for reason, _ in bad:
        wanted[reason] = wanted.get(reason, 0) + 1
    sent = f"{len(bad)} malformed requests ({wanted}) for episode {episode_id} (n_params {n})"
    expect_running(client, sent)
    client.expect_drops(before, wanted, "Q4", sent)
    state = (episode_id, 0, 0, np.ones(client.info.obs_dim))
    keys = client.send([state])
    client.expect_no_answer(
        keys, "Q4", f"{sent}, then the state {keys[0]}: a bad request programmed the episode"
    )
    client.request(episode_id)  # now a valid one
    client.send([state])  # as a plant re-sends an unanswered state
    client.wait_answer(keys[0], rule="Q15", sent=f"{sent}, then the state, then a valid request")
    alive(client, episode_id + 1, "Q15", "malformed requests")


def check_request_conflict(client, episode_id=800):
    """Q5: while two nodes publish on mh/episode_request, every request is ignored."""
    client.ready()
    client.wait_report()
    state = (episode_id, 0, 0, np.ones(client.info.obs_dim))
    with second_request_publisher(client) as topic:
        before = client.drops()
        client.request(episode_id)
        sent = f"a request of episode {episode_id} while two publishers exist on {topic}"
        client.expect_drops(before, {"request_conflict": 1}, "Q5", sent)
        keys = client.send([state])
        client.expect_no_answer(keys, "Q5", f"{sent}, then its state: the request was taken")
    client.request(episode_id)
    client.send([state])  # as a plant re-sends an unanswered state
    sent += "; then the second publisher left, the request came again and the state again"
    client.wait_answer(keys[0], rule="Q5", sent=sent)


def check_answers(client, episode_id=100, steps=12, resent=5, attempt=1):
    """Q6: one answer per state, with its ids (attempt 1: the sampler's re-run of an episode)
    and an action in range, nothing else; Q8: a re-sent state gets the same action again."""
    client.ready()
    client.request(episode_id, attempt=attempt)
    obs = client.observations(episode_id, steps)
    for s in range(steps):
        key = (episode_id, attempt, s)
        client.send([(*key, obs[s])])
        sent = f"the states ({episode_id},{attempt},0..{s}), one at a time"
        first = client.wait_answer(key, sent=sent)
        if s == resent:  # the plant re-sends the state (its action timed out)
            client.send([(*key, obs[s])])
            sent += f", then ({episode_id},{attempt},{s}) again"
            again = client.wait_answer(key, count=2, rule="Q8", sent=sent)
            expect(
                again.action == first.action,
                "Q8",
                sent,
                f"action {again.action}; the first answer was {first.action}",
            )
    time.sleep(QUIET_S)
    sent = f"states 0..{steps - 1} of episode {episode_id} attempt {attempt}, {resent} twice"
    counts = {s: len(client.answers((episode_id, attempt, s))) for s in range(steps)}
    wrong = {s: n for s, n in counts.items() if n != (2 if s == resent else 1)}
    expect(not wrong, "Q6", sent, f"answers per step {wrong}")
    strays = client.unsolicited()
    expect(not strays, "Q6", sent, f"actions for states never sent: {strays[:3]}")


def check_vectorised(client, episode_id=200, rounds=6):
    """Q7: a state message of R rows is answered by one action message with R rows (the
    rows may be at different steps: an episode joins later); Q6 each row's ids."""
    client.ready()
    width = min(client.info.batch_size, 4)
    ids = [episode_id + i for i in range(width)]
    for e in ids:
        client.request(e)
    obs = {e: client.observations(e, rounds) for e in ids}
    late = ids[-1] if width > 1 else None  # joins two rounds later, at step 0
    for r in range(rounds):
        rows = [(e, 0, r - 2 if e == late else r, obs[e][r]) for e in ids]
        rows = [row for row in rows if row[2] >= 0]
        keys = client.send(rows)
        sent = f"one state message of rows {rows_of(rows)}"
        for key in keys:
            client.wait_answer(key, sent=sent)
        time.sleep(0.05)
        messages = {i for key in keys for i, _ in client.answers(key)}
        if r > 0:  # (round 0 may meet a state held for its request: answered on its own)
            expect(len(messages) == 1, "Q7", sent, f"the answers came in {len(messages)} messages")
            rows_in = [row for i, row in client.answer_rows() if i in messages]
            expect(
                len(rows_in) == len(keys),
                "Q7",
                sent,
                f"an answer message of {len(rows_in)} rows for {len(keys)} states",
            )


def check_orphans(client, episode_id=400):
    """Q9: a state whose request has not arrived (also of a new attempt) is held and answered
    when the request comes; one whose request never comes is dropped (unknown_episode)."""
    client.ready()
    obs = client.observations(episode_id, 2)
    for attempt in (0, 1):  # attempt 1: the plant restarted the episode before the policy knew
        keys = client.send([(episode_id, attempt, 0, obs[attempt])])
        sent = f"the state {keys[0]}, then {HOLD_S} s later its request"
        client.expect_no_answer(keys, "Q9", sent + " (answered before the request)", wait=HOLD_S)
        client.request(episode_id, attempt=attempt)
        client.wait_answer(keys[0], rule="Q9", sent=sent)
    before = client.drops()
    keys = client.send([(episode_id + 1, 0, 0, obs[0])])
    sent = f"the state {keys[0]} of an episode never requested"
    client.expect_drops(
        before,
        {"unknown_episode": 1},
        "Q9",
        sent,
        timeout=client.orphan_timeout_s + client.DROPS_TIMEOUT_S,
    )
    client.expect_no_answer(keys, "Q9", sent, wait=0)


def check_stale_rows(client, episode_id=500):
    """Q10: a state of an earlier step or attempt (stale_state), one more than a step ahead
    (step_gap) and a second row of one episode in a message (duplicate_state) are dropped,
    without moving the episode on; the other rows of their messages are answered.  Q14."""
    client.ready()
    e, other = episode_id, episode_id + 1
    client.request(e)
    client.request(other)
    obs = client.observations(e, 8)
    client.play([(e, 0, obs[:4])], together=False)  # steps 0..3 answered
    client.wait_report()
    before = client.drops()
    stale, gap, old = (e, 0, 1, obs[1]), (e, 0, 6, obs[6]), (e, 0, 5, obs[5])
    wanted = {"stale_state": 1, "step_gap": 1}
    batched = client.info.batch_size >= 2
    if batched:  # each beside a good row, then two rows of one episode
        messages = [[stale, (other, 0, 0, obs[0])], [gap, (other, 0, 1, obs[1])]]
        messages.append([(other, 0, 2, obs[2]), (other, 0, 2, obs[3])])
        wanted["duplicate_state"] = 1
    else:
        messages = [[stale], [gap]]
    for rows in messages:
        client.send(rows)
    sent = "the state messages " + "; ".join(rows_of(rows) for rows in messages)
    for s in range(3) if batched else ():  # the good rows
        client.wait_answer((other, 0, s), rule="Q10", sent=f"{sent} (a good row in each)")
    client.send([(e, 0, 4, obs[4])])  # the next step: the bad rows did not move the episode
    client.wait_answer((e, 0, 4), rule="Q10", sent=f"{sent}, then the state ({e},0,4)")
    client.request(e, attempt=1)  # the sampler re-runs the episode
    client.send([(e, 1, 0, obs[0])])
    client.wait_answer((e, 1, 0), rule="Q10", sent=f"{sent}; then episode {e} under attempt 1")
    client.send([old])
    sent += f"; episode {e} under attempt 1, then the state {rows_of([old])} of attempt 0"
    wanted["stale_state"] += 1
    client.expect_drops(before, wanted, "Q10", sent)
    client.expect_no_answer(
        [stale[:3], gap[:3], old[:3], (other, 0, 2)],
        "Q10",
        sent,
        already={stale[:3]: 1, (other, 0, 2): 1},  # step 1 was answered before; one of two
    )
    check_diagnostics(client, wait=False)


def check_bad_states(client, episode_id=600):
    """Q11: malformed state messages are dropped whole, by reason; Q15: the policy goes on."""
    client.ready()
    client.request(episode_id)
    obs = client.observations(episode_id, 3)
    client.play([(episode_id, 0, obs[:2])], together=False)  # steps 0, 1 answered
    client.wait_report()
    before = client.drops()
    F = 3 + client.info.obs_dim
    good = [float(episode_id), 0.0, 2.0, *obs[2]]  # the next state, in every malformed message
    client.sent.add((episode_id, 0, 2))
    nan = list(good)
    nan[3] = float("nan")
    S = Float64MultiArray
    for msg in (
        table(S, 1, F, good, dims=1),  # one dimension
        table(S, 1, F, good, offset=1),  # data_offset 1
        table(S, 1, F, good, strides=(F, 1)),  # wrong strides
        table(S, 1, F + 1, good + [0.0]),  # one field too many
        table(S, 0, F, []),  # no rows
        table(S, 2, F, good),  # 2 rows announced, 1 sent
        table(S, 1, F, [-good[0], *good[1:]]),  # a negative id
        table(S, 1, F, [*good[:2], 2.5, *good[3:]]),  # a non-integral step
        table(S, 1, F, nan),  # NaN in an observation
    ):
        client.states.publish(msg)
    sent = (
        f"9 state messages, each with the next state ({episode_id},0,2): 1 dim, data_offset 1, "
        f"strides ({F}, 1), {F + 1} fields, 0 rows, 2x{F} with {F} values, a negative "
        "episode_id, step 2.5, a NaN"
    )
    expect_running(client, sent)
    wanted = {"bad_layout": 3, "wrong_size": 3, "bad_field": 2, "non_finite": 1}
    client.expect_drops(before, wanted, "Q11", sent)
    client.expect_no_answer([(episode_id, 0, 2)], "Q11", f"{sent}: one was answered", wait=0)
    client.send([(episode_id, 0, 2, obs[2])])
    client.wait_answer((episode_id, 0, 2), rule="Q15", sent=f"{sent}, then the state itself")
    alive(client, episode_id + 1, "Q15", "malformed state messages")


def check_capacity(client, episode_id=900):
    """Q12: the episodes the sampler keeps in flight (batch_size + 1, or the announced
    max_episodes if fewer) are all answered, whatever order their states come in."""
    client.ready()
    ids = [episode_id + i for i in range(capacity(client))]
    for e in ids:
        client.request(e)
    time.sleep(QUIET_S)
    obs = {e: client.observations(e, 2) for e in ids}
    sent = f"requests of episodes {ids}, then the states of step 0 in reverse order and of step 1"
    for s, order in ((0, ids[::-1]), (1, ids)):
        for e in order:
            client.send([(e, 0, s, obs[e][s])])
        for e in order:
            client.wait_answer((e, 0, s), rule="Q12", sent=sent)


def check_determinism(client, episode_id=300, steps=16):
    """Q13: the same theta, seed and observations give the same actions: alone, interleaved
    with another episode (in one message if the plant batches), as a new attempt, and with its
    request re-sent mid-episode (the running network goes on); each from a fresh state."""
    client.ready()
    for k in range(3):  # three networks: a state kept or lost by mistake rarely hides in all
        base = episode_id + 10 * k
        theta, obs = client.theta(base), client.observations(base, steps)
        a, b, other, d = base, base + 1, base + 2, base + 3
        for e in (a, b, d):
            client.request(e, theta=theta, seed=7)
        client.request(other, seed=8)
        alone = client.play([(a, 0, obs)], together=False)[a]
        runs = {"alone": alone}
        mixed = client.play([(b, 0, obs), (other, 0, client.observations(other, steps))])
        runs["interleaved with another episode"] = mixed[b]
        client.request(b, theta=theta, seed=7, attempt=1)
        runs["as attempt 1 after attempt 0"] = client.play([(b, 1, obs)], together=False)[b]
        again = c.EpisodeRequest(d, 0, 1, "proposal", 7, theta)
        runs[f"with its request re-sent before step {steps // 2}"] = client.play(
            [(d, 0, obs)], together=False, resend_request_at={d: (steps // 2, again)}
        )[d]
        for how, actions in runs.items():
            expect(
                actions == alone,
                "Q13",
                f"one theta, seed 7 and {steps} observations, {how} (episode {base}: alone)",
                f"actions {actions}; alone {alone}",
            )


# What each check verifies; test_policy_conformance runs them all (check_announcement first: it
# is the one that sees the policy before plant/info), a broken policy only those of its rule.
CHECKS = {
    check_announcement: ("Q1", "Q2", "Q3", "Q14"),
    check_bad_requests: ("Q4", "Q15"),
    check_request_conflict: ("Q5",),
    check_answers: ("Q6", "Q8"),
    check_vectorised: ("Q7", "Q6"),
    check_orphans: ("Q9",),
    check_stale_rows: ("Q10", "Q14"),
    check_bad_states: ("Q11", "Q15"),
    check_capacity: ("Q12",),
    check_determinism: ("Q13",),
}
