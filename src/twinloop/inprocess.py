"""One method for one seed on the in-process engine, the twin protocol's port in this process included."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from twinloop.checkpoint import save_agents
from twinloop.curves import LearningCurve
from twinloop.engine import Engine, Snapshot, TaskRecord
from twinloop.manifest import TwinJobRecord
from twinloop.methods import MethodSpec
from twinloop.offline import FROZEN, OfflineAgents, online_checkpoint
from twinloop.protocol import TwinEvent, TwinProtocol
from twinloop.scenario import Scenario, ScenarioError
from twinloop.schedule import TwinJobSlot
from twinloop.twin import TwinWorker


class InProcessTwin:
    """The twin protocol's port in this process: a `TwinWorker` trains, the engine's agents take the sync."""

    def __init__(self, engine: Engine, twin: TwinWorker, events: list[dict], twin_jobs: list[TwinJobRecord],
                 curves: dict[str, LearningCurve]):
        self.engine, self.twin, self.events, self.twin_jobs, self.curves = engine, twin, events, twin_jobs, curves
        self.jobs = 0

    def new_job(self, source: str, reason: str) -> str:
        self.jobs += 1
        return f"{source}-{self.jobs}"

    def trigger(self, job: TwinJobSlot, reason: str) -> int:
        snap = self.engine.snapshot()
        self.twin.submit(self.engine.sc, snap, job.seed, job.plan.multi, job.plan.t_dt_s, self.engine.policy_name)
        return len(snap.vehicles)

    def sync(self, job: TwinJobSlot) -> int:
        result = self.twin.result()
        e = self.engine
        synced = [vid for vid in result.agents if vid in e.agents]
        for vid in synced:  # each agent applies its state whole or not at all (validated first)
            e.agents.apply_sync(vid, e.policy_class.sync_content(result.agents[vid], e.sc.twin.sync_carries))
        self.twin_jobs.append(TwinJobRecord(job_id=job.job_id, trigger=job.index, sim_s=result.sim_s,
                                            wall_s=result.wall_s, scenarios=[s.__dict__ for s in result.scenarios],
                                            estimates=result.estimates, prediction=result.prediction))
        self.curves.update({f"twin-{job.job_id}-{name}": curve for name, curve in result.curves.items()})
        return len(synced)

    def exploit(self) -> None:
        self.engine.temperature_override = self.engine.sc.agent.temperature_min

    def landed(self, t: float | None) -> float:
        return self.engine.t

    def skipped(self, job_id: str, t: float) -> None:
        pass  # the event says it

    def failed(self, job_id: str, exc: Exception) -> None:
        raise exc  # in this process a twin that fails is a bug: the run stops with it

    def event(self, event: TwinEvent) -> None:
        self.events.append(event.record())


class WarmupCheckpoint:
    """An engine hook (before_tasks) that leaves an Online run's agents as they were at the end of its warm-up
    (its first phase) at `path`, for `offline-warmup`: at the first tick past the warm-up, every agent seen in it,
    removed ones included. No agent learns between a tick's end and the next tick's hooks, so these are the
    weights after the warm-up's last tick; the vehicles that join at this tick never saw the warm-up."""

    def __init__(self, path: Path):
        self.path = path
        self.joined = 0  # vehicles that joined by the last warm-up tick (arrival numbers below this)
        self.saved = False

    def __call__(self, e: Engine) -> None:
        if self.saved:
            return
        if e.phase == 0:
            self.joined = e.world.vehicle_counter
            return
        fleet = e.fleet
        present = {vid: e.agents.export_state(vid)
                   for vid, number in zip(fleet.ids, fleet.number.tolist(), strict=True) if number < self.joined}
        save_agents(self.path, {**e.removed_agents, **present},
                    {"scenario": e.sc.name, "seed": e.seed, "time_s": e.t, "phase": 0})
        self.saved = True


@dataclass
class MethodResult:
    method: str
    seed: int
    records: list[TaskRecord]
    events: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    twin: list[TwinJobRecord] = field(default_factory=list)  # each twin job that synced
    curves: dict[str, LearningCurve] = field(default_factory=dict)  # "physical", and each synced twin job's
    snapshot: Snapshot | None = None  # Phi where the run was stopped early (`snapshot_at_s`)


def run_method(
    sc: Scenario,
    spec: MethodSpec,
    seed: int,
    time_scale: float = 1.0,
    checkpoint_dir: Path | None = None,
    progress=None,
    warmup_agents: bool = False,
    snapshot_at_s: float | None = None,
) -> MethodResult:
    """Run one method for one seed on the physical side (in this process) from t = 0 to the end; an Online run
    leaves its agents in `checkpoint_dir` at the end, and with `warmup_agents` at the warm-up's end too.
    `snapshot_at_s`: stop at the first tick boundary at or after it instead and return Phi there (`snapshot`: the
    run as it was, a twin job still training then not landed; twinloop.whatif asks its questions of it)."""
    wall = time.perf_counter()
    engine = Engine(sc, seed, policy=spec.policy, learning=spec.learning)
    events: list[dict] = []
    twin_jobs: list[TwinJobRecord] = []
    curves = {"physical": engine.host.curve}

    if spec.offline:
        if checkpoint_dir is None:
            raise ScenarioError("offline needs the checkpoint of an online run (checkpoint_dir)")
        engine.preset = OfflineAgents.load(checkpoint_dir, seed, spec.offline,
                                           partial(engine.policy_class.explore_again, sc))
        if spec.offline in FROZEN:
            engine.temperature_override = sc.agent.temperature_min  # frozen: exploit the trained policy
    if spec.is_online:
        engine.keep_removed_agents = True  # the checkpoints hold every vehicle's last weights
        if warmup_agents and checkpoint_dir is not None and len(sc.phases) > 1:
            engine.before_tasks.append(WarmupCheckpoint(online_checkpoint(checkpoint_dir, seed, warmup=True)))

    twin: TwinWorker | None = None
    protocol = TwinProtocol(sc, seed, spec, time_scale)  # what the method means for the twin, read there once
    if protocol.uses_twin:
        twin = TwinWorker()
        port = InProcessTwin(engine, twin, events, twin_jobs, curves)
        engine.before_tasks.append(lambda e: protocol.at_boundary(e.t, port))
        if protocol.detector is not None:
            engine.after_tick.append(lambda e, records: protocol.observe(e.t, records, e.server_rate,
                                                                         len(e.fleet), port))
    snapshot = None
    try:
        engine.run_until(sc.duration_s if snapshot_at_s is None else snapshot_at_s, progress)
        if snapshot_at_s is not None:
            snapshot = engine.snapshot()
        elif spec.is_online and checkpoint_dir is not None:
            final = {**engine.removed_agents, **{v: engine.agents.export_state(v) for v in engine.agents.slot_of}}
            save_agents(online_checkpoint(checkpoint_dir, seed), final,
                        {"scenario": sc.name, "seed": seed, "time_s": engine.t})
    finally:
        engine.close()
        if twin is not None:
            twin.close()
    curves = {source: curve for source, curve in curves.items() if not curve.empty}
    return MethodResult(spec.name, seed, engine.records, events, time.perf_counter() - wall, twin_jobs, curves,
                        snapshot)
