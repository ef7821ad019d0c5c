"""The plant conformance checks of docs/topics.md ("Plant rules", P1..P20), from the outside.

Each check plays sampler and policy against one running plant over DDS and raises
`Violation` (an AssertionError) naming the rule it found broken, with what was sent and what
came back.  test_plant_conformance.py runs every check against a plant; test_broken_plants.py
runs them against deliberately broken plants and requires each to be caught.

A Client talks to the plant in a namespace ("" = the root namespace): the plant's topics are
<ns>/plant/info etc., and its /diagnostics status is the one whose name starts with <ns>/.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from contextlib import contextmanager

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_contract import contract as c

# How long the suite waits for a plant to re-send an unanswered state (lockstep) or to see a
# missed deadline (realtime); it waits 10 times as long for the episode to be aborted.
ACTION_TIMEOUT_S = float(os.environ.get("PLANT_ACTION_TIMEOUT_S", "2"))
STATE_TIMEOUT_S = 10.0  # how long the suite waits for a state it asked for

SECTION = 'docs/topics.md, "Plant rules"'
# rule id -> its title in docs/topics.md (a unit test checks both lists agree)
RULES = {
    "P1": "announce the plant on plant/info, latched, as a valid 2.x announcement",
    "P2": "offer the contract's QoS and types, one publisher per topic",
    "P3": "start every episode with step 0, the reset's observation",
    "P4": "publish states as valid tables",
    "P5": "lockstep plants publish the next step only after applying the answer",
    "P6": "realtime plants publish a state every control period without waiting",
    "P7": "publish no state after the action that ends an episode",
    "P8": "publish one result per episode run, with the request's ids and true fields",
    "P9": "seedable plants give the same episode for the same seed and actions",
    "P10": "apply an action only if it answers the awaited state",
    "P11": "drop a malformed action message whole, under its reason",
    "P12": "re-send an unanswered state, then abort the episode",
    "P13": "start requests in arrival order",
    "P14": "never run a duplicate of a queued or running request",
    "P15": "answer a request for a finished episode with its cached result",
    "P16": "run a new attempt of an episode as a new episode",
    "P17": "validate every request; drop a bad one under its reason",
    "P18": "ignore every request while more than one node publishes requests",
    "P19": "report drop counters on /diagnostics",
    "P20": "keep running and serving after any bad input",
}


# rule id -> the contract version that last changed what a plant must do under it; every rule
# changed since 1.0 is listed in docs/topics.md, "What changed from 1.x", and in the one line a
# refused 1.x plant is told (contract.CHANGES_FROM_1) -- a unit test checks both
RULE_VERSIONS = {rule: "1.0" for rule in RULES} | {
    "P1": "2.0",
    "P4": "1.1",
    "P10": "1.1",
    "P11": "1.1",
    "P17": "1.1",
    "P18": "1.1",
    "P19": "2.0",
}
# rule-id prefix -> (the section of docs/topics.md, its rules): the plant rules here, the policy
# rules of policy_conformance.py (which adds "Q")
RULE_BOOKS = {"P": (SECTION, RULES)}


class Violation(AssertionError):
    """A node broke rule `rule`; the message says what was sent and what came back."""

    def __init__(self, rule: str, sent: str, got: str):
        self.rule = rule
        section, rules = RULE_BOOKS[rule[0]]
        super().__init__(f"{rule} ({section}: {rules[rule]})\n  sent: {sent}\n  got:  {got}")


def expect(condition, rule: str, sent: str, got: str):
    if not condition:
        raise Violation(rule, sent, got)


class Peer:
    """What a suite's client knows of the node it checks (in namespace `ns`): its /diagnostics
    status and drop counters.  A subclass names the rules a silent or stopped node breaks."""

    DIAGNOSTICS_RULE = "P19"  # report drop counters on /diagnostics
    RUNNING_RULE = "P20"  # keep running after any bad input
    WHAT = "plant"
    DROPS_TIMEOUT_S = 4.0  # how long expect_drops waits for the counters

    def __init__(self, probe, ns: str = ""):
        self.probe, self.ns = probe, ns
        self.status: dict[str, DiagnosticStatus] = {}  # by node name, under ns
        _diagnostics_hub(probe).append(self)

    def topic(self, name: str) -> str:
        return f"{self.ns}/{name}" if self.ns else name

    def wait(self, predicate, timeout: float, what: str) -> None:
        """probe.wait_for, polling at once and then ever less often (every 50 ms at most): many
        clients waiting together must leave the probe's executor, which receives every message
        of every node, its share of the CPU.  AssertionError after `timeout` s."""
        deadline, pause = time.monotonic() + timeout, 0.001
        while True:
            with self.probe.lock:
                if predicate():
                    return
            if time.monotonic() >= deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            time.sleep(pause)
            pause = min(0.05, pause * 1.5)

    def _on_diagnostics(self, msg):
        with self.probe.lock:
            for status in msg.status:
                if status.name.startswith(self.ns + "/"):
                    self.status[status.name] = status

    def drops(self) -> Counter:
        """dropped.<reason> counts of the node's latest /diagnostics report."""
        with self.probe.lock:
            statuses = list(self.status.values())
        out = Counter()
        for status in statuses:
            for kv in status.values:
                if kv.key.startswith("dropped.") and kv.key != "dropped.total":
                    out[kv.key[len("dropped.") :]] += int(kv.value)
        return out

    def reported(self, key: str) -> str | None:
        """The value of one key of the node's latest /diagnostics report (None: not there)."""
        with self.probe.lock:
            statuses = list(self.status.values())
        values = [kv.value for status in statuses for kv in status.values if kv.key == key]
        return values[-1] if values else None

    def wait_report(self, timeout: float = 5.0, rule: str | None = None, sent: str = ""):
        """Wait for the node's next /diagnostics report; a violation of `rule` if none comes
        (default DIAGNOSTICS_RULE: it reports nothing; RUNNING_RULE: it stopped after `sent`)."""
        before = {n: s for n, s in self.status.items()}
        try:
            self.wait(
                lambda: any(before.get(n) is not s for n, s in self.status.items()),
                timeout=timeout,
                what="a /diagnostics report",
            )
        except AssertionError:
            raise Violation(
                rule or self.DIAGNOSTICS_RULE,
                sent or f"(listening on /diagnostics for a status named {self.ns}/<node>)",
                f"no report in {timeout} s",
            ) from None

    def stopped(self) -> bool:
        """No node (but the probe) left in the namespace."""
        own = self.probe.node.get_name()
        return not [
            (ns, n)
            for n, ns in self.probe.node.get_node_names_and_namespaces()
            if n != own and (not self.ns or ns == self.ns)
        ]

    def expect_drops(self, before: Counter, wanted: dict, rule: str, sent: str, timeout=None):
        """Wait until the node counted at least `wanted` more drops under each reason (a
        violation of RUNNING_RULE if it stopped instead)."""

        def reached():
            now = self.drops()
            return all(now[r] - before[r] >= n for r, n in wanted.items())

        try:
            self.wait(reached, timeout=timeout or self.DROPS_TIMEOUT_S, what="drop counters")
        except AssertionError:
            if self.stopped():
                raise Violation(
                    self.RUNNING_RULE, sent, f"no node left in namespace {self.ns or '/'}"
                ) from None
            now = self.drops()
            delta = {r: now[r] - before[r] for r in set(now) | set(before) if now[r] != before[r]}
            raise Violation(
                rule,
                sent,
                f"drop counters changed by {delta or 'nothing'}; expected "
                + ", ".join(f"dropped.{r} +{n}" for r, n in wanted.items()),
            ) from None


class Client(Peer):
    """The probe playing sampler and policy for one plant (in namespace `ns`)."""

    def __init__(self, probe, ns: str = "", info_timeout: float = 30.0):
        super().__init__(probe, ns)
        self.infos = probe.collect(String, self.topic(c.TOPIC_PLANT_INFO), c.LATCHED_QOS)
        self.states = probe.collect(Float64MultiArray, self.topic(c.TOPIC_STATE), c.STEP_QOS)
        self.results = probe.collect(String, self.topic(c.TOPIC_EPISODE_RESULT), c.CONTROL_QOS)
        self.requests = probe.publisher(String, self.topic(c.TOPIC_EPISODE_REQUEST), c.CONTROL_QOS)
        self.actions = probe.publisher(Int64MultiArray, self.topic(c.TOPIC_ACTION), c.STEP_QOS)
        self._decoded: list[list] = []  # state_rows(): per message received, its rows
        self.info = None
        try:
            self.wait(lambda: self.infos, timeout=info_timeout, what="plant/info")
        except AssertionError:
            raise Violation(
                "P1", f"subscribed to {self.topic(c.TOPIC_PLANT_INFO)} (LATCHED_QOS)", "nothing"
            ) from None
        self.info = decode_info(self.infos[-1])
        self.realtime = self.info.timing == "realtime"
        probe.wait_for_subscribers(self.requests)
        probe.wait_for_subscribers(self.actions)

    # -- what the plant says -------------------------------------------------------------------
    def state_rows(self):
        """Every state row received so far, as (message index, StateRow); a message that is not
        a valid table is a P4 violation."""
        decoded = self._decoded  # rows of the messages seen so far: each is decoded once
        for i, msg in enumerate(list(self.states)[len(decoded) :], start=len(decoded)):
            try:
                rows = c.decode_states(msg, self.info.obs_dim)
            except c.ContractError as exc:
                raise Violation("P4", "(listening)", f"a plant/state message: {exc}") from None
            expect(
                len(rows) <= self.info.batch_size,
                "P4",
                "(listening)",
                f"a state message of {len(rows)} rows; batch_size is {self.info.batch_size}",
            )
            decoded.append([(i, r) for r in rows])
        return [row for rows in decoded for row in rows]

    def rows(self, episode_id=None, attempt=None):
        return [
            r
            for _, r in self.state_rows()
            if (episode_id is None or r.episode_id == episode_id)
            and (attempt is None or r.attempt == attempt)
        ]

    def results_of(self, episode_id, attempt=None):
        out = []
        for msg in list(self.results):
            try:
                res = c.decode_result(msg)
            except c.ContractError as exc:
                raise Violation("P8", "(listening)", f"a mh/episode_result: {exc}") from None
            if res.episode_id == episode_id and (attempt is None or res.attempt == attempt):
                out.append(res)
        return out

    # -- what the suite sends ------------------------------------------------------------------
    def request(self, episode_id, seed=3, role="proposal", attempt=0, proposal_id=1):
        req = c.EpisodeRequest(episode_id, attempt, proposal_id, role, seed, [0.0])
        self.requests.publish(c.encode_request(req))
        return req

    def request_json(self, payload) -> None:
        msg = String()
        msg.data = payload if isinstance(payload, str) else json.dumps(payload)
        self.requests.publish(msg)

    def act(self, episode_id, step, action, attempt=0):
        self.actions.publish(c.encode_actions([c.ActionRow(episode_id, attempt, step, action)]))

    def wait_state(self, episode_id, step, attempt=0, count=1, timeout=None, rule="P3", sent=""):
        timeout = STATE_TIMEOUT_S if timeout is None else timeout

        def match():
            return [r for r in self.rows(episode_id, attempt) if r.step == step]

        try:
            self.wait(lambda: len(match()) >= count, timeout=timeout, what="state")
        except AssertionError:
            seen = sorted({r.step for r in self.rows(episode_id, attempt)})
            raise Violation(
                rule,
                sent or f"request of episode {episode_id} attempt {attempt}",
                f"no state ({episode_id},{attempt},{step}) x{count} in {timeout} s "
                f"(steps seen: {seen[:12]})",
            ) from None
        return match()[-1]

    def wait_result(self, episode_id, attempt=0, index=0, timeout=30.0, rule="P8", sent=""):
        try:
            self.wait(
                lambda: len(self.results_of(episode_id, attempt)) > index,
                timeout=timeout,
                what="result",
            )
        except AssertionError:
            raise Violation(
                rule,
                sent or f"episode {episode_id} attempt {attempt}",
                f"no result #{index + 1} in {timeout} s",
            ) from None
        return self.results_of(episode_id, attempt)[index]

    def play(self, episode_ids, policy, timeout=60.0, attempt=0, answered=(), rule="P8", sent=""):
        """Answer every state of these episodes (any order: a batched plant runs several at
        once) until all their results have arrived; returns {episode_id: [obs...]}.
        `answered`: (episode_id, attempt, step) keys the caller has answered already; a missing
        result is a violation of `rule` (P8 unless the request itself was what was checked)."""
        answered, observations = set(answered), {e: [] for e in episode_ids}
        deadline = time.monotonic() + timeout
        while not all(self.results_of(e, attempt) for e in episode_ids):
            if time.monotonic() > deadline:
                missing = [e for e in episode_ids if not self.results_of(e, attempt)]
                raise Violation(
                    rule,
                    f"{sent + ', then ' if sent else ''}answered every state of {episode_ids}",
                    f"no result of {missing}",
                )
            with self.probe.lock:
                rows = [r for r in self.rows(attempt=attempt) if r.episode_id in observations]
            for r in rows:
                key = (r.episode_id, r.attempt, r.step)
                if key not in answered:
                    answered.add(key)
                    observations[r.episode_id].append(r.obs)
                    self.act(r.episode_id, r.step, policy(r.obs), attempt=r.attempt)
            time.sleep(0.002)
        return observations


def _diagnostics_hub(probe) -> list:
    """The clients of a probe: one /diagnostics subscription feeds them all."""
    hub = getattr(probe, "conformance_clients", None)
    if hub is None:
        hub = probe.conformance_clients = []

        def on_diagnostics(msg):
            for client in list(hub):
                client._on_diagnostics(msg)

        probe.node.create_subscription(
            DiagnosticArray, c.TOPIC_DIAGNOSTICS, on_diagnostics, c.DIAGNOSTICS_QOS
        )
    return hub


def run_concurrently(jobs: dict) -> dict:
    """Run {name: callable} in one thread each; {name: the exception it raised, or None}."""
    outcome = {}

    def run(name, job):
        try:
            job()
            outcome[name] = None
        except BaseException as exc:  # noqa: BLE001  (reported per job)
            outcome[name] = exc

    threads = [threading.Thread(target=run, args=item, daemon=True) for item in jobs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcome


def decode_info(msg) -> c.PlantInfo:
    try:
        info = c.decode_plant_info(msg)
    except c.ContractError as exc:
        raise Violation("P1", "(listening on plant/info)", f"{msg.data[:300]} -> {exc}") from None
    expect(
        info.contract_version == c.CONTRACT_VERSION,
        "P1",
        "(listening on plant/info)",
        f"contract_version {info.contract_version!r}; this suite checks {c.CONTRACT_VERSION}",
    )
    expect(
        info.timing != "realtime" or (info.control_period_s or 0) > 0,
        "P1",
        "(listening on plant/info)",
        "a realtime plant without control_period_s",
    )
    return info


def as_int(level) -> int:
    """A DiagnosticStatus level (a one-byte bytes in rclpy) as an int."""
    return int.from_bytes(level, "little") if isinstance(level, bytes) else int(level)


def push(obs):
    """Always action 0: ends a CartPole episode in ~10 steps (a rig hits its track limit)."""
    return 0


def table(cls, rows, cols, data, strides=None, offset=0, dims=2):
    msg = cls()
    strides = strides or (rows * cols, cols)
    msg.layout.dim = [
        MultiArrayDimension(label="rows", size=rows, stride=strides[0]),
        MultiArrayDimension(label="episode_id,attempt,step,action", size=cols, stride=strides[1]),
    ][:dims]
    msg.layout.data_offset = offset
    msg.data = data
    return msg


def expect_running(client, sent):
    """P20 (a policy: Q15): the node is still in the graph and still reports on /diagnostics."""
    time.sleep(0.3)
    expect(
        not client.stopped(),
        client.RUNNING_RULE,
        sent,
        f"no node left in namespace {client.ns or '/'}: the {client.WHAT} stopped",
    )
    client.wait_report(rule=client.RUNNING_RULE, sent=sent)  # a stopped node reports nothing


def alive(client, episode_id, rule, sent):
    """P20: after bad input the plant still runs a request (and answers its step 0)."""
    client.request(episode_id)
    client.wait_state(episode_id, 0, rule=rule, sent=f"{sent}, then a valid request")
    try:
        client.play([episode_id], push, timeout=30)
    except Violation as exc:
        raise Violation(rule, f"{sent}, then a valid request", str(exc)) from None


def expect_latched(client, topic: str, rule: str):
    """`rule`: a subscriber that joins after the announcement on `topic` still gets it."""
    late = []
    client.probe.node.create_subscription(String, client.topic(topic), late.append, c.LATCHED_QOS)
    try:
        client.wait(lambda: late, timeout=5, what=f"{topic} for a late subscriber")
    except AssertionError:
        raise Violation(
            rule,
            f"a second {topic} subscription (LATCHED_QOS) after the first announcement",
            "nothing within 5 s: the announcement is not latched (transient local)",
        ) from None


def expect_graph(client, rule: str, published, subscribed):
    """`rule` in the graph: exactly one publisher on each (topic, type, latched) of `published`,
    of that type, reliable (and transient local if latched); the node's subscriptions on each
    of `subscribed` of that type (and transient local if latched)."""
    node = client.probe.node
    for topic, kind, latched in published:
        resolved = node.resolve_topic_name(client.topic(topic))
        where = f"(graph query on {resolved})"
        pubs = node.get_publishers_info_by_topic(resolved)
        expect(len(pubs) == 1, rule, where, f"{len(pubs)} publishers")
        qos = pubs[0].qos_profile
        expect(pubs[0].topic_type == kind, rule, where, pubs[0].topic_type)
        expect(
            qos.reliability == ReliabilityPolicy.RELIABLE,
            rule,
            where,
            f"reliability {qos.reliability.name}",
        )
        expect(
            not latched or qos.durability == DurabilityPolicy.TRANSIENT_LOCAL,
            rule,
            where,
            f"durability {qos.durability.name}",
        )
    for topic, kind, latched in subscribed:
        resolved = node.resolve_topic_name(client.topic(topic))
        where = f"(graph query on {resolved})"
        subs = [
            s
            for s in node.get_subscriptions_info_by_topic(resolved)
            if s.node_name != node.get_name()
        ]
        kinds = {s.topic_type for s in subs}
        expect(kinds == {kind}, rule, where, f"subscriptions of {kinds}")
        durability = {s.qos_profile.durability.name for s in subs}
        expect(
            not latched or durability == {"TRANSIENT_LOCAL"},
            rule,
            where,
            f"subscriptions of durability {durability}",
        )


# -- the checks ----------------------------------------------------------------------------
def check_announcement(client):
    """P1 (a late subscriber still gets plant/info), P2 (QoS, types, one publisher), P19."""
    expect_latched(client, c.TOPIC_PLANT_INFO, "P1")
    expect_graph(
        client,
        "P2",
        published=(
            (c.TOPIC_PLANT_INFO, "std_msgs/msg/String", True),
            (c.TOPIC_STATE, "std_msgs/msg/Float64MultiArray", False),
            (c.TOPIC_EPISODE_RESULT, "std_msgs/msg/String", False),
        ),
        subscribed=(
            (c.TOPIC_ACTION, "std_msgs/msg/Int64MultiArray", False),
            (c.TOPIC_EPISODE_REQUEST, "std_msgs/msg/String", False),
        ),
    )
    check_diagnostics(client)


def check_diagnostics(client, wait: bool = True):
    """P19 (a policy: Q14): a status named after the node, at least every 2 s, integer counters,
    dropped.total = the sum of dropped.<reason>, level >= WARN once anything was dropped."""
    if wait:
        client.wait_report(timeout=5)
        client.wait_report(timeout=2.5)
    names = {
        (ns.rstrip("/") + "/" + n) for n, ns in client.probe.node.get_node_names_and_namespaces()
    }
    sent, rule = "(listening on /diagnostics)", client.DIAGNOSTICS_RULE
    with client.probe.lock:
        statuses = dict(client.status)
    expect(
        any(n in names for n in statuses),
        rule,
        sent,
        f"status names {sorted(statuses)}; none is a node's fully qualified name",
    )
    for status in statuses.values():
        values = {kv.key: kv.value for kv in status.values}
        expect(
            "dropped.total" in values, rule, sent, f"keys {sorted(values)[:10]}: no dropped.total"
        )
        try:
            counts = {k: int(v) for k, v in values.items() if k.startswith("dropped.")}
        except ValueError:
            raise Violation(
                rule, sent, f"a dropped.* value that is not an integer: {values}"
            ) from None
        total = counts.pop("dropped.total")
        expect(
            total == sum(counts.values()),
            rule,
            sent,
            f"dropped.total {total} but the reasons add up to {sum(counts.values())}",
        )
        level = as_int(status.level)
        expect(
            total == 0 or level >= as_int(DiagnosticStatus.WARN),
            rule,
            sent,
            f"{total} inputs dropped and level {level} (must be >= WARN)",
        )


EPISODE_TRIES = 3  # an abort for a late action is the suite's lateness, not the plant's fault


def check_episode(client, episode_id=11, seed=5):
    """P3 step 0, P4 tables, P5 lockstep, P7 no state after the end, P8 the result.

    A plant may abort an episode whose actions come late (P6); on a loaded machine the suite's
    own answers can be that late, so an `action_timeout` abort is run again under a new id, up
    to EPISODE_TRIES times: a plant that aborts every time still fails P8."""
    for k in range(EPISODE_TRIES):
        try_id = episode_id + 100 * k
        req, first, res = _one_episode(client, try_id, seed)
        if not (res.status == "aborted" and res.reason == "action_timeout"):
            break
    _check_episode_result(client, try_id, req, first, res)


def _one_episode(client, episode_id, seed):
    """Request one episode, check its opening (P3, P5), answer push to every state and return
    (request, first state, result)."""
    req = client.request(episode_id, seed=seed, role="validation", proposal_id=4)
    first = client.wait_state(episode_id, 0, sent=f"request {req}")
    opening = client.rows(episode_id)[0]
    expect(opening.step == 0, "P3", f"request {req}", f"a state of step {opening.step} first")
    if not client.realtime:  # lockstep: nothing more until step 0 is answered
        time.sleep(0.3)
        ahead = sorted({r.step for r in client.rows(episode_id)} - {0})
        expect(
            not ahead,
            "P5",
            f"request {req}, then no action for 0.3 s",
            f"states of steps {ahead[:5]} before step 0 was answered",
        )
    client.play([episode_id], push)
    return req, first, client.wait_result(episode_id)


def _check_episode_result(client, episode_id, req, first, res):
    """P7 and P8 (and P3's initial_obs, P5's order) of one episode's states and result."""
    time.sleep(0.3)  # anything published after the result would show up by now
    rows = client.rows(episode_id)
    steps = [r.step for r in rows]
    sent = f"request {req}, then action 0 for every state"
    expect(
        (res.episode_id, res.attempt, res.proposal_id, res.role, res.seed)
        == (req.episode_id, req.attempt, req.proposal_id, req.role, req.seed),
        "P8",
        sent,
        f"a result with ids ({res.episode_id},{res.attempt},{res.proposal_id},{res.role},"
        f"{res.seed})",
    )
    expect(len(client.results_of(episode_id)) == 1, "P8", sent, "more than one result")
    expect(res.status == "completed", "P8", sent, f"status {res.status!r} ({res.reason})")
    expect(
        res.terminated or res.truncated,
        "P8",
        sent,
        "a completed result neither terminated nor truncated",
    )
    published = sorted(set(steps))
    expect(
        published[-1] < res.steps,
        "P7",
        sent,
        f"a state of step {published[-1]} after the episode ended with steps={res.steps}",
    )
    expect(
        published == list(range(res.steps)),
        "P8",
        sent,
        f"steps={res.steps} but states of steps {published[:5]}..{published[-3:]} were published",
    )
    if not client.realtime:  # each step once, in order (a re-send repeats the same row)
        expect(steps == sorted(steps), "P5", sent, f"steps out of order: {steps[:20]}")
    expect(np.isfinite(res.episode_return), "P8", sent, f"return {res.episode_return}")
    bounds = client.info.return_bounds
    expect(
        bounds is None or bounds[0] <= res.episode_return <= bounds[1],
        "P8",
        sent,
        f"return {res.episode_return} outside the announced return_bounds {bounds}",
    )
    expect(
        res.seeded == client.info.seedable,
        "P8",
        sent,
        f"seeded={res.seeded} from a plant announcing seedable={client.info.seedable}",
    )
    if res.initial_obs is not None:
        expect(
            np.allclose(res.initial_obs, first.obs),
            "P3",
            sent,
            f"initial_obs {res.initial_obs} but step 0 was {list(first.obs)}",
        )
    expect(
        0 <= res.deadline_misses <= res.steps,
        "P8",
        sent,
        f"deadline_misses {res.deadline_misses} of {res.steps} steps",
    )
    if not client.realtime:
        check_lockstep_waits(client, episode_id + 1)


def check_lockstep_waits(client, episode_id):
    """P5: a lockstep plant publishes nothing new while its state is unanswered."""
    client.request(episode_id)
    client.wait_state(episode_id, 0)
    time.sleep(min(0.5, ACTION_TIMEOUT_S / 4))
    ahead = [r.step for r in client.rows(episode_id) if r.step > 0]
    expect(not ahead, "P5", "a request, then no action", f"states of steps {ahead[:5]}")
    client.play([episode_id], push)


def check_realtime_period(client, episode_id=71):
    """P6: a realtime plant steps every control period with no action at all."""
    if not client.realtime:
        return  # a lockstep plant waits for every action (P5)
    stamps = {}

    def timed(msg):
        for row in c.decode_states(msg, client.info.obs_dim):
            if row.episode_id == episode_id:
                stamps.setdefault(row.step, time.monotonic())

    client.probe.node.create_subscription(
        Float64MultiArray, client.topic(c.TOPIC_STATE), timed, c.STEP_QOS
    )
    time.sleep(0.5)  # let the extra subscription match
    client.request(episode_id)
    client.wait_state(episode_id, 0)
    client.act(episode_id, 0, 1)  # one answer, then silence
    sent = "a request, one action for step 0, then nothing"
    res = client.wait_result(episode_id, timeout=10 * ACTION_TIMEOUT_S, rule="P6", sent=sent)
    steps = sorted(stamps)
    expect(len(steps) >= 3 and res.steps >= 2, "P6", sent, f"states of steps {steps}")
    expect(res.deadline_misses >= 1, "P6", sent, f"deadline_misses={res.deadline_misses}")
    wall_period = client.info.control_period_s / float(client.info.details.get("time_scale", 1.0))
    interval = (stamps[steps[-1]] - stamps[steps[0]]) / (steps[-1] - steps[0])
    expect(
        0.7 * wall_period < interval < 2.0 * wall_period,
        "P6",
        sent,
        f"a state every {interval:.4f} s; control_period_s gives {wall_period:.4f} s",
    )


def check_seeds(client, episode_id=21, seed=9):
    """P9: same seed, same actions -> same episode; the top of the seed range is accepted."""
    top = c.SEED_LIMIT - 1
    client.request(episode_id + 2, seed=top)
    client.wait_state(episode_id + 2, 0, rule="P9", sent=f"a request with seed {top} (2^32 - 1)")
    client.play([episode_id + 2], push)
    if not client.info.seedable:
        return
    for e in (episode_id, episode_id + 1):
        client.request(e, seed=seed)
    obs = client.play([episode_id, episode_id + 1], push)
    first, second = client.wait_result(episode_id), client.wait_result(episode_id + 1)
    sent = f"episodes {episode_id} and {episode_id + 1}, both seed {seed}, action 0 throughout"
    expect(
        (first.episode_return, first.steps) == (second.episode_return, second.steps)
        and len(obs[episode_id]) == len(obs[episode_id + 1])
        and np.array_equal(np.array(obs[episode_id]), np.array(obs[episode_id + 1])),
        "P9",
        sent,
        f"returns {first.episode_return} / {second.episode_return}, first observations "
        f"{[list(o[0]) if o else None for o in (obs[episode_id], obs[episode_id + 1])]}",
    )


def check_actions(client, episode_id=31):
    """P10: only the action answering the awaited state is applied; the others are counted
    as mismatched_action, stale_action or bad_action.  The wrong actions are sent well
    within the plant's action timeout; the counters are read at the end."""
    client.wait_report()
    client.request(episode_id)
    client.wait_state(episode_id, 0)
    before = client.drops()
    client.act(episode_id, 10**6, 0)  # a step not published
    client.act(episode_id + 1000, 0, 0)  # an episode that is not running
    client.act(episode_id, 0, client.info.n_actions + 5)  # not an action
    sent = (
        f"actions ({episode_id},0,{10**6},0), ({episode_id + 1000},0,0,0) and "
        f"({episode_id},0,0,{client.info.n_actions + 5}) for the awaited state "
        f"({episode_id},0,0)"
    )
    wanted = {"mismatched_action": 2, "bad_action": 1, "stale_action": 1}
    if not client.realtime:  # a realtime plant steps on regardless: the drops are the check
        time.sleep(0.1)
        ahead = [r.step for r in client.rows(episode_id) if r.step > 0]
        expect(not ahead, "P10", sent, f"the plant stepped on to step {ahead[:1]}")
        client.act(episode_id, 0, 1)  # the answer
        client.wait_state(episode_id, 1, rule="P10", sent=f"{sent}, then the answer")
        # The answer to step 0 again (stale now), then the answer to step 1: one writer's
        # messages arrive in order, so once step 2 is out both have been taken or dropped.
        client.act(episode_id, 0, 1)
        client.act(episode_id, 1, 0)
        sent += ", the answer, the answer again, and the answer to step 1"
        client.wait_state(episode_id, 2, rule="P10", sent=sent)
        # The stale answer is counted as soon as it is dropped (a plant that applied it as the
        # answer to step 1 never counts it), so this does not depend on how late step 3 is.
        counted = {"mismatched_action": 2, "bad_action": 1, "stale_action": 1}
        client.expect_drops(before, counted, "P10", sent)
        ahead = [r.step for r in client.rows(episode_id) if r.step > 2]
        expect(not ahead, "P10", sent, f"the plant stepped on to step {ahead[:1]}")
        wanted["stale_action"] += 1
        done = {(episode_id, 0, 0), (episode_id, 0, 1)}
    else:
        done = ()
    client.play([episode_id], push, answered=done)
    client.act(episode_id, 0, 0)  # an action of the finished episode
    sent += f", then an action of the finished episode {episode_id}"
    client.expect_drops(before, wanted, "P10", sent)
    check_diagnostics(client, wait=False)


def check_malformed_actions(client, episode_id=81):
    """P11: malformed action messages are dropped whole, by reason; P20: the plant goes on."""
    client.request(episode_id)
    client.wait_state(episode_id, 0)
    before = client.drops()
    I = Int64MultiArray  # noqa: E741
    good = [episode_id, 0, 0, 0]
    n = client.info.batch_size + 1  # one row more than the plant runs at once
    oversized = good + sum(([episode_id + 5000 + i, 0, 0, 0] for i in range(1, n)), [])
    for msg in (
        table(I, 1, 4, good, dims=1),  # one dimension
        table(I, 1, 4, good, offset=1),  # data_offset 1
        table(I, 1, 4, good, strides=(4, 1)),  # wrong strides
        table(I, 1, 3, good[:3]),  # 3 fields
        table(I, 0, 4, []),  # no rows
        table(I, 2, 4, good),  # 8 values announced, 4 sent
        table(I, 1, 4, [-episode_id, 0, 0, 0]),  # negative id
        table(I, n, 4, oversized),  # more rows than batch_size, the first one the answer
    ):
        client.actions.publish(msg)
    sent = (
        "8 action messages, each with the answer to the awaited state: 1 dim, data_offset 1, "
        f"strides (4, 1), 3 fields, 0 rows, 2x4 with 4 values, a negative episode_id, {n} "
        f"rows (batch_size {client.info.batch_size})"
    )
    if not client.realtime:
        time.sleep(0.15)
        ahead = [r.step for r in client.rows(episode_id) if r.step > 0]
        expect(not ahead, "P11", sent, f"one was applied (a state of step {ahead[:1]})")
    expect_running(client, sent)
    client.expect_drops(before, {"bad_layout": 3, "wrong_size": 4, "bad_field": 1}, "P11", sent)
    client.play([episode_id], push)
    alive(client, episode_id + 1, "P20", "malformed action messages")


def check_unanswered(client, episode_id=41, seed=2):
    """P12: an unanswered state is re-sent (lockstep), then the episode is aborted; P8 the
    aborted result; P16 the next attempt runs as a new episode."""
    client.request(episode_id, seed=seed)
    client.wait_state(episode_id, 0)
    sent = f"request of episode {episode_id}, then no action at all"
    if not client.realtime:
        again = client.wait_state(
            episode_id, 0, count=2, timeout=ACTION_TIMEOUT_S + 1, rule="P12", sent=sent
        )
        expect(
            np.array_equal(again.obs, client.rows(episode_id)[0].obs),
            "P12",
            sent,
            "a re-sent state with other values than the first",
        )
    res = client.wait_result(episode_id, timeout=10 * ACTION_TIMEOUT_S, rule="P12", sent=sent)
    expect(
        res.status == "aborted" and res.reason,
        "P12",
        sent,
        f"status {res.status!r}, reason {res.reason!r}",
    )
    expect(
        not res.terminated and not res.truncated,
        "P8",
        sent,
        f"an aborted result with terminated={res.terminated} truncated={res.truncated}",
    )
    last = max(r.step for r in client.rows(episode_id))
    expect(
        res.steps == last,
        "P8",
        sent,
        f"aborted with steps={res.steps}; the last state was step {last}",
    )
    client.request(episode_id, seed=seed, attempt=1)  # the sampler's re-run
    sent = f"episode {episode_id} again under attempt 1"
    client.wait_state(episode_id, 0, attempt=1, rule="P16", sent=sent)
    client.play([episode_id], push, attempt=1)
    res1 = client.wait_result(episode_id, attempt=1, rule="P16", sent=sent)
    expect(res1.status == "completed", "P16", sent, f"status {res1.status!r}")


def check_queue(client, episode_id=51):
    """P13 arrival order, P14 duplicates never run twice, P15 cached results."""
    ids = [episode_id + i for i in range(client.info.batch_size + 2)]
    for e in ids:
        client.request(e, seed=e)
    client.request(ids[0], seed=ids[0])  # a duplicate of a running request
    client.request(ids[-1], seed=ids[-1])  # ... and of a queued one
    client.play(ids, push)
    time.sleep(0.3)
    sent = f"requests {ids}, then {ids[0]} and {ids[-1]} again before they finished"
    first_message = {}
    for i, r in client.state_rows():
        if r.episode_id in ids:
            first_message.setdefault(r.episode_id, i)
    unseen = [e for e in ids if e not in first_message]
    expect(not unseen, "P13", sent, f"results but no state of episode(s) {unseen}")
    order = sorted(ids, key=lambda e: first_message[e])
    expect(
        [first_message[e] for e in ids] == sorted(first_message[e] for e in ids),
        "P13",
        sent,
        f"episodes started in the order {order}",
    )
    for e in ids:
        steps = [r.step for r in client.rows(e)]
        restarted = any(b < a for a, b in zip(steps, steps[1:]))
        n_results = len(client.results_of(e))
        expect(
            not restarted and n_results == 1,
            "P14",
            sent,
            f"episode {e} ran again ({n_results} results, steps {steps[:30]})",
        )
    first = client.wait_result(ids[0])
    states_before = len(client.rows(ids[0]))
    client.request(ids[0], seed=ids[0])  # the sampler missed the result
    sent = f"request {ids[0]} again after its result"
    again = client.wait_result(ids[0], index=1, timeout=5, rule="P15", sent=sent)
    expect(again == first, "P15", sent, f"a result {again} (first was {first})")
    time.sleep(0.3)
    expect(
        len(client.rows(ids[0])) == states_before,
        "P15",
        sent,
        "new states of the finished episode: it ran again",
    )


def malformed_requests(base: dict) -> list[tuple[str, str]]:
    """(drop reason, request text) of the malformed requests both suites send (P17, Q4):
    `base` is a valid request, each entry breaks one field of it."""
    theta = base["theta"]
    return [
        ("malformed_json", "{not json"),
        ("malformed_json", "[1, 2]"),
        ("non_finite", json.dumps({**base, "theta": [float("nan")] * len(theta)})),
        ("bad_field", json.dumps({**base, "episode_id": -4})),
        ("bad_field", json.dumps({**base, "episode_id": 0})),
        ("bad_field", json.dumps({**base, "episode_id": 2**53})),
        ("bad_field", json.dumps({**base, "attempt": -1})),
        ("bad_field", json.dumps({**base, "role": "boss"})),
        ("bad_field", json.dumps({**base, "seed": 2**32})),
        ("bad_field", json.dumps({**base, "seed": 1.5})),
        ("bad_field", json.dumps({**base, "theta": "0"})),
        ("bad_field", json.dumps({k: v for k, v in base.items() if k != "proposal_id"})),
    ]


def check_bad_requests(client, episode_id=61):
    """P17: a valid request of every role runs, each malformed request is dropped under its
    reason and starts no episode; P19 the plant counts them as dropped requests and reports
    the last one's reason."""
    roles = [role for role in c.ROLES if role != "proposal"]  # (proposal: every other check)
    ids = [episode_id + 2 + i for i in range(len(roles))]
    for e, role in zip(ids, roles):
        client.request(e, seed=e, role=role)
    sent = f"valid requests of the roles {roles} (episodes {ids})"
    client.play(ids, push, timeout=20, rule="P17", sent=sent)
    for e, role in zip(ids, roles):
        res = client.wait_result(e, timeout=10, rule="P17", sent=sent)
        expect(res.status == "completed", "P17", sent, f"episode {e} ({role}): {res.status}")
    client.wait_report()
    before = client.drops()
    requests_before = int(client.reported("requests_dropped") or 0)
    base = dict(
        episode_id=episode_id, attempt=0, proposal_id=1, role="proposal", seed=3, theta=[0.0]
    )
    bad = malformed_requests(base)
    for _, text in bad:
        client.request_json(text)
    wanted = Counter(reason for reason, _ in bad)
    sent = f"{len(bad)} malformed requests ({dict(wanted)}) for episode {episode_id}"
    client.expect_drops(before, dict(wanted), "P17", sent)
    time.sleep(0.3)
    started = [r for r in client.rows(episode_id)]
    expect(not started, "P17", sent, f"a state of episode {episode_id}: a bad request started it")
    client.wait_report()
    counted = int(client.reported("requests_dropped") or 0) - requests_before
    last = client.reported("last_request_drop") or ""
    expect(
        counted >= len(bad) and last.split(":")[0] in wanted,
        "P19",
        sent,
        f"requests_dropped +{counted}, last_request_drop {last!r} on /diagnostics",
    )
    alive(client, episode_id + 1, "P20", "malformed requests")


@contextmanager
def second_request_publisher(client):
    """A second publisher on the node's mh/episode_request while the block runs (a request
    conflict, P18 / Q5); yields the topic.  Both ends wait until the node can see it."""
    node = client.probe.node
    topic = node.resolve_topic_name(client.topic(c.TOPIC_EPISODE_REQUEST))
    second = node.create_publisher(String, client.topic(c.TOPIC_EPISODE_REQUEST), c.CONTROL_QOS)
    client.probe.wait_for(lambda: node.count_publishers(topic) >= 2, 10, what="2 publishers")
    time.sleep(0.5)  # the node's view of the graph catches up
    try:
        yield topic
    finally:
        node.destroy_publisher(second)
        client.probe.wait_for(lambda: node.count_publishers(topic) == 1, 10, what="1 publisher")
        time.sleep(1.0)


def check_request_conflict(client, episode_id=91):
    """P18: while two nodes publish on mh/episode_request, every request is ignored."""
    client.wait_report()
    with second_request_publisher(client) as topic:
        before = client.drops()
        client.request(episode_id)
        sent = f"a request of episode {episode_id} while two publishers exist on {topic}"
        client.expect_drops(before, {"request_conflict": 1}, "P18", sent)
        time.sleep(0.3)
        started = client.rows(episode_id)
        expect(not started, "P18", sent, f"a state of episode {episode_id}: the request was taken")
    alive(
        client,
        episode_id,
        "P18",
        f"{sent}; then the second publisher left and the request came again",
    )


# What each check verifies; test_plant_conformance runs them all, a broken plant only those of
# its rule.
CHECKS = {
    check_announcement: ("P1", "P2", "P19"),
    check_episode: ("P3", "P4", "P5", "P7", "P8"),
    check_realtime_period: ("P6",),
    check_seeds: ("P9",),
    check_actions: ("P10", "P19"),
    check_malformed_actions: ("P11", "P20"),
    check_unanswered: ("P12", "P8", "P16"),
    check_queue: ("P13", "P14", "P15"),
    check_bad_requests: ("P17", "P19", "P20"),
    check_request_conflict: ("P18",),
}
