"""What every plant does with episode requests and results, whatever it runs on.

Requests are queued in arrival order; a duplicate of a queued or running request is ignored;
a request for an episode the plant has already finished gets the cached result again (the
sampler missed it).  Results are published once and cached for that.  gym_bridge and the rig
emulator both use this, so the rules of docs/topics.md are implemented once.
"""

from __future__ import annotations

from collections import OrderedDict, deque

from snn_mh_contract import contract as c

RESULT_CACHE_SIZE = 512


class EpisodeBook:
    def __init__(self, counters, result_pub, cache_size: int = RESULT_CACHE_SIZE):
        self.counters = counters
        self.result_pub = result_pub
        self.cache_size = cache_size
        self.queue: deque[c.EpisodeRequest] = deque()
        self.finished: OrderedDict[tuple, object] = (
            OrderedDict()
        )  # (episode_id, attempt) -> result msg

    def on_request(self, msg, is_running) -> bool:
        """Handle one mh/episode_request; True if a new episode was queued.
        is_running((episode_id, attempt)) tells whether the plant runs that episode now."""
        req = self.counters.decode(c.decode_request, msg, "episode request")
        if req is None:
            return False
        key = (req.episode_id, req.attempt)
        if key in self.finished:  # the sampler missed our result: send it again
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
