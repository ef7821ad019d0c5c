"""Progress of a run while it goes: the figures of the sampler's progress line and of
mh/progress, without ROS.

The sampler node tells a `ProgressTracker` every result it uses (`record`) and every batch the
chain set hands out (`observe`); on its timer it asks whether a report is `due` and, if so,
logs `Progress.line()` and publishes `Progress.to_json()` on mh/progress (docs/topics.md).

Cadence (`due`): never more often than every MIN_PERIOD_S, never less often than every
MAX_PERIOD_S while the run goes.  The regular period is PERIOD_S; a notable change (the phase,
the best score, a validation check started or passed) is reported as soon as MIN_PERIOD_S has
passed since the last report, so a short run still shows its phases.  A hung graph keeps
reporting too: the figures stop moving and `since_result_s` grows.

Counts: training and validation episodes are the chain set's counts at the start (a resumed
run's, from its checkpoint) plus every result used since, so they move within a generation
(ChainSet counts a generation's episodes only at its end); test episodes likewise.  At every
generation's end they equal the chain set's own counts (unit test).  Plant time likewise: the
chain set's plant steps at the start plus the steps of every result since, times the plant's
control period (plant/info `control_period_s`; none announced: no plant time).

Rates and the estimate:
    episodes_per_s = results in the last RATE_WINDOW_S / min(RATE_WINDOW_S, time since start)
    eta_s (test phase only) = (test_budget - test_done) * (t_now - t_test_start) / test_done
While training there is no ETA: the run stops at the first validation check that passes, and
episodes get longer as the controller improves, so the remaining time cannot be estimated
honestly from the budget.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

from snn_mh_core.run_folder import duration_text
from snn_mh_core.seeds import TRAINING_ROLES, Role

MIN_PERIOD_S = 2.0  # never report more often (the console and the topic stay low-rate)
PERIOD_S = 5.0  # the regular cadence
MAX_PERIOD_S = 10.0  # never less often: a silent console looks like a hung run
RATE_WINDOW_S = 20.0  # episodes per second over this much recent time
STALL_NOTE_S = 10.0  # the line says "no result for N s" once nothing came for this long


class Phase:
    TRAINING = "training"  # training iterations (no validation check running)
    VALIDATION = "validation"  # a check of a candidate best is running (between iterations)
    TEST = "test"  # the chosen best on the test seeds (report only)
    DONE = "done"


@dataclass(frozen=True)
class Progress:
    """One report: what mh/progress carries (to_json) and what the log line says (line)."""

    run_id: str | None
    phase: str
    training_episodes: int
    validation_episodes: int
    plant_episodes: int  # training + validation: what the budget counts
    budget: int  # the budget of training + validation episodes (`episodes`)
    test_episodes: int
    test_budget: int  # `test_episodes`
    iterations: int
    acceptance_rate: float
    best_score: float | None  # the run's best mean training return so far (None: none yet)
    checks: int  # validation checks started
    validated: bool  # a check has passed
    in_flight: int  # episodes requested and not answered yet
    episodes_per_s: float  # every role, over the last RATE_WINDOW_S
    elapsed_s: float  # since training started (in this process: a resumed run restarts it)
    since_result_s: float  # since the last result used (or since training started)
    eta_s: float | None  # test phase only, see the module docstring
    plant_time_s: float | None = None  # every role's steps x control_period_s (None: unknown)

    def to_json(self) -> dict:
        out = asdict(self)
        for key in ("acceptance_rate", "episodes_per_s", "elapsed_s", "since_result_s"):
            out[key] = round(out[key], 3)
        if out["best_score"] is not None:
            out["best_score"] = round(out["best_score"], 3)
        if out["eta_s"] is not None:
            out["eta_s"] = round(out["eta_s"], 1)
        if out["plant_time_s"] is not None:
            out["plant_time_s"] = round(out["plant_time_s"], 3)
        return out

    def line(self) -> str:
        best = "none yet" if self.best_score is None else f"{self.best_score:.1f}"
        checks = ""
        if self.checks:
            checks = f", {self.checks} check(s)" + (", validated" if self.validated else "")
        text = (
            f"progress: {self.phase} | {self.plant_episodes}/{self.budget} episodes "
            f"({self.training_episodes} training + {self.validation_episodes} validation"
            f"{checks}), test {self.test_episodes}/{self.test_budget}"
            + (
                ""
                if self.plant_time_s is None
                else f", {duration_text(self.plant_time_s)} of plant time"
            )
            + f" | best {best}, "
            f"acceptance {self.acceptance_rate:.2f} over {self.iterations} iterations | "
            f"{self.episodes_per_s:.1f} episodes/s, {self.elapsed_s:.0f} s elapsed"
        )
        if self.eta_s is not None:
            text += f", ETA {self.eta_s:.0f} s"
        if self.since_result_s >= STALL_NOTE_S and self.phase != Phase.DONE:
            text += (
                f" | no result for {self.since_result_s:.0f} s ({self.in_flight} episode(s) "
                f"in flight)"
            )
        return text


def phase_of(chains) -> str:
    """What the chain set (snn_mh_core.chains.ChainSet) is doing now."""
    if chains.done:
        return Phase.DONE
    if chains.final_chain is not None:
        return Phase.TEST
    if any(t.candidates for t in chains.trainers):
        return Phase.VALIDATION
    return Phase.TRAINING


class ProgressTracker:
    """Counts, rates and the report cadence of one sampler process (times: time.monotonic())."""

    def __init__(self, chains, now: float, control_period_s: float | None = None):
        self.started_at = now
        self.control_period_s = control_period_s
        self.steps = chains.plant_steps()["total"]  # a resumed run's plant steps so far
        self.training = chains.episodes_run  # a resumed run's counts so far
        self.validation = chains.validation_run
        self.test = 0
        self.last_result_at = now
        self.test_started_at: float | None = None
        self.recent: deque[float] = deque()  # result times within RATE_WINDOW_S
        self.last_report_at: float | None = None
        self.last_key = None

    def record(self, role: str, now: float, steps: int = 0) -> None:
        """One result the sampler used (each episode once, whatever its attempts), `steps`
        plant steps long."""
        self.steps += int(steps)
        if role in TRAINING_ROLES:
            self.training += 1
        elif role == Role.VALIDATION:
            self.validation += 1
        else:
            self.test += 1
        self.last_result_at = now
        self.recent.append(now)

    def observe(self, chains, now: float) -> None:
        """After the chain set handed out a batch: note when the test phase began."""
        if self.test_started_at is None and chains.final_chain is not None:
            self.test_started_at = now

    def episodes_per_s(self, now: float) -> float:
        while self.recent and self.recent[0] <= now - RATE_WINDOW_S:  # (now - W, now]
            self.recent.popleft()
        span = min(RATE_WINDOW_S, now - self.started_at)
        return len(self.recent) / span if span > 0 else 0.0

    def eta_s(self, test_budget: int, now: float) -> float | None:
        if self.test_started_at is None or self.test == 0:
            return None
        per_episode = (now - self.test_started_at) / self.test
        return max(0, test_budget - self.test) * per_episode

    def snapshot(self, chains, now: float, in_flight: int, run_id: str | None = None) -> Progress:
        config = chains.config
        best = chains.best_chain.best_return
        phase = phase_of(chains)
        return Progress(
            run_id=run_id,
            phase=phase,
            training_episodes=self.training,
            validation_episodes=self.validation,
            plant_episodes=self.training + self.validation,
            budget=config.episodes,
            test_episodes=self.test,
            test_budget=config.test_episodes,
            iterations=chains.iterations,
            acceptance_rate=chains.acceptance_rate,
            best_score=float(best) if math.isfinite(best) else None,
            checks=chains.checks_run,
            validated=chains.checks_passed > 0,
            in_flight=in_flight,
            episodes_per_s=self.episodes_per_s(now),
            elapsed_s=now - self.started_at,
            since_result_s=now - self.last_result_at,
            eta_s=self.eta_s(config.test_episodes, now) if phase == Phase.TEST else None,
            plant_time_s=(
                None if not self.control_period_s else self.steps * self.control_period_s
            ),
        )

    @staticmethod
    def notable(p: Progress) -> tuple:
        """What is reported as soon as MIN_PERIOD_S allows when it changes."""
        return (p.phase, p.best_score, p.checks, p.validated)

    def due(self, p: Progress, now: float) -> bool:
        """Report now?  (Call mark() after reporting.)"""
        since = now - (self.started_at if self.last_report_at is None else self.last_report_at)
        if since >= PERIOD_S:
            return True
        return since >= MIN_PERIOD_S and self.notable(p) != self.last_key

    def mark(self, p: Progress, now: float) -> None:
        self.last_report_at, self.last_key = now, self.notable(p)
