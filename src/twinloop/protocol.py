"""The twin's protocol at the physical side's tick boundaries, written once for both engines.

A method's meaning for the twin is read here, once (`TwinProtocol.__init__` from a `MethodSpec`): how many
scheduled triggers per phase (or, dt-oracle, scheduled triggers at the run's true change times), T_DT, the
what-if list or one scenario, exploit after a sync, triggers on the change detector's detections. At every tick boundary it is given (`at_boundary`), in this order:

1. a due sync lands (the twin's trained agents are applied; exploit plans then act at tau_min);
2. the triggers due here, scheduled ones first, then requested ones (a detection of the tick before, a REST
   job) in the order they came: each starts a job on the run's `TwinSchedule`, or is skipped while the twin
   is busy with an earlier one;
3. a sync due at its own trigger's boundary lands (the physical side pauses while the twin trains).

A sync is due n_scenarios x T_DT / speedup simulated seconds after its trigger (`TwinSchedule`). Where the
clock runs in real time (the services' `realtime`), a sync lands as soon as the twin has trained instead, and
the engine calls `land` itself. Everything the protocol does goes through a `TwinPort`: the in-process engine's
(`twinloop.inprocess`) runs a `TwinWorker` and sets the temperature itself; the orchestrator's carries the same
calls to the PT and the twin over Zenoh. Both record the same `TwinEvent`s.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Literal, Protocol

from pydantic import BaseModel, Field

from twinloop.detector import ChangeDetector, Detection, oracle_trigger_times
from twinloop.schedule import TwinJobSlot, TwinPlan, TwinSchedule

if TYPE_CHECKING:
    from twinloop.methods import MethodSpec
    from twinloop.scenario import Scenario

EventKind = Literal["trigger", "sync", "skipped", "detected"]
Source = Literal["scheduled", "rest", "detect"]
MAX_REQUESTS = 1024  # triggers waiting for a boundary (each engine bounds its own queue before this)


class ObservedTask(Protocol):
    """What the change detector reads of a task (a TaskRecord in-process, a TaskMetric over the bus)."""

    demand_cycles: float
    data_bits: float
    latency_s: float


class TwinEvent(BaseModel):
    """A twin trigger, sync, skipped trigger or detection, at the simulated time it happened: one record for both
    engines (run.json's `events`, the orchestrator's ledger and REST)."""

    kind: EventKind
    time_s: float
    job: str = Field("", description="the job it belongs to (a detection: none)")
    agents: int | None = Field(None, description="trigger: agents in the snapshot; sync: agents synced")
    feature: str | None = Field(None, description="detected: the feature whose window changed")
    change: float | None = Field(None, description="detected: its relative change")

    def record(self) -> dict:
        """The event as run.json and the ledger keep it (fields that do not apply left out)."""
        return self.model_dump(mode="json", exclude_none=True)


class TwinPort(Protocol):
    """What the protocol asks of the engine that drives it. Each call is bounded; a failure raises."""

    def new_job(self, source: Source, reason: str) -> str:
        """A fresh job id (the orchestrator also records the job)."""

    def trigger(self, job: TwinJobSlot, reason: str) -> int:
        """Snapshot Phi at this boundary and start the twin training `job`; returns the agents snapshotted."""

    def sync(self, job: TwinJobSlot) -> int:
        """Once the twin has trained `job`, apply its agents; returns how many were synced."""

    def exploit(self) -> None:
        """From now on every agent acts at tau_min."""

    def landed(self, t: float | None) -> float:
        """The simulated time a sync landed: t, the boundary's, or (None) wherever the physical side is now."""

    def skipped(self, job_id: str, t: float) -> None:
        """The trigger was skipped: the twin was busy with an earlier job."""

    def failed(self, job_id: str, exc: Exception) -> None:
        """The job failed (its trigger or its sync raised); the twin's schedule is free again."""

    def event(self, event: TwinEvent) -> None:
        """Record an event of the run."""


class TwinProtocol:
    """One run's twin protocol: which boundary triggers, skips and syncs, exploit and detection."""

    def __init__(self, sc: Scenario, run_seed: int, spec: MethodSpec, time_scale: float = 1.0,
                 lands_at_sync_time: bool = True):
        self.spec = spec
        # dt-oracle's triggers are scheduled ones at the run's true change times: both engines take them as any other
        self.schedule = TwinSchedule(sc, run_seed, spec.k if spec.k is not None and not spec.detect else None,
                                     at=oracle_trigger_times(sc, run_seed) if spec.oracle else ())
        self.plan: TwinPlan = self.schedule.plan(spec.t_dt_s * time_scale if spec.t_dt_s is not None else None,
                                                 spec.multi, spec.exploit)
        self.detector = ChangeDetector(sc.detector) if spec.detect else None
        self.lands_at_sync_time = lands_at_sync_time
        self.requests: deque[tuple[str | None, TwinPlan, Source, str]] = deque()  # (job id or None, plan, ...)

    @property
    def uses_twin(self) -> bool:
        """Whether this method triggers the twin by itself (on a schedule or on detections)."""
        return bool(self.schedule.pending_triggers) or self.detector is not None

    def observe(self, t: float, tasks: Sequence[ObservedTask], server_rates: Iterable[float], vehicles: int,
                port: TwinPort, act: bool = True) -> Detection | None:
        """One tick's observed task stream (what the PT publishes of it: its tasks, the servers' rates, the
        vehicles); a detection triggers at the next boundary. act=False: the detector learns the tick but a
        detection triggers nothing (a restarted orchestrator's replay of ticks its predecessor handled)."""
        if self.detector is None:
            return None
        capacity_hz = math.fsum(server_rates)  # exact: a list over the bus and an array in-process sum the same
        det = self.detector.observe(t, [x.demand_cycles for x in tasks], [x.data_bits for x in tasks],
                                    [x.latency_s for x in tasks], capacity_hz, vehicles)
        if det is not None and act:
            port.event(TwinEvent(kind="detected", time_s=det.t, feature=det.feature, change=det.change))
            self.request(None, self.plan, "detect", f"detected {det.feature}")
        return det

    def request(self, job_id: str | None, plan: TwinPlan, source: Source, reason: str) -> None:
        """A trigger at the next boundary (job_id None: the port makes one there)."""
        if len(self.requests) >= MAX_REQUESTS:
            raise OverflowError(f"{MAX_REQUESTS} twin triggers are waiting for a tick boundary already")
        self.requests.append((job_id, plan, source, reason))

    def at_boundary(self, t: float, port: TwinPort) -> None:
        """Everything due at the tick boundary at t: a sync, the triggers, a paused sync (the module's order)."""
        self._land_if_due(t, port)
        for _ in self.schedule.triggers_due(t):
            self._trigger(t, port.new_job("scheduled", "scheduled"), self.plan, "scheduled", port)
        while self.requests:
            job_id, plan, source, reason = self.requests.popleft()
            self._trigger(t, job_id if job_id is not None else port.new_job(source, reason), plan, reason, port)
        self._land_if_due(t, port)

    def land(self, job: TwinJobSlot, t: float | None, port: TwinPort) -> None:
        """The job's sync lands (at the boundary at t, or wherever the physical side is: t None); the schedule is
        free again whatever happens."""
        try:
            agents = port.sync(job)
            if job.plan.exploit:
                port.exploit()
            port.event(TwinEvent(kind="sync", time_s=port.landed(t), job=job.job_id, agents=agents))
        except Exception as exc:
            port.failed(job.job_id, exc)
        finally:
            self.schedule.end(job.job_id)

    def fail(self, job: TwinJobSlot, exc: Exception, port: TwinPort) -> None:
        """The busy job cannot sync (its training failed, or the run ended first): the twin is free again."""
        port.failed(job.job_id, exc)
        self.schedule.end(job.job_id)

    def _land_if_due(self, t: float, port: TwinPort) -> None:
        job = self.schedule.sync_due(t)
        if job is not None and (self.lands_at_sync_time or job.sync_t <= job.trigger_t):
            self.land(job, t, port)

    def _trigger(self, t: float, job_id: str, plan: TwinPlan, reason: str, port: TwinPort) -> None:
        job = self.schedule.begin(job_id, t, plan)
        if job is None:
            port.skipped(job_id, t)
            port.event(TwinEvent(kind="skipped", time_s=t, job=job_id))
            return
        try:
            agents = port.trigger(job, reason)
        except Exception as exc:
            self.schedule.end(job_id)
            port.failed(job_id, exc)
            return
        port.event(TwinEvent(kind="trigger", time_s=t, job=job_id, agents=agents))
