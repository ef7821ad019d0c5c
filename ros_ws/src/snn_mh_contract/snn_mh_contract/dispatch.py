"""Which episode runs on which worker, under which attempt: a requester's bookkeeping, without ROS.

The episode client (snn_mh_contract.requester, used by the sampler and the evaluator) hands the
jobs to an EpisodeLedger and asks it, at each turn, which episodes to send where; every result
it takes is first judged by the ledger.  The
rules (docs/topics.md, "Worker namespaces" and "Id rules"):

* an episode is outstanding on one worker at a time; a worker gets at most its capacity, and
  the worker with the most room takes the next episode (ties: the larger namespace name, so
  the order is deterministic);
* moving an episode to another worker (its worker was lost, or stayed silent too long) or
  re-running it (aborted, or run while the graph was in conflict) bumps its attempt, so a late
  result of the old attempt is stale and nothing is ever counted twice;
* a result is used only if it names an outstanding episode, its attempt, proposal, role and
  seed, and comes from the worker the episode is assigned to;
* a worker that let an episode time out is *silent*: it gets no new episodes while another
  worker can take them, until any result from it shows it is answering again.  Each time
  its episodes time out the node logs one warning naming the worker and those episodes
  (`timeout_line`), and one line when it answers again.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import StrEnum

from snn_mh_core.trainer import EpisodeJob


class Verdict(StrEnum):
    """EpisodeLedger.judge()'s answer; a drop's value is the sampler's dropped.<reason> counter."""

    USE = "use"
    ABORTED = "aborted"  # re-run it under the next attempt: retry()
    UNKNOWN_EPISODE = "unknown_episode"
    DUPLICATE_RESULT = "duplicate_result"
    GRAPH_CONFLICT = "graph_conflict"
    MISMATCHED_RESULT = "mismatched_result"
    STALE_ATTEMPT = "stale_attempt"


DROP_REASONS = tuple(v.value for v in Verdict if v not in (Verdict.USE, Verdict.ABORTED))


@dataclass
class InFlight:
    job: EpisodeJob
    attempt: int = 0
    sent_at: float = 0.0
    tainted: bool = False  # ran while several plants or policies published: re-run it
    worker: str | None = None  # namespace it is assigned to; None = waiting for a worker
    aborts: int = 0  # times the plant reported it aborted
    timeouts: int = 0  # times it was outstanding for episode_timeout_s without a result


class EpisodeLedger:
    def __init__(self):
        self.queued: deque[EpisodeJob] = deque()  # issued by the chains (ChainSet), not sent yet
        self.in_flight: dict[int, InFlight] = {}  # episode_id -> its outstanding attempt
        self.completed: set[int] = set()
        self.silent: set[str] = set()  # workers that let an episode time out
        self.attempt_floor = 0  # first attempt of a new episode (raised by graph conflicts)

    @property
    def idle(self) -> bool:
        """Nothing queued or outstanding: time for the chains' next batch."""
        return not self.queued and not self.in_flight

    def queue(self, jobs) -> None:
        self.queued.extend(jobs)

    def on_worker(self, ns: str) -> list[int]:
        return [e for e, f in self.in_flight.items() if f.worker == ns]

    def assign(self, capacity: dict[str, int]) -> list[int]:
        """Fill the workers (namespace -> capacity, ready ones only): episodes that lost their
        worker first, then queued ones.  Returns the episode ids to send, in order."""
        answering = {ns: n for ns, n in capacity.items() if ns not in self.silent}
        capacity = answering or capacity  # only silent workers left: use them anyway
        load = dict.fromkeys(capacity, 0)
        for f in self.in_flight.values():
            if f.worker in load:
                load[f.worker] += 1
        unassigned = [e for e, f in self.in_flight.items() if f.worker is None]
        to_send = []
        while unassigned or self.queued:
            room = [(capacity[ns] - n, ns) for ns, n in load.items() if n < capacity[ns]]
            if not room:
                break
            ns = max(room)[1]
            if unassigned:
                episode_id = unassigned.pop(0)
            else:
                job = self.queued.popleft()
                episode_id = job.episode_id
                self.in_flight[episode_id] = InFlight(job, attempt=self.attempt_floor)
            self.in_flight[episode_id].worker = ns
            load[ns] += 1
            to_send.append(episode_id)
        return to_send

    def sent(self, episode_id: int, now: float) -> InFlight:
        """Note a request going out (again): its clock restarts and it is clean."""
        f = self.in_flight[episode_id]
        f.sent_at, f.tainted = now, False
        return f

    def release(self, episode_id: int, timed_out: bool = False) -> None:
        """Take the episode off its worker under the next attempt; assign() gives it to another.
        timed_out: its worker stayed silent, so it gets no new episodes until it answers."""
        f = self.in_flight[episode_id]
        if timed_out:
            self.silent.add(f.worker)
        f.attempt += 1
        f.worker = None

    def release_worker(self, ns: str) -> list[int]:
        """A lost worker: every episode it holds goes back for another worker."""
        moved = self.on_worker(ns)
        for episode_id in moved:
            self.release(episode_id)
        self.silent.discard(ns)
        return moved

    def heard_from(self, ns: str) -> bool:
        """Any message from a worker shows it answers: it is no longer silent.  True if it
        was silent."""
        was = ns in self.silent
        self.silent.discard(ns)
        return was

    def overdue_by_worker(self, now: float, timeout_s: float) -> dict[str, list[int]]:
        """overdue(), grouped by the worker each episode waits on (ids in order)."""
        out: dict[str, list[int]] = {}
        for episode_id in self.overdue(now, timeout_s):
            out.setdefault(self.in_flight[episode_id].worker, []).append(episode_id)
        return out

    def time_out(self, ns: str, episode_ids: list[int], move: bool) -> bool:
        """Episodes of worker `ns` got no result in time: it is silent now.  move: take them
        off it (release, for another worker); else they stay on it, to be sent again.  Returns
        True if the worker was not silent before (a new occurrence)."""
        newly = ns not in self.silent
        self.silent.add(ns)
        for episode_id in episode_ids:
            self.in_flight[episode_id].timeouts += 1
            if move:
                self.release(episode_id, timed_out=True)
        return newly

    def taint_worker(self, ns: str) -> None:
        """Its topics have several plants or policies: results of what runs there now are
        unusable."""
        for episode_id in self.on_worker(ns):
            self.in_flight[episode_id].tainted = True

    def raise_attempt_floor(self) -> None:
        """After a conflict, new episodes start at a higher attempt: a request or result that
        an intruder sent ahead of time for a future episode id is then stale."""
        self.attempt_floor = (
            max([self.attempt_floor, *(f.attempt for f in self.in_flight.values())]) + 1
        )

    def retry_tainted(self, ns: str) -> list[int]:
        """The conflict is over: re-run its tainted episodes under the next attempt (to re-send)."""
        again = [e for e in self.on_worker(ns) if self.in_flight[e].tainted]
        for episode_id in again:
            self.retry(episode_id)
        return again

    def wait_again(self, episode_ids: list[int], now: float) -> None:
        """Their worker is busy (its plant steps other episodes): their clocks restart, without
        a time-out or a new request."""
        for episode_id in episode_ids:
            self.in_flight[episode_id].sent_at = now

    def overdue(self, now: float, timeout_s: float) -> list[int]:
        return [
            e
            for e, f in self.in_flight.items()
            if f.worker is not None and now - f.sent_at > timeout_s
        ]

    def judge(self, res, from_ns: str, worker_in_conflict: bool = False) -> tuple[str, str]:
        """(verdict, why) for one decoded EpisodeResult from worker `from_ns`."""
        self.heard_from(from_ns)  # whatever it says, it is answering
        f = self.in_flight.get(res.episode_id)
        if f is None:
            reason = (
                Verdict.DUPLICATE_RESULT
                if res.episode_id in self.completed
                else Verdict.UNKNOWN_EPISODE
            )
            return reason, f"episode {res.episode_id} is not outstanding"
        job = f.job
        if f.tainted or worker_in_conflict:
            # it ran (or was re-sent) while the worker had several plants or policies: unusable,
            # and re-run under the next attempt once the conflict is over (retry_tainted)
            f.tainted = True
            return Verdict.GRAPH_CONFLICT, (
                f"episode {res.episode_id} ran while several plants or policies were "
                f"publishing; it will be re-run"
            )
        if (res.proposal_id, res.role, res.seed) != (job.proposal_id, job.role, job.seed):
            return Verdict.MISMATCHED_RESULT, (
                f"episode {res.episode_id}: got proposal {res.proposal_id} {res.role} "
                f"seed {res.seed}, asked proposal {job.proposal_id} {job.role} seed {job.seed}"
            )
        if res.attempt != f.attempt or f.worker != from_ns:
            on = "no worker" if f.worker is None else f.worker or "/"
            return Verdict.STALE_ATTEMPT, (
                f"episode {res.episode_id} attempt {res.attempt} from {from_ns or '/'}, "
                f"outstanding attempt {f.attempt} on {on}"
            )
        if res.status == "aborted":
            return Verdict.ABORTED, f"episode {res.episode_id} aborted by the plant ({res.reason})"
        return Verdict.USE, ""

    def ran_forged(self, res, from_ns: str) -> bool:
        """A mismatched result came for the outstanding (episode, attempt) from its own worker:
        that plant ran a request someone else sent under these ids (a forger)."""
        f = self.in_flight.get(res.episode_id)
        return f is not None and f.attempt == res.attempt and f.worker == from_ns

    def abort(self, episode_id: int) -> int:
        """The plant aborted the episode: re-run it under the next attempt.  Returns how many
        times it was aborted."""
        self.in_flight[episode_id].aborts += 1
        self.retry(episode_id)
        return self.in_flight[episode_id].aborts

    def retry(self, episode_id: int) -> int:
        """The same episode again under the next attempt, on the same worker (aborted, or run
        during a graph conflict).  Returns the attempts used so far."""
        f = self.in_flight[episode_id]
        f.attempt += 1
        return f.attempt

    def complete(self, episode_id: int) -> EpisodeJob:
        f = self.in_flight.pop(episode_id)
        self.completed.add(episode_id)
        return f.job


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 < 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def timeout_line(
    worker: str, episodes: list[tuple[int, InFlight]], timeout_s: float, move: bool, newly: bool
) -> str:
    """The one warning for one worker's episodes that timed out together: which worker, which
    episodes (id, role, seed, attempt), for how long, and what happens now.  `episodes` are
    (episode_id, InFlight) after EpisodeLedger.time_out() (moved ones: attempt already bumped).
    """
    shown = 3

    def one(episode_id: int, f: InFlight) -> str:
        attempt = f.attempt - 1 if move else f.attempt  # the attempt that got no answer
        return f"{episode_id} ({f.job.role}, seed {f.job.seed}, attempt {attempt})"

    listed = ", ".join(one(e, f) for e, f in episodes[:shown])
    if len(episodes) > shown:
        listed += f" and {len(episodes) - shown} more"
    what = f"episode {listed}" if len(episodes) == 1 else f"{len(episodes)} episodes: {listed}"
    times = max(f.timeouts for _, f in episodes)
    again = "" if times <= 1 else f" ({_ordinal(times)} time-out in a row)"
    each = "" if len(episodes) == 1 else "for each, "
    if move:
        action = f"{each}running it on another worker (and no new episodes for it until it answers)"
    else:
        action = f"{each}requesting it again"
    hint = " -- is its plant or policy hung?" if newly else ""
    return f"{worker}: no result for {what} after {timeout_s:.0f} s{again}; {action}{hint}"
