"""Helpers shared by unit tests: a deterministic stand-in for an environment."""

import numpy as np


def fake_return(job):
    """A deterministic 'environment': return depends on theta and seed only."""
    return float(100 - 10 * np.sum((job.theta - 0.5) ** 2) + (job.seed % 7))


def drive(trainer, shuffle=None, score=fake_return, seen=None):
    """Run a Trainer or ChainSet to the end, answering every job with `score`."""
    while not trainer.done:
        jobs = trainer.next_jobs()
        if seen is not None:
            seen.extend(jobs)
        if shuffle is not None:
            shuffle.shuffle(jobs)
        for job in jobs:
            assert trainer.record_result(job.episode_id, score(job), 10)
    return trainer
