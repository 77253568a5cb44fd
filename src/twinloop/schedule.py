"""The twin's schedule, written once for both engines: when it triggers, when a trigger is skipped, when
its weights land and which seed it trains with (what a sync carries is its policy's: twinloop.policies).

The twin protocol (`twinloop.protocol`), which both engines drive, keeps one `TwinSchedule` per run:
a trigger while the twin is still busy with an earlier job is skipped (as in the reference); a job's sync
lands n_scenarios x T_DT / speedup simulated seconds after its trigger (the twin is `speedup` times faster
than the physical world), or at the trigger's own tick when the physical side pauses while the twin trains
(`twin.physical_while_training: paused`); a sync lands before a trigger due at the same tick.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from twinloop.scenario import Scenario
from twinloop.world import STREAM_TWIN, stream_seed


@dataclass(frozen=True)
class TwinPlan:
    """What one twin job trains: T_DT simulated seconds per what-if scenario."""

    t_dt_s: float
    multi: bool = False
    exploit: bool = False  # after the sync every agent acts at tau_min


@dataclass
class TwinJobSlot:
    """The job the twin is busy with, from its trigger to its sync."""

    job_id: str
    index: int  # the run's n-th accepted trigger
    seed: int  # the twin's training seed for this job (`twin_seed(run, index)`)
    plan: TwinPlan
    trigger_t: float
    sync_t: float


class TwinSchedule:
    """One run's twin schedule: scheduled trigger times (k per phase at the scenario's offsets, or the times
    `at`), one job at a time, sync times and seeds."""

    def __init__(self, sc: Scenario, run_seed: int, k: int | None = None, at: Sequence[float] = ()):
        self.sc = sc
        self.run_seed = run_seed
        self.pending_triggers: list[float] = sc.trigger_times(k) if k is not None else sorted(at)
        self.busy: TwinJobSlot | None = None
        self.accepted = 0
        self._reached: list[float] = []  # scheduled trigger times taken by triggers_due, in order
        self._begun: list[tuple[float, str]] = []  # (trigger time, job id) of every accepted trigger, in order

    def plan(self, t_dt_s: float | None = None, multi: bool = False, exploit: bool = False) -> TwinPlan:
        """A job's plan; T_DT defaults to the scenario's."""
        return TwinPlan(self.sc.twin.t_dt_s if t_dt_s is None else t_dt_s, multi, exploit)

    def n_scenarios(self, plan: TwinPlan) -> int:
        return len(self.sc.twin.multi_scenarios) if plan.multi else 1

    def sync_delay(self, plan: TwinPlan) -> float:
        """Simulated seconds from a trigger to its sync: none when the physical side pauses while the twin trains."""
        if self.sc.twin.physical_while_training == "paused":
            return 0.0
        return self.n_scenarios(plan) * plan.t_dt_s / self.sc.twin.speedup

    def triggers_due(self, t: float) -> list[float]:
        """Scheduled trigger times reached at t (removed from the schedule)."""
        due = [x for x in self.pending_triggers if t >= x - 1e-9]
        self.pending_triggers = self.pending_triggers[len(due):]
        self._reached += due
        return due

    def begin(self, job_id: str, trigger_t: float, plan: TwinPlan) -> TwinJobSlot | None:
        """Accept a trigger at trigger_t, or None when the twin is busy (the trigger is skipped)."""
        if self.busy is not None:
            return None
        self.busy = TwinJobSlot(job_id, self.accepted, twin_seed(self.run_seed, self.accepted), plan, trigger_t,
                                trigger_t + self.sync_delay(plan))
        self.accepted += 1
        self._begun.append((trigger_t, job_id))
        return self.busy

    def sync_due(self, t: float) -> TwinJobSlot | None:
        """The busy job if its sync time has come at t."""
        if self.busy is not None and t >= self.busy.sync_t - 1e-9:
            return self.busy
        return None

    def rewind(self, t: float) -> list[str]:
        """The physical side went back to time t (a PT resumed from its checkpoint): every trigger after t is
        undone (scheduled ones are due again, and the next accepted trigger gets the seed the first undone one
        had); returns the undone jobs' ids. A job triggered at or before t stays busy: its sync is still ahead."""
        undone = [job for x, job in self._begun if x > t + 1e-9]
        self._begun = [(x, job) for x, job in self._begun if x <= t + 1e-9]
        self.accepted = len(self._begun)
        again = [x for x in self._reached if x > t + 1e-9]
        self._reached = self._reached[:len(self._reached) - len(again)]
        self.pending_triggers = sorted([*again, *self.pending_triggers])
        if self.busy is not None and self.busy.job_id in undone:
            self.busy = None
        return undone

    def end(self, job_id: str) -> None:
        """The job synced (or failed): the twin is free again."""
        if self.busy is not None and self.busy.job_id == job_id:
            self.busy = None


def twin_seed(run_seed: int, trigger_index: int) -> int:
    """The seed of the run's n-th accepted twin job (each what-if scenario derives its own from it)."""
    return stream_seed(run_seed, STREAM_TWIN, 1000 + trigger_index)
