"""digital_twin: Algorithm 1 as a service.

Keys in:
  twin/snapshot (TwinTrigger)    acquire Phi over Zenoh: the world from pt/snapshot, every RSU's (f_j, L_j)
                                 at that tick, every agent's blob from agent/<vid>/state -> a job
  twin/train (TwinJobRequest)    rebuild the core engine from Phi and train T_DT simulated seconds (single or
                                 multi-scenario) in a background thread; progress on twin/progress
  twin/sync (TwinJobRequest)     push every trained agent back (agent/<vid>/state with a blob); each agent
                                 validates and applies it whole, then acknowledges
  twin/status                    the jobs
The twin's SUMO runs in this process (libsumo: one simulation per process); one training at a time.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.messages import (
    Ack,
    RsuStatus,
    RsuStatusRequest,
    TwinJob,
    TwinJobRequest,
    TwinStatus,
    TwinTrigger,
    WorldSnapshot,
)
from services.common import (
    RemoteError,
    Service,
    add_common_args,
    fetch_run_info,
    query_payload,
    setup_logging,
)
from twinloop.layout import Layout
from twinloop.scenario import Scenario
from twinloop.twin import TwinResult, train_in_twin
from twinloop.world import STREAM_TWIN, Snapshot, VehicleSnapshot, stream_seed

log = logging.getLogger("twinloop.twin")


class DigitalTwin:
    def __init__(self, svc: Service, sc: Scenario, seed: int):
        self.svc, self.sc, self.seed, self.keys = svc, sc, seed, svc.keys
        self.layout = Layout.of(sc)
        self.jobs: dict[str, TwinJob] = {}
        self.snapshots: dict[str, Snapshot] = {}
        self.results: dict[str, TwinResult] = {}
        self.triggers = 0
        self.training: threading.Thread | None = None
        self.progress_pub = svc.publisher(self.keys.twin_progress)
        self.lock = threading.Lock()

    def _update(self, job_id: str, **changes) -> TwinJob:
        with self.lock:
            job = self.jobs[job_id].model_copy(update=changes)
            self.jobs[job_id] = job
        return job

    # ---- stage 1 --------------------------------------------------------------------------------
    def snapshot(self, trig: TwinTrigger) -> TwinJob:
        if trig.job_id in self.jobs:
            raise ProtoError(f"job {trig.job_id} exists")
        t0 = time.perf_counter()
        world = self.svc.request(self.keys.pt_snapshot, None, WorldSnapshot, timeout=30)[0]
        status = self.svc.request(self.keys.rsu_status_all, RsuStatusRequest(tick=world.tick), RsuStatus,
                                  timeout=30)
        if len(status) != self.sc.n_servers:
            raise RemoteError(f"{len(status)}/{self.sc.n_servers} RSUs answered")
        status.sort(key=lambda s: s.server)
        calls = {v.vid: self.svc.start_request(self.keys.agent_state(v.vid), None, timeout=30) for v in world.vehicles}
        agents, n_bytes = {}, 0
        for vid, replies in calls.items():
            key = self.keys.agent_state(vid)
            blobs = self.svc.collect(key, replies, None)
            if blobs:
                n_bytes += len(blobs[0])
                try:
                    agents[vid] = decode_agent_blob(blobs[0], self.layout, expect_agent=vid)[2]
                except ProtoError as exc:  # counted under the agent's key; no job is created
                    self.svc.bad_reply(key, exc)
        snap = Snapshot(
            time_s=world.time_s, phase=world.phase, server_xy=np.array(world.server_xy),
            server_rate_hz=np.array([s.rate_hz for s in status]),
            server_load_cycles=np.array([s.load_cycles for s in status]),
            vehicles=[VehicleSnapshot(**v.model_dump()) for v in world.vehicles],
            arrival_mean_s=world.arrival_mean_s, weights=list(world.weights),
            demand_multiplier=world.demand_multiplier, data_multiplier=world.data_multiplier,
            speed_factor=world.speed_factor, agents=agents,
        )  # fmt: skip
        t_dt = trig.t_dt_s if trig.t_dt_s is not None else self.sc.twin.t_dt_s
        job = TwinJob(job_id=trig.job_id, trigger_index=self.triggers, state="snapshotted", reason=trig.reason,
                      snapshot_t=world.time_s, vehicles=len(agents), t_dt_s=t_dt, multi=trig.multi,
                      snapshot_wall_s=time.perf_counter() - t0, snapshot_bytes=n_bytes)
        self.triggers += 1
        with self.lock:
            self.jobs[trig.job_id] = job
        self.snapshots[trig.job_id] = snap
        log.info("job %s: snapshot at t=%g s, %d agents, %.3f s", trig.job_id, world.time_s, len(agents),
                 time.perf_counter() - t0)
        return job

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
        seed = stream_seed(self.seed, STREAM_TWIN, 1000 + job.trigger_index)  # as the in-process methods

        def progress(t: float) -> None:
            self._update(job.job_id, progress_sim_s=t)
            self.progress_pub.put(encode(self.jobs[job.job_id]))

        t0 = time.perf_counter()
        try:
            result = train_in_twin(self.sc, snap, seed, job.multi, job.t_dt_s, progress)
        except Exception as exc:
            log.exception("job %s failed", job.job_id)
            self._update(job.job_id, state="failed", error=repr(exc))
            return
        finally:
            del self.snapshots[job.job_id]  # Phi holds every agent's full state: freed once training ends
        self.results[job.job_id] = result
        done = self._update(job.job_id, state="trained", train_wall_s=time.perf_counter() - t0,
                            progress_sim_s=result.sim_s)
        self.progress_pub.put(encode(done))
        log.info("job %s: trained %g sim-s in %.1f s", job.job_id, result.sim_s, done.train_wall_s)

    # ---- stage 3 --------------------------------------------------------------------------------
    def sync(self, req: TwinJobRequest) -> TwinJob:
        job = self._job(req.job_id)
        if job.state != "trained":
            raise ProtoError(f"job {job.job_id} is {job.state}, not trained")
        self._update(job.job_id, state="syncing")
        try:
            return self._sync(job)
        except Exception as exc:  # recorded on the job (its blobs may be partly sent: no retry)
            log.exception("job %s: sync failed", job.job_id)
            self._update(job.job_id, state="failed", error=f"sync: {exc!r}")
            raise

    def _sync(self, job: TwinJob) -> TwinJob:
        t0 = time.perf_counter()
        result = self.results.pop(job.job_id)
        full = self.sc.twin.sync_carries == "full"
        calls = {}
        for vid, state in result.agents.items():
            carried = {k: v for k, v in state.items() if full or k not in ("adam_m", "adam_v", "adam_step", "replay", "replay_ptr")}
            blob = encode_agent_blob(vid, 0, carried, self.layout)
            calls[vid] = self.svc.start_request(self.keys.agent_state(vid), blob, timeout=30)
        synced = rejected = 0
        for vid, replies in calls.items():
            try:
                acks = self.svc.collect(self.keys.agent_state(vid), replies, Ack)
            except RemoteError as exc:
                log.warning("sync of %s rejected: %s", vid, exc)
                rejected += 1
                continue
            if acks and acks[0].ok:
                synced += 1
            else:  # the vehicle left since the snapshot: nobody answers
                rejected += 1
        log.info("job %s: synced %d agents (%d not applied)", job.job_id, synced, rejected)
        return self._update(job.job_id, state="synced", synced_agents=synced, rejected_agents=rejected,
                            sync_wall_s=time.perf_counter() - t0)

    def _job(self, job_id: str) -> TwinJob:
        if job_id not in self.jobs:
            raise ProtoError(f"no job {job_id}")
        return self.jobs[job_id]

    def status(self) -> TwinStatus:
        busy = self.training is not None and self.training.is_alive()
        with self.lock:
            return TwinStatus(busy=busy, jobs=list(self.jobs.values()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="digital_twin", description=__doc__)
    add_common_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, "twin")
    import torch

    torch.set_num_threads(1)
    svc = Service("twin", args.connect, args.deployment)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    twin = DigitalTwin(svc, Scenario.model_validate(info.scenario), info.seed)
    k = svc.keys
    svc.serve(k.twin("snapshot"), lambda q: encode(twin.snapshot(decode(query_payload(q), TwinTrigger))))
    svc.serve(k.twin("train"), lambda q: encode(twin.train(decode(query_payload(q), TwinJobRequest))))
    svc.serve(k.twin("sync"), lambda q: encode(twin.sync(decode(query_payload(q), TwinJobRequest))))
    svc.serve(k.twin("status"), lambda q: encode(twin.status()), inline=True)
    svc.token(k.alive("twin", "twin"))
    svc.ready()
    log.info("digital twin ready")
    svc.stop.wait()
    svc.close()
    return 0
