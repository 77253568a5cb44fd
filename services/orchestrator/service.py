"""orchestrator: decides when the twin runs and exposes the REST API (FastAPI + uvicorn).

Modes: `scheduled` (k triggers per phase at the scenario's offsets: the paper's protocol), `detect` (the
change detector on observed streams; never reads pt/phase), `manual` (REST only). Every trigger, whatever
its source, runs the same job on the run's `twinloop.schedule.TwinSchedule` (the one the in-process DT
methods drive): hold the PT at a tick boundary, twin snapshot, resume, twin train; a trigger while the twin
is busy is skipped; the sync lands n_scenarios x T_DT / speedup simulated seconds after the trigger
(lockstep: the PT holds there until it is done; realtime: as soon as training ends). It records every task
from metrics/tasks, every job and every event in its ledger (`services.orchestrator.ledger`, SQLite in the
output directory, as they arrive), serves them over REST and, when the run ends, writes them through
`twinloop.report.write_run_outputs` (tasks.csv from the ledger, table.md/csv, figures, run.json last).

`Orchestrator` holds no Zenoh: it reaches the PT and the twin through a `Link` (`ZenohLink`, or a fake in
the unit tests).
"""

from __future__ import annotations

import hmac
import logging
import math
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Annotated, Protocol, TypeVar

import uvicorn
from fastapi import Depends, FastAPI, HTTPException, Response, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi_offline import FastAPIOffline
from starlette.middleware.trustedhost import TrustedHostMiddleware

from proto import Keys, ProtoError, RejectCounter, decode
from proto.messages import (
    Control,
    ControlReply,
    Done,
    FleetPositions,
    Held,
    Hold,
    Message,
    RunInfo,
    TaskMetric,
    TickMetrics,
    TwinJob,
    TwinJobRequest,
    TwinStatus,
    TwinTrigger,
)
from services.common import RemoteError, Service, fetch_run_info, setup_logging
from services.orchestrator import dashboard
from services.orchestrator.dashboard import (
    CachedState,
    CountersView,
    DashboardSettings,
    DashboardState,
    EventMark,
    LiveMonitor,
)
from services.orchestrator.jobs import OPEN, JobEvent, next_state
from services.orchestrator.ledger import FILE as LEDGER_FILE
from services.orchestrator.ledger import Ledger
from services.orchestrator.metrics import CONTENT_TYPE, MetricsExporter
from services.orchestrator.peers import PtWatch, TwinWatch
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.views import (
    AgentStatesView,
    ClockView,
    DetectorView,
    EventView,
    Health,
    JobView,
    PhaseRow,
    PhaseView,
    Problem,
    Source,
    StatusView,
    TriggerAccepted,
    TriggerRequest,
    TwinUnavailable,
    ValidationProblem,
    synced_twin_jobs,
    trigger_request,
)
from services.orchestrator.whatifs import WhatIfDesk
from services.orchestrator.whatifs import routes as whatif_routes
from twinloop import curves, report
from twinloop.detector import ChangeDetector
from twinloop.manifest import ServicesRecord, one_run
from twinloop.methods import MethodSpec, parse_method
from twinloop.policies import load_policy
from twinloop.protocol import TwinEvent, TwinProtocol
from twinloop.records import RunRecords, TaskRecord
from twinloop.scenario import Scenario
from twinloop.schedule import TwinJobSlot, TwinPlan

log = logging.getLogger("twinloop.orchestrator")
M = TypeVar("M", bound=Message)
OBSERVATIONS_MAX = 100_000  # ticks waiting for the detector (the controller takes them every sync_poll_s)


# ---- who may call ----------------------------------------------------------------------------------
BEARER = HTTPBearer(auto_error=False, description="the deployment's REST token (required where one is set)")


class JobQueueFull(Exception):
    """The twin's job queue holds max_queued_jobs already; nothing was queued."""


class RunEnded(Exception):
    """The run ended before a job could sync."""


class InjectedFault(Exception):
    """The controller's deterministic fault point (`fault_at_hold`) was reached."""


# ---- the Zenoh side -----------------------------------------------------------------------------
class Link(Protocol):
    """What the orchestrator needs of Zenoh. Every call is bounded and raises RemoteError on failure."""

    keys: Keys
    rejects: RejectCounter

    def pt(self, msg: Control, timeout_s: float | None = None) -> ControlReply: ...

    def twin(self, op: str, msg: Message | None, reply: type[M]) -> M: ...

    def rsus_alive(self) -> int: ...

    def pt_alive(self) -> bool: ...

    def router_connected(self) -> bool: ...


class ZenohLink:
    def __init__(self, svc: Service, settings: OrchestratorSettings):
        self.svc, self.settings = svc, settings
        self.keys, self.rejects = svc.keys, svc.rejects
        self.twin_watch = TwinWatch(settings.twin_gone_grace_s)

    def on_twin_alive(self, alive: bool) -> None:
        """The twin's liveliness token came or went (Zenoh callback)."""
        self.twin_watch.token(alive, time.monotonic())

    def twin_there(self) -> bool:
        """False once the twin's token has been gone for twin_gone_grace_s (a router restart's blink is not)."""
        return self.twin_watch.there(time.monotonic())

    def pt(self, msg: Control, timeout_s: float | None = None) -> ControlReply:
        """One pt/control query, bounded by `timeout_s` (pt_timeout_s where None)."""
        return self._one(self.keys.pt_control, msg, ControlReply,
                         self.settings.pt_timeout_s if timeout_s is None else timeout_s)

    def twin(self, op: str, msg: Message | None, reply: type[M]) -> M:
        """One twin call; a twin killed while it works (a snapshot, a sync) fails the call within
        twin_gone_grace_s of its token going, not after twin_timeout_s."""
        key, timeout, asked = self.keys.twin(op), self.settings.twin_timeout_s, time.monotonic()
        replies = self.svc.collect_while(key, self.svc.start_request(key, msg, timeout), reply, self.twin_there)
        if not replies:  # Zenoh ends a query at once when no queryable (or no longer one) can answer it
            raise RemoteError(f"{key}: no answer (the query ended after {time.monotonic() - asked:.1f} s of "
                              f"{timeout:g} s without a reply)")
        return replies[0]

    def router_connected(self) -> bool:
        return self.svc.router_connected()

    def rsus_alive(self) -> int:
        replies = self.svc.session.liveliness().get(self.keys.alive_all("rsu"),
                                                    timeout=self.settings.rsu_count_timeout_s)
        return sum(1 for r in replies if r.ok)

    def pt_alive(self) -> bool:
        replies = self.svc.session.liveliness().get(self.keys.alive("pt", "pt"),
                                                    timeout=self.settings.pt_alive_timeout_s)
        return any(r.ok for r in replies)

    def _one(self, key: str, msg: Message | None, reply: type[M], timeout: float) -> M:
        replies = self.svc.request(key, msg, reply, timeout=timeout)
        if not replies:
            raise RemoteError(f"{key}: no answer within {timeout:g} s")
        return replies[0]


@dataclass(frozen=True)
class BusView:
    """What /api/v1/status shows of the other processes, as the status thread last asked them."""

    pt: ControlReply | None
    pt_error: str  # why the last question to the PT failed ("" when it answered)
    pt_at: float  # time.monotonic() of the PT's last answer
    twin: TwinStatus | TwinUnavailable
    rsus: int


# ---- the controller -----------------------------------------------------------------------------
def method_of(name: str, policy: str) -> MethodSpec:
    """The method the orchestrator drives: a learning row learns with the PT's policy where that one learns."""
    spec = parse_method(name)
    if spec.learning and policy != spec.policy and load_policy(policy).learns:
        return parse_method(name, policy)
    return spec


class Orchestrator:
    def __init__(self, link: Link, info: RunInfo, settings: OrchestratorSettings):
        self.link, self.keys, self.settings = link, link.keys, settings
        self.info = info
        self.sc = Scenario.model_validate(info.scenario)
        self.lockstep = info.clock == "lockstep"
        self.spec = method_of(settings.method, info.policy)
        # realtime: a sync lands as soon as the twin has trained, not at its sync time
        self.protocol = TwinProtocol(self.sc, info.seed, self.spec, info.time_scale, lands_at_sync_time=self.lockstep)
        self.schedule = self.protocol.schedule
        self.detector = self.protocol.detector or ChangeDetector(self.sc.detector)  # /api/v1/status shows its state
        # detection: each tick's observed stream, from the metrics callback to the controller, in tick order
        self.observations: queue.Queue[tuple[TickMetrics, bool]] = queue.Queue(maxsize=OBSERVATIONS_MAX)
        self.observe_armed = False  # a hold at the next boundary is armed for the protocol's requests
        self.done: Done | None = None
        # every task, job and event, persisted as it arrives; tasks.csv is exported from it
        self.metrics = MetricsExporter([p.name for p in self.sc.phases], link.rejects.reasons)
        self.ledger = Ledger(settings.out / LEDGER_FILE if settings.out is not None else ":memory:", info.run_id)
        # a restarted orchestrator of this run (same PT, same output directory) takes up what was recorded
        self.events: list[EventView] = [EventView.model_validate(e) for e in self.ledger.events()]
        self.jobs: dict[str, JobView] = {j: JobView.model_validate(v) for j, v in self.ledger.jobs().items()}
        self.taken_up_tick = self.ledger.last_tick()[0]  # 0 for a fresh run
        self.monitor = LiveMonitor(self.sc, self.ledger.tasks())  # the dashboard's
        self.dashboard_state = CachedState(self._dashboard_state, DashboardSettings().stream_period_s / 2)
        self.replayed_ticks = 0  # ticks of the PT's metrics history recorded before (by a predecessor)
        self.detector_tick = 0  # the last tick handed to the detector (the metrics callback's)
        self.observed_tick = 0  # the last tick the detector has seen (the controller's)
        self._done_seen: float | None = None  # time.monotonic() when the controller first saw the PT's end
        # holds up to this tick are over (a predecessor's; one start() resumed): the PT's history repeats them
        self.held_through = self.taken_up_tick if self.ledger.has_tick(self.taken_up_tick) else -1
        self.lock = threading.Lock()  # events, jobs: read by REST, written by callbacks and the loop
        self.stop = threading.Event()
        self.held: queue.Queue[Held] = queue.Queue()
        self.requests: queue.Queue[tuple[str, TwinPlan]] = queue.Queue()  # REST and detector jobs, in order
        self.submitting = threading.Lock()  # the queue's bound is checked and a job queued as one step
        self.armed: dict[str, TwinPlan] = {}  # the queued job whose trigger hold is armed (one at most)
        self.train_deadlines: dict[str, float] = {}  # job -> time.monotonic() by which it must have trained
        self.started = False  # resumed from the PT's start hold
        self.started_at = time.monotonic()  # run.json's wall_s: this orchestrator's time on the run
        self.pt_watch = PtWatch(settings.pt_lost_after_s)  # services.orchestrator.peers: is the PT lost?
        self.resume_owed: Held | None = None  # a hold whose resume did not reach the PT: asked again
        self.holder = uuid.uuid4().hex[:16]  # this process, as the holder of the holds it arms (their ids name it)
        self.holds_armed = 0
        self._resume_asked_at = 0.0  # time.monotonic() of the last try
        self.incomplete: str | None = None  # why the run ended before its end, if it did
        self.outputs_written = False
        self.controller_error: str | None = None  # set if the controller loop died: the process is not live
        self.on_controller_death: Callable[[], None] = lambda: None  # main: stop serving, exit non-zero
        self.holds_seen = 0  # holds taken from the queue (the fault point counts them)
        self._lease_failing = False  # the last renewal failed (logged once per streak)
        self.bus_view: BusView | None = None  # what /api/v1/status shows of the PT, twin and RSUs (status thread)
        self.whatifs = WhatIfDesk(link, self.sc, self.spec.learning, self.twin_free, self.vehicles_now,
                                  settings.whatif_deadline_s, settings.whatif_poll_s)
        self._write_lock = threading.Lock()

    # ---- Zenoh callbacks: decode and store only -------------------------------------------------
    def on_metrics(self, payload: bytes) -> None:
        try:
            m = self._this_run(decode(payload, TickMetrics))
            if any(t.phase >= len(self.sc.phases) for t in m.tasks):  # it indexes the phase table
                raise ProtoError(f"TickMetrics: a task's phase is not one of the scenario's {len(self.sc.phases)}")
            if len(m.server_rate_hz) != self.sc.n_servers:
                raise ProtoError(f"TickMetrics: {len(m.server_rate_hz)} server rates, expected {self.sc.n_servers}")
            if m.server_load_cycles and len(m.server_load_cycles) != self.sc.n_servers:  # the dashboard indexes it
                raise ProtoError(f"TickMetrics: {len(m.server_load_cycles)} server loads, "
                                 f"expected {self.sc.n_servers}")
        except ProtoError as exc:
            self.link.rejects.reject(self.keys.metrics_tasks, str(exc))
            return
        recorded = self.ledger.tick_incarnation(m.tick)
        if recorded is not None and m.incarnation > recorded:  # a resumed PT ran this tick again: it replaces it
            self.ledger.record_tick(m.tick, m.t, m.generated_total, [TaskRecord(**t.model_dump()) for t in m.tasks],
                                    m.incarnation)
        elif recorded is not None and m.tick <= self.taken_up_tick:
            self.replayed_ticks += 1  # the PT's history of a tick a predecessor recorded: the detector's, the curve's
            self.monitor.observe_learning(m)
        else:
            refused = self.ledger.record_tick(m.tick, m.t, m.generated_total,
                                              [TaskRecord(**t.model_dump()) for t in m.tasks], m.incarnation)
            self.metrics.observe_tick(m)
            self.monitor.observe_tick(m)
            if refused:
                self.link.rejects.reject(self.keys.metrics_tasks, f"tasks {refused[:5]} are recorded already: not again")
        if self.protocol.detector is not None and m.tick > self.detector_tick:  # in tick order (history, then live)
            self.detector_tick = m.tick
            try:  # a tick its predecessor handled teaches the detector, but triggers nothing again
                self.observations.put_nowait((m, m.tick > self.taken_up_tick))
            except queue.Full:
                self.link.rejects.reject(self.keys.metrics_tasks, f"{OBSERVATIONS_MAX} ticks wait for the detector")

    def on_held(self, payload: bytes) -> None:
        try:
            held = self._this_run(decode(payload, Held))
        except ProtoError as exc:
            self.link.rejects.reject(self.keys.pt_held, str(exc))
            return
        if not self._over(held):
            self.held.put(held)

    def _over(self, held: Held) -> bool:
        """A hold of the PT's history that is over already (a predecessor's, or one the PT has gone past); a resumed
        PT's holds are new whatever their tick."""
        return held.tick <= self.held_through and not any(h.kind == "resume" for h in held.holds)

    def on_done(self, payload: bytes) -> None:
        try:
            self.done = self._this_run(decode(payload, Done))
        except ProtoError as exc:
            self.link.rejects.reject(self.keys.pt_done, str(exc))

    def on_fleet(self, payload: bytes) -> None:
        try:
            self.monitor.observe_fleet(self._this_run(decode(payload, FleetPositions)))
        except ProtoError as exc:
            self.link.rejects.reject(self.keys.pt_fleet, str(exc))

    def on_twin_progress(self, payload: bytes) -> None:
        try:
            self.monitor.observe_twin(decode(payload, TwinJob))
        except ProtoError as exc:
            self.link.rejects.reject(self.keys.twin_progress, str(exc))

    def on_rsu_alive(self, key: str, alive: bool) -> None:
        """An RSU's liveliness token came or went (Zenoh callback): the dashboard shows it up or down."""
        name = key.rsplit("/", 1)[-1]
        if name.isdigit():
            self.monitor.observe_rsu(int(name), alive)

    def on_pt_alive(self, alive: bool) -> None:
        """The PT's liveliness token came or went (Zenoh callback): a PT gone before its run's end, and not back
        within pt_lost_after_s, is lost (`PtWatch`)."""
        if self.done is not None or self.outputs_written:
            return
        if self.pt_watch.token(alive, time.monotonic()):
            if alive:
                log.warning("the PT's token is back")
            else:
                log.warning("the PT's token is gone before the run's end: the run ends incomplete unless it is back "
                            "within %g s", self.settings.pt_lost_after_s)

    def _this_run(self, msg: M) -> M:
        """`msg` if it is from this run's PT; a restarted PT's messages belong to another run."""
        if msg.run_id != self.info.run_id:
            raise ProtoError(f"{type(msg).__name__}: from run {msg.run_id}, not this run {self.info.run_id}")
        return msg

    # ---- jobs -----------------------------------------------------------------------------------
    # ---- the twin protocol's port (twinloop.protocol.TwinPort) ----------------------------------------
    def new_job(self, source: Source, reason: str) -> str:
        job_id = f"{source}-{uuid.uuid4().hex[:8]}"
        job = JobView(job_id=job_id, source=source, reason=reason, state="queued")
        with self.lock:
            self.jobs[job_id] = job
        self.ledger.save_job(job_id, job.model_dump(mode="json"))
        return job_id

    def submit(self, plan: TwinPlan, source: Source, reason: str) -> str:
        """Queue a REST or detector job; the controller arms one at a time, while the twin is free. A full
        queue (max_queued_jobs) raises JobQueueFull and records no job."""
        with self.submitting:
            if self.requests.qsize() >= self.settings.max_queued_jobs:
                raise JobQueueFull(f"{self.settings.max_queued_jobs} twin jobs are queued already: try again later")
            job_id = self.new_job(source, reason)
            self.requests.put((job_id, plan))
        return job_id

    def _move(self, job_id: str, event: JobEvent, **changes) -> None:
        """The job's state changes by `event` (services.orchestrator.jobs: JobTransitionError where it cannot)."""
        with self.lock:
            current = self.jobs[job_id]
            job = self.jobs[job_id] = current.model_copy(update={**changes, "state": next_state(current.state, event)})
        self.ledger.save_job(job_id, job.model_dump(mode="json"))
        if job.state in ("synced", "failed"):
            self.metrics.observe_job(job.state, job.twin)

    def trigger(self, job: TwinJobSlot, reason: str) -> int:
        """The twin snapshots Phi at this hold and starts training (lockstep: the sync's hold is armed)."""
        snap = self.link.twin("snapshot", TwinTrigger(job_id=job.job_id, trigger_index=job.index,
                                                      t_dt_s=job.plan.t_dt_s, multi=job.plan.multi, reason=reason),
                              TwinJob)
        if snap.snapshot_t != job.trigger_t:  # the sync time counts from the hold's time
            raise RemoteError(f"the twin's snapshot is at t={snap.snapshot_t}, the hold at t={job.trigger_t}")
        self.link.twin("train", TwinJobRequest(job_id=job.job_id), TwinJob)
        self.train_deadlines[job.job_id] = time.monotonic() + self.settings.train_deadline_s
        self._move(job.job_id, "train", trigger_t=job.trigger_t, sync_t=job.sync_t, twin=snap)
        if self.lockstep and job.sync_t > job.trigger_t:  # (paused: the protocol lands it in this very hold)
            self.link.pt(Control(op="hold_at", t=job.sync_t, hold=self._new_hold("sync", job.job_id)))
        return snap.vehicles

    def sync(self, job: TwinJobSlot) -> int:
        """Once the twin has trained the job, it pushes the agents back."""
        while not self._training_over(job.job_id):
            if self.stop.wait(self.settings.sync_poll_s):
                raise RemoteError("stopping")
        done = self.link.twin("sync", TwinJobRequest(job_id=job.job_id), TwinJob)
        self._move(job.job_id, "sync", synced_agents=done.synced_agents, twin=done)
        return done.synced_agents

    def exploit(self) -> None:
        self.link.pt(Control(op="set_temperature", value=self.sc.agent.temperature_min))

    def landed(self, t: float | None) -> float:
        # realtime: the sync landed between ticks, not in a hold: the PT checkpoints at once, so that no resume from
        # an older checkpoint undoes it
        return t if t is not None else self.link.pt(Control(op="checkpoint")).t

    def skipped(self, job_id: str, t: float) -> None:
        self._move(job_id, "skip", trigger_t=t, error="the twin is busy with an earlier job")

    def failed(self, job_id: str, exc: Exception) -> None:
        if isinstance(exc, RunEnded):  # not an error: the reason is the whole story
            self._move(job_id, "fail", error=str(exc))
            return
        log.error("twin job %s failed", job_id, exc_info=exc)
        self._move(job_id, "fail", error=repr(exc))

    def event(self, event: TwinEvent) -> None:
        with self.lock:
            self.events.append(event)
        self.ledger.add_event(event.record())

    def twin_free(self) -> bool:
        """No twin job is open here: a what-if may start (services.orchestrator.whatifs)."""
        return self.schedule.busy is None and not self.armed and self.requests.empty() and self.done is None

    def vehicles_now(self) -> int | None:
        """The fleet's size as the status thread last saw it (None before its first answer)."""
        bus = self.bus_view
        return len(bus.pt.vehicles) if bus is not None and bus.pt is not None else None

    def _dashboard_state(self) -> DashboardState:
        events = [EventMark(method=self.spec.name, kind=e.kind, time_s=e.time_s, job=e.job) for e in self.event_list()]
        done = self.done
        counters = CountersView(rejected_payloads=dict(self.link.rejects.counts), ledger=self.ledger.view())
        if (tick := self.monitor.tick) is not None:
            counters = counters.model_copy(update={"late_decisions": tick.late_decisions,
                                                   "lost_states": tick.lost_states,
                                                   "restored_states": tick.restored_states})
        busy = self.schedule.busy
        return self.monitor.state(self.spec.name, self.label, self.info.seed, self.job_list(), busy.job_id if busy else None, events,
                                  counters, done=done is not None or self.outputs_written,
                                  incomplete=self.incomplete if self.outputs_written else None)

    def job_list(self) -> list[JobView]:
        with self.lock:
            return list(self.jobs.values())

    def event_list(self) -> list[EventView]:
        with self.lock:
            return list(self.events)

    # ---- the controller loop --------------------------------------------------------------------
    def run(self, wait_for_twin: Callable[[], object] = lambda: None) -> None:
        """The controller: wait for the twin, start the run, then step until stopped. It never ends quietly: if
        anything escapes it, `controller_error` says what, /healthz answers 503, and the process exits non-zero
        (compose and `twinloop up` start it again; the PT's hold ends by its lease, which nobody renews now)."""
        try:
            wait_for_twin()
            self.start()
            while not self.stop.is_set():
                self.step()
        except Exception as exc:
            self.controller_error = repr(exc)
            log.exception("the controller stopped: the orchestrator exits")
            self.stop.set()
            self.on_controller_death()

    def renew_lease(self) -> None:
        """Renew the lease on the holds this orchestrator arms (bounded by pt_timeout_s; raises on failure)."""
        self.link.pt(Control(op="renew", value=self.settings.lease_s, holder=self.holder))

    def _first_renewal(self) -> None:
        """The lease's first renewal, asked again while the PT is still starting (up to pt_wait_s)."""
        deadline = time.monotonic() + self.settings.pt_wait_s
        while True:
            try:
                self.renew_lease()
                return
            except RemoteError:
                if time.monotonic() > deadline or self.stop.wait(self.settings.lease_renew_s):
                    raise

    def keep_lease(self, controller: threading.Thread) -> None:
        """The lease thread: renew every lease_renew_s while the controller lives (a dead one renews nothing)."""
        while not self.stop.is_set() and controller.is_alive():
            try:
                self.renew_lease()
                if self._lease_failing:
                    log.warning("the lease is renewed again")
                self._lease_failing = False
            except Exception as exc:
                if not self._lease_failing:
                    log.warning("renewing the lease failed (asked again every %g s): %s", self.settings.lease_renew_s, exc)
                self._lease_failing = True
            self.stop.wait(self.settings.lease_renew_s)

    def refresh_status(self) -> None:
        """Ask the PT, the twin and the RSUs' tokens what /api/v1/status shows (the status thread, every
        status_refresh_s): no REST request waits on the bus. A PT that does not answer keeps its last answer."""
        try:  # briefly: a PT stuck in a long tick must not hold back the twin's and the RSUs' part
            pt, pt_error, pt_at = self.link.pt(Control(op="status"), self.settings.status_pt_timeout_s), "", \
                time.monotonic()
        except Exception as exc:
            last = self.bus_view
            pt, pt_error, pt_at = (last.pt, str(exc), last.pt_at) if last else (None, str(exc), 0.0)
        try:
            twin: TwinStatus | TwinUnavailable = self.link.twin("status", None, TwinStatus)
        except Exception as exc:
            twin = TwinUnavailable(error=str(exc))
        self.bus_view = BusView(pt=pt, pt_error=pt_error, pt_at=pt_at, twin=twin, rsus=self.link.rsus_alive())

    def refresh_status_until_stopped(self) -> None:
        while not self.stop.is_set():
            try:
                self.refresh_status()
            except Exception:  # the next pass asks again; REST shows how old the last answer is
                log.exception("refreshing the status failed")
            self.stop.wait(self.settings.status_refresh_s)

    def status_view(self) -> StatusView:
        """/api/v1/status from the status thread's last answers and this process's own records; raises
        RemoteError while the PT has not answered within pt_timeout_s (or never)."""
        bus = self.bus_view
        if bus is None or bus.pt is None:
            raise RemoteError(bus.pt_error if bus is not None else "not asked yet")
        age = time.monotonic() - bus.pt_at
        if age > self.settings.pt_timeout_s + self.settings.status_refresh_s:
            raise RemoteError(f"no answer for {age:.0f} s: {bus.pt_error}")
        pt = bus.pt
        return StatusView(
            clock=ClockView(tick=pt.tick, t=pt.t, held=pt.held, done=pt.done, incarnation=pt.incarnation),
            phase=PhaseView(index=pt.phase, name=self.sc.phases[pt.phase].name),
            vehicles=pt.vehicles, hosts=pt.hosts, rsus=bus.rsus, late_decisions=pt.late_decisions,
            agent_states=AgentStatesView(lost=pt.lost_states, restored_from_backup=pt.restored_states),
            method=self.spec.name, twin=bus.twin, jobs=self.job_list(),
            detector=DetectorView.model_validate(self.detector.state()), outputs_written=self.outputs_written,
            rejected_payloads=dict(self.link.rejects.counts), pt_rejected_payloads=pt.rejected_payloads,
            ledger=self.ledger.view(), status_age_s=round(age, 3),
        )  # fmt: skip

    def start(self) -> None:
        """Arm the scheduled holds still ahead of the PT's clock, then let the run start (the PT starts held, so
        they precede tick 1). A restarted orchestrator first settles the jobs its predecessor left open and
        never arms a hold in the past (it would trigger at the wrong time)."""
        self._first_renewal()  # before any hold is armed: the lease covers them from the first
        now = self.link.pt(Control(op="status"))
        self._settle_inherited_jobs()
        past = [t for t in self.schedule.pending_triggers if t <= now.t]
        self.schedule.pending_triggers = [t for t in self.schedule.pending_triggers if t > now.t]
        for t in past:
            if not any(j.source == "scheduled" and j.trigger_t == t for j in self.jobs.values()):
                job_id = self.new_job("scheduled", "scheduled")
                self._move(job_id, "skip", trigger_t=t,
                          error=f"the run was at t = {now.t:g} s when this orchestrator started")
        for t in self.schedule.pending_triggers:
            self.link.pt(Control(op="hold_at", t=t, hold=self._new_hold("scheduled")))
        if self.protocol.detector is not None and self.lockstep:  # the first tick's boundary
            self._arm_boundary(now.t + self.sc.step_s / 2)
        if now.held:
            self.started = True
            self.held_through = max(self.held_through, now.tick)
            self.link.pt(Control(op="resume", hold_ids=now.held_ids))
        else:  # a hold of the tick it is in is over (or, at tick 0, the start hold still to come)
            self.held_through = max(self.held_through, now.tick - 1)

    def _settle_inherited_jobs(self) -> None:
        """Jobs a predecessor left unfinished cannot be taken up (their holds and the twin's schedule went with
        it): each fails, and one in training is cancelled in the twin, which frees it."""
        for job in list(self.jobs.values()):
            if job.state in OPEN:
                self._move(job.job_id, "fail", error=f"the orchestrator restarted while it was {job.state}")
                if job.state == "training":
                    self._cancel(job.job_id)

    def step(self) -> None:
        """One pass: a hold first; else the detector's ticks, a resume still owed, (realtime) the busy job's sync once
        trained, or the next queued job."""
        try:
            held = self.held.get(timeout=self.settings.sync_poll_s)
        except queue.Empty:
            held = None
        if held is not None:
            if self._over(held):  # taken from the history before start() knew the PT's tick
                return
            self.holds_seen += 1
            if self.holds_seen == self.settings.fault_at_hold:
                raise InjectedFault(f"the fault point at hold {self.holds_seen} (t = {held.t:g} s)")
            self.resume_owed = None  # a newer hold: the PT left the one it was owed a resume for
            try:
                self.handle_hold(held)
            except Exception:  # the controller must live on: the PT waits for its resume
                log.exception("handling the hold at t=%g (%s) failed", held.t, held.holds)
                self._resume_after_failure(held)
            return
        self._observe_waiting()
        if self.protocol.requests and not self.observe_armed:  # realtime: a detection needs a boundary of its own
            self._arm_boundary()
        elif self.resume_owed is not None:
            self._resume_again(self.resume_owed)
        elif (slot := self.schedule.busy) is not None:
            if not self.lockstep:
                self._sync_when_trained(slot)
        elif not self.armed and not self.requests.empty():
            self._arm(*self.requests.get())
        if self.done is not None and self.held.empty() and not self.outputs_written and self._all_ticks_in():
            if self.done.incomplete is not None:
                self._record_failed(self.done)
            self.finish(self.done.incomplete)
        elif self.done is None and not self.outputs_written and self.pt_watch.due(time.monotonic()) and \
                self.link.router_connected():
            self._declare_pt_lost_unless_there()

    def _declare_pt_lost_unless_there(self) -> None:
        """Past the deadline, the last two questions before the run ends as lost: does a liveliness query find the
        PT's token, has the PT answered the status thread since its token went (`PtWatch.decide`)."""
        view = self.bus_view
        answered = view.pt_at if view is not None and view.pt is not None else None
        state = self.pt_watch.decide(self.link.pt_alive(), answered, time.monotonic())
        if state == "up":
            log.warning("the PT's token is there when asked: the run goes on")
        elif state == "gone":
            log.warning("the PT's token is still gone, but the PT answered %.1f s ago: the run goes on",
                        time.monotonic() - (answered or 0.0))
        else:
            last = self.ledger.last_tick()
            self.finish(f"the PT was lost after t = {last[1]:g} s (tick {last[0]}): its liveliness token is gone")

    def _all_ticks_in(self) -> bool:
        """Whether every task the PT's ticks reported is recorded (a restarted orchestrator may get the end, and
        the newest ticks, before the history of the ticks it missed: the count of tasks recorded says it, not the
        newest tick's generated total), or the wait for them is over (what is missing shows as unaccounted)."""
        if self._done_seen is None:
            self._done_seen = time.monotonic()
        assert self.done is not None
        expected = self.done.tasks - len(self.done.failed_tasks)
        view = self.ledger.view()
        return view.completed + view.failed >= expected or \
            time.monotonic() > self._done_seen + self.settings.done_wait_s

    def handle_hold(self, held: Held) -> None:
        """The tick boundary the PT holds at goes to the twin protocol (syncs, triggers, a paused sync, in its order),
        after every tick before it has been observed (detection); then the PT resumes. A hold for a job this
        controller does not know is counted (under pt/held) and ignored."""
        if {h.kind for h in held.holds} == {"start"} and self.started:
            return  # the start hold start() already resumed from, seen late
        self.started = True
        if any(h.kind == "resume" for h in held.holds):
            self._take_up_resumed_pt(held)
        for h in held.holds:
            if h.kind == "sync" and (self.schedule.busy is None or self.schedule.busy.job_id != h.job_id):
                self.link.rejects.reject(self.link.keys.pt_held, f"sync of unknown job {h.job_id}: ignored")
            elif h.kind == "trigger":
                plan = self.armed.pop(h.job_id, None)
                if plan is None:
                    self.link.rejects.reject(self.link.keys.pt_held, f"trigger of unknown job {h.job_id}: ignored")
                    continue
                with self.lock:
                    reason = self.jobs[h.job_id].reason
                self.protocol.request(h.job_id, plan, "rest", reason)
            elif h.kind == "observe":
                self.observe_armed = False
        if self.protocol.detector is not None:
            self._observe_through(held.tick - 1)
        self.protocol.at_boundary(held.t, self)
        if self.protocol.detector is not None and self.lockstep:  # every boundary: a detection triggers at the next
            self._arm_boundary(held.t + self.sc.step_s / 2)
        self._resume(held)

    def _observe_waiting(self) -> None:
        """Hand every tick the metrics callback has queued to the protocol's detector."""
        while True:
            try:
                m, act = self.observations.get_nowait()
            except queue.Empty:
                return
            self.observed_tick = m.tick
            det = self.protocol.observe(m.t, m.tasks, m.server_rate_hz, m.vehicles, self, act)
            if det is not None:
                log.info("detector fired at t=%g on %s (%+.0f %%)%s", det.t, det.feature, 100 * det.change,
                         "" if act else ": its predecessor handled it")

    def _observe_through(self, tick: int) -> None:
        """Lockstep: the ticks up to `tick` observed before their boundary's decisions (their metrics left the PT
        before its hold; they may still be on their way here, for at most observe_wait_s)."""
        deadline = time.monotonic() + self.settings.observe_wait_s
        self._observe_waiting()
        while self.lockstep and self.observed_tick < tick and time.monotonic() < deadline:
            time.sleep(0.001)
            self._observe_waiting()
        if self.lockstep and self.observed_tick < tick:
            log.warning("the metrics of ticks %d..%d did not come within %g s: the detector decides without them",
                        self.observed_tick + 1, tick, self.settings.observe_wait_s)

    def _arm_boundary(self, t: float | None = None) -> None:
        """Hold the PT at its next tick boundary at or after t (None: its clock now): the protocol's requests (a
        detection) are taken there."""
        if t is None:
            now = self.link.pt(Control(op="status"))
            if now.done:
                return
            t = now.t
        self.link.pt(Control(op="hold_at", t=t, hold=self._new_hold("observe")))
        self.observe_armed = True

    def _take_up_resumed_pt(self, held: Held) -> None:
        """The PT died and resumed from its checkpoint at held.t: the ticks since are undone and will be run again.
        So are the twin jobs triggered since (each fails, its events leave the run's history, the twin drops it, and
        a scheduled trigger is due again, with the same seed); a job triggered before keeps its sync hold, which
        the checkpoint holds. A REST job
        armed meanwhile is armed again at the next boundary."""
        log.warning("the PT resumed from its checkpoint at t = %g s (tick %d, incarnation %d)", held.t, held.tick,
                    held.incarnation)
        self.held_through = held.tick  # holds after the checkpoint come again
        for job_id in self.schedule.rewind(held.t):
            self.train_deadlines.pop(job_id, None)
            with self.lock:  # its trigger (and sync) are no longer in the run's history: the tasks since are replaced
                self.events = [e for e in self.events if e.job != job_id]
            self.ledger.remove_events(job_id)
            if self.jobs[job_id].state in ("training", "synced"):
                self._move(job_id, "undo", error=f"undone: the PT resumed from its checkpoint at t = "
                                                        f"{held.t:g} s, before this job's trigger")
                self._cancel(job_id)
        for job_id, plan in list(self.armed.items()):
            del self.armed[job_id]
            self.requests.put((job_id, plan))
        for event in self.event_list():  # realtime: a sync that landed in the tick the PT died in
            if event.kind == "sync" and event.time_s > held.t + 1e-9 and self.jobs[event.job].state == "synced":
                self._move(event.job, "undo", error=f"synced at t = {event.time_s:g} s, undone: the PT "
                                                           f"resumed from its checkpoint at t = {held.t:g} s")

    def _resume(self, held: Held) -> ControlReply:
        """End the holds of this boundary, by their ids (a PT no longer in them answers ok=False and goes on)."""
        return self.link.pt(Control(op="resume", hold_ids=[h.hold_id for h in held.holds]))

    def _new_hold(self, kind: str, job_id: str | None = None) -> Hold:
        """A hold this orchestrator arms: its id names this process as the holder (its lease alone keeps it)."""
        self.holds_armed += 1
        return Hold(kind=kind, hold_id=f"{self.holder}.{self.holds_armed}", job_id=job_id)

    def _resume_after_failure(self, held: Held) -> None:
        try:
            self._resume(held)
        except Exception:
            log.exception("resume failed; asked again every %g s while the PT is in the hold at t = %g s",
                          self.settings.resume_retry_s, held.t)
            self.resume_owed, self._resume_asked_at = held, time.monotonic()

    def _resume_again(self, owed: Held) -> None:
        """Ask again for the resume that did not reach the PT (a link cut in the hold). It names the holds, so a PT
        that went on by itself after a cut longer than the lease refuses it (ok=False) rather than leave its next
        hold."""
        if time.monotonic() - self._resume_asked_at < self.settings.resume_retry_s:
            return
        self._resume_asked_at = time.monotonic()
        try:
            if self._resume(owed).ok:
                log.warning("the PT is resumed from its hold at t = %g s", owed.t)
            else:
                log.warning("the PT went on from its hold at t = %g s by itself", owed.t)
        except Exception as exc:
            log.warning("the resume of the hold at t = %g s fails again: %s", owed.t, exc)
            return
        self.resume_owed = None

    def _arm(self, job_id: str, plan: TwinPlan) -> None:
        """A REST or detector job: hold the PT at its next tick boundary, where Phi is consistent."""
        try:
            now = self.link.pt(Control(op="status"))
            if now.done:
                raise RemoteError("the run is over")
            self.armed[job_id] = plan
            self.link.pt(Control(op="hold_at", t=now.t, hold=self._new_hold("trigger", job_id)))
            self._move(job_id, "arm")
        except Exception as exc:
            self.armed.pop(job_id, None)
            self._move(job_id, "fail", error=repr(exc))

    def _training_over(self, job_id: str) -> bool:
        """Whether the twin has trained job_id; raises when the job failed there, or when its training passed
        its deadline (the twin is told to cancel it, so its memory is freed and the next job can train)."""
        job = next((j for j in self.link.twin("status", None, TwinStatus).jobs if j.job_id == job_id), None)
        if job is None or job.state == "failed":
            raise RemoteError(job.error if job is not None else f"the twin has no job {job_id}")
        if job.state == "trained":
            return True
        if time.monotonic() > self.train_deadlines.get(job_id, math.inf):
            self._cancel(job_id)
            raise RemoteError(f"training passed its deadline ({self.settings.train_deadline_s:g} s): cancelled")
        return False

    def _cancel(self, job_id: str) -> None:
        """Ask the twin to drop a job that will not sync (bounded by the twin timeout; a failure is logged)."""
        try:
            self.link.twin("cancel", TwinJobRequest(job_id=job_id), TwinJob)
        except Exception:
            log.exception("the twin did not cancel job %s", job_id)

    def _sync_when_trained(self, slot: TwinJobSlot) -> None:
        """Realtime: the sync lands as soon as the twin has trained (the clock does not wait for it)."""
        try:
            if not self._training_over(slot.job_id):
                return
        except Exception as exc:
            self.protocol.fail(slot, exc, self)
            return
        self.protocol.land(slot, None, self)

    def _record_failed(self, done: Done) -> None:
        """A run the PT ended early: its cut tick's tasks go into the ledger as failed, with the PT's reason."""
        tasks = [TaskRecord(**f.model_dump(), action=-1, latency_s=float("nan")) for f in done.failed_tasks]
        self.ledger.record_failed(done.tick, done.t, done.tasks, tasks, done.incomplete or "")
        log.error("the PT ended the run early (%s): %d tasks of its last tick failed", done.incomplete, len(tasks))

    def finish(self, incomplete: str | None = None) -> None:
        """The run ended (`incomplete`: why before its end): a job whose sync can no longer land and every job
        not yet triggered fail; then the outputs are written (what was recorded, marked incomplete if so)."""
        self.incomplete = incomplete
        lost = self.pt_watch.state == "lost"
        self.pt_watch.ended()
        ended = "the run ended" if incomplete is None else \
            "the PT was lost" if lost else "the run ended early"
        if (slot := self.schedule.busy) is not None:
            self.protocol.fail(slot, RunEnded(f"{ended} before its sync"), self)
            self._cancel(slot.job_id)
        waiting = list(self.armed)
        self.armed.clear()
        while not self.requests.empty():
            waiting.append(self.requests.get()[0])
        for job_id in waiting:
            self._move(job_id, "fail", error=f"{ended} before its trigger")
        self.whatifs.end(ended)
        self.write_outputs()

    # ---- records and outputs ------------------------------------------------------------------
    @property
    def label(self) -> str:
        """The method's row name (with the PT's policy where the method does not say it)."""
        return self.spec.label if self.spec.policy == self.info.policy else f"{self.info.policy} ({self.spec.label})"

    def run_records(self) -> RunRecords:
        """Every task recorded so far (the ledger's, in task_id order) and every event: what the output writer
        takes."""
        with self.lock:
            events = [e.model_dump(exclude_none=True) for e in self.events]
        return RunRecords(self.spec.name, self.info.seed, self.ledger.tasks(), events)

    def phase_rows(self) -> list[dict]:
        names = [p.name for p in self.sc.phases]
        return report.phase_table(report.task_columns([self.run_records()], names), [self.spec.name], names)

    def write_outputs(self) -> None:
        """Write the run's outputs once; `outputs_written` turns true only when every file is complete."""
        with self._write_lock:
            if self.outputs_written:
                return
            if self.settings.out is not None:
                run, jobs = self.run_records(), self.job_list()
                services = ServicesRecord(
                    label=self.label, jobs=[j.model_dump(mode="json") for j in jobs], detector=self.detector.state(),
                    rejected_payloads=dict(self.link.rejects.counts), ledger=self.ledger.view().model_dump(),
                    incomplete=self.incomplete, replayed_ticks=self.replayed_ticks,
                    pt=None if self.done is None or self.done.status is None
                    else self.done.status.model_dump(mode="json", exclude={"vehicles"}))
                curve = self.monitor.curve
                written = curves.write_run_curves(self.settings.out, {(self.spec.name, self.info.seed): {
                    "physical": curve}} if not curve.empty else {})
                meta = one_run(self.sc, self.spec, self.info.seed, self.info.time_scale,
                               time.monotonic() - self.started_at, len(run.records), run.events,
                               synced_twin_jobs(jobs), services, [*report.OUTPUTS, *written],
                               {} if curve.empty else
                               curve.summary([p.start_s for p in self.sc.phases], [p.name for p in self.sc.phases]))
                report.write_run_outputs(self.settings.out, [p.name for p in self.sc.phases],
                                         [p.start_s for p in self.sc.phases[1:]], self.sc.duration_s, [run],
                                         {self.spec.name: self.label}, meta.model_dump(mode="json"))
                log.info("wrote %d tasks to %s", len(run.records), self.settings.out)
            self.outputs_written = True


# ---- REST ---------------------------------------------------------------------------------------
def make_app(orch: Orchestrator) -> FastAPI:
    # /docs and /redoc load their scripts and styles from this service (fastapi-offline), never from a CDN: the
    # API docs work on an air-gapped edge site
    app = FastAPIOffline(title="TwinLoop orchestrator", version="1",
                  description="Digital-twin triggers, jobs, live metrics and results of a TwinLoop deployment.")
    # a page on another site that rebinds its name to 127.0.0.1 sends its own Host: answered with 400
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(orch.settings.answered_hosts))

    def require_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Security(BEARER)]) -> None:
        expected = orch.settings.rest_token
        if expected is None:
            return
        if credentials is None or not hmac.compare_digest(credentials.credentials.encode(), expected.encode()):
            raise HTTPException(401, "this route needs the deployment's REST token (Authorization: Bearer ...)",
                                headers={"WWW-Authenticate": "Bearer"})

    @app.get("/healthz", responses={503: {"model": Problem, "description": "the controller loop has stopped"}})
    def healthz() -> Health:
        if orch.controller_error is not None:
            raise HTTPException(503, f"the controller stopped: {orch.controller_error}")
        return Health()

    @app.get("/api/v1/status", responses={503: {"model": Problem, "description": "the PT does not answer"}})
    def status() -> StatusView:
        """The run as the status thread last saw it (`status_age_s` ago; it asks every status_refresh_s)."""
        try:
            return orch.status_view()
        except RemoteError as exc:
            raise HTTPException(503, f"the PT does not answer: {exc}") from None

    def trigger(req: TriggerRequest) -> TriggerAccepted:
        if orch.done is not None:
            raise HTTPException(409, "the run has ended; no more twin jobs")
        plan = orch.schedule.plan(req.t_dt_s, multi=req.scenarios > 1, exploit=req.exploit)
        try:
            return TriggerAccepted(job_id=orch.submit(plan, "rest", req.reason), state="queued")
        except JobQueueFull as exc:
            raise HTTPException(429, str(exc), headers={"Retry-After": "5"}) from None

    # the body's model names the `scenarios` this run takes, so the published schema is what the route accepts
    trigger.__annotations__["req"] = trigger_request(len(orch.sc.twin.multi_scenarios))
    app.post("/api/v1/twin/trigger", status_code=202, dependencies=[Depends(require_token)], responses={
        400: {"model": Problem, "description": "the body is not JSON"},
        401: {"model": Problem, "description": "a REST token is set and the request does not carry it"},
        409: {"model": Problem, "description": "the run has ended"},
        429: {"model": Problem, "description": "max_queued_jobs twin jobs are queued already"},
        422: {"model": ValidationProblem, "description": "a field out of range or of another type, an unknown "
                                                         "field, or `scenarios` neither 1 nor the length of the "
                                                         "scenario's what-if list"}})(trigger)  # fmt: skip

    @app.get("/api/v1/twin/jobs")
    def jobs() -> list[JobView]:
        return orch.job_list()

    @app.get("/api/v1/twin/jobs/{job_id}", responses={404: {"model": Problem, "description": "no such job"}})
    def job(job_id: str) -> JobView:
        with orch.lock:
            if job_id not in orch.jobs:
                raise HTTPException(404, f"no job {job_id!r}")
            return orch.jobs[job_id]

    @app.get("/api/v1/metrics/phases")
    def phases() -> list[PhaseRow]:
        return [PhaseRow.model_validate({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                         for k, v in row.items()}) for row in orch.phase_rows()]

    @app.get("/api/v1/tasks")
    def tasks() -> list[TaskMetric]:
        """Every task recorded so far, in task_id order."""
        return [TaskMetric(**asdict(r)) for r in orch.run_records().records]  # the wire form of a TaskRecord

    @app.get("/api/v1/events")
    def events() -> list[EventView]:
        """Every twin trigger, sync and skipped trigger so far, in the order they happened."""
        return orch.event_list()

    @app.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
    def metrics() -> Response:
        """Prometheus text exposition: tasks and latency per phase, the tick's legs, late decisions, vehicles
        per host, RSU backlogs and rates, twin job times and sizes, rejected payloads per key and reason."""
        return Response(orch.metrics.render(), media_type=CONTENT_TYPE)

    app.include_router(whatif_routes(orch.whatifs, require_token))
    dashboard.mount(app, orch.sc, orch.dashboard_state, live=lambda: not orch.outputs_written)
    return app


def main(argv: list[str] | None = None) -> int:
    settings = OrchestratorSettings.parse(argv)
    setup_logging(settings.log, "orchestrator", settings.log_format)
    svc = Service.of("orchestrator", settings)
    link = ZenohLink(svc, settings)
    orch = Orchestrator(link, fetch_run_info(svc), settings)
    keys = svc.keys
    # with the PT's history: a restarted orchestrator (or one cut off by a router restart) gets what it missed
    for key, callback, history in ((keys.metrics_tasks, orch.on_metrics, True), (keys.pt_held, orch.on_held, True),
                                   (keys.pt_done, orch.on_done, True)):
        svc.subscribe(key, lambda sample, callback=callback: callback(sample.payload.to_bytes()), history=history)
    svc.watch_alive(keys.alive("pt", "pt"), orch.on_pt_alive)
    svc.watch_alive(keys.alive("twin", "twin"), link.on_twin_alive)
    svc.token(keys.alive("orchestrator", "orchestrator"))  # who is up (healthchecks, the dashboard's peers)
    # the dashboard's: droppable monitoring, no history
    svc.subscribe(keys.pt_fleet, lambda sample: orch.on_fleet(sample.payload.to_bytes()))
    svc.subscribe(keys.twin_progress, lambda sample: orch.on_twin_progress(sample.payload.to_bytes()))
    svc.watch_tokens(keys.alive_all("rsu"), orch.on_rsu_alive)

    def wait_for_twin() -> None:  # REST answers while the twin is still starting
        svc.wait_alive(keys.alive_all("twin"), 1, timeout=settings.twin_wait_s)

    server = uvicorn.Server(uvicorn.Config(make_app(orch), host=settings.host, port=settings.port,
                                           log_level="warning", timeout_graceful_shutdown=settings.shutdown_grace_s))
    controller = threading.Thread(target=orch.run, args=(wait_for_twin,), name="controller", daemon=True)
    orch.on_controller_death = lambda: setattr(server, "should_exit", True)
    controller.start()
    threading.Thread(target=orch.keep_lease, args=(controller,), name="lease", daemon=True).start()
    threading.Thread(target=orch.refresh_status_until_stopped, name="status", daemon=True).start()
    threading.Thread(target=orch.whatifs.run, args=(orch.stop,), name="whatif", daemon=True).start()
    server.run()  # handles SIGTERM/SIGINT itself
    orch.stop.set()
    svc.stop.set()
    if orch.done is not None and not orch.outputs_written:
        orch.write_outputs()
    orch.ledger.close()
    svc.close()
    return 1 if orch.controller_error is not None else 0
