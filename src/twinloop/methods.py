"""The methods of Table I and how one of them runs on the physical side.

Names: random, online, offline, offline-reference, exploit-<T>, dt-k<k>[-<T>], dt-multi-k<k>[-<T>],
dt-detect[-<T>] (T = T_DT in simulated seconds, default the scenario's). `all` is the ten rows of Table I.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from twinloop.checkpoint import save_agents
from twinloop.detector import ChangeDetector
from twinloop.engine import Engine, TaskRecord
from twinloop.offline import OfflineAgents, online_checkpoint
from twinloop.scenario import Scenario, ScenarioError
from twinloop.schedule import TwinSchedule, sync_content, sync_parts
from twinloop.twin import TwinWorker

TABLE_I = ["random", "online", "offline", "exploit-250", "exploit-500", "dt-k1", "dt-k2", "dt-k4",
           "dt-multi-k1", "dt-multi-k2"]  # fmt: skip


@dataclass(frozen=True)
class MethodSpec:
    name: str
    policy: str = "d3qn"
    learning: bool = True
    k: int | None = None  # twin triggers per phase; None = no twin
    t_dt_s: float | None = None  # None: the scenario's T_DT
    multi: bool = False
    exploit: bool = False
    offline: str = ""  # "paired" (frozen at tau_min) or "reference" (as the reference code): twinloop.offline
    detect: bool = False  # the twin triggers when the change detector fires (twinloop.detector), not on a schedule

    @property
    def label(self) -> str:
        """The row name used in Table I."""
        t = f"T_DT={self.t_dt_s:g}" if self.t_dt_s is not None else "T_DT=500"
        if self.policy == "random":
            return "Random"
        if self.offline:
            return "Offline" if self.offline == "paired" else "Offline (reference)"
        if self.exploit:
            return f"Exploit ({t})"
        if self.detect:
            return f"DT detect ({t})"
        if self.k is None:
            return "Online"
        return f"DT {'multi ' if self.multi else ''}k={self.k} ({t})"


def parse_method(name: str) -> MethodSpec:
    name = name.strip().lower()
    if name == "random":
        return MethodSpec(name, policy="random", learning=False)
    if name == "online":
        return MethodSpec(name)
    if name in ("offline", "offline-reference"):
        return MethodSpec(name, learning=False, offline="paired" if name == "offline" else "reference")
    if m := re.fullmatch(r"exploit-(\d+(?:\.\d+)?)", name):
        return MethodSpec(name, k=1, t_dt_s=float(m[1]), exploit=True)
    if m := re.fullmatch(r"dt-detect(?:-(\d+(?:\.\d+)?))?", name):
        return MethodSpec(name, t_dt_s=float(m[1]) if m[1] else None, detect=True)
    if m := re.fullmatch(r"dt-(multi-)?k(\d+)(?:-(\d+(?:\.\d+)?))?", name):
        return MethodSpec(name, k=int(m[2]), t_dt_s=float(m[3]) if m[3] else None, multi=bool(m[1]))
    raise ScenarioError(
        f"unknown method {name!r}: use random, online, offline, offline-reference, exploit-<T>, dt-k<k>[-<T>], "
        "dt-multi-k<k>[-<T>], dt-detect[-<T>] or all"
    )


def parse_methods(text: str) -> list[MethodSpec]:
    names = [m for n in text.split(",") if n.strip() for m in (TABLE_I if n.strip().lower() == "all" else [n])]
    specs = [parse_method(n) for n in names]
    if len({s.name for s in specs}) != len(specs):
        raise ScenarioError("a method is listed twice")
    return specs


@dataclass
class MethodResult:
    method: str
    seed: int
    records: list[TaskRecord]
    events: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    twin: list[dict] = field(default_factory=list)


def run_method(
    sc: Scenario,
    spec: MethodSpec,
    seed: int,
    time_scale: float = 1.0,
    checkpoint_dir: Path | None = None,
    progress=None,
) -> MethodResult:
    """Run one method for one seed on the physical side (in this process) from t = 0 to the end."""
    wall = time.perf_counter()
    engine = Engine(sc, seed, policy=spec.policy, learning=spec.learning)
    events: list[dict] = []
    twin_stats: list[dict] = []
    tmin = sc.agent.temperature_min

    if spec.offline:
        if checkpoint_dir is None:
            raise ScenarioError("offline needs the checkpoint of an online run (checkpoint_dir)")
        engine.preset = OfflineAgents.load(checkpoint_dir, seed, spec.offline == "reference", sc.agent.temperature_start)
        if spec.offline == "paired":
            engine.temperature_override = tmin  # frozen: exploit the converged policy
    if spec.name == "online":
        engine.keep_removed_agents = True  # the checkpoint holds every vehicle's last weights

    twin: TwinWorker | None = None
    if spec.k is not None or spec.detect:
        schedule = TwinSchedule(sc, seed, spec.k)  # detect: no scheduled triggers
        plan = schedule.plan(spec.t_dt_s * time_scale if spec.t_dt_s is not None else None, spec.multi, spec.exploit)
        twin = TwinWorker()
        detected: list[float] = []  # detection times not yet triggered (they trigger at the next tick boundary)

        def trigger(e: Engine, t_trig: float) -> None:
            job = schedule.begin(f"trigger-{schedule.accepted}", e.t, plan)
            if job is None:  # the twin is still busy: this trigger is skipped
                events.append({"kind": "skipped", "time_s": t_trig})
                return
            snap = e.snapshot()
            twin.submit(sc, snap, job.seed, plan.multi, plan.t_dt_s)
            events.append({"kind": "trigger", "time_s": e.t, "vehicles": len(snap.vehicles)})

        def land_due_sync(e: Engine) -> None:
            if (job := schedule.sync_due(e.t)) is not None:
                result = twin.result()
                synced = [vid for vid in result.agents if vid in e.agents]
                for vid in synced:  # each agent applies its state whole or not at all (validated first)
                    carried = sync_content(result.agents[vid], sc.twin.sync_carries)
                    e.agents.import_state(vid, carried, sync_parts(carried))
                if job.plan.exploit:
                    e.temperature_override = tmin
                events.append({"kind": "sync", "time_s": e.t, "agents": len(synced)})
                twin_stats.append({"trigger": job.index, "sim_s": result.sim_s, "wall_s": result.wall_s,
                                   "scenarios": [s.__dict__ for s in result.scenarios]})
                schedule.end(job.job_id)

        def dt_hook(e: Engine) -> None:
            land_due_sync(e)
            for t_trig in [*schedule.triggers_due(e.t), *detected]:
                trigger(e, t_trig)
            detected.clear()
            land_due_sync(e)  # a paused physical side: the sync lands at its trigger's tick, before its tasks

        if spec.detect:
            detector = ChangeDetector(sc.detector)

            def observe(e: Engine, records: list[TaskRecord]) -> None:  # what the orchestrator sees of a tick
                det = detector.observe(e.t, [r.demand_cycles for r in records], [r.data_bits for r in records],
                                       [r.latency_s for r in records], float(e.server_rate.sum()), len(e.fleet))
                if det is not None:
                    detected.append(det.t)
                    events.append({"kind": "detected", "time_s": det.t, "feature": det.feature, "change": det.change})

            engine.after_tick.append(observe)

        engine.before_tasks.append(dt_hook)
    try:
        engine.run_until(sc.duration_s, progress)
        if spec.name == "online" and checkpoint_dir is not None:
            final = {**engine.removed_agents, **{v: engine.agents.export_state(v) for v in engine.agents.slot_of}}
            save_agents(online_checkpoint(checkpoint_dir, seed), final,
                        {"scenario": sc.name, "seed": seed, "time_s": engine.t})
    finally:
        engine.close()
        if twin is not None:
            twin.close()
    return MethodResult(spec.name, seed, engine.records, events, time.perf_counter() - wall, twin_stats)
