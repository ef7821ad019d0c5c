"""Where every episode's environment seed comes from, and the roles that name the streams.

Three disjoint streams, every seed below 2^32 (a 32-bit firmware seed or numpy's legacy
`np.random.seed` takes any of them):

    training     S * 10^6 + k          chain seed S < 4000, k < 10^6      [0, 4 * 10^9)
    validation   4 * 10^9 + j          j < 10^8: the j-th validation episode of the chain
    test         4.1 * 10^9 + i        i < test_episodes (at most 10^8)

Training episode k of a chain runs on S * 10^6 + k, so two chains (or runs) never share a
training seed; chain c of a run with seed S and N chains has seed S * N + c.  Validation
episodes (every episode a decision looks at beyond training: the checks that stop a run and
choose its best) take the next unused validation seed, so each check sees fresh episodes.
Test episodes run once at the end, on the best that training and validation chose, only for
the report: no decision reads them.  The streams cannot overlap: each lives in its own range.
"""

from __future__ import annotations

from enum import StrEnum

TRAIN_SEED_STRIDE = 1_000_000
MAX_CHAIN_SEED = 4000  # chain seeds S < 4000: training seeds < 4 * 10^9
VALIDATION_SEED_BASE = 4_000_000_000
TEST_SEED_BASE = 4_100_000_000
STREAM_SIZE = 100_000_000  # validation and test episodes a stream holds
SEED_LIMIT = 2**32


class Role(StrEnum):
    """What an episode is for; the value is what episodes.csv and the contract carry."""

    PROPOSAL = "proposal"  # scores the proposal W' of an iteration (training)
    CURRENT = "current"  # re-scores the current sample W_{n-1} (training)
    VALIDATION = "validation"  # a check of a candidate best (stops the run, chooses the best)
    TEST = "test"  # the final report of the chosen best; never read by a decision


TRAINING_ROLES = (Role.PROPOSAL, Role.CURRENT)


def train_seed(run_seed: int, k: int) -> int:
    """Env seed of training episode k of the chain with seed `run_seed`."""
    if not (0 <= run_seed < MAX_CHAIN_SEED and 0 <= k < TRAIN_SEED_STRIDE):
        raise ValueError(f"training seed out of range: chain seed {run_seed}, episode {k}")
    return run_seed * TRAIN_SEED_STRIDE + k


def chain_seed(run_seed: int, chains: int, c: int) -> int:
    """Seed of chain c of a run: chains of different run seeds never coincide."""
    return run_seed * chains + c


def validation_seed(j: int) -> int:
    """Env seed of the j-th validation episode of a chain."""
    if not 0 <= j < STREAM_SIZE:
        raise ValueError(f"validation episode {j} out of range")
    return VALIDATION_SEED_BASE + j


def seeds_for_test(n: int) -> list[int]:
    """The n test env seeds."""
    if not 0 <= n <= STREAM_SIZE:
        raise ValueError(f"{n} test episodes out of range")
    return [TEST_SEED_BASE + i for i in range(n)]


def stream_of(seed: int) -> str:
    """Which stream an env seed belongs to: "training", "validation" or "test"."""
    if 0 <= seed < MAX_CHAIN_SEED * TRAIN_SEED_STRIDE:
        return "training"
    if VALIDATION_SEED_BASE <= seed < VALIDATION_SEED_BASE + STREAM_SIZE:
        return "validation"
    if TEST_SEED_BASE <= seed < TEST_SEED_BASE + STREAM_SIZE:
        return "test"
    raise ValueError(f"seed {seed} is in no stream")


def is_test_seed(seed: int) -> bool:
    """Whether an env seed is in the test stream (any integer; no error outside the streams)."""
    return TEST_SEED_BASE <= seed < TEST_SEED_BASE + STREAM_SIZE


SEED_RULES = {
    "training": "chain_seed * 10**6 + k (chain_seed < 4000, k < 10**6)",
    "validation": "4 * 10**9 + j, j = the chain's validation episodes so far",
    "test": "4.1 * 10**9 + i for i in range(test_episodes)",
}
