"""The plant side of the topic contract, implemented once: the base node every plant subclasses
(gym_bridge, cartpole_rig, examples/plant_template.py, yours).

    sub  mh/episode_request  (CONTROL_QOS)   queued first in, first out (P13-P18)
    sub  policy/action       (STEP_QOS)      serialized bytes, decoded and checked (P10, P11)
    pub  plant/info          (LATCHED_QOS)   what the plant is, once (P1)
    pub  plant/state         (STEP_QOS)      [episode_id, attempt, step, obs...] per row (P3, P4)
    pub  mh/episode_result   (CONTROL_QOS)   one per episode, built from its request (P8, P15)
    pub  /diagnostics        1 Hz            drop counters, requests dropped, steps (P19)

`PlantNode` holds what every plant does whatever paces it: the request book (arrival order, a
duplicate ignored, a finished episode's cached result sent again), the request intake (P17,
P18), the action codec and the action rule (`action_problem`, P10), the result built from the
request (P8) and the counters.  A subclass announces itself with `open_plant(info)` once its
parameters are read, and implements `requests_waiting()` (a request was queued) and
`take_actions(table)` (a decoded action table of at most batch_size rows).

`LockstepPlant` is the pacing of a plant that waits for the answer to every state (a simulator,
or hardware stepped by hand): up to batch_size episodes of an episode batch (the interface of
snn_mh_core.episode_runner's batches: begin(slot, seed), step(slots, actions), outcome(slot))
run in lockstep, one state message per round, an unanswered state re-sent every
action_timeout_s and the episode aborted after max_state_resends (P5, P12).  gym_bridge runs
Gymnasium batches on it; the template runs one `reset(seed)` / `step(action)` hardware object
through `HardwareBatch`.  A realtime plant (cartpole_rig) keeps its own clock on `PlantNode`.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from snn_mh_contract import contract as c
from snn_mh_contract.node_support import DropCounters, RequestIntake
from snn_mh_core.episode_runner import EpisodeOutcome
from snn_mh_core.params import in_range, param, validate

RESULT_CACHE_SIZE = 512  # the contract asks for at least 256 (P15)


def action_problem(
    running: bool,
    finished: bool,
    step: int,
    awaited: int,
    published: bool,
    answered: bool,
    action: int,
    n_actions: int,
) -> str:
    """The drop reason of one action row (P10), or "" if it answers the awaited state.

    running / finished: whether its (episode_id, attempt) runs on the plant / has finished
    there; awaited: the step whose action the episode waits for; published: that step's state
    is out; answered: that state already has its action (e.g. this is the answer to a re-sent
    state)."""
    if not running:
        return "stale_action" if finished else "mismatched_action"
    if step > awaited or (step == awaited and not published):
        return "mismatched_action"  # answers a state the plant has not published
    if step < awaited or answered:
        return "stale_action"  # its state is past, or has its action already
    if not 0 <= action < n_actions:
        return "bad_action"
    return ""


class EpisodeBook:
    """Requests in arrival order, and the results of finished episodes (P13-P16)."""

    def __init__(self, counters: DropCounters, result_pub, cache_size: int = RESULT_CACHE_SIZE):
        self.counters, self.result_pub, self.cache_size = counters, result_pub, cache_size
        self.queue: deque[c.EpisodeRequest] = deque()
        self.finished: OrderedDict[tuple, String] = OrderedDict()  # (episode_id, attempt) -> msg

    def offer(self, req: c.EpisodeRequest, is_running) -> bool:
        """A valid request; True if it was queued as a new episode.  A finished episode's
        result goes out again (the sampler missed it); a duplicate of a queued or running one
        is ignored.  is_running((episode_id, attempt)) tells whether the plant runs it now."""
        key = (req.episode_id, req.attempt)
        if key in self.finished:
            self.result_pub.publish(self.finished[key])
            self.counters.count("published.mh/episode_result")
            self.counters.count("results_resent")
            return False
        if is_running(key) or any((q.episode_id, q.attempt) == key for q in self.queue):
            self.counters.count("duplicate_requests")
            return False
        self.queue.append(req)
        return True

    def next_request(self) -> c.EpisodeRequest | None:
        return self.queue.popleft() if self.queue else None

    def publish_result(self, result: c.EpisodeResult) -> None:
        msg = c.encode_result(result)
        self.result_pub.publish(msg)
        self.counters.count("published.mh/episode_result")
        self.counters.count(f"episodes_{result.status}")
        self.finished[(result.episode_id, result.attempt)] = msg
        if len(self.finished) > self.cache_size:
            self.finished.popitem(last=False)

    def is_finished(self, key) -> bool:
        return key in self.finished


class PlantNode(Node):
    """The contract's plant side for a subclass that runs the episodes (see the module)."""

    info: c.PlantInfo

    def open_plant(self, info: c.PlantInfo, hardware_id: str = "") -> None:
        """Announce the plant and start taking requests and actions."""
        self.info = info
        self.counters = DropCounters(self, hardware_id=hardware_id or info.plant)
        self.info_pub = self.create_publisher(String, c.TOPIC_PLANT_INFO, c.LATCHED_QOS)
        # the step topics travel as serialized bytes (snn_mh_contract.cdr): no message objects
        self.state_pub = self.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        self.result_pub = self.create_publisher(String, c.TOPIC_EPISODE_RESULT, c.CONTROL_QOS)
        self.book = EpisodeBook(self.counters, self.result_pub)
        self.intake = RequestIntake(self, self.counters)
        self.create_subscription(String, c.TOPIC_EPISODE_REQUEST, self.on_request, c.CONTROL_QOS)
        self.create_subscription(
            Int64MultiArray, c.TOPIC_ACTION, self.on_action, c.STEP_QOS, raw=True
        )
        self.info_pub.publish(c.encode_plant_info(info))

    # -- what a subclass implements ----------------------------------------------------------
    def is_running(self, key: tuple) -> bool:
        """Whether (episode_id, attempt) runs now."""
        raise NotImplementedError

    def requests_waiting(self) -> None:
        """A new request was queued (self.book.queue)."""

    def take_actions(self, table: np.ndarray) -> None:
        """An action table (R, 4) [episode_id, attempt, step, action], R <= batch_size."""
        raise NotImplementedError

    # -- the contract -------------------------------------------------------------------------
    def on_request(self, msg: String) -> None:
        req = self.intake.take(msg)
        if req is not None and self.book.offer(req, self.is_running):
            self.requests_waiting()

    def on_action(self, data: bytes) -> None:
        # more rows than batch_size are wrong_size, checked before the ids (the table's order)
        table = self.counters.decode(c.decode_action_table, data, "action", self.info.batch_size)
        if table is not None:
            self.take_actions(table)

    def publish_states(self, ids: np.ndarray, obs: np.ndarray) -> None:
        """One state message: ids (R, 3) [episode_id, attempt, step], obs (R, obs_dim)."""
        self.state_pub.publish(c.encode_state_table(ids, obs))
        self.counters.count("published.plant/state")

    def finish(
        self,
        req: c.EpisodeRequest,
        outcome: EpisodeOutcome,
        reason: str = "",
        initial_obs: list | None = None,
        deadline_misses: int = 0,
    ) -> None:
        """Publish the result of `req` (and keep it for a repeated request)."""
        self.book.publish_result(self.result_of(req, outcome, reason, initial_obs, deadline_misses))

    def result_of(
        self, req, outcome, reason="", initial_obs=None, deadline_misses=0
    ) -> c.EpisodeResult:
        """The result of `req`: completed with the outcome's return and steps, or, with a
        `reason`, aborted (partial return, the steps applied, neither terminated nor
        truncated)."""
        aborted = bool(reason)
        return c.EpisodeResult(
            episode_id=req.episode_id,
            attempt=req.attempt,
            proposal_id=req.proposal_id,
            role=req.role,
            seed=req.seed,
            episode_return=float(outcome.episode_return),
            steps=int(outcome.steps),
            status="aborted" if aborted else "completed",
            terminated=False if aborted else bool(outcome.terminated),
            truncated=False if aborted else bool(outcome.truncated),
            seeded=self.info.seedable,
            plant=self.info.plant,
            reason=reason,
            deadline_misses=deadline_misses,
            initial_obs=initial_obs,
        )

    def close(self) -> None:
        if hasattr(self, "counters"):
            self.counters.publish_final()  # final counters, for recorders and monitors


@dataclass(frozen=True)
class LockstepSettings:
    """How a lockstep plant treats a policy that does not answer (P12)."""

    action_timeout_s: float = param(
        1.0,
        "seconds to wait for the action answering a state before re-sending it",
        in_range(0.0, 600.0, lo_open=True),
    )
    max_state_resends: int = param(
        3, "re-sends of an unanswered state before the episode is aborted", in_range(0, 1000)
    )

    def __post_init__(self):
        validate(self)


class LockstepPlant(PlantNode):
    """Episodes of an episode batch in lockstep (see the module).

    Each round: once no published state awaits its action, queued requests start in the free
    slots (reset with their seed) and the latest state of every running episode goes out in
    one message; the actions that answer exactly those (episode, attempt, step) are applied,
    in one batch step; an episode that ends frees its slot for the next round, so short
    episodes never hold up long ones.  The slots are arrays, so the common action message --
    the answer to every row of the last state message, in order -- is checked and applied with
    a few numpy operations; any other goes row by row through action_problem(), which accepts
    the same rows."""

    def open_lockstep(self, envs, info: c.PlantInfo, settings: LockstepSettings, hardware_id=""):
        self.envs, self.settings = envs, settings
        n = info.batch_size
        self.requests: list[c.EpisodeRequest | None] = [None] * n  # the episode a slot runs
        self.initial_obs: list[list | None] = [None] * n
        self.ids = np.zeros((n, 3), dtype=np.int64)  # [episode_id, attempt, step] of its state
        self.obs = np.zeros((n, info.obs_dim))  # its latest observation
        self.awaiting = np.zeros(n, dtype=bool)  # its latest state awaits its action
        self.sent_at = np.zeros(n)  # when that state was (re-)sent
        self.resends = np.zeros(n, dtype=np.int64)
        self.sent = np.zeros(0, dtype=np.intp)  # slots of the last state message, in row order
        self.sent_ids = self.ids[self.sent]  # and their rows' ids
        self.running: np.ndarray | None = None  # slots with an episode (None: to recount)
        self.by_key: dict[tuple, int] = {}  # running (episode_id, attempt) -> slot
        self.open_plant(info, hardware_id)
        self.create_timer(min(0.1, settings.action_timeout_s / 4.0), self.on_watchdog)

    def is_running(self, key: tuple) -> bool:
        return key in self.by_key

    def requests_waiting(self) -> None:
        self.advance_round()

    def advance_round(self) -> None:
        """Once no published state awaits its action, start queued episodes in the free slots
        and publish every running episode's state in one message."""
        if self.awaiting.any():
            return
        if self.book.queue:
            for slot in range(self.info.batch_size):
                if self.requests[slot] is None:
                    req = self.requests[slot] = self.book.next_request()
                    obs = self.envs.begin(slot, req.seed)
                    self.obs[slot] = obs
                    self.initial_obs[slot] = [float(x) for x in obs]
                    self.ids[slot] = (req.episode_id, req.attempt, 0)
                    self.by_key[(req.episode_id, req.attempt)] = slot
                    self.running = None
                    if not self.book.queue:
                        break
        if self.running is None:
            self.running = np.flatnonzero(self.ids[:, 0] > 0)  # episode_id 0: a free slot
        self.send_states(self.running)

    def send_states(self, slots: np.ndarray, resend: bool = False) -> None:
        if not slots.size:
            return
        ids = self.ids[slots]
        self.publish_states(ids, self.obs[slots])
        self.awaiting[slots], self.sent_at[slots] = True, time.monotonic()
        self.resends[slots] = self.resends[slots] + 1 if resend else 0
        self.sent, self.sent_ids = slots, ids

    def take_actions(self, table: np.ndarray) -> None:
        slots = self.answers_to_last_states(table)
        if slots is not None:
            actions = table[:, 3]
            self.awaiting[slots] = False
        else:  # not simply the answer to the last state message: row by row
            answered: dict[int, None] = {}  # slots answered by the rows so far, in row order
            kept = [row for row in table.tolist() if self.accept(row, answered)]
            slots = np.array(list(answered), dtype=np.intp)
            actions = np.array([row[3] for row in kept], dtype=np.int64)
        if slots.size:  # every answered slot in one batch step
            obs, done = self.envs.step(slots, actions)
            self.counters.count("steps", int(slots.size))
            going = ~done
            self.ids[slots[going], 2] += 1
            self.obs[slots[going]] = obs[going]
            for slot in slots[done].tolist():
                self.end(slot)
        self.advance_round()

    def answers_to_last_states(self, table: np.ndarray) -> np.ndarray | None:
        """The slots of the last state message if `table` answers exactly its rows, in order,
        each still awaited, with valid actions (the common case, as array work); else None."""
        slots = self.sent
        if len(table) != slots.size or not self.awaiting[slots].all():
            return None
        actions = table[:, 3]
        if not (
            np.array_equal(table[:, :3], self.sent_ids)  # (a slot's ids change only once answered)
            and actions.min() >= 0
            and actions.max() < self.info.n_actions
        ):
            return None
        return slots

    def accept(self, row: list, answered: dict[int, None]) -> bool:
        """Whether the action row answers an awaited state (its slot then joins `answered`);
        False after counting why it is dropped."""
        reason = self.why_not(row, answered)
        episode, attempt, step, action = row
        if reason:
            slot = self.by_key.get((episode, attempt))
            where = "no such episode running" if slot is None else f"awaiting {self.ids[slot, 2]}"
            self.counters.drop(reason, f"action ({episode},{attempt},{step}) = {action}; {where}")
            return False
        slot = self.by_key[(episode, attempt)]
        self.awaiting[slot] = False
        answered[slot] = None  # a second row for the same slot is now stale
        return True

    def why_not(self, row: list, answered: dict[int, None]) -> str:
        """action_problem() of the row against its slot: a drop reason, or ""."""
        episode, attempt, step, action = row
        slot = self.by_key.get((episode, attempt))
        running = slot is not None
        answered_now = running and slot in answered
        return action_problem(
            running,
            self.book.is_finished((episode, attempt)),
            step,
            int(self.ids[slot, 2]) if running else 0,
            running and (bool(self.awaiting[slot]) or answered_now),
            answered_now,
            action,
            self.info.n_actions,
        )

    def end(self, slot: int, reason: str = "") -> None:
        """The slot's episode ended (or, with a reason, was aborted): its result goes out and
        the slot is free."""
        req = self.requests[slot]
        self.finish(req, self.envs.outcome(slot), reason, self.initial_obs[slot])
        del self.by_key[(req.episode_id, req.attempt)]
        self.requests[slot], self.awaiting[slot] = None, False
        self.ids[slot] = 0  # episode_id 0: a free slot (ids are >= 1)
        self.running = None

    def on_watchdog(self) -> None:
        now = time.monotonic()
        late = np.flatnonzero(
            self.awaiting & (now - self.sent_at >= self.settings.action_timeout_s)
        )
        if not late.size:
            return
        exhausted = self.resends[late] >= self.settings.max_state_resends
        for slot in late[exhausted].tolist():
            req = self.requests[slot]
            self.get_logger().warning(
                f"episode {req.episode_id} attempt {req.attempt}: no action for step "
                f"{self.ids[slot, 2]} after {self.resends[slot]} re-sends; aborting"
            )
            self.end(slot, reason="action_timeout")
        resend = late[~exhausted]
        if resend.size:
            self.send_states(resend, resend=True)
            self.counters.count("states_resent", int(resend.size))
        else:
            self.advance_round()

    def close(self) -> None:
        super().close()
        if hasattr(self, "envs"):
            self.envs.close()


class HardwareBatch:
    """One episode at a time on an object with `reset(seed) -> obs` and `step(action) -> (obs,
    reward, terminated)`, truncated after max_episode_steps: the episode-batch interface of
    LockstepPlant at batch size 1 (the plant template's hardware)."""

    def __init__(self, hardware, max_episode_steps: int | None):
        self.hw, self.max_episode_steps = hardware, max_episode_steps
        self.seed, self.episode_return, self.steps = 0, 0.0, 0
        self.terminated = self.truncated = False

    def begin(self, slot: int, seed: int) -> np.ndarray:
        self.seed, self.episode_return, self.steps = int(seed), 0.0, 0
        self.terminated = self.truncated = False
        return np.asarray(self.hw.reset(int(seed)), dtype=np.float64)

    def step(self, slots, actions) -> tuple[np.ndarray, np.ndarray]:
        obs, reward, terminated = self.hw.step(int(actions[0]))
        self.episode_return += float(reward)
        self.steps += 1
        self.terminated = bool(terminated)
        limit = self.max_episode_steps
        self.truncated = not self.terminated and limit is not None and self.steps >= limit
        done = self.terminated or self.truncated
        return np.asarray(obs, dtype=np.float64)[None], np.array([done])

    def outcome(self, slot: int) -> EpisodeOutcome:
        return EpisodeOutcome(
            self.seed, self.episode_return, self.steps, self.terminated, self.truncated
        )

    def close(self) -> None:
        pass
