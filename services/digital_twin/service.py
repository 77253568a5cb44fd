"""digital_twin: Algorithm 1 as a service.

Keys in:
  twin/snapshot (TwinTrigger)    acquire Phi over Zenoh: the world from pt/snapshot, every RSU's (f_j, L_j)
                                 at that tick, every agent's blob from agent/<vid>/state -> a job
  twin/train (TwinJobRequest)    rebuild the core engine from Phi and train T_DT simulated seconds (single or
                                 multi-scenario) in a background thread; progress on twin/progress
  twin/sync (TwinJobRequest)     push every trained agent back (agent/<vid>/state with a blob); each agent
                                 validates and applies it whole, then acknowledges
  twin/whatif (WhatIfAsk)        answer a what-if (twinloop.whatif) from the last job's Phi or a fresh one, in a child
                                 process (services.digital_twin.whatif); a job's snapshot preempts it
  twin/whatif_result, twin/whatif_cancel (WhatIfRequest)   the what-if's record with its outcomes; stop it
  twin/status                    the jobs, the last what-if (without its outcomes)
The twin's SUMO runs in this process (libsumo: one simulation per process); one training at a time. The seed
of the n-th job and what a sync carries are the core's rules (`twinloop.schedule`), as in the in-process
methods; n is the orchestrator's schedule's count (`TwinTrigger.trigger_index`), so a restarted twin, or a trigger
undone by a resumed PT, trains as the undisturbed run would. `DigitalTwin` holds no Zenoh: it reaches the PT, the
RSUs and the agents through a `TwinTransport` (`ZenohTwinTransport`, or a fake in the unit tests).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import ClassVar, NoReturn, Protocol

import numpy as np
from pydantic import Field, PositiveFloat

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.messages import (
    Ack,
    Estimate,
    Prediction,
    RsuStatus,
    RsuStatusRequest,
    TwinJob,
    TwinJobRequest,
    TwinScenario,
    TwinStatus,
    TwinTrigger,
    WhatIfAsk,
    WhatIfRequest,
    WhatIfRun,
    WorldSnapshot,
)
from services.common import RemoteError, Service, fetch_run_info, query_payload, setup_logging
from services.digital_twin.whatif import WhatIfRunner
from services.settings import ServiceSettings
from twinloop.curves import write_tensorboard
from twinloop.estimate import ObservedTotals
from twinloop.policies import DEFAULT_POLICY, AgentStateError, load_policy
from twinloop.scenario import Scenario
from twinloop.schedule import twin_seed
from twinloop.twin import TwinResult, train_in_twin
from twinloop.whatif import WhatIfError
from twinloop.world import Snapshot, VehicleSnapshot

log = logging.getLogger("twinloop.twin")


class TwinSettings(ServiceSettings):
    """Everything the twin is told (services.settings: each a flag and a TWINLOOP_ variable)."""

    prog: ClassVar[str] = "digital_twin"

    world_timeout_s: PositiveFloat = 30.0
    """pt/snapshot, and every RSU's status at the snapshot's tick"""
    agent_timeout_s: PositiveFloat = 30.0
    """one agent/<vid>/state GET (snapshot) or SET (sync)"""
    agent_window: int = Field(64, ge=1)
    """agent states in flight at once (snapshot GETs, sync SETs), a sliding window: each is ~1-2 MB, and a whole
    fleet at once is GBs held in the router and the twin (docs/benchmarks.md, twin_cycle and first_touch)"""
    cancel_wait_s: PositiveFloat = 30.0
    """a cancelled job's training stops at its next progress report: wait this long"""
    curves_dir: str | None = None
    """each job's training curves as TensorBoard event files here (twin-<job>-<scenario>; none: not written)"""


class TwinTransport(Protocol):
    """How the twin reaches the PT, the RSUs and the agents. Every call is bounded and raises RemoteError."""

    def world(self) -> WorldSnapshot:
        """The PT's world at the tick it holds."""

    def check_servers(self, world: WorldSnapshot) -> list[int]:
        """Ask every RSU for its queue at the world's tick; the RSUs that did not answer it as the PT's snapshot
        has it (missing, or another rate or backlog) are counted, and returned."""

    def agent_blobs(self, vids: list[str]) -> Iterator[tuple[str, bytes]]:
        """(vehicle, its agent blob) as each arrives; a vehicle nobody answers for, asked again, is left out and
        counted under its key."""

    def bad_blob(self, vid: str, exc: ProtoError | AgentStateError) -> NoReturn:
        """Count a malformed blob under the vehicle's key and raise a RemoteError: the snapshot fails."""

    def push_blobs(self, blobs: Iterable[tuple[str, bytes]], applied: dict[str, bool]) -> None:
        """Send each (vehicle, blob), taken from `blobs` only as it is sent; `applied` gets, per vehicle as its
        answer comes, whether its agent applied it (what it holds when a send fails half-way is exact)."""

    def progress(self, job: TwinJob) -> None:
        """Publish a job's progress (monitoring)."""


AGENT_ASKS, AGENT_ASK_AGAIN_S = 3, 0.25  # a snapshot's GET of an agent nobody answered: asked again after 0.25, 0.5 s


class ZenohTwinTransport:
    def __init__(self, svc: Service, settings: TwinSettings):
        self.svc, self.settings, self.keys = svc, settings, svc.keys
        self.progress_pub = svc.publisher(self.keys.twin_progress)

    def world(self) -> WorldSnapshot:
        """The PT's world, and from it the sessions that answer for each agent and RSU."""
        replies = self.svc.request(self.keys.pt_snapshot, None, WorldSnapshot, timeout=self.settings.world_timeout_s)
        if not replies:
            raise RemoteError(f"{self.keys.pt_snapshot}: no answer")
        world, k = replies[0], self.keys
        self.svc.repliers.told({k.agent_state(v): z for v, z in world.agent_sessions.items()}, f"{k.root}/agent/")
        self.svc.repliers.told({k.rsu(j): z for j, z in enumerate(world.server_sessions) if z}, f"{k.root}/rsu/")
        return world

    def check_servers(self, world: WorldSnapshot) -> list[int]:
        # one query per RSU, all in flight at once: each status only from its RSU's session, and about it
        request = RsuStatusRequest(tick=world.tick)
        calls = {j: self.svc.start_request(self.keys.rsu_status(j), request, timeout=self.settings.world_timeout_s)
                 for j in range(len(world.server_rate_hz))}
        differing = []
        for j, replies in calls.items():
            key = self.keys.rsu_status(j)
            try:
                got = self.svc.collect(key, replies, RsuStatus, replier=self.keys.rsu(j))
            except RemoteError as exc:
                got, why = [], str(exc)
            else:
                why = "no answer"
            expected = (j, world.tick, world.server_rate_hz[j], world.server_load_cycles[j])
            if got and all((s.server, s.tick, s.rate_hz, s.load_cycles) == expected for s in got):
                continue
            if got:
                why = f"RsuStatus {got[0].model_dump()} is not the PT's (server, tick, rate, backlog) {expected}"
            self.svc.rejects.reject(key, f"status: {why}")
            differing.append(j)
        return differing

    def agent_blobs(self, vids: list[str]) -> Iterator[tuple[str, bytes]]:
        unanswered = []
        for vid, replies in self._windowed((vid, None) for vid in vids):
            if blobs := self.svc.collect(self.keys.agent_state(vid), replies, None, replier=self.keys.agent_state(vid)):
                yield vid, blobs[0]
            else:
                unanswered.append(vid)
        # a vehicle placed just before the hold: its host's queryable may not have reached the router when the
        # window asked; asked again, each at most AGENT_ASKS times (a held PT moves no vehicle meanwhile)
        for attempt in range(1, AGENT_ASKS):
            if not unanswered:
                return
            time.sleep(AGENT_ASK_AGAIN_S * attempt)
            again, unanswered = unanswered, []
            for vid, replies in self._windowed((vid, None) for vid in again):
                if blobs := self.svc.collect(self.keys.agent_state(vid), replies, None,
                                             replier=self.keys.agent_state(vid)):
                    yield vid, blobs[0]
                else:
                    unanswered.append(vid)
        for vid in unanswered:  # left out of Phi: its agent keeps learning on its own, untrained by this job
            self.svc.rejects.reject(self.keys.agent_state(vid), f"snapshot: no answer after {AGENT_ASKS} asks")

    def bad_blob(self, vid: str, exc: ProtoError | AgentStateError) -> NoReturn:
        self.svc.bad_reply(self.keys.agent_state(vid), exc)  # raises BadReply

    def push_blobs(self, blobs: Iterable[tuple[str, bytes]], applied: dict[str, bool]) -> None:
        self.world()  # who holds each agent now: vehicles may have moved since the snapshot
        for vid, replies in self._windowed(blobs):
            try:
                acks = self.svc.collect(self.keys.agent_state(vid), replies, Ack, replier=self.keys.agent_state(vid))
            except RemoteError as exc:
                log.warning("sync of %s rejected: %s", vid, exc, extra={"vid": vid})
                acks = []
            applied[vid] = bool(acks) and acks[0].ok  # nobody answers: the vehicle left since the snapshot

    def _windowed(self, payloads: Iterable[tuple[str, bytes | None]]) -> Iterator[tuple[str, object]]:
        """GET agent/<vid>/state for each (vehicle, payload) (with a payload: a SET), at most `agent_window` in
        flight; yields (vehicle, its pending replies) oldest first, and sends the next only once one is taken. The
        window stays full while neither side holds a fleet of blobs: on this machine's VM, memory a process has
        not used before costs ~10x more to touch (docs/benchmarks.md, first_touch)."""
        in_flight: deque = deque()
        for vid, payload in payloads:
            if len(in_flight) == self.settings.agent_window:
                yield in_flight.popleft()
            in_flight.append((vid, self.svc.start_request(self.keys.agent_state(vid), payload,
                                                          timeout=self.settings.agent_timeout_s)))
        while in_flight:
            yield in_flight.popleft()

    def progress(self, job: TwinJob) -> None:
        self.progress_pub.put(encode(job))


class JobCancelled(Exception):
    """The orchestrator cancelled the job (its training passed its deadline, or the run ended)."""


MAX_HELD_JOBS = 2  # jobs whose Phi or trained agents the twin holds at once (~119 MB each for 65 agents)
MAX_JOB_RECORDS = 1000  # ended jobs whose records it keeps (twin/status)


class DigitalTwin:
    def __init__(self, transport: TwinTransport, sc: Scenario, seed: int, cancel_wait_s: float = 30.0,
                 policy: str = DEFAULT_POLICY, curves_dir: Path | None = None):
        self.transport, self.sc, self.seed = transport, sc, seed
        self.cancel_wait_s, self.curves_dir = cancel_wait_s, curves_dir
        self.cancelled: set[str] = set()
        self.policy_name, self.policy = policy, load_policy(policy)  # the physical agents': the twin trains copies
        self.signature = self.policy.signature(sc)
        self.jobs: dict[str, TwinJob] = {}
        self.snapshots: dict[str, Snapshot] = {}
        self.results: dict[str, TwinResult] = {}
        self.training: threading.Thread | None = None
        self.lock = threading.Lock()
        self.latest: Snapshot | None = None  # the last job's Phi, kept for what-ifs (one more Phi held)
        self.whatifs = WhatIfRunner(sc, seed, policy)
        self.whatif_lock = threading.Lock()  # a what-if starts, or a job preempts it: one at a time
        self.jobs_started = 0

    def _update(self, job_id: str, **changes) -> TwinJob:
        with self.lock:
            job = self.jobs[job_id].model_copy(update=changes)
            self.jobs[job_id] = job
        return job

    # ---- stage 1 --------------------------------------------------------------------------------
    def snapshot(self, trig: TwinTrigger) -> TwinJob:
        if trig.job_id in self.jobs:
            raise ProtoError(f"job {trig.job_id} exists")
        if len(self.snapshots) + len(self.results) >= MAX_HELD_JOBS:  # each holds every agent's full state
            raise ProtoError(f"the twin holds {MAX_HELD_JOBS} jobs' agent states already: sync or cancel one first")
        with self.whatif_lock:  # a what-if never delays a job: stopped before Phi is taken
            self.jobs_started += 1
            if self.whatifs.running:
                self.whatifs.cancel(f"preempted: twin job {trig.job_id} started", "preempted")
        snap, acquired = self._acquire(trig.job_id)
        t_dt = trig.t_dt_s if trig.t_dt_s is not None else self.sc.twin.t_dt_s
        job = TwinJob(job_id=trig.job_id, trigger_index=trig.trigger_index, state="snapshotted", reason=trig.reason,
                      snapshot_t=snap.time_s, vehicles=len(snap.agents), t_dt_s=t_dt, multi=trig.multi, **acquired)
        with self.lock:
            self.jobs[trig.job_id] = job
            for old in [j for j, v in self.jobs.items() if v.state in ("synced", "failed")][:-MAX_JOB_RECORDS]:
                del self.jobs[old]  # the records of ended jobs, the newest kept
        self.snapshots[trig.job_id] = snap
        self.latest = snap
        return job

    def _acquire(self, purpose: str, abandon: Callable[[], bool] = lambda: False) -> tuple[Snapshot, dict]:
        """Phi over the transport: the PT's world, the RSUs' cross-check, every agent's state (decoded as each
        arrives); and how long it took and how large it was (a job's record). Given up (ProtoError) as soon as
        `abandon` says so, between two agents."""
        t0 = time.perf_counter()
        world = self.transport.world()
        if len(world.server_rate_hz) != self.sc.n_servers or len(world.server_load_cycles) != self.sc.n_servers:
            raise ProtoError(f"WorldSnapshot: {len(world.server_rate_hz)} server rates and "
                             f"{len(world.server_load_cycles)} backlogs for {self.sc.n_servers} servers")
        # Phi's servers are the PT's (its mirror is the authority); the RSUs' own answers only cross-check it
        if differing := self.transport.check_servers(world):
            log.warning("%s: RSU(s) %s did not confirm the PT's snapshot of their queues (counted)", purpose, differing)
        t_world = time.perf_counter()
        agents, snapshot_bytes, decoding_s = {}, 0, 0.0
        for vid, blob in self.transport.agent_blobs([v.vid for v in world.vehicles]):  # decoded as each arrives
            if abandon():
                raise ProtoError(f"{purpose}: given up after {len(agents)} agents")
            t_decode = time.perf_counter()
            snapshot_bytes += len(blob)
            try:
                agents[vid] = decode_agent_blob(blob, self.signature, expect_agent=vid)[2]
                self.policy.check_state(self.sc, agents[vid])
            except (ProtoError, AgentStateError) as exc:  # counted under the agent's key; no job is created
                self.transport.bad_blob(vid, exc)
            decoding_s += time.perf_counter() - t_decode
        snap = Snapshot(
            time_s=world.time_s, phase=world.phase, server_xy=np.array(world.server_xy),
            server_rate_hz=np.array(world.server_rate_hz), server_load_cycles=np.array(world.server_load_cycles),
            vehicles=[VehicleSnapshot(**v.model_dump()) for v in world.vehicles],
            arrival_mean_s=world.arrival_mean_s, weights=list(world.weights),
            demand_multiplier=world.demand_multiplier, data_multiplier=world.data_multiplier,
            speed_factor=world.speed_factor, agents=agents,
            observed=ObservedTotals(**world.observed.model_dump()) if world.observed is not None else None,
        )  # fmt: skip
        log.info("%s: snapshot at t=%g s, %d agents, %.3f s (world and RSUs %.3f s, agent states %.3f s of "
                 "which decoding %.3f s)", purpose, world.time_s, len(agents), time.perf_counter() - t0,
                 t_world - t0, time.perf_counter() - t_world, decoding_s, extra={"job": purpose})
        return snap, {"snapshot_wall_s": time.perf_counter() - t0, "snapshot_bytes": snapshot_bytes}

    # ---- stage 2 --------------------------------------------------------------------------------
    def train(self, req: TwinJobRequest) -> TwinJob:
        job = self._job(req.job_id)
        if job.state != "snapshotted":
            raise ProtoError(f"job {job.job_id} is {job.state}, not snapshotted")
        if self.training is not None and self.training.is_alive():
            raise ProtoError("the twin is training another job")
        job = self._update(job.job_id, state="training")
        self.training = threading.Thread(target=self._train, args=(job,), name="twin-train", daemon=True)
        self.training.start()
        return job

    def _train(self, job: TwinJob) -> None:
        snap = self.snapshots[job.job_id]

        def progress(t: float) -> None:
            if job.job_id in self.cancelled:
                raise JobCancelled(f"job {job.job_id} cancelled at {t:g} simulated s")
            self.transport.progress(self._update(job.job_id, progress_sim_s=t))

        t0 = time.perf_counter()
        try:
            result = train_in_twin(self.sc, snap, twin_seed(self.seed, job.trigger_index), job.multi, job.t_dt_s,
                                   progress, self.policy_name)
        except JobCancelled as exc:
            log.warning("%s", exc)
            self._update(job.job_id, state="failed", error=f"cancelled: {exc}")
            return
        except Exception as exc:
            log.exception("job %s failed", job.job_id)
            self._update(job.job_id, state="failed", error=repr(exc))
            return
        finally:
            self.snapshots.pop(job.job_id, None)  # Phi holds every agent's full state: freed once training ends
        if job.job_id in self.cancelled:  # cancelled after its last progress report: its agents are not kept
            self._update(job.job_id, state="failed", error="cancelled after training")
            return
        self.results[job.job_id] = result
        if self.curves_dir is not None:
            for name, curve in result.curves.items():
                write_tensorboard(curve, self.curves_dir / f"twin-{job.job_id}-{name}")
        done = self._update(job.job_id, state="trained", train_wall_s=time.perf_counter() - t0,
                            progress_sim_s=result.sim_s,
                            scenarios=[TwinScenario(**s.__dict__) for s in result.scenarios],
                            estimates={k: Estimate(**v) for k, v in result.estimates.items() if k != "priors"},
                            estimate_priors=result.estimates.get("priors", []),
                            prediction=Prediction(**result.prediction))
        self.transport.progress(done)
        log.info("job %s: trained %g sim-s in %.1f s", job.job_id, result.sim_s, done.train_wall_s, extra={"job": job.job_id})

    # ---- stage 3 --------------------------------------------------------------------------------
    def sync(self, req: TwinJobRequest) -> TwinJob:
        job = self._job(req.job_id)
        if job.state != "trained":
            raise ProtoError(f"job {job.job_id} is {job.state}, not trained")
        self._update(job.job_id, state="syncing")
        t0, sent, applied, sent_bytes = time.perf_counter(), [], {}, 0

        def sending() -> Iterator[tuple[str, bytes]]:  # the transport takes a blob only to send it
            nonlocal sent_bytes
            for vid, blob in self.sync_blobs(self.results.pop(job.job_id)):
                sent.append(vid)
                sent_bytes += len(blob)
                yield vid, blob

        try:
            self.transport.push_blobs(sending(), applied)
        except Exception as exc:  # no retry: the job records exactly which agents hold its state and which may
            log.exception("job %s: sync failed", job.job_id)
            self._update(job.job_id, state="failed", error=f"sync: {exc!r}", **self._sync_record(sent, applied))
            raise
        record = self._sync_record(sent, applied)
        log.info("job %s: synced %d agents (%d not applied)", job.job_id, record["synced_agents"],
                 record["rejected_agents"], extra={"job": job.job_id})
        return self._update(job.job_id, state="synced", sync_wall_s=time.perf_counter() - t0,
                            sync_bytes=sent_bytes, **record)

    @staticmethod
    def _sync_record(sent: list[str], applied: dict[str, bool]) -> dict:
        return {"synced_agents": sum(applied.values()), "rejected_agents": len(applied) - sum(applied.values()),
                "applied_agents": sorted(v for v, ok in applied.items() if ok),
                "unconfirmed_agents": sorted(v for v in sent if v not in applied)}

    def sync_blobs(self, result: TwinResult) -> Iterator[tuple[str, bytes]]:
        """Per trained agent, the blob a sync sends (what the scenario's `twin.sync_carries` says it carries),
        encoded only when the window has room for it."""
        for vid, state in result.agents.items():
            yield vid, encode_agent_blob(vid, 0, self.policy.sync_content(state, self.sc.twin.sync_carries))

    # ---- what-if queries ----------------------------------------------------------------------------
    def whatif(self, ask: WhatIfAsk) -> WhatIfRun:
        """Start answering `ask` (services.digital_twin.whatif) from the last job's Phi or a fresh one, taken
        without a hold (its agents' states may be a few ticks newer than its world). Refused while another runs,
        while a job is open, or when the change does not fit the run; a job that starts meanwhile wins."""
        if self.whatifs.running:
            raise ProtoError(f"what-if {self.whatifs.record.whatif_id} runs: one at a time")
        if open_job := self._open_job():
            raise ProtoError(f"the twin is busy with job {open_job}: a what-if waits for its sync")
        started = self.jobs_started
        if ask.snapshot == "latest":
            if self.latest is None:
                raise ProtoError("the twin has no snapshot yet: ask for a fresh one")
            snap = self.latest
        else:  # a job that starts meanwhile takes the bandwidth: this snapshot stops at once
            snap = self._acquire(f"what-if {ask.whatif_id}", lambda: self.jobs_started != started)[0]
        try:
            ask.change.check(self.sc, len(snap.vehicles))
        except WhatIfError as exc:
            raise ProtoError(str(exc)) from None
        with self.whatif_lock:
            if self.jobs_started != started or self._open_job():
                raise ProtoError("a twin job started while the what-if's snapshot was taken: ask again after it")
            return self.whatifs.start(ask, snap)

    def _open_job(self) -> str | None:
        with self.lock:
            return next((j.job_id for j in self.jobs.values() if j.state not in ("synced", "failed")), None)

    def whatif_result(self, req: WhatIfRequest) -> WhatIfRun:
        record = self.whatifs.record
        if record is None or record.whatif_id != req.whatif_id:
            raise ProtoError(f"no what-if {req.whatif_id} (the twin keeps its last one only)")
        return record

    def whatif_cancel(self, req: WhatIfRequest) -> WhatIfRun:
        self.whatif_result(req)  # refuses another id
        return self.whatifs.cancel("cancelled")

    # ---- cancel -----------------------------------------------------------------------------------
    def cancel(self, req: TwinJobRequest) -> TwinJob:
        """Stop a job that is no longer wanted and free what it holds (Phi, trained agents): its training stops at
        its next progress report (waited for up to `cancel_wait_s`). A syncing job ends on its own; a finished one
        is left as it is."""
        job = self._job(req.job_id)
        if job.state in ("synced", "failed"):
            return job
        if job.state == "syncing":
            raise ProtoError(f"job {job.job_id} is syncing: it ends on its own")
        self.cancelled.add(job.job_id)
        if job.state == "training" and self.training is not None:
            self.training.join(self.cancel_wait_s)
        self.snapshots.pop(job.job_id, None)
        self.results.pop(job.job_id, None)
        if self._job(job.job_id).state != "failed":
            self._update(job.job_id, state="failed", error="cancelled")
        return self._job(job.job_id)

    def _job(self, job_id: str) -> TwinJob:
        if job_id not in self.jobs:
            raise ProtoError(f"no job {job_id}")
        return self.jobs[job_id]

    def status(self, rejected_payloads: dict[str, int] | None = None) -> TwinStatus:
        busy = self.training is not None and self.training.is_alive()
        last = self.whatifs.record
        with self.lock:
            return TwinStatus(busy=busy, jobs=list(self.jobs.values()), rejected_payloads=rejected_payloads or {},
                              whatif=last.model_copy(update={"current": None, "retrained": None}) if last else None)


def main(argv: list[str] | None = None) -> int:
    settings = TwinSettings.parse(argv)
    setup_logging(settings.log, "twin", settings.log_format)
    import torch

    torch.set_num_threads(1)  # tiny per-agent matmuls: one thread is fastest and leaves the cores to the PT
    svc = Service.of("twin", settings)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    twin = DigitalTwin(ZenohTwinTransport(svc, settings), Scenario.model_validate(info.scenario), info.seed,
                       settings.cancel_wait_s, info.policy, settings.curves_dir and Path(settings.curves_dir))
    k = svc.keys
    svc.serve(k.twin("snapshot"), lambda q: encode(twin.snapshot(decode(query_payload(q), TwinTrigger))))
    svc.serve(k.twin("train"), lambda q: encode(twin.train(decode(query_payload(q), TwinJobRequest))))
    svc.serve(k.twin("sync"), lambda q: encode(twin.sync(decode(query_payload(q), TwinJobRequest))))
    svc.serve(k.twin("cancel"), lambda q: encode(twin.cancel(decode(query_payload(q), TwinJobRequest))))
    svc.serve(k.twin("whatif"), lambda q: encode(twin.whatif(decode(query_payload(q), WhatIfAsk))))
    svc.serve(k.twin("whatif_result"), lambda q: encode(twin.whatif_result(decode(query_payload(q), WhatIfRequest))))
    svc.serve(k.twin("whatif_cancel"), lambda q: encode(twin.whatif_cancel(decode(query_payload(q), WhatIfRequest))))
    svc.serve(k.twin("status"), lambda q: encode(twin.status(dict(svc.rejects.counts))), inline=True)
    svc.token(k.alive("twin", "twin"))
    svc.ready()
    log.info("digital twin ready")
    svc.stop.wait()
    twin.whatifs.close()
    svc.close()
    return 0
