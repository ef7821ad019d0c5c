"""Episodes of many parameter sets at once: B env slots and one LifPool, stepped together.

Used by the in-process mode, the bag tools' re-evaluation and the study.  Each slot is
computed bit for bit independently, so a job's return does not depend on what else runs.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from snn_mh_core.batches import make_batch
from snn_mh_core.lif import DeviceModel, LifPool, LifShape
from snn_mh_core.task_defaults import resolve_input_scale


class BatchEvaluator:
    """Runs episode jobs `batch_size` at a time: B env slots and one LifPool, stepped together."""

    def __init__(
        self,
        env_id: str,
        batch_size: int = 1,
        sim_steps: int = 8,
        input_scale: float | None = None,
        device: DeviceModel | None = None,
        vectorised: bool | None = None,
        randomization=None,
        envs=None,
        hidden_neurons: int = 0,
        hidden_skip: bool = False,
    ):
        """`hidden_neurons`, `hidden_skip`: the network's hidden layer and its skip path
        (snn_mh_core.lif.Architecture; 0, False: none);
        `randomization`: a snn_mh_core.randomization.Randomization (see make_batch); `envs`:
        any batch of `batch_size` slots with the numpy batches' interface (e.g. the rig model,
        rig_emulator.lockstep) to run instead of make_batch's; `input_scale` None (or nan): the
        task's default (snn_mh_core.task_defaults)."""
        self.envs = (
            envs if envs is not None else make_batch(env_id, batch_size, vectorised, randomization)
        )  # same numbers whether vectorised or not
        self.batch_size = batch_size
        self.info = self.envs.info
        self.shape = LifShape(
            self.info["obs_dim"], self.info["n_actions"], hidden_neurons, hidden_skip
        )
        self.pool = LifPool(
            self.shape,
            batch_size,
            sim_steps=sim_steps,
            input_scale=resolve_input_scale(input_scale, self.info["env_id"]),
            device=device,
        )
        self.steps = 0
        self.outcome = None  # the EpisodeOutcome of the episode on_result is called for

    def run(self, jobs, on_result) -> None:
        """Run every job (anything with .theta and .seed); on_result(job, episode_return, steps)
        as each episode ends (it may call submit() to add jobs to this run)."""
        todo = self._todo = deque(jobs)
        active: dict[int, object] = {}  # slot -> job
        obs = np.zeros((self.batch_size, self.shape.obs_dim))
        while todo or active:
            for slot in range(self.batch_size):  # a slot whose episode ended takes the next job
                if slot not in active and todo:
                    job = active[slot] = todo.popleft()
                    self.pool.load(slot, job.theta, noise_seed=job.seed)
                    obs[slot] = self.envs.begin(slot, job.seed)
            slots = np.array(sorted(active), dtype=np.intp)
            actions = self.pool.step(slots, obs[slots])
            obs[slots], done = self.envs.step(slots, actions)
            self.steps += slots.size
            for slot in slots[done].tolist():
                out = self.outcome = self.envs.outcome(slot)
                on_result(active.pop(slot), out.episode_return, out.steps)

    def submit(self, jobs) -> None:
        """Add jobs to the run() in progress (from inside on_result)."""
        self._todo.extend(jobs)

    def close(self):
        self.envs.close()
