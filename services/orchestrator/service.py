"""orchestrator: decides when the twin runs and exposes the REST API (FastAPI + uvicorn).

Modes: `scheduled` (k triggers per phase at the scenario's offsets: the paper's protocol), `detect` (the
change detector on observed streams; never reads pt/phase), `manual` (REST only). Every trigger, whatever
its source, runs the same job: hold the PT at a tick boundary, twin snapshot, resume, twin train; the sync
lands n_scenarios x T_DT / speedup simulated seconds later (lockstep: the PT holds there until it is done;
realtime: as soon as training ends). It collects every task from metrics/tasks and, when the run ends,
writes the same outputs as `twinloop experiment` (tasks.csv, table.md/csv, figures, run.json).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import uvicorn
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel, Field

from proto import ProtoError, decode
from proto.messages import (
    Clock,
    Control,
    ControlReply,
    Done,
    Held,
    TickMetrics,
    TwinJob,
    TwinJobRequest,
    TwinStatus,
    TwinTrigger,
)
from services.common import RemoteError, Service, add_common_args, fetch_run_info, setup_logging
from services.orchestrator.detector import ChangeDetector
from twinloop import report
from twinloop.scenario import Scenario

log = logging.getLogger("twinloop.orchestrator")


# ---- REST contract ------------------------------------------------------------------------------
class TriggerRequest(BaseModel):
    t_dt_s: float | None = Field(None, gt=0, le=100_000, description="twin training budget (simulated s)")
    scenarios: int = Field(1, ge=1, le=16, description="1: single scenario; more: the scenario's multi list")
    exploit: bool = Field(False, description="agents act at tau_min after the sync")
    reason: str = Field("manual", max_length=200)


class TriggerAccepted(BaseModel):
    job_id: str
    state: str


class JobView(BaseModel):
    job_id: str
    source: str
    reason: str
    state: str
    trigger_t: float | None = None
    sync_t: float | None = None
    synced_agents: int = 0
    twin: dict | None = None
    error: str = ""


class Orchestrator:
    def __init__(self, svc: Service, mode: str, k: int | None, t_dt: float | None, multi: bool, exploit: bool,
                 out: Path | None):
        self.svc, self.keys = svc, svc.keys
        self.info = fetch_run_info(svc)
        self.sc = Scenario.model_validate(self.info.scenario)
        self.mode, self.k, self.t_dt, self.multi, self.exploit = mode, k, t_dt, multi, exploit
        self.out = out
        self.clock: Clock | None = None
        self.done: Done | None = None
        self.tasks: list = []
        self.events: list[dict] = []
        self.jobs: dict[str, JobView] = {}
        self.lock = threading.Lock()
        self.held: queue.Queue[Held] = queue.Queue()
        self.requests: queue.Queue[tuple[str, TriggerRequest, str]] = queue.Queue()
        self.detector = ChangeDetector()
        self.pending_sync: list[tuple[float, str, TriggerRequest]] = []  # (sync time, job id, request)
        self._requests_armed: dict[str, TriggerRequest] = {}
        self.outputs_written = False
        self._write_lock = threading.Lock()
        svc.subscribe(self.keys.pt_clock, self._on_clock)
        svc.subscribe(self.keys.metrics_tasks, self._on_metrics)
        svc.subscribe(self.keys.pt_held, self._on_held_sample)
        svc.subscribe(self.keys.pt_done, self._on_done)

    # ---- Zenoh callbacks: decode and store only -------------------------------------------------
    def _on_clock(self, sample) -> None:
        try:
            self.clock = decode(sample.payload.to_bytes(), Clock)
        except Exception as exc:
            self.svc.rejects.reject(self.keys.pt_clock, str(exc))

    def _on_metrics(self, sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), TickMetrics)
            if any(t.phase >= len(self.sc.phases) for t in m.tasks):  # it indexes the phase table
                raise ProtoError(f"TickMetrics: a task's phase is not one of the scenario's {len(self.sc.phases)}")
            if len(m.server_rate_hz) != self.sc.n_servers:
                raise ProtoError(f"TickMetrics: {len(m.server_rate_hz)} server rates, expected {self.sc.n_servers}")
        except Exception as exc:
            self.svc.rejects.reject(self.keys.metrics_tasks, str(exc))
            return
        with self.lock:
            self.tasks.extend(m.tasks)
        if self.mode == "detect":
            det = self.detector.observe(m.t, [x.demand_cycles for x in m.tasks], [x.data_bits for x in m.tasks],
                                        [x.latency_s for x in m.tasks], float(sum(m.server_rate_hz)), m.vehicles)
            if det is not None:
                log.info("detector fired at t=%g on %s (%+.0f %%)", det.t, det.feature, 100 * det.change)
                self.submit(TriggerRequest(t_dt_s=self.t_dt,
                                           scenarios=len(self.sc.twin.multi_scenarios) if self.multi else 1,
                                           exploit=self.exploit, reason=f"detected {det.feature}"), "detect")

    def _on_held_sample(self, sample) -> None:
        try:
            self.held.put(decode(sample.payload.to_bytes(), Held))
        except Exception as exc:
            self.svc.rejects.reject(self.keys.pt_held, str(exc))

    def _on_done(self, sample) -> None:
        try:
            self.done = decode(sample.payload.to_bytes(), Done)
        except Exception as exc:
            self.svc.rejects.reject(self.keys.pt_done, str(exc))

    # ---- control --------------------------------------------------------------------------------
    def pt(self, op: str, **kw) -> ControlReply:
        return self.svc.request(self.keys.pt_control, Control(op=op, **kw), ControlReply, timeout=30)[0]

    def twin(self, op: str, msg, reply=TwinJob):
        return self.svc.request(self.keys.twin(op), msg, reply, timeout=120)[0]

    def submit(self, req: TriggerRequest, source: str) -> str:
        job_id = f"{source}-{uuid.uuid4().hex[:8]}"
        with self.lock:
            self.jobs[job_id] = JobView(job_id=job_id, source=source, reason=req.reason, state="queued")
        self.requests.put((job_id, req, source))
        return job_id

    def _set(self, job_id: str, **kw) -> None:
        with self.lock:
            self.jobs[job_id] = self.jobs[job_id].model_copy(update=kw)

    def run(self) -> None:
        """The controller loop: arm the schedule, start the run, then handle holds, triggers and syncs
        one at a time (the PT tells why it holds: "scheduled", "trigger <job>", "sync <job>")."""
        self.svc.wait_alive(self.keys.alive_all("twin"), 1)
        lockstep = self.info.clock == "lockstep"
        if self.mode == "scheduled" and self.k is not None:
            for t in self.sc.trigger_times(self.k):
                self.pt("hold_at", t=t, reason="scheduled")
        if self.pt("status").held:  # started held, so the holds above are armed before tick 1
            while not self.held.empty():
                self.held.get()
            self.pt("resume")
        while not self.svc.stop.is_set():
            try:
                held = self.held.get(timeout=0.05)
            except queue.Empty:
                held = None
            if held is not None:
                try:
                    self._on_held(held, lockstep)
                except Exception:  # the controller must live on: the PT waits for its resume
                    log.exception("handling the hold at t=%g (%s) failed", held.t, held.reason)
                    self._resume_after_failure()
            elif not self.requests.empty() and not self.pending_sync and not self._requests_armed:
                self._arm(*self.requests.get())  # REST/detector jobs wait for the twin, one armed at a time
            elif self.pending_sync and not lockstep:  # realtime: sync as soon as training is done
                self._sync_when_ready(*self.pending_sync.pop(0))
            if self.done is not None and not self.pending_sync and not self.outputs_written:
                self.write_outputs()

    def _arm(self, job_id: str, req: TriggerRequest, source: str) -> None:
        """A REST or detector trigger: hold the PT at its next tick boundary, where Phi is consistent."""
        try:
            now = self.pt("status")
            if now.done:
                raise RemoteError("the run is over")
            self._requests_armed[job_id] = req
            self.pt("hold_at", t=now.t, reason=f"trigger {job_id}")
            self._set(job_id, state="waiting for a tick boundary")
        except Exception as exc:
            self._requests_armed.pop(job_id, None)
            self._set(job_id, state="failed", error=repr(exc))

    def _resume_after_failure(self) -> None:
        try:
            self.pt("resume")
        except Exception:
            log.exception("resume failed; the PT stays held until a resume reaches it")

    def _on_held(self, held: Held, lockstep: bool) -> None:
        reasons = [r.strip() for r in held.reason.split(";")]
        for r in reasons:
            if r.startswith("sync "):
                job_id = r.split(" ", 1)[1]
                i = next((i for i, p in enumerate(self.pending_sync) if p[1] == job_id), None)
                if i is None:
                    log.warning("hold for the sync of unknown job %s: ignored", job_id)
                    continue
                self._sync_when_ready(*self.pending_sync.pop(i))
        for r in reasons:
            if r == "scheduled":
                req = TriggerRequest(t_dt_s=self.t_dt, scenarios=len(self.sc.twin.multi_scenarios) if self.multi else 1,
                                     exploit=self.exploit, reason="scheduled")
                job_id = f"scheduled-{uuid.uuid4().hex[:8]}"
                with self.lock:
                    self.jobs[job_id] = JobView(job_id=job_id, source="scheduled", reason="scheduled", state="queued")
                self._trigger(job_id, req, lockstep)
            elif r.startswith("trigger "):
                job_id = r.split(" ", 1)[1]
                if job_id not in self._requests_armed:
                    log.warning("hold for the trigger of unknown job %s: ignored", job_id)
                    continue
                self._trigger(job_id, self._requests_armed.pop(job_id), lockstep)
        self.pt("resume")

    def _trigger(self, job_id: str, req: TriggerRequest, lockstep: bool) -> None:
        """At a hold: snapshot, start training, arm the sync."""
        if self.pending_sync:  # a scheduled trigger while the twin is busy is skipped, as in the reference
            # the twin is still busy with an earlier job (the reference skips such a trigger too)
            self._set(job_id, state="skipped", error="the twin is busy with an earlier job")
            self.events.append({"kind": "skipped", "time_s": self.clock.t if self.clock else 0.0, "job": job_id})
            return
        try:
            multi = req.scenarios > 1
            snap = self.twin("snapshot", TwinTrigger(job_id=job_id, t_dt_s=req.t_dt_s, multi=multi,
                                                    reason=req.reason))
            self.twin("train", TwinJobRequest(job_id=job_id))
            n_scen = len(self.sc.twin.multi_scenarios) if multi else 1
            sync_t = snap.snapshot_t + n_scen * snap.t_dt_s / self.sc.twin.speedup
            self._set(job_id, state="training", trigger_t=snap.snapshot_t, sync_t=sync_t, twin=snap.model_dump())
            self.events.append({"kind": "trigger", "time_s": snap.snapshot_t, "job": job_id})
            self.pending_sync.append((sync_t, job_id, req))
            if lockstep:
                self.pt("hold_at", t=sync_t, reason=f"sync {job_id}")
        except Exception as exc:
            log.exception("trigger %s failed", job_id)
            self._set(job_id, state="failed", error=repr(exc))

    def _sync_when_ready(self, sync_t: float, job_id: str, req: TriggerRequest) -> None:
        try:
            while True:
                st = self.twin("status", None, TwinStatus)
                job = next(j for j in st.jobs if j.job_id == job_id)
                if job.state in ("trained", "failed"):
                    break
                time.sleep(0.05)
            if job.state == "failed":
                raise RemoteError(job.error)
            done = self.twin("sync", TwinJobRequest(job_id=job_id))
            if req.exploit:
                self.pt("set_temperature", value=self.sc.agent.temperature_min)
            t_now = self.clock.t if self.clock else sync_t
            self.events.append({"kind": "sync", "time_s": max(sync_t, t_now), "job": job_id,
                                "agents": done.synced_agents})
            self._set(job_id, state="synced", synced_agents=done.synced_agents, twin=done.model_dump())
        except Exception as exc:
            log.exception("sync %s failed", job_id)
            self._set(job_id, state="failed", error=repr(exc))

    # ---- metrics and outputs ------------------------------------------------------------------
    def records(self) -> dict[str, np.ndarray]:
        with self.lock:
            tasks = list(self.tasks)
        names = [p.name for p in self.sc.phases]
        cols = {c: [] for c in report.TASK_COLUMNS}
        for t in tasks:
            row = {"method": "services", "seed": self.info.seed, "phase_name": names[t.phase], **t.model_dump()}
            for c in cols:
                cols[c].append(row[c])
        return {c: np.array(v) for c, v in cols.items()}

    def phase_rows(self) -> list[dict]:
        return report.phase_table(self.records(), ["services"], [p.name for p in self.sc.phases])

    def write_outputs(self) -> None:
        """Write the run's outputs once; `outputs_written` turns true only when every file is complete."""
        with self._write_lock:
            if not self.outputs_written:
                self._write_outputs()
                self.outputs_written = True

    def _write_outputs(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with self.lock:
            tasks = sorted(self.tasks, key=lambda t: t.task_id)
        names = [p.name for p in self.sc.phases]
        report.write_tasks_csv(self.out / "tasks.csv", [
            {"method": "services", "seed": self.info.seed, "phase_name": names[t.phase], **t.model_dump()}
            for t in tasks])  # fmt: skip
        tasks_cols = report.read_tasks_csv(self.out / "tasks.csv")
        if len(tasks_cols["task_id"]):
            label = {"services": f"{self.info.policy} ({self.mode}{f', k={self.k}' if self.k else ''})"}
            rows = report.phase_table(tasks_cols, ["services"], names)
            report.write_table(rows, self.out, label)
            report.plot_phase_means(rows, self.out / "phase_means.png", label)
            report.plot_trajectory(tasks_cols, ["services"], self.out / "trajectory.png",
                                   [p.start_s for p in self.sc.phases[1:]], {"services": self.events},
                                   bin_s=max(self.sc.duration_s / 35, 1.0), labels=label)
        events = {"events": self.events, "jobs": [j.model_dump() for j in self.jobs.values()],
                  "detector": self.detector.state(), "rejected_payloads": dict(self.svc.rejects.counts)}
        tmp = self.out / "events.json.tmp"  # written last and renamed: its presence means the outputs are whole
        tmp.write_text(json.dumps(events, indent=1))
        tmp.replace(self.out / "events.json")
        log.info("wrote %d tasks to %s", len(tasks), self.out)


def make_app(orch: Orchestrator) -> FastAPI:
    app = FastAPI(title="TwinLoop orchestrator", version="1",
                  description="Digital-twin triggers, jobs and live metrics of a TwinLoop deployment.")

    @app.get("/healthz")
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/api/v1/status")
    def status() -> dict:
        try:
            pt = orch.pt("status").model_dump()
        except Exception as exc:
            raise HTTPException(503, f"the PT does not answer: {exc}") from None
        rsus = len([r for r in orch.svc.session.liveliness().get(orch.keys.alive_all("rsu"), timeout=2) if r.ok])
        try:
            twin = orch.twin("status", None, TwinStatus).model_dump()
        except Exception as exc:
            twin = {"error": str(exc)}
        with orch.lock:
            jobs = [j.model_dump() for j in orch.jobs.values()]
        return {"clock": {"tick": pt["tick"], "t": pt["t"], "held": pt["held"], "done": pt["done"]},
                "phase": {"index": pt["phase"], "name": orch.sc.phases[pt["phase"]].name},
                "vehicles": pt["vehicles"], "hosts": pt["hosts"], "rsus": rsus,
                "late_decisions": pt["late_decisions"],
                "agent_states": {"lost": pt["lost_states"], "restored_from_backup": pt["restored_states"]},
                "mode": orch.mode, "twin": twin,
                "jobs": jobs, "detector": orch.detector.state(), "outputs_written": orch.outputs_written,
                "rejected_payloads": dict(orch.svc.rejects.counts)}

    @app.post("/api/v1/twin/trigger", status_code=202)
    def trigger(req: TriggerRequest) -> TriggerAccepted:
        if orch.done is not None:
            raise HTTPException(409, "the run has ended; no more twin jobs")
        if req.scenarios > 1 and req.scenarios != len(orch.sc.twin.multi_scenarios):
            raise HTTPException(422, f"scenarios must be 1 or {len(orch.sc.twin.multi_scenarios)} (the scenario's list)")
        job_id = orch.submit(req, "rest")
        return TriggerAccepted(job_id=job_id, state="queued")

    @app.get("/api/v1/twin/jobs")
    def jobs() -> list[JobView]:
        with orch.lock:
            return list(orch.jobs.values())

    @app.get("/api/v1/twin/jobs/{job_id}")
    def job(job_id: str) -> JobView:
        with orch.lock:
            if job_id not in orch.jobs:
                raise HTTPException(404, f"no job {job_id!r}")
            return orch.jobs[job_id]

    @app.get("/api/v1/metrics/phases")
    def phases() -> list[dict]:
        rows = orch.phase_rows()
        return [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()} for r in rows]

    return app


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="orchestrator", description=__doc__)
    p.add_argument("--mode", choices=["scheduled", "detect", "manual"], default="scheduled")
    p.add_argument("--k", type=int, default=None, help="scheduled: triggers per phase")
    p.add_argument("--t-dt", type=float, default=None, help="T_DT per trigger (simulated s)")
    p.add_argument("--multi", action="store_true")
    p.add_argument("--exploit", action="store_true")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--out", default=None, help="write tasks.csv and events.json here when the run ends")
    add_common_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, "orchestrator")
    svc = Service("orchestrator", args.connect, args.deployment)
    orch = Orchestrator(svc, args.mode, args.k, args.t_dt, args.multi, args.exploit,
                        Path(args.out) if args.out else None)
    server = uvicorn.Server(uvicorn.Config(make_app(orch), host=args.host, port=args.port, log_level="warning"))
    threading.Thread(target=orch.run, name="controller", daemon=True).start()
    server.run()  # handles SIGTERM/SIGINT itself
    svc.stop.set()
    if orch.done is not None and not orch.outputs_written:
        orch.write_outputs()
    svc.close()
    return 0
