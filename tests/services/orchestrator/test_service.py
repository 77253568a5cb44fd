"""services.orchestrator.service without Zenoh: the controller on the run's TwinSchedule against a fake PT and
twin (holds, triggers, skips, syncs, queued REST jobs, exploit, the run's end and its outputs), the settings,
and the REST app through FastAPI's TestClient (every route's response against its model)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time

import hypothesis
import pytest
import schemathesis
from fastapi.testclient import TestClient
from helpers import services_run

from proto import Keys, RejectCounter, encode
from proto.messages import (
    Control,
    ControlReply,
    Done,
    DrawnTask,
    Held,
    Hold,
    Learned,
    RunInfo,
    TaskMetric,
    TickMetrics,
    TwinJob,
    TwinStatus,
)
from services.common import RemoteError
from services.orchestrator.metrics import CONTENT_TYPE
from services.orchestrator.service import Orchestrator, OrchestratorSettings, make_app
from services.orchestrator.views import (
    EventView,
    Health,
    JobView,
    PhaseRow,
    Problem,
    StatusView,
    TriggerAccepted,
    ValidationProblem,
)
from twinloop import report
from twinloop.curves import CurvePoint
from twinloop.scenario import Scenario, load_scenario, parse_scenario, with_overrides
from twinloop.schedule import TwinSchedule

SEED = 3


class FakeLink:
    """The PT and the twin as the controller sees them: every call recorded, answers set by the test."""

    def __init__(self) -> None:
        self.keys = Keys("unit")
        self.rejects = RejectCounter("fake")
        self.now = ControlReply(ok=True, tick=0, t=0.0, held=True)
        self.controls: list[Control] = []
        self.twin_calls: list[tuple[str, str | None]] = []
        self.twin_jobs: dict[str, TwinJob] = {}
        self.after_train = "trained"  # the state twin/status reports once a job trains
        self.failing: set[str] = set()  # pt ops / twin ops that raise
        self.pt_token = True  # whether a liveliness query finds the PT's token
        self.renewals: list[float] = []  # the lease's, apart from the other controls

    def pt(self, msg: Control, timeout_s: float | None = None) -> ControlReply:
        if msg.op in self.failing:
            raise RemoteError(f"pt {msg.op} failed")
        if msg.op == "renew":
            self.renewals.append(msg.value)
            return self.now
        self.controls.append(msg)
        if msg.op == "resume":  # as the PT: a resume ends the holds it names, and none it does not
            if not self.now.held or sorted(msg.hold_ids) != sorted(self.now.held_ids):
                return self.now.model_copy(update={"ok": False, "error": "not in those holds"})
            self.now = self.now.model_copy(update={"held": False, "held_ids": []})
        return self.now

    def twin(self, op: str, msg, reply):
        if op in self.failing:
            raise RemoteError(f"twin {op} failed")
        job_id = getattr(msg, "job_id", None)
        self.twin_calls.append((op, job_id))
        if op == "snapshot":
            self.twin_jobs[job_id] = TwinJob(job_id=job_id, trigger_index=msg.trigger_index, state="snapshotted",
                                             snapshot_t=self.now.t, vehicles=7, t_dt_s=msg.t_dt_s, multi=msg.multi)
        elif op == "train":
            self.twin_jobs[job_id] = self.twin_jobs[job_id].model_copy(update={"state": self.after_train})
        elif op == "sync":
            self.twin_jobs[job_id] = self.twin_jobs[job_id].model_copy(update={"state": "synced", "synced_agents": 5})
        elif op == "cancel":
            self.twin_jobs[job_id] = self.twin_jobs[job_id].model_copy(update={"state": "failed", "error": "cancelled"})
        elif op == "status":
            return TwinStatus(busy=False, jobs=list(self.twin_jobs.values()))
        return self.twin_jobs[job_id]

    def router_connected(self) -> bool:
        return True

    def rsus_alive(self) -> int:
        return 16

    def pt_alive(self) -> bool:
        return self.pt_token

    def at(self, t: float, *holds: Hold) -> None:
        """The PT's clock is at t (and held there, in these holds)."""
        self.now = self.now.model_copy(update={"t": t, "tick": round(t / 0.5), "held": True,
                                               "held_ids": [h.hold_id for h in holds]})

    def ops(self) -> list[str]:
        return [c.op for c in self.controls]


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario("reference").scaled(0.02)


def _orch(sc: Scenario, clock: str = "lockstep", **settings) -> tuple[Orchestrator, FakeLink]:
    link = FakeLink()
    info = RunInfo(deployment="unit", run_id="run-1", scenario=sc.model_dump(mode="json"), seed=SEED, clock=clock)
    orch = Orchestrator(link, info, OrchestratorSettings(**{"sync_poll_s": 0.001, **settings}))
    return orch, link


_hold_ids = itertools.count(1)


def H(kind: str, job_id: str | None = None) -> Hold:  # noqa: N802 (a hold as the PT reports it, with its id)
    holder = "pt" if kind in ("start", "resume") else "test"
    return Hold(kind=kind, hold_id=f"{holder}.{next(_hold_ids)}", job_id=job_id)


def _held(link: FakeLink, t: float, *holds: Hold) -> Held:
    link.at(t, *holds)
    return Held(run_id="run-1", tick=round(t / 0.5), t=t, holds=list(holds))


def _sync_hold(link: FakeLink) -> Control:
    return next(c for c in reversed(link.controls) if c.op == "hold_at" and c.hold.kind == "sync")


def _job(orch: Orchestrator, source: str) -> JobView:
    return next(j for j in orch.job_list() if j.source == source)


# ---- the controller -----------------------------------------------------------------------------
def test_scheduled_holds_are_armed_at_the_schedule_times_then_the_run_starts(sc) -> None:
    orch, link = _orch(sc, method="dt-k2")
    orch.start()
    holds = [c for c in link.controls if c.op == "hold_at"]
    assert [c.t for c in holds] == sc.trigger_times(2) == TwinSchedule(sc, SEED, 2).pending_triggers
    assert all(c.hold.kind == "scheduled" and c.hold.holder == orch.holder for c in holds)
    assert link.ops()[-1] == "resume"  # the PT started held: resumed once the holds are in
    # the start hold's own sample, arriving late, is not resumed again (it could resume a later hold)
    orch.handle_hold(Held(run_id="run-1", tick=0, t=0.0, holds=[H("start")]))
    assert link.ops().count("resume") == 1
    manual, link = _orch(sc, method="online")  # REST triggers only
    manual.start()
    assert "hold_at" not in link.ops()


def test_a_start_hold_seen_first_is_resumed(sc) -> None:
    orch, link = _orch(sc, method="online")
    link.now = link.now.model_copy(update={"held": False})  # the PT was still waiting for its hosts
    orch.start()
    assert link.ops() == ["status"]
    orch.handle_hold(Held(run_id="run-1", tick=0, t=0.0, holds=[H("start")]))
    assert link.ops() == ["status", "resume"]


def test_scheduled_trigger_snapshots_trains_and_arms_the_sync_at_the_schedules_time(sc) -> None:
    orch, link = _orch(sc, method="dt-k1")
    t0 = sc.trigger_times(1)[0]
    orch.handle_hold(_held(link, t0, H("scheduled")))
    job = _job(orch, "scheduled")
    ref = TwinSchedule(sc, SEED, 1)
    expected_sync = ref.begin("x", t0, ref.plan()).sync_t
    assert expected_sync == t0 + sc.twin.t_dt_s / sc.twin.speedup
    assert (job.state, job.trigger_t, job.sync_t) == ("training", t0, expected_sync)
    assert link.twin_calls == [("snapshot", job.job_id), ("train", job.job_id)]
    assert link.twin_jobs[job.job_id].t_dt_s == sc.twin.t_dt_s and not link.twin_jobs[job.job_id].multi
    sync = _sync_hold(link)
    assert (sync.t, sync.hold.kind, sync.hold.job_id) == (expected_sync, "sync", job.job_id)
    assert link.ops()[-1] == "resume"
    assert orch.schedule.busy.job_id == job.job_id and orch.schedule.pending_triggers == sc.trigger_times(1)[1:]
    # the sync hold: the agents go back, the schedule is free, the PT resumes
    t_sync = expected_sync + 0.1  # the first tick at or after the sync time
    orch.handle_hold(_held(link, t_sync, H("sync", job.job_id)))
    job = orch.jobs[job.job_id]
    assert (job.state, job.synced_agents, job.twin.state) == ("synced", 5, "synced")
    assert orch.schedule.busy is None
    assert link.twin_calls[-2:] == [("status", None), ("sync", job.job_id)]
    assert link.ops()[-1] == "resume" and "set_temperature" not in link.ops()
    assert orch.event_list() == [EventView(kind="trigger", time_s=t0, job=job.job_id, agents=7),
                                 EventView(kind="sync", time_s=t_sync, job=job.job_id, agents=5)]


def test_a_resumed_pt_undoes_the_jobs_triggered_after_its_checkpoint_and_they_trigger_again(sc) -> None:
    """The PT died and resumed from a checkpoint taken after the first job's sync and before the second trigger:
    the second job fails as undone (its events leave the history, the twin drops it), the replayed scheduled
    hold triggers it again with the same trigger index (seed), and holds before the checkpoint stay over."""
    orch, link = _orch(sc, method="dt-k1")
    t0, t1 = sc.trigger_times(1)[:2]
    first = _sync_after_trigger(orch, link, t0)
    orch.handle_hold(_held(link, t1, H("scheduled")))
    undone = next(j for j in orch.job_list() if j.state == "training")
    assert link.twin_jobs[undone.job_id].trigger_index == 1
    t_checkpoint = (t0 + t1) / 2
    resumed = _held(link, t_checkpoint, H("resume")).model_copy(update={"incarnation": 1})
    orch.on_held(encode(resumed))  # its tick is before the holds handled already: still taken
    orch.step()
    job = orch.jobs[undone.job_id]
    assert job.state == "failed" and job.error.startswith("undone: the PT resumed from its checkpoint")
    assert ("cancel", undone.job_id) in link.twin_calls and orch.schedule.busy is None
    assert [e.job for e in orch.event_list()] == [first, first] and orch.held_through == resumed.tick
    assert [e["job"] for e in orch.ledger.events()] == [first, first]  # the database forgot it too
    assert link.ops()[-1] == "resume"
    orch.on_held(encode(_held(link, t1, H("scheduled")).model_copy(update={"incarnation": 1})))
    orch.step()  # the replay reaches the trigger again
    again = next(j for j in orch.job_list() if j.state == "training")
    assert again.job_id != undone.job_id and link.twin_jobs[again.job_id].trigger_index == 1
    orch.on_held(encode(_held(link, t0 + 0.5, H("scheduled"))))  # a hold before the checkpoint: over
    assert orch.held.empty()


def _sync_after_trigger(orch: Orchestrator, link: FakeLink, t: float) -> str:
    """A scheduled job triggered at t and synced at its sync time; its id."""
    orch.handle_hold(_held(link, t, H("scheduled")))
    job = _job(orch, "scheduled")
    orch.handle_hold(_held(link, job.sync_t, H("sync", job.job_id)))
    assert orch.jobs[job.job_id].state == "synced"
    return job.job_id


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_paused_physical_side_takes_the_sync_in_the_triggers_own_hold(sc, clock: str) -> None:
    paused = with_overrides(sc, {"twin.physical_while_training": "paused"})
    orch, link = _orch(paused, clock, method="dt-k1")
    t0 = paused.trigger_times(1)[0]
    link.after_train = "training"  # the twin reports training at first: the PT stays held while it polls
    polls: list[str | None] = []  # the PT's last control at each status poll
    real_twin = link.twin

    def twin(op, msg, reply):
        if op == "status" and len(polls) == 2:
            for job_id, job in link.twin_jobs.items():
                link.twin_jobs[job_id] = job.model_copy(update={"state": "trained"})
        if op == "status":
            polls.append(link.ops()[-1] if link.controls else None)
        return real_twin(op, msg, reply)

    link.twin = twin
    orch.handle_hold(_held(link, t0, H("scheduled")))
    job = _job(orch, "scheduled")
    assert (job.state, job.trigger_t, job.sync_t) == ("synced", t0, t0)
    assert [op for op, _ in link.twin_calls] == ["snapshot", "train", "status", "status", "status", "sync"]
    assert "resume" not in polls and link.ops()[-1] == "resume"  # held through training, resumed after the sync
    assert not any(c.op == "hold_at" and c.hold.kind == "sync" for c in link.controls)
    assert [(e.kind, e.time_s) for e in orch.event_list()] == [("trigger", t0), ("sync", t0)]
    assert orch.schedule.busy is None


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_training_past_its_deadline_is_cancelled_the_pt_resumed_and_the_next_trigger_works(sc, clock: str) -> None:
    orch, link = _orch(sc, clock, method="dt-k1", train_deadline_s=0.05)
    first, second = sc.trigger_times(1)[:2]
    link.after_train = "training"  # a twin that never finishes
    orch.handle_hold(_held(link, first, H("scheduled")))
    job = _job(orch, "scheduled").job_id
    time.sleep(0.1)
    if clock == "lockstep":  # the PT is held at the sync time until the job is settled
        orch.handle_hold(_held(link, orch.jobs[job].sync_t, H("sync", job)))
    else:
        orch.step()
    assert orch.jobs[job].state == "failed" and "deadline (0.05 s): cancelled" in orch.jobs[job].error
    assert ("cancel", job) in link.twin_calls and link.twin_jobs[job].state == "failed"
    assert orch.schedule.busy is None and link.ops()[-1] == "resume"
    link.after_train = "trained"
    orch.handle_hold(_held(link, second, H("scheduled")))
    assert [j.state for j in orch.job_list()] == ["failed", "training"]


def test_a_trigger_while_the_twin_is_busy_is_skipped(sc) -> None:
    orch, link = _orch(sc, method="dt-k1-2000")  # the sync lands 80 s later: after the next trigger
    first, second = sc.trigger_times(1)[:2]
    assert second < first + 2000.0 / sc.twin.speedup
    orch.handle_hold(_held(link, first, H("scheduled")))
    orch.handle_hold(_held(link, second, H("scheduled")))
    jobs = orch.job_list()
    assert [j.state for j in jobs] == ["training", "skipped"]
    assert [op for op, _ in link.twin_calls] == ["snapshot", "train"]  # no second snapshot
    assert [(e.kind, e.time_s) for e in orch.event_list()] == [("trigger", first), ("skipped", second)]
    assert link.ops()[-1] == "resume" and orch.schedule.busy.job_id == jobs[0].job_id


def test_a_sync_lands_before_a_trigger_due_at_the_same_tick(sc) -> None:
    orch, link = _orch(sc, method="dt-k1")
    first, second = sc.trigger_times(1)[:2]
    orch.handle_hold(_held(link, first, H("scheduled")))
    job = _job(orch, "scheduled").job_id
    # both holds due at one boundary, the trigger armed first: the sync still goes first, so nothing is skipped
    orch.handle_hold(_held(link, second, H("scheduled"), H("sync", job)))
    assert [j.state for j in orch.job_list()] == ["synced", "training"]
    assert [e.kind for e in orch.event_list()] == ["trigger", "sync", "trigger"]


def test_rest_jobs_queue_while_the_twin_is_busy_and_are_armed_one_at_a_time(sc) -> None:
    orch, link = _orch(sc, method="online")
    a = orch.submit(orch.schedule.plan(5.0), "rest", "first")
    b = orch.submit(orch.schedule.plan(5.0, multi=True), "rest", "second")
    link.at(3.0)
    orch.step()
    assert orch.jobs[a].state == "waiting for a tick boundary" and orch.jobs[b].state == "queued"
    assert (link.controls[-1].op, link.controls[-1].t, link.controls[-1].hold.job_id) == ("hold_at", 3.0, a)
    orch.step()  # a is armed: b waits
    assert orch.jobs[b].state == "queued"
    orch.handle_hold(_held(link, 3.5, H("trigger", a)))
    assert orch.jobs[a].state == "training" and orch.jobs[a].sync_t == 3.5 + 5.0 / sc.twin.speedup
    orch.step()  # the twin is busy: b still waits (and is not skipped)
    assert orch.jobs[b].state == "queued"
    orch.handle_hold(_held(link, 4.0, H("sync", a)))
    assert orch.jobs[a].state == "synced"
    orch.step()
    assert orch.jobs[b].state == "waiting for a tick boundary"
    orch.handle_hold(_held(link, 4.5, H("trigger", b)))
    n_multi = len(sc.twin.multi_scenarios)
    assert orch.jobs[b].state == "training" and orch.jobs[b].sync_t == 4.5 + n_multi * 5.0 / sc.twin.speedup
    assert link.twin_jobs[b].multi


def test_exploit_sets_tau_min_after_the_sync(sc) -> None:
    orch, link = _orch(sc, method="exploit-10")
    t0 = sc.trigger_times(1)[0]
    orch.handle_hold(_held(link, t0, H("scheduled")))
    assert "set_temperature" not in link.ops()
    job = _job(orch, "scheduled")
    orch.handle_hold(_held(link, job.sync_t + 0.1, H("sync", job.job_id)))
    assert link.ops()[-2:] == ["set_temperature", "resume"]
    assert link.controls[-2].value == sc.agent.temperature_min


def test_a_hold_for_an_unknown_job_is_ignored_and_the_pt_resumed(sc) -> None:
    orch, link = _orch(sc, method="online")
    orch.handle_hold(_held(link, 1.0, H("trigger", "ghost"), H("sync", "ghost")))
    assert link.twin_calls == [] and orch.jobs == {} and orch.events == []
    assert link.ops() == ["resume"]


def test_a_failed_hold_still_resumes_the_pt(sc) -> None:
    orch, link = _orch(sc, method="dt-k1")
    link.failing = {"snapshot"}
    orch.held.put(_held(link, sc.trigger_times(1)[0], H("scheduled")))
    orch.step()
    job = _job(orch, "scheduled")
    assert job.state == "failed" and "snapshot failed" in job.error
    assert orch.schedule.busy is None and link.ops()[-1] == "resume"


def test_a_resume_that_did_not_reach_the_pt_is_asked_again_and_names_its_holds(sc) -> None:
    """A link cut in a hold: the resume fails, and the controller asks again (every resume_retry_s), naming the
    holds it ends; a PT that went on by itself (its lease lapsed) and holds again refuses it (ok=False), so the
    retry never ends a later hold; a newer hold settles what was owed."""
    orch, link = _orch(sc, method="online", resume_retry_s=0.0)
    link.failing = {"resume"}
    first = _held(link, 1.0, H("trigger", "ghost"))
    orch.held.put(first)
    orch.step()
    orch.step()  # the link is still cut
    assert orch.resume_owed is not None and link.ops() == []
    link.failing = set()
    orch.step()
    assert link.ops() == ["resume"] and link.controls[-1].hold_ids == [first.holds[0].hold_id]
    assert not link.now.held and orch.resume_owed is None
    orch.step()
    assert link.ops() == ["resume"]  # asked once
    link.failing = {"resume"}
    orch.held.put(_held(link, 2.0, H("trigger", "ghost")))
    orch.step()
    link.failing = set()
    later = H("trigger", "ghost")
    link.at(3.0, later)  # it went on by itself, and holds again at a later tick
    orch.step()
    assert link.ops()[1:] == ["resume"] and link.now.held and link.now.held_ids == [later.hold_id]  # refused
    assert orch.resume_owed is None
    link.failing = {"resume"}
    orch.held.put(_held(link, 4.0, H("trigger", "ghost")))
    orch.step()
    assert orch.resume_owed is not None
    link.failing = set()
    orch.held.put(_held(link, 5.0, H("trigger", "ghost")))
    orch.step()
    assert orch.resume_owed is None and link.ops()[2:] == ["resume"] and not link.now.held


def test_a_resume_is_asked_again_only_every_resume_retry_s(sc) -> None:
    orch, link = _orch(sc, method="online", resume_retry_s=3600.0)
    link.failing = {"resume"}
    orch.held.put(_held(link, 1.0, H("trigger", "ghost")))
    orch.step()
    link.failing = set()
    orch.step()
    assert orch.resume_owed is not None and link.ops() == []
    orch._resume_asked_at -= 3600.0
    orch.step()
    assert link.ops() == ["resume"] and orch.resume_owed is None


def test_a_failed_training_fails_the_job_and_frees_the_schedule(sc) -> None:
    orch, link = _orch(sc, method="dt-k1")
    link.after_train = "failed"
    t0 = sc.trigger_times(1)[0]
    orch.handle_hold(_held(link, t0, H("scheduled")))
    orch.handle_hold(_held(link, _sync_hold(link).t, H("sync", _job(orch, "scheduled").job_id)))
    assert _job(orch, "scheduled").state == "failed"
    assert orch.schedule.busy is None and ("sync", _job(orch, "scheduled").job_id) not in link.twin_calls


def test_realtime_syncs_as_soon_as_the_twin_has_trained(sc) -> None:
    orch, link = _orch(sc, clock="realtime", method="dt-k1")
    link.after_train = "training"
    t0 = sc.trigger_times(1)[0]
    orch.handle_hold(_held(link, t0, H("scheduled")))
    assert not any(c.op == "hold_at" for c in link.controls)  # realtime: no sync hold
    job = _job(orch, "scheduled").job_id
    link.at(t0 + 0.2)
    orch.step()
    assert orch.jobs[job].state == "training"
    link.twin_jobs[job] = link.twin_jobs[job].model_copy(update={"state": "trained"})
    link.at(t0 + 0.3)
    orch.step()
    assert orch.jobs[job].state == "synced" and orch.schedule.busy is None
    assert orch.event_list()[-1] == EventView(kind="sync", time_s=t0 + 0.3, job=job, agents=5)


def test_metrics_are_recorded_as_task_records_and_bad_ones_counted(sc) -> None:
    orch, link = _orch(sc, method="online")
    tasks = [TaskMetric(sim_time=1.0, vehicle="veh0001", task_id=i, template=0, demand_cycles=1e9,
                        data_bits=1e6, action=1, latency_s=0.1 + 0.2, phase=0) for i in (2, 1)]
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=2, t=1.0, tasks=tasks, generated_total=3, server_rate_hz=[1e9] * 16,
                                       vehicles=1)))
    bad = tasks[0].model_copy(update={"phase": 99})
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=3, t=1.5, tasks=[bad], generated_total=4, server_rate_hz=[1e9] * 16,
                                       vehicles=1)))
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=3, t=1.5, tasks=[], generated_total=4, server_rate_hz=[1e9] * 3,
                                       vehicles=1)))
    orch.on_held(b"\x93garbage")
    assert link.rejects.counts == {link.keys.metrics_tasks: 2, link.keys.pt_held: 1}
    records = orch.run_records().records
    assert [r.task_id for r in records] == [1, 2] and records[0].latency_s == 0.1 + 0.2
    assert orch.held.empty()
    late = tasks[1].model_copy(update={"latency_s": 5.0})  # task 1 again: refused, counted, not recorded twice
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=4, t=2.0, tasks=[late], generated_total=4, server_rate_hz=[1e9] * 16,
                                       vehicles=1)))
    assert link.rejects.counts[link.keys.metrics_tasks] == 3 and len(orch.run_records().records) == 2
    assert orch.ledger.view().model_dump(exclude={"run_id"}) == {
        "generated": 4, "completed": 2, "failed": 0, "in_flight": 0, "unaccounted": 2, "duplicates_refused": 1,
        "replayed": 0}
    # a PT resumed from its checkpoint runs tick 2 again as incarnation 1: its tasks replace the first records
    replay = [t.model_copy(update={"latency_s": 0.25}) for t in tasks]
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=2, t=1.0, tasks=replay, generated_total=3,
                                       server_rate_hz=[1e9] * 16, vehicles=1, incarnation=1)))
    assert [r.latency_s for r in orch.run_records().records] == [0.25, 0.25]
    assert link.rejects.counts[link.keys.metrics_tasks] == 3  # not a duplicate
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=2, t=1.0, tasks=replay, generated_total=3,
                                       server_rate_hz=[1e9] * 16, vehicles=1, incarnation=1)))  # the same again
    view = orch.ledger.view()
    assert (view.completed, view.replayed, view.duplicates_refused) == (2, 2, 3)  # refused: that incarnation has them


def test_detect_mode_uses_the_scenarios_detector_section(sc) -> None:
    data = sc.model_dump()
    # one task per tick: 3 tasks in the first 1 s window, 2 in the later ones (their arrival rate moves by 1/3)
    data["detector"] = {"window_s": 1.0, "min_tasks": 1, "cooldown_s": 0.0, "thresholds": {"arrival_rate": 0.5}}
    orch, link = _orch(parse_scenario(data), method="dt-detect-7")
    assert orch.detector.config.window_s == 1.0

    def tick(k: int, demand: float) -> bytes:
        task = TaskMetric(sim_time=k * 0.5, vehicle="veh0001", task_id=k, template=0, demand_cycles=demand,
                          data_bits=1e6, action=0, latency_s=0.5, phase=0)
        return encode(TickMetrics(run_id="run-1", tick=k, t=k * 0.5, tasks=[task], generated_total=k + 1, server_rate_hz=[1e9] * 16,
                                  vehicles=1))

    for k in range(6):
        orch.on_metrics(tick(k, 1e9))
    orch.step()
    assert orch.jobs == {} and orch.event_list() == []
    for k in range(6, 12):
        orch.on_metrics(tick(k, 2e9))
    orch.step()  # the detection waits for the next boundary (lockstep: the PT holds at every one)
    assert [(e.kind, e.feature) for e in orch.event_list()] == [("detected", "demand")] and orch.jobs == {}
    orch.handle_hold(_held(link, 6.0, H("observe")))  # tick 12: ticks up to 11 are observed
    job = _job(orch, "detect")
    assert (job.state, job.reason, job.trigger_t) == ("training", "detected demand", 6.0)
    assert link.twin_jobs[job.job_id].t_dt_s == 7.0
    assert [e.kind for e in orch.event_list()] == ["detected", "trigger"]
    next_hold = link.controls[-2]  # armed before the resume: the next tick's boundary
    assert (next_hold.op, next_hold.hold.kind, next_hold.t) == ("hold_at", "observe", 6.0 + sc.step_s / 2)


def test_a_restarted_orchestrator_waits_for_the_history_of_the_ticks_it_missed_before_it_writes(sc, tmp_path) -> None:
    """The PT ended while the orchestrator was down: its end and its newest tick (with the run's generated total)
    can arrive before the history of the ticks before it; the outputs wait for every task reported."""
    orch, link = _orch(sc, out=tmp_path)

    def tick(n: int) -> bytes:
        task = TaskMetric(sim_time=0.5 * n, vehicle="veh0001", task_id=n, template=0, demand_cycles=1e9,
                          data_bits=1e6, action=0, latency_s=0.5, phase=0)
        return encode(TickMetrics(run_id="run-1", tick=n, t=0.5 * n, tasks=[task], generated_total=n + 1,
                                  server_rate_hz=[1e9] * 16, vehicles=1))

    orch.on_metrics(tick(2))  # the newest first: generated total 3, one task recorded
    orch.on_done(encode(Done(run_id="run-1", tick=2, t=1.0, tasks=3)))
    link.now = link.now.model_copy(update={"done": True})
    orch.step()
    assert not orch.outputs_written  # 1 of 3 tasks in: the history of ticks 0 and 1 is still on its way
    orch.on_metrics(tick(0))
    orch.on_metrics(tick(1))
    orch.step()
    assert orch.outputs_written and services_run(tmp_path / "run.json")["ledger"]["unaccounted"] == 0


def test_the_run_end_fails_what_cannot_run_and_writes_the_outputs(sc, tmp_path) -> None:
    orch, link = _orch(sc, method="dt-k1-2000", out=tmp_path)
    t0 = sc.trigger_times(1)[0]
    metric = TaskMetric(sim_time=t0, vehicle="veh0001", task_id=1, template=0, demand_cycles=1e9, data_bits=1e6,
                        action=0, latency_s=0.1 + 0.2, phase=1)
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=1, t=t0, tasks=[metric], generated_total=2, server_rate_hz=[1e9] * 16,
                                       vehicles=1)))
    orch.handle_hold(_held(link, t0, H("scheduled")))
    queued = orch.submit(orch.schedule.plan(), "rest", "late")
    orch.on_done(encode(Done(run_id="run-1", tick=99, t=sc.duration_s, tasks=1, status=ControlReply(
        ok=True, tick=99, t=sc.duration_s, held=False, done=True, moved_vehicles=3, vehicles={"veh0001": "h0"}))))
    link.now = link.now.model_copy(update={"done": True})
    orch.step()
    assert orch.outputs_written
    assert [j.state for j in orch.job_list()] == ["failed", "failed"]
    assert orch.jobs[queued].error == "the run ended before its trigger" and orch.schedule.busy is None
    meta = services_run(tmp_path / "run.json")
    assert set(meta) == {"label", "events", "jobs", "detector", "rejected_payloads", "pt", "ledger", "incomplete",
                         "replayed_ticks", "manifest"}  # run.json passed the one schema of every engine's
    assert meta["incomplete"] is None  # the PT said the run is done
    assert meta["ledger"] == {"run_id": "run-1", "generated": 2, "completed": 1, "failed": 0, "in_flight": 0,
                              "unaccounted": 1, "duplicates_refused": 0, "replayed": 0}  # task 0 was never reported
    assert meta["pt"]["moved_vehicles"] == 3 and "vehicles" not in meta["pt"]  # the PT's counters, not its map
    manifest = meta["manifest"]
    assert (manifest.scenario, manifest.seeds, manifest.methods[0]["name"]) == (sc.name, [SEED], "dt-k1-2000")
    assert [(r.method, r.seed, r.tasks) for r in manifest.runs] == [("dt-k1-2000", SEED, 1)]
    assert meta["events"] == [{"kind": "trigger", "time_s": t0, "job": orch.job_list()[0].job_id, "agents": 7}]
    assert [JobView.model_validate(j) for j in meta["jobs"]] == orch.job_list()
    tasks = report.read_tasks_csv(tmp_path / "tasks.csv")
    assert list(tasks["method"]) == ["dt-k1-2000"] and tasks["latency_s"][0] == 0.1 + 0.2
    assert "DT k=1 (T_DT=2000)" in (tmp_path / "table.md").read_text()
    assert not list(tmp_path.glob("*.tmp"))


def test_a_restarted_orchestrator_takes_up_the_ledger_settles_open_jobs_and_arms_no_past_hold(sc, tmp_path) -> None:
    first, link = _orch(sc, method="dt-k1", out=tmp_path)
    triggers = sc.trigger_times(1)
    metric = TaskMetric(sim_time=1.0, vehicle="veh0001", task_id=0, template=0, demand_cycles=1e9, data_bits=1e6,
                        action=0, latency_s=0.5, phase=0)
    first.on_metrics(encode(TickMetrics(run_id="run-1", tick=2, t=1.0, tasks=[metric], generated_total=1,
                                        server_rate_hz=[1e9] * 16, vehicles=1)))
    first.handle_hold(_held(link, triggers[0], H("scheduled")))  # training when it dies
    training = _job(first, "scheduled").job_id
    # a second orchestrator of the same run and output directory, the PT past the second trigger, held
    second = Orchestrator(link, first.info, first.settings)
    assert second.ledger.tasks() == first.ledger.tasks() and second.event_list() == first.event_list()
    link.controls.clear()
    link.at(triggers[1] + 1.0)
    second.start()
    jobs = {j.job_id: j for j in second.job_list()}
    assert jobs[training].state == "failed" and jobs[training].error == \
        "the orchestrator restarted while it was training"
    assert ("cancel", training) in link.twin_calls  # the twin frees it
    skipped = [j for j in jobs.values() if j.state == "skipped"]
    assert [j.trigger_t for j in skipped] == [triggers[1]]  # the trigger it missed: recorded, never armed
    armed = [c.t for c in link.controls if c.op == "hold_at"]
    assert armed == [t for t in triggers if t > triggers[1] + 1.0] and link.ops()[-1] == "resume"
    assert second.schedule.busy is None and second.schedule.pending_triggers == armed


def _tick(tick: int, *task_ids: int) -> bytes:
    tasks = [TaskMetric(sim_time=tick / 2, vehicle="veh0001", task_id=i, template=0, demand_cycles=1e9,
                        data_bits=1e6, action=1, latency_s=0.5, phase=0) for i in task_ids]
    return encode(TickMetrics(run_id="run-1", tick=tick, t=tick / 2, tasks=tasks, generated_total=max(task_ids) + 1,
                              server_rate_hz=[1e9] * 16, vehicles=1,
                              learned=Learned(updates=1, sums={"td_loss": float(tick)}, outcomes=2, reward_sum=-1.0)))


def test_a_restarted_orchestrator_records_the_ticks_it_missed_from_the_pts_history_once(sc, tmp_path) -> None:
    first, link = _orch(sc, method="dt-detect", out=tmp_path)
    for tick in (1, 2, 3):
        first.on_metrics(_tick(tick, 2 * tick - 2, 2 * tick - 1))
    second = Orchestrator(link, first.info, first.settings)  # the first died after tick 3; ticks 4-5 went unheard
    for tick in (1, 2, 3, 4, 5, 6):  # the PT's history (every tick so far), then a live tick
        second.on_metrics(_tick(tick, 2 * tick - 2, 2 * tick - 1))
    assert second.replayed_ticks == 3 and second.detector_tick == 6 and not link.rejects.counts
    second.monitor.curve.close()  # ticks 1-6 are one 10 s window: each tick's learning step once, 1-3 replayed
    assert second.monitor.curve.points == [CurvePoint(10.0, updates=6, outcomes=12, sums={"td_loss": 21.0},
                                                      reward_sum=-6.0)]
    assert [r.task_id for r in second.ledger.tasks()] == list(range(12))
    assert second.ledger.view().unaccounted == 0 and second.ledger.view().duplicates_refused == 0
    second.on_held(encode(Held(run_id="run-1", tick=2, t=1.0, holds=[H("scheduled")])))  # history: over
    assert second.held.empty()
    second.on_held(encode(Held(run_id="run-1", tick=7, t=3.5, holds=[H("scheduled")])))
    assert second.held.get_nowait().tick == 7
    second.on_metrics(_tick(5, 8))  # a live report of a tick it has (not history): refused and counted
    assert second.ledger.view().duplicates_refused == 1 and link.rejects.counts == {link.keys.metrics_tasks: 1}


def test_messages_of_another_run_are_refused_and_counted(sc) -> None:
    orch, link = _orch(sc, method="online")
    task = TaskMetric(sim_time=1.0, vehicle="veh0001", task_id=0, template=0, demand_cycles=1e9, data_bits=1e6,
                      action=1, latency_s=0.5, phase=0)
    orch.on_metrics(encode(TickMetrics(run_id="run-2", tick=2, t=1.0, tasks=[task], generated_total=1,
                                       server_rate_hz=[1e9] * 16, vehicles=1)))
    orch.on_held(encode(Held(run_id="run-2", tick=2, t=1.0, holds=[H("start")])))
    orch.on_done(encode(Done(run_id="run-2", tick=2, t=1.0, tasks=1)))
    assert link.rejects.counts == {link.keys.metrics_tasks: 1, link.keys.pt_held: 1, link.keys.pt_done: 1}
    assert orch.ledger.view().generated == 0 and orch.held.empty() and orch.done is None


def test_a_pt_lost_before_the_runs_end_ends_it_incomplete_with_what_was_recorded(sc, tmp_path) -> None:
    orch, link = _orch(sc, method="dt-k1", out=tmp_path, pt_lost_after_s=0.2)
    t0 = sc.trigger_times(1)[0]
    metric = TaskMetric(sim_time=t0, vehicle="veh0001", task_id=0, template=0, demand_cycles=1e9, data_bits=1e6,
                        action=0, latency_s=0.5, phase=1)
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=51, t=t0, tasks=[metric], generated_total=1,
                                       server_rate_hz=[1e9] * 16, vehicles=1)))
    orch.handle_hold(_held(link, t0, H("scheduled")))  # a job is training
    orch.on_pt_alive(True)
    orch.step()
    assert not orch.outputs_written  # the token is there: nothing happens
    orch.on_pt_alive(False)
    orch.on_pt_alive(True)  # back within pt_lost_after_s (a router restart): nothing happens
    orch.step()
    assert not orch.outputs_written and orch.pt_watch.state == "up"
    orch.on_pt_alive(False)
    orch.step()
    assert not orch.outputs_written  # not yet gone for pt_lost_after_s
    time.sleep(0.25)
    orch.step()
    assert not orch.outputs_written and orch.pt_watch.state == "up"  # gone long enough, but a query finds it
    orch.on_pt_alive(False)
    link.pt_token = False
    orch.refresh_status()  # the PT answers the status thread while its token stays gone
    time.sleep(0.25)
    orch.step()
    assert not orch.outputs_written and orch.pt_watch.state == "gone"  # gone long enough, but it answered since
    time.sleep(0.25)
    orch.step()  # no answer since the wait started again: lost
    assert orch.outputs_written and orch.incomplete == f"the PT was lost after t = {t0:g} s (tick 51): its " \
        "liveliness token is gone"
    meta = services_run(tmp_path / "run.json")
    assert meta["incomplete"] == orch.incomplete and meta["ledger"]["unaccounted"] == 0
    assert [j["state"] for j in meta["jobs"]] == ["failed"] and meta["jobs"][0]["error"] == \
        "the PT was lost before its sync"
    assert ("cancel", meta["jobs"][0]["job_id"]) in link.twin_calls  # the twin frees the job
    assert len(report.read_tasks_csv(tmp_path / "tasks.csv")["task_id"]) == 1


def test_a_run_the_pt_ends_early_records_its_cut_ticks_tasks_as_failed(sc, tmp_path) -> None:
    orch, _ = _orch(sc, out=tmp_path)
    done_metric = TaskMetric(sim_time=1.0, vehicle="veh0001", task_id=0, template=0, demand_cycles=1e9,
                             data_bits=1e6, action=0, latency_s=0.5, phase=0)
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=2, t=1.0, tasks=[done_metric], generated_total=1,
                                       server_rate_hz=[1e9] * 16, vehicles=1)))
    cut = [DrawnTask(sim_time=1.5, vehicle=f"veh000{i}", task_id=i, template=0, demand_cycles=1e9, data_bits=1e6,
                      phase=0) for i in (1, 2)]
    why = "t = 1.5 s: RSU 4 was not back within 30 s (tick 3's offload failed; last: no answer)"
    orch.on_done(encode(Done(run_id="run-1", tick=3, t=1.5, tasks=3, incomplete=why, failed_tasks=cut)))
    orch.step()
    meta = services_run(tmp_path / "run.json")
    assert meta["incomplete"] == why and orch.ledger.failed() == [(1, why), (2, why)]
    assert meta["ledger"] | {"run_id": None} == {"run_id": None, "generated": 3, "completed": 1, "failed": 2,
                                                  "in_flight": 0, "unaccounted": 0, "duplicates_refused": 0,
                                                  "replayed": 0}
    assert len(report.read_tasks_csv(tmp_path / "tasks.csv")["task_id"]) == 1


def test_settings_keep_every_flag_the_launcher_passes(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("TWINLOOP_ALLOWED_HOSTS", raising=False)
    monkeypatch.setenv("TWINLOOP_REST_TOKEN", "a-token-of-enough-length")  # binding beyond loopback needs one
    s = OrchestratorSettings.parse(["--port", "9000", "--method", "DT-Multi-k2-250", "--out", "/tmp/x", "--host",
                                    "0.0.0.0", "--zenoh", "tcp/h:1", "--deployment", "d1", "--twin-timeout-s", "5",
                                    "--train-deadline-s", "60", "--allowed-hosts", "a.example", "--allowed-hosts", "b"])
    assert (s.port, s.method, str(s.out), s.host) == (9000, "dt-multi-k2-250", "/tmp/x", "0.0.0.0")
    assert (s.zenoh, s.deployment, s.twin_timeout_s, s.pt_timeout_s) == ("tcp/h:1", "d1", 5.0, 20.0)
    assert s.train_deadline_s == 60.0 and s.rest_token == "a-token-of-enough-length"
    assert s.answered_hosts == ("127.0.0.1", "localhost", "::1", "a.example", "b")
    monkeypatch.delenv("TWINLOOP_REST_TOKEN")
    monkeypatch.setenv("TWINLOOP_PT_LOST_AFTER_S", "3600")  # the twin's site of a two-site deployment
    monkeypatch.setenv("TWINLOOP_ALLOWED_HOSTS", "x.example, y.example")
    assert OrchestratorSettings.parse([]).pt_lost_after_s == 3600.0
    assert OrchestratorSettings.parse([]).allowed_hosts == ("x.example", "y.example")
    assert OrchestratorSettings.parse(["--pt-lost-after-s", "20"]).pt_lost_after_s == 20.0
    (tmp_path / "empty").write_text("\n")
    for bad in (["--method", "dt-k0x"], ["--method", "offline"], ["--mode", "scheduled"], ["--train-deadline-s", "0"],
                ["--pt-lost-after-s", "0"], ["--rest-token-file", str(tmp_path / "empty")],
                ["--rest-token", "a-token-of-enough-length"]):  # a token is never a flag (`ps` shows flags)
        with pytest.raises(SystemExit) as exit_:
            OrchestratorSettings.parse(bad)
        assert exit_.value.code == 2, bad


def test_settings_check_the_relations_between_their_timeouts() -> None:
    OrchestratorSettings()  # the defaults hold
    for bad, broken in (({"lease_s": 2.0, "lease_renew_s": 1.0}, "three renewals"),
                        ({"pt_timeout_s": 30.0, "lease_s": 30.0}, "shorter than the lease"),
                        ({"status_pt_timeout_s": 25.0}, "status thread"),
                        ({"fault_at_hold": -1}, "greater than or equal to 0"),
                        ({"rest_token": "short"}, "at least 16")):
        with pytest.raises(ValueError, match=broken):
            OrchestratorSettings(**bad)
    with pytest.raises(SystemExit):
        OrchestratorSettings.parse(["--lease-s", "2"])  # a flag that breaks one: a usage error


def test_the_lease_is_renewed_before_any_hold_and_only_while_the_controller_lives(sc) -> None:
    orch, link = _orch(sc, method="dt-k1", lease_renew_s=0.01, lease_s=1.0, pt_timeout_s=0.5, status_pt_timeout_s=0.5)
    orch.start()
    assert link.renewals == [1.0] and link.ops()[0] == "status"  # renewed before the first hold_at
    controller = threading.Thread(target=orch.stop.wait, args=(0.2,))
    controller.start()
    orch.keep_lease(controller)  # returns once the controller is gone
    assert not controller.is_alive() and len(link.renewals) > 3
    link.failing.add("renew")
    orch.keep_lease(threading.Thread())  # never started: not alive, so nothing is renewed
    assert "status" not in [c.op for c in link.controls[1:]]  # the lease thread asks nothing else


def test_a_hold_of_the_history_the_pt_has_gone_past_is_not_handled(sc) -> None:
    """A restarted orchestrator gets the PT's last hold from its history, before start() knows the PT's tick: a
    hold the PT has gone past (its lease lapsed) is neither resumed nor counted; a new one is handled."""
    orch, link = _orch(sc, method="online")
    link.now = ControlReply(ok=True, tick=40, t=20.0, held=False)
    orch.on_held(encode(Held(run_id="run-1", tick=30, t=15.0, holds=[H("trigger", "gone")])))
    orch.start()
    orch.step()
    assert "resume" not in link.ops() and orch.held.empty() and not link.rejects.counts
    orch.on_held(encode(Held(run_id="run-1", tick=41, t=20.5, holds=[H("trigger", "gone")])))
    orch.step()
    assert link.ops()[-1] == "resume" and sum(link.rejects.counts.values()) == 1  # its job is unknown: counted


def test_a_controller_that_dies_at_its_fault_point_stops_the_process(sc) -> None:
    orch, link = _orch(sc, method="dt-k1", fault_at_hold=1)
    died = threading.Event()
    orch.on_controller_death = died.set
    t0 = sc.trigger_times(1)[0]
    orch.on_held(encode(Held(run_id="run-1", tick=21, t=t0, holds=[H("scheduled")])))  # the PT: at its start
    orch.run()  # returns: the injected fault escaped the loop
    assert died.is_set() and orch.stop.is_set() and "fault point at hold 1" in orch.controller_error
    assert link.ops().count("resume") == 1  # start()'s: the trigger's hold is left to its lease


# ---- REST ---------------------------------------------------------------------------------------
@pytest.fixture()
def api(sc):
    orch, link = _orch(sc, method="dt-k1")
    return orch, link, TestClient(make_app(orch), base_url="http://127.0.0.1")


def test_the_api_docs_load_nothing_from_outside_the_service(api) -> None:
    """/docs and /redoc on an air-gapped site: every script and style they load is served by the service."""
    import re

    _, _, client = api
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200
        assets = re.findall(r'(?:src|href)="([^"]+)"', r.text)
        assert assets and all(a.startswith("/") for a in assets), assets  # nothing from a CDN
        for asset in assets:
            if asset != "/openapi.json":
                got = client.get(asset)
                assert got.status_code == 200 and len(got.content) > 1000, asset
    assert "paths" in client.get("/openapi.json").json()


def test_metrics_are_served_in_prometheus_text_format(api) -> None:
    from prometheus_client.parser import text_string_to_metric_families

    orch, _, client = api
    orch.on_metrics(_tick(1, 0, 1))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"] == CONTENT_TYPE
    tasks = next(f for f in text_string_to_metric_families(r.text) if f.name == "twinloop_tasks")
    assert sum(s.value for s in tasks.samples) == 2


def test_healthz_and_status_validate_against_their_models(api, sc) -> None:
    orch, link, client = api
    r = client.get("/healthz")
    assert r.status_code == 200 and Health.model_validate(r.json()) == Health()
    r = client.get("/api/v1/status")
    assert r.status_code == 503 and "not asked yet" in r.json()["detail"]  # the status thread has not asked yet
    link.now = link.now.model_copy(update={"tick": 4, "t": 2.0, "phase": 0, "vehicles": {"veh0001": "host0"},
                                           "hosts": ["host0"], "lost_states": 1, "restored_states": 2})
    orch.refresh_status()
    asked = len(link.controls)
    body = client.get("/api/v1/status").json()
    assert len(link.controls) == asked  # a request asks nobody: it shows what the status thread last heard
    view = StatusView.model_validate(body)
    assert view.clock.model_dump() == {"tick": 4, "t": 2.0, "held": True, "done": False, "incarnation": 0}
    assert (view.phase.index, view.phase.name) == (0, sc.phases[0].name)
    assert (view.vehicles, view.hosts, view.rsus, view.method) == ({"veh0001": "host0"}, ["host0"], 16, "dt-k1")
    assert view.agent_states.model_dump() == {"lost": 1, "restored_from_backup": 2}
    assert isinstance(view.twin, TwinStatus) and view.detector.window_s == sc.detector.window_s
    assert set(body) == set(StatusView.model_fields) and not view.outputs_written
    assert (view.ledger.run_id, view.ledger.generated, view.ledger.unaccounted) == ("run-1", 0, 0)
    assert 0 <= view.status_age_s < 5
    link.failing = {"status"}  # the twin's (and the PT's) status calls fail: the PT's last answer stays shown
    orch.refresh_status()
    view = StatusView.model_validate(client.get("/api/v1/status").json())
    assert view.clock.tick == 4 and view.twin.error == "twin status failed"
    orch.bus_view = dataclasses.replace(orch.bus_view, pt_at=time.monotonic() - orch.settings.pt_timeout_s - 1)
    r = client.get("/api/v1/status")  # until it is older than a PT query may take
    assert r.status_code == 503 and "pt status failed" in Problem.model_validate(r.json()).detail
    link.failing = set()

    def twin_down(op, msg, reply):
        raise RemoteError("the twin is gone")

    link.twin = twin_down
    orch.refresh_status()
    assert StatusView.model_validate(client.get("/api/v1/status").json()).twin.error == "the twin is gone"


def test_a_rest_token_guards_the_trigger_and_nothing_else(sc) -> None:
    """With a token set, a trigger without it, or with another one, is refused (401) and queues nothing; reads
    need none."""
    orch, _ = _orch(sc, method="online", rest_token="s3cret-token-0123456789")
    client = TestClient(make_app(orch), base_url="http://127.0.0.1")
    for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": "Basic eA=="}):
        r = client.post("/api/v1/twin/trigger", json={"t_dt_s": 10}, headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer" and Problem.model_validate(r.json())
    assert orch.job_list() == []
    r = client.post("/api/v1/twin/trigger", json={"t_dt_s": 10},
                    headers={"Authorization": "Bearer s3cret-token-0123456789"})
    assert r.status_code == 202 and [j.job_id for j in orch.job_list()] == [r.json()["job_id"]]
    for path in ("/healthz", "/api/v1/twin/jobs", "/api/v1/dashboard/state", "/"):
        assert client.get(path).status_code == 200, path


def test_a_foreign_host_header_is_refused(api) -> None:
    """DNS rebinding: a page on another site whose name now points at 127.0.0.1 sends its own Host."""
    orch, _, client = api
    assert client.get("/healthz", headers={"Host": "evil.example"}).status_code == 400
    r = client.post("/api/v1/twin/trigger", json={"t_dt_s": 10}, headers={"Host": "evil.example:8080"})
    assert r.status_code == 400 and orch.job_list() == []
    assert client.get("/healthz", headers={"Host": "localhost:8080"}).status_code == 200


def test_settings_refuse_an_api_beyond_loopback_without_a_token(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("TWINLOOP_REST_TOKEN", raising=False)
    monkeypatch.delenv("TWINLOOP_REST_TOKEN_FILE", raising=False)
    monkeypatch.delenv("TWINLOOP_ALLOWED_HOSTS", raising=False)
    assert OrchestratorSettings.parse(["--host", "127.0.0.1"]).rest_token is None  # loopback: optional
    for argv, why in ((["--host", "0.0.0.0"], "reaches beyond loopback"),
                      (["--rest-token-file", str(tmp_path / "none")], "No such file"),
                      (["--host", "0.0.0.0", "--rest-token-file", str(tmp_path)], "Is a directory")):
        with pytest.raises(SystemExit):
            OrchestratorSettings.parse(argv)
        assert why in capsys.readouterr().err, argv
    monkeypatch.setenv("TWINLOOP_REST_TOKEN", "short")
    with pytest.raises(SystemExit):
        OrchestratorSettings.parse(["--host", "0.0.0.0"])
    assert "at least 16" in capsys.readouterr().err
    (tmp_path / "token").write_text("from-a-secret-file-0123\n")
    monkeypatch.setenv("TWINLOOP_ALLOWED_HOSTS", "edge-7.example, 10.0.0.5")
    s = OrchestratorSettings.parse(["--host", "0.0.0.0", "--rest-token-file", str(tmp_path / "token")])
    assert s.rest_token == "from-a-secret-file-0123"  # the file wins over the environment, stripped
    assert s.answered_hosts == ("127.0.0.1", "localhost", "::1", "edge-7.example", "10.0.0.5")


def test_a_controller_that_dies_makes_healthz_unhealthy(api, sc) -> None:
    orch, link, client = api
    link.failing = {"hold_at"}  # the PT refuses the scheduled holds (k = 1): start() raises
    orch.run()  # returns: it does not hang, and does not die quietly
    assert orch.controller_error == "RemoteError('pt hold_at failed')"
    r = client.get("/healthz")
    assert r.status_code == 503 and "the controller stopped: RemoteError" in Problem.model_validate(r.json()).detail


def test_trigger_and_jobs(api, sc) -> None:
    orch, link, client = api
    r = client.post("/api/v1/twin/trigger", json={"t_dt_s": 250, "reason": "test"})
    assert r.status_code == 202
    acc = TriggerAccepted.model_validate(r.json())
    assert acc.state == "queued" and orch.requests.get_nowait() == (acc.job_id, orch.schedule.plan(250.0))
    jobs = [JobView.model_validate(j) for j in client.get("/api/v1/twin/jobs").json()]
    assert [(j.job_id, j.source, j.reason, j.state) for j in jobs] == [(acc.job_id, "rest", "test", "queued")]
    assert JobView.model_validate(client.get(f"/api/v1/twin/jobs/{acc.job_id}").json()) == jobs[0]
    r = client.get("/api/v1/twin/jobs/nope")
    assert r.status_code == 404 and "nope" in Problem.model_validate(r.json()).detail
    for bad, field in (({"t_dt_s": -5}, "t_dt_s"), ({"scenarios": 2}, "scenarios"), ({"reason": "x" * 201}, "reason")):
        r = client.post("/api/v1/twin/trigger", json=bad)
        assert r.status_code == 422, bad
        assert ValidationProblem.model_validate(r.json()).detail[0].loc == ["body", field]
    multi = client.post("/api/v1/twin/trigger", json={"scenarios": len(sc.twin.multi_scenarios), "exploit": True})
    assert multi.status_code == 202 and orch.requests.get_nowait()[1] == orch.schedule.plan(multi=True, exploit=True)
    orch.done = Done(run_id="run-1", tick=9, t=sc.duration_s, tasks=0)
    r = client.post("/api/v1/twin/trigger", json={})
    assert r.status_code == 409 and Problem.model_validate(r.json())
    assert orch.requests.empty()


def test_a_trigger_past_the_queues_bound_gets_429_and_queues_nothing(api) -> None:
    orch, _, client = api
    for _ in range(orch.settings.max_queued_jobs):
        assert client.post("/api/v1/twin/trigger", json={}).status_code == 202
    jobs = len(orch.job_list())
    r = client.post("/api/v1/twin/trigger", json={"reason": "one too many"})
    assert r.status_code == 429 and r.headers["Retry-After"] and "queued already" in Problem.model_validate(r.json()).detail
    assert len(orch.job_list()) == jobs and orch.requests.qsize() == orch.settings.max_queued_jobs
    orch.requests.get_nowait()  # the controller took one: there is room again
    assert client.post("/api/v1/twin/trigger", json={}).status_code == 202


def test_phases_tasks_and_events(api, sc) -> None:
    orch, link, client = api
    assert [PhaseRow.model_validate(r) for r in client.get("/api/v1/metrics/phases").json()] == [
        PhaseRow(method=orch.spec.name, phase=p.name, n=0, n_nonfinite=0, seeds=0, mean=None, p90=None, p99=None)
        for p in sc.phases]  # fmt: skip
    tricky = [0.1 + 0.2, 1 / 3, 5e-324, 9.87654321234567e16, 123456789.12345679]
    metrics = [TaskMetric(sim_time=0.5 * i, vehicle=f"veh{i:04d}", task_id=10 - i, template=i % 6,
                          demand_cycles=1e9 + x, data_bits=1e6 + x, action=i, latency_s=x, phase=1)
               for i, x in enumerate(tricky)]  # fmt: skip
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=1, t=0.5, tasks=metrics, generated_total=11, server_rate_hz=[1e9] * 16,
                                       vehicles=5)))
    got = [TaskMetric.model_validate(t) for t in client.get("/api/v1/tasks").json()]
    assert [t.task_id for t in got] == sorted(m.task_id for m in metrics)
    by_id = {m.task_id: m for m in metrics}
    assert all(t.model_dump() == by_id[t.task_id].model_dump() for t in got)  # every float exact
    assert client.get("/api/v1/tasks").json()[-1]["latency_s"] == 0.30000000000000004
    rows = [PhaseRow.model_validate(r) for r in client.get("/api/v1/metrics/phases").json()]
    assert rows[1].n == len(tricky) and rows[1].mean == pytest.approx(sum(tricky) / len(tricky))
    assert rows[0].mean is None and math.isfinite(rows[1].p99)
    # events, in order
    t0 = sc.trigger_times(1)[0]
    orch.handle_hold(_held(link, t0, H("scheduled")))
    t_sync = _job(orch, "scheduled").sync_t + 0.1 + 0.2  # a float the JSON must carry exactly
    orch.handle_hold(_held(link, t_sync, H("sync", _job(orch, "scheduled").job_id)))
    events = [EventView.model_validate(e) for e in client.get("/api/v1/events").json()]
    assert events == orch.event_list() and [e.kind for e in events] == ["trigger", "sync"]
    assert events[1].time_s == t_sync


def test_openapi_documents_every_response(api) -> None:
    _, _, client = api
    paths = client.get("/openapi.json").json()["paths"]
    expected = {
        ("get", "/healthz"): {"200", "503"},
        ("get", "/api/v1/status"): {"200", "503"},
        ("post", "/api/v1/twin/trigger"): {"202", "400", "401", "409", "422", "429"},
        ("get", "/api/v1/twin/jobs"): {"200"},
        ("get", "/api/v1/twin/jobs/{job_id}"): {"200", "404", "422"},
        ("get", "/api/v1/metrics/phases"): {"200"},
        ("get", "/api/v1/tasks"): {"200"},
        ("get", "/api/v1/events"): {"200"},
        ("get", "/api/v1/dashboard/network"): {"200"},
        ("get", "/api/v1/dashboard/state"): {"200"},
        ("post", "/api/v1/whatif"): {"202", "400", "401", "409", "422"},  # 400: not JSON
        ("get", "/api/v1/whatifs"): {"200"},
        ("get", "/api/v1/whatif/{whatif_id}"): {"200", "404", "422"},
        ("post", "/api/v1/whatif/{whatif_id}/cancel"): {"200", "401", "404", "422"},
    }
    streams = {("get", "/metrics"), ("get", "/api/v1/dashboard/stream")}
    assert {(m, p) for p, ops in paths.items() for m in ops} == set(expected) | streams
    for (method, path), codes in expected.items():
        responses = paths[path][method]["responses"]
        assert set(responses) == codes, path
        for code in codes:  # every response has a schema, not an untyped body
            assert responses[code]["content"]["application/json"]["schema"], (path, code)
    # Prometheus' text format, documented as such
    assert set(paths["/metrics"]["get"]["responses"]["200"]["content"]) == {CONTENT_TYPE}
    assert set(paths["/api/v1/dashboard/stream"]["get"]["responses"]["200"]["content"]) == {"text/event-stream"}
    job_state = client.get("/openapi.json").json()["components"]["schemas"]["JobView"]["properties"]["state"]
    assert set(job_state["enum"]) == {"queued", "waiting for a tick boundary", "training", "synced", "skipped",
                                      "failed"}


# ---- the REST contract, fuzzed from its own OpenAPI schema (Schemathesis, every check) --------------------
FUZZ_TOKEN = "fuzz-token-0123456789"


def _fuzzed() -> Orchestrator:
    """An orchestrator with a recorded tick, so reads have content to check."""
    sc = load_scenario("reference").scaled(0.02)
    orch, _ = _orch(sc, method="online", allowed_hosts=("testserver", "127.0.0.1"), rest_token=FUZZ_TOKEN)
    orch.on_metrics(encode(TickMetrics(run_id="run-1", tick=3, t=1.5, tasks=[], generated_total=0,
                                       server_rate_hz=[1e9] * sc.n_servers, vehicles=0)))
    return orch


FUZZED_ORCH = _fuzzed()
FUZZED = schemathesis.openapi.from_asgi("/openapi.json", make_app(FUZZED_ORCH)).exclude(
    path="/api/v1/dashboard/stream")  # an endless event stream: test_dashboard reads it to its end


@FUZZED.parametrize()
@hypothesis.settings(max_examples=25, deadline=None, derandomize=True,  # one run, one result
                     suppress_health_check=list(hypothesis.HealthCheck))
def test_the_rest_api_keeps_its_own_contract_under_fuzzing(case) -> None:
    """No 5xx, every status code documented, every response (422s too) matching its schema, schema-invalid
    requests refused and valid ones accepted; the token-guarded trigger refuses a request without it."""
    FUZZED_ORCH.refresh_status()  # as the status thread does: a fresh answer from the (fake) PT
    case.call_and_validate(headers={"Authorization": f"Bearer {FUZZ_TOKEN}"})


def test_a_body_that_is_not_json_is_refused_as_documented(api) -> None:
    orch, _, client = api
    r = client.post("/api/v1/twin/trigger", content=b"\xff{", headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and Problem.model_validate(r.json()) and orch.job_list() == []
