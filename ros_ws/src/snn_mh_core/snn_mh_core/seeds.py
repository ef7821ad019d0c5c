"""Where every episode's environment seed comes from, and the roles that name the streams.

Training episode k of a chain with seed S runs on env seed S * 10^6 + k (k < 10^6), so two
chains, or two runs, never share a training seed.  Held-out episodes run on 10^12 + i,
i < heldout_episodes, disjoint from every training seed because S < 10^6.  Chain c of a run
with seed S and N chains has seed S * N + c.
"""

from __future__ import annotations

from enum import StrEnum

TRAIN_SEED_STRIDE = 1_000_000
HELDOUT_SEED_BASE = 10**12


class Role(StrEnum):
    """What an episode is for; the value is what episodes.csv and the contract carry."""

    PROPOSAL = "proposal"  # scores the proposal W' of an iteration
    CURRENT = "current"  # re-scores the current sample W_{n-1}
    HELDOUT = "heldout"  # held-out check or final evaluation of a best


def train_seed(run_seed: int, k: int) -> int:
    """Env seed of training episode k of the chain with seed `run_seed`."""
    return run_seed * TRAIN_SEED_STRIDE + k


def chain_seed(run_seed: int, chains: int, c: int) -> int:
    """Seed of chain c of a run: chains of different run seeds never coincide."""
    return run_seed * chains + c


def heldout_seeds(n: int) -> list[int]:
    """The n held-out env seeds."""
    return [HELDOUT_SEED_BASE + i for i in range(n)]
