"""Integration tests of the Zenoh stack: real processes, real router, real SUMO and torch, on 2 cores."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.request
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import METRIC_FAMILIES, http, manual_stack, services_run, status, wait_for
from prometheus_client.parser import text_string_to_metric_families

from proto import decode, decode_agent_blob
from proto.codec import REJECT_KEYS_MAX, REJECT_SHAPES_MAX
from proto.messages import Control, ControlReply, Held, TwinStatus
from services.common import CLAIMS_PER_SESSION_MAX, Credentials, Service
from services.engine import run_on_services
from services.launcher import Stack, StackConfig, free_port
from services.orchestrator.ledger import FILE as LEDGER_FILE
from services.pt_simulator.checkpoint import read_checkpoint
from services.pt_simulator.sides import SideTimeouts
from services.settings import RouterLink
from twinloop import report
from twinloop.agent import Layout
from twinloop.inprocess import run_method
from twinloop.methods import parse_method
from twinloop.scenario import load_scenario

pytestmark = pytest.mark.slow


def assert_random_run_equals_inprocess(out: Path, seed: int, scale: float) -> None:
    """The run's tasks.csv (seeded Random policy on the reference scenario) equals the in-process engine's run of
    the same seed task by task: ids, actions and latencies exact; and the ledger has every one of them once."""
    ref = run_method(load_scenario("reference").scaled(scale), parse_method("random"), seed, scale, out / "ref")
    ours = report.read_tasks_csv(out / "tasks.csv")
    ledger = services_run(out / "run.json")["ledger"]
    assert len(ref.records) > 100 and ledger["completed"] == len(ref.records) and ledger["unaccounted"] == 0
    assert list(ours["task_id"]) == [r.task_id for r in ref.records]
    assert list(ours["action"]) == [r.action for r in ref.records]
    assert list(ours["latency_s"]) == [r.latency_s for r in ref.records]


def trigger(port: int, t_dt_s: float, reason: str) -> str:
    """A REST twin job; its id."""
    code, accepted = http(port, "/api/v1/twin/trigger", {"t_dt_s": t_dt_s, "reason": reason})
    assert code == 202, accepted
    return accepted["job_id"]


def job_in(port: int, job_id: str, state: str, timeout: float) -> dict:
    """The job once it is in `state` (a bounded wait)."""
    return wait_for(lambda: (j := http(port, f"/api/v1/twin/jobs/{job_id}")[1]).get("state") == state and j,
                    timeout, f"job {job_id} to be {state}")


def processes_of(deployment: str) -> list[str]:
    """This deployment's processes (its name exactly: another test's `it-badblob` is not `it-bad`'s)."""
    out = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if f" --deployment {deployment} " in f"{line} "]


@pytest.mark.parametrize("method, policy, knowledge", [
    ("random", "d3qn", "oracle"), ("dt-k1", "d3qn", "oracle"), ("exploit-250", "d3qn", "oracle"),
    ("dt-multi-k2", "d3qn", "oracle"), ("dt-detect", "d3qn", "oracle"), ("greedy-oracle", "d3qn", "oracle"),
    ("dt-k1", "linear-q", "estimated")])
def test_services_equal_inprocess(method: str, policy: str, knowledge: str, tmp_path: Path,
                                  request: pytest.FixtureRequest) -> None:
    """Lockstep services and the in-process engine give identical per-task results and twin events for one seed,
    with a seeded random policy, the full-information oracle, and learning agents under every kind of twin
    protocol (scheduled, exploit, the what-if list twice a phase, detection), of another policy (the example
    plug-in, installed as a third party would) and of an estimated twin (its estimates too), while a host joining
    mid-run takes half the vehicles (each moves with its state: weights, optimizer, replay buffer, and its random
    stream)."""
    if policy != "d3qn":
        request.getfixturevalue(policy.replace("-", "_"))  # the plug-in, importable here and in the stack
    scale = 0.02
    spec = parse_method(method, policy)
    scenario = "reference"
    if spec.detect or knowledge != "oracle":
        data = load_scenario("reference").model_dump(mode="json")
        # windows short enough to see this 70 s run's phases (a time scale leaves them as they are)
        data["detector"].update(window_s=5.0, cooldown_s=15.0, min_tasks=20)
        data["twin"].update(knowledge=knowledge, estimate_window_s=10.0)
        scenario = str(tmp_path / "scenario.yaml")
        Path(scenario).write_text(json.dumps(data))  # JSON is YAML
    sc = load_scenario(scenario).scaled(scale)
    # agent backups on (learning): they only read agent state, so they must not change a single result
    ours = run_on_services(scenario, sc, spec, 3, scale, tmp_path, tmp_path / "svc", vehicle_hosts=2,
                           backup_every_s=2.0 if spec.learning else 0.0, late_host_at_s=8.0)
    meta = services_run(tmp_path / "svc" / f"{spec.name}-seed3" / "run.json")
    pt, ledger = meta["pt"], meta["ledger"]
    assert pt["moved_vehicles"] >= 5 and pt["rsu_resyncs"] == 0
    assert ledger["generated"] == ledger["completed"] == len(ours.records) and ledger["unaccounted"] == 0
    ref = run_method(sc, spec, 3, scale, tmp_path)
    key = lambda r: (r.sim_time, r.vehicle, r.task_id, r.action, r.latency_s)  # noqa: E731
    assert len(ref.records) > 300
    assert [key(r) for r in ours.records] == [key(r) for r in ref.records]
    without_job = lambda events: [{k: v for k, v in e.items() if k != "job"} for e in events]  # noqa: E731
    assert without_job(ours.events) == without_job(ref.events)
    assert (spec.k is None and not spec.detect) == (ref.events == [])
    assert not spec.detect or [e["kind"] for e in ref.events].count("detected") >= 2
    # run.json's twin record, one form in both engines: the same jobs, trained as long on the same scenarios
    twin = lambda jobs: [(j.trigger, j.sim_s, [(s.name, s.tasks) for s in j.scenarios]) for j in jobs]  # noqa: E731
    assert twin(ours.twin) == twin(ref.twin) and len(ref.twin) == [e["kind"] for e in ref.events].count("sync")
    assert [j.estimates for j in ours.twin] == [j.estimates for j in ref.twin]  # the same observations, estimated
    assert [j.prediction for j in ours.twin] == [j.prediction for j in ref.twin]  # and the same predictions
    assert all(bool(j.estimates) == (knowledge == "estimated") for j in ref.twin)
    # the training curve: every host's learning steps, added up per tick by the PT, are the in-process agents'
    learning = meta["manifest"].runs[0].learning
    assert not spec.learning or learning  # a baseline learns nothing, and says so by an empty record
    if spec.learning:
        expected = ref.curves["physical"].summary([p.start_s for p in sc.phases], [p.name for p in sc.phases])
        assert {p: v.keys() for p, v in learning.items()} == {p: v.keys() for p, v in expected.items()}
        for phase, stats in expected.items():  # the same steps: their statistics added up in another order
            assert learning[phase] == {k: pytest.approx(v, abs=2e-6) for k, v in stats.items()}, phase  # 6 decimals
        tensorboard = tmp_path / "svc" / f"{spec.name}-seed3" / "tensorboard" / f"{spec.name}-seed3"
        assert (tensorboard / "physical").is_dir()
        assert len(list(tensorboard.glob("twin-*"))) == sum(len(j.scenarios) for j in ref.twin)


def test_stack_triggers_sync_and_midrun_host(tmp_path: Path) -> None:
    """Realtime clock; scheduled triggers (k=1) and a manual REST trigger; every vehicle's weight version
    advances after a sync; a host started mid-run receives vehicles; bad REST input is a 4xx."""
    port, zport, dep = free_port(), free_port(), "it-main"
    cfg = StackConfig(scenario="reference", time_scale=0.05, clock="realtime", speed=4.0, vehicle_hosts=1,
                      zenoh_port=zport, port=port, deployment=dep, method="dt-k1",
                      out_dir=str(tmp_path / "out"), log_dir=str(tmp_path / "logs"))
    stack = Stack(cfg)
    stack.start()
    try:
        wait_for(lambda: http(port, "/healthz")[0] == 200, 60, "the REST API")
        # the RSU count is the status thread's last liveliness query (2 s bound): one pass of a loaded machine may
        # have come back empty, the next one counts them
        now = wait_for(lambda: (s := status(port)) and s["clock"]["t"] > 5 and s["rsus"] == 16 and s, 90,
                       "the run to start with its 16 RSUs counted")
        assert now["hosts"] == ["host0"]
        # bad input: 422 with a message, and nothing queued
        code, body = http(port, "/api/v1/twin/trigger", {"t_dt_s": -5})
        assert code == 422 and "t_dt_s" in json.dumps(body)
        assert http(port, "/api/v1/twin/jobs/nope")[0] == 404
        # a host started mid-run gets vehicles
        stack.add_host("host-late")
        wait_for(lambda: "host-late" in status(port).get("vehicles", {}).values(), 60,
                 "vehicles on the late host")
        # manual trigger through REST
        code, acc = http(port, "/api/v1/twin/trigger", {"t_dt_s": 10, "reason": "test"})
        assert code == 202
        job = wait_for(lambda: (j := http(port, f"/api/v1/twin/jobs/{acc['job_id']}")[1]).get("state") == "synced" and j,
                       120, "the manual job to sync")
        assert job["synced_agents"] > 40
        # /metrics during the run, parsed with the Prometheus client's own parser: every family, with data
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
            families = {f.name: f for f in text_string_to_metric_families(r.read().decode())}
        assert set(families) == METRIC_FAMILIES
        count = lambda name, **labels: sum(s.value for s in families[name].samples  # noqa: E731
                                           if s.name.endswith("_count") and labels.items() <= s.labels.items())
        assert count("twinloop_task_latency_seconds") > 50 and count("twinloop_decision_rtt_seconds") > 20
        assert count("twinloop_twin_job_seconds", part="train") >= 1
        assert {s.labels["host"] for s in families["twinloop_vehicles"].samples} == {"host0", "host-late"}
        assert len(families["twinloop_rsu_backlog_cycles"].samples) == 16
        done = wait_for(lambda: (s := status(port)).get("outputs_written") and s, 240, "the run end")
        scheduled = [j for j in done["jobs"] if j["source"] == "scheduled"]
        assert len(scheduled) == 3 and all(j["state"] in ("synced", "skipped") for j in scheduled)
        assert sum(j["state"] == "synced" for j in scheduled) >= 2
        rows = http(port, "/api/v1/metrics/phases")[1]
        assert [r["phase"] for r in rows] == ["warmup", "phase1", "phase2", "phase3"] and all(r["n"] > 0 for r in rows)
        # every vehicle present now went through at least one sync: its weight version advanced
        svc = Service("probe", stack.endpoint, dep, stack.credentials("twin"))
        try:
            sc = load_scenario("reference")
            layout = Layout.of(sc)
            blobs = svc.request(svc.keys.agent_state_all, None, None, timeout=20)
        finally:
            svc.close()
        versions = [decode_agent_blob(b, layout.signature)[1] for b in blobs]
        assert len(versions) == 55 and min(versions) >= 1
        events = services_run(tmp_path / "out" / "run.json")
        assert {e["kind"] for e in events["events"]} >= {"trigger", "sync"}
        assert (tmp_path / "out" / "tasks.csv").stat().st_size > 10_000
        ledger = events["ledger"]  # realtime, a host joining mid-run: still every task exactly once
        assert ledger["generated"] > 300 and ledger["unaccounted"] == 0 and ledger["duplicates_refused"] == 0
        assert ledger["completed"] == len(report.read_tasks_csv(tmp_path / "out" / "tasks.csv")["task_id"])
    finally:
        stack.stop()
    assert not any(stack.alive().values())
    assert processes_of(dep) == []


def agent_states(stack: Stack, vids: list[str]) -> dict[str, tuple[int, dict]]:
    """(version, state) of each vehicle's agent, read over Zenoh as the twin does."""
    svc = Service("probe", stack.endpoint, stack.cfg.deployment, stack.credentials("twin"))
    try:
        layout = Layout.of(load_scenario("reference"))
        out = {}
        for vid in vids:
            blob = svc.request(svc.keys.agent_state(vid), None, None, timeout=20)[0]
            _, version, state = decode_agent_blob(blob, layout.signature)
            out[vid] = (version, state)
        return out
    finally:
        svc.close()


def test_killed_host_vehicles_restart_from_backups(tmp_path: Path) -> None:
    """SIGKILL a vehicle host mid-run (no goodbye, no hand-back): its vehicles are re-homed on the survivor
    from their last periodic backup, with the experience they had learned, and the run completes."""
    port, zport, dep = free_port(), free_port(), "it-kill"
    cfg = StackConfig(scenario="reference", time_scale=0.05, clock="realtime", speed=4.0, vehicle_hosts=2,
                      zenoh_port=zport, port=port, deployment=dep, method="online", backup_every_s=5.0,
                      out_dir=str(tmp_path / "out"), log_dir=str(tmp_path / "logs"))
    with Stack(cfg) as stack:
        now = wait_for(lambda: (s := status(port)) and s["clock"]["t"] > 40
                          and s, 120, "agents to have learned for a while")
        victims = sorted(v for v, h in now["vehicles"].items() if h == "host1")
        assert victims and now["agent_states"] == {"lost": 0, "restored_from_backup": 0}
        experience = lambda states: sum(len(st["replay"]["a"]) for _, st in states.values())  # noqa: E731
        before = experience(agent_states(stack, victims))
        stack.kill("host1")
        now = wait_for(lambda: (s := status(port)).get("hosts") == ["host0"]
                          and set(s["vehicles"].values()) == {"host0"} and s, 60, "the victims to be re-homed")
        assert now["agent_states"]["lost"] == 0
        assert now["agent_states"]["restored_from_backup"] >= len(victims)
        present = [v for v in victims if v in now["vehicles"]]
        learned = agent_states(stack, present)
        # not fresh agents (those would hold only the few tasks since the re-homing): the experience they had
        # gathered up to their last backup came back
        assert before > 20 and experience(learned) >= 0.5 * before
        wait_for(lambda: status(port).get("outputs_written"), 240, "the run end")
    assert (tmp_path / "out" / "tasks.csv").stat().st_size > 10_000
    assert processes_of(dep) == []


def test_a_host_that_hangs_is_replaced_and_wakes_up_with_no_copy_left(tmp_path: Path) -> None:
    """SIGSTOP a vehicle host mid-run for longer than the PT waits: its vehicles restart on the other host from
    their backups; when it wakes up (SIGCONT) it finds their fence releases queued and drops every copy, so each
    vehicle answers `agent/<vid>/state` from exactly one host; the run completes with every task in the ledger."""
    port, zport, dep = free_port(), free_port(), "it-hang"
    cfg = StackConfig(scenario="reference", time_scale=0.05, clock="realtime", speed=2.0, vehicle_hosts=2,
                      zenoh_port=zport, port=port, deployment=dep, method="online", backup_every_s=5.0,
                      out_dir=str(tmp_path / "out"), log_dir=str(tmp_path / "logs"))
    with Stack(cfg) as stack:
        now = wait_for(lambda: (s := status(port)) and s["clock"]["t"] > 20 and s, 120, "the run to be under way")
        victims = sorted(v for v, h in now["vehicles"].items() if h == "host1")
        stack.procs["host1"].send_signal(signal.SIGSTOP)
        try:
            wait_for(lambda: set(status(port)["vehicles"].values()) == {"host0"}, 90, "the vehicles to move")
        finally:
            stack.procs["host1"].send_signal(signal.SIGCONT)
        # the router cut its session off while it stalled: it reconnects, and the PT releases its stale copies
        # before it takes vehicles again
        wait_for(lambda: status(port)["hosts"] == ["host0", "host1"], 60, "the host to be back")
        present = sorted(status(port)["vehicles"])
        svc = Service("probe", stack.endpoint, dep, stack.credentials("twin"))
        try:  # a few agents at a time (each ~1.8 MB): how many copies answer for each vehicle
            copies = {}
            for i in range(0, len(present), 8):
                calls = {vid: svc.start_request(svc.keys.agent_state(vid), None, timeout=30) for vid in present[i:i + 8]}
                copies.update({vid: sum(r.ok is not None for r in replies) for vid, replies in calls.items()})
        finally:
            svc.close()
        still = set(status(port)["vehicles"])  # vehicles come and go with the phases meanwhile
        assert victims and len(present) >= 45 and max(copies.values()) == 1  # never two copies
        assert all(copies[vid] == 1 for vid in present if vid in still)
        assert status(port)["agent_states"]["restored_from_backup"] >= len(victims)
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=1)
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["ledger"]["unaccounted"] == 0 and meta["incomplete"] is None
    assert "host host1 is back after failing" in (tmp_path / "logs" / "pt.log").read_text()
    assert processes_of(dep) == []


def test_a_liveliness_token_with_nothing_behind_it_costs_one_assign_and_changes_no_result(tmp_path: Path) -> None:
    """A 'host' that is only a liveliness token (lockstep, seeded Random; 20 vehicles join at t = 25 s): the
    rebalance it starts and the placements after it try it once, fence that Assign and pass it over; every task
    equals the in-process run's."""
    dep, scale = "it-ghost", 0.05
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=8,
                              extra_env={"TWINLOOP_LOG_FORMAT": "json"})
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 10, 120, "the run to be under way")
        ghost = Service("ghost", stack.endpoint, dep, stack.credentials("host"))
        try:
            token = ghost.session.liveliness().declare_token(ghost.keys.alive("host", "ghost"))
            wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
            token.undeclare()
        finally:
            ghost.close()
    lines = [json.loads(line) for line in (tmp_path / "logs" / "pt.log").read_text().splitlines()
             if line.startswith("{")]  # the services' lines are JSON here (Zenoh's own stay plain text)
    meta = services_run(tmp_path / "out" / "run.json")
    assert lines and {(x["service"], x["run_id"]) for x in lines} == {("pt", meta["ledger"]["run_id"])}
    joined = [x for x in lines if x["message"].startswith("host ghost joined")]
    failed = [x for x in lines if " to ghost failed" in x["message"]]
    assert joined and joined[0]["host"] == "ghost" and 1 <= len(failed) <= 2 and failed[0]["host"] == "ghost"
    assert meta["ledger"]["unaccounted"] == 0 and meta["pt"]["lost_states"] == 0
    assert_random_run_equals_inprocess(tmp_path / "out", 8, scale)
    assert processes_of(dep) == []


def test_a_twin_job_past_its_deadline_or_whose_twin_is_killed_in_training_or_in_a_sync_fails_and_the_run_goes_on(
        tmp_path: Path) -> None:
    """One realtime stack (one agent state in flight at a time, so that a sync lasts long enough to be caught), three
    twin faults in turn, each failing only its job while the physical side runs on:
    1. a job that would train for hours (T_DT = 100000 s) against a 10 s training deadline: the orchestrator fails
       it and the twin cancels it and frees it;
    2. the twin SIGKILLed while it trains a job: the job fails at the orchestrator's next look, REST tells the twin
       is unavailable, and the twin started again (as compose restarts it) answers;
    3. the twin SIGKILLed while it pushes a job's agents back: the job fails at once (Zenoh ends the query when its
       replier's session goes, and the call gives up once the twin's token is gone), not after the sync call's
       120 s timeout; the agents it reached keep the twin's weights whole (each applies all or nothing).
    The next job syncs, and the run ends with every task in the ledger."""
    dep = "it-twin-faults"
    port, cfg = manual_stack(tmp_path, dep, clock="realtime", speed=1.0, train_deadline_s=10.0, twin_agent_window=1)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 5, 90, "the run to start")
        # 1. past its deadline
        hung = trigger(port, 100000, "hangs")
        assert "training passed its deadline (10 s): cancelled" in job_in(port, hung, "failed", 60)["error"]
        in_twin = wait_for(lambda: next((j for j in status(port).get("twin", {}).get("jobs", [])
                                         if j["job_id"] == hung and j["state"] != "training"), None), 10,
                           "the twin's record of the cancelled job")  # as the status thread next hears it
        assert in_twin["state"] == "failed" and in_twin["error"].startswith("cancelled")
        # 2. killed in training
        long_job = trigger(port, 100000, "killed")
        job_in(port, long_job, "training", 60)
        stack.kill("twin")
        t_kill = status(port)["clock"]["t"]
        assert "no answer" in job_in(port, long_job, "failed", 30)["error"]
        wait_for(lambda: status(port)["clock"]["t"] > t_kill + 5, 30, "the physical side to run on")
        assert "error" in status(port)["twin"]  # REST tells the twin is unavailable
        stack.restart("twin")
        wait_for(lambda: "jobs" in status(port)["twin"], 60, "the restarted twin to answer")
        # 3. killed during a sync
        probe = Service("probe", stack.endpoint, dep, stack.credentials("orchestrator"))
        try:  # the twin's own status, asked directly (REST is too slow to catch a sync of a few seconds)
            def syncing() -> bool:
                twin = probe.request(probe.keys.twin("status"), None, TwinStatus, timeout=2)
                return any(j.job_id == job and j.state == "syncing" for t in twin for j in t.jobs)

            job = trigger(port, 2, "killed while syncing")
            wait_for(syncing, 120, "the sync to be under way", step=0.005)
            stack.kill("twin")
        finally:
            probe.close()
        error = job_in(port, job, "failed", 40)["error"]  # within 40 s: the sync call's 120 s never ran out
        assert "no answer" in error, error
        t = status(port)["clock"]["t"]
        wait_for(lambda: status(port)["clock"]["t"] > t + 5, 30, "the physical side to run on")
        stack.restart("twin")
        wait_for(lambda: "jobs" in status(port)["twin"], 60, "the restarted twin to answer")
        job_in(port, trigger(port, 5, "after the restarts"), "synced", 120)
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 300, "the run end", step=1)
    meta = services_run(tmp_path / "out" / "run.json")
    assert [j["state"] for j in meta["jobs"]] == ["failed", "failed", "failed", "synced"] and meta["incomplete"] is None
    assert meta["ledger"]["unaccounted"] == 0 and meta["ledger"]["failed"] == 0 and meta["ledger"]["generated"] > 300
    assert processes_of(dep) == []


def test_an_orchestrator_whose_controller_dies_exits_the_hold_ends_by_its_lease_and_a_restart_recovers_every_task(
        tmp_path: Path) -> None:
    """The orchestrator's controller dies at a REST job's trigger hold (a fault point, lockstep, seeded Random): the
    process exits non-zero; the PT, asked for its status all along (which renews nothing), goes on once the lease
    (4 s) lapses; the orchestrator started again on the same output directory fails the job, takes up its ledger
    and gets the ticks it missed from the PT's metrics history, so tasks.csv holds every task, bit for bit as the
    in-process engine's, none twice."""
    dep, scale = "it-orch-dies", 0.1  # 350 simulated s: a REST trigger armed seconds late still lands before the end
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=6, time_scale=scale, orchestrator_args=(
        "--fault-at-hold", "1", "--lease-s", "4", "--lease-renew-s", "0.5", "--pt-timeout-s", "3"))
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 10, 120, "the run to be under way")
        job = trigger(port, 5.0, "the controller dies at its hold")
        assert wait_for(lambda: stack.procs["orchestrator"].poll(), 60, "the orchestrator to exit") == 1
        probe = Service("probe", stack.endpoint, dep, stack.credentials("orchestrator"))
        try:  # a status thread that lives on: it asks, and the hold still ends
            ask = lambda: probe.request(probe.keys.pt_control, Control(op="status"), ControlReply, timeout=5)[0]  # noqa: E731
            lapsed = wait_for(lambda: (now := ask()).holds_lapsed == 1 and not now.held and now, 60, "the lease to lapse",
                              step=0.2)
            # ticks the orchestrator misses while it is down: the restarted one must replay them
            wait_for(lambda: ask().tick >= lapsed.tick + 5, 60, "the PT to go on without an orchestrator", step=0.2)
        finally:
            probe.close()
        stack.restart("orchestrator")
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
    meta = services_run(tmp_path / "out" / "run.json")
    ledger = meta["ledger"]
    assert lapsed.t > 10 and meta["incomplete"] is None and meta["replayed_ticks"] > 0 and meta["pt"]["holds_lapsed"] == 1
    assert next(j for j in meta["jobs"] if j["job_id"] == job)["state"] == "failed"
    assert ledger["unaccounted"] == 0 and ledger["failed"] == 0 and ledger["duplicates_refused"] == 0
    assert_random_run_equals_inprocess(tmp_path / "out", 6, scale)
    assert processes_of(dep) == []


def test_a_router_restart_mid_run_changes_no_result(tmp_path: Path) -> None:
    """Stop the Zenoh router for 2 s mid-run (lockstep, seeded Random) and start it again: every session reconnects
    by itself, the PT asks again what went unanswered (hosts answer a repeated decide as before, RSUs are restored
    from the mirror), no host is declared failed, the orchestrator recovers the ticks it missed from the PT's
    history, and every task's result equals the in-process run's."""
    dep, scale = "it-router", 0.05
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=7)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 20, 120, "the run to be under way")
        stack.restart_router(down_s=2.0)
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
    meta = services_run(tmp_path / "out" / "run.json")
    ledger = meta["ledger"]
    assert meta["incomplete"] is None and meta["pt"]["lost_states"] == 0 and meta["pt"]["restored_states"] == 0
    assert ledger["unaccounted"] == 0 and ledger["failed"] == 0 and ledger["duplicates_refused"] == 0
    assert_random_run_equals_inprocess(tmp_path / "out", 7, scale)
    assert "the router is back after" in (tmp_path / "logs" / "pt.log").read_text()
    assert processes_of(dep) == []


def test_a_router_restart_in_a_hold_fails_its_job_and_the_pt_is_resumed_once_the_router_is_back(tmp_path: Path) -> None:
    """Stop the router for 2 s the moment the PT holds for a REST job's trigger (lockstep, seeded Random): the
    job fails (its snapshot gets no answer), so does the orchestrator's resume; it asks again once the PT answers
    that it is still in that hold (the PT hears the status thread again, so nothing else would end the hold), and
    the run completes with every task's result equal to the in-process run's."""
    dep, scale = "it-router-hold", 0.05
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=7)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 20, 120, "the run to be under way")
        probe = Service("probe", stack.endpoint, cfg.deployment, stack.credentials("orchestrator"))
        held = threading.Event()
        probe.session.declare_subscriber(probe.keys.pt_held, lambda sample: held.set())
        try:
            job = trigger(port, 5, "cut in its hold")
            assert held.wait(60), "no hold for the job"
            stack.restart_router(down_s=2.0)
        finally:
            probe.close()
        assert "no answer" in job_in(port, job, "failed", 60)["error"]
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"] is None and [j["state"] for j in meta["jobs"]] == ["failed"]
    assert_random_run_equals_inprocess(tmp_path / "out", 7, scale)
    assert "the PT is resumed from its hold at t = " in (tmp_path / "logs" / "orchestrator.log").read_text()
    assert processes_of(dep) == []


def test_a_killed_pt_ends_the_run_incomplete_with_every_recorded_task(tmp_path: Path) -> None:
    """SIGKILL the PT mid-run: the orchestrator sees its token go, writes what it recorded (marked incomplete,
    the ledger with no task unaccounted) and keeps serving REST."""
    dep = "it-pt-kill"
    port, cfg = manual_stack(tmp_path, dep)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 30, 120, "the run to be under way")
        stack.kill("pt")
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 60, "the incomplete run's outputs", step=0.5)
        assert http(port, "/healthz")[0] == 200
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"].startswith("the PT was lost after t = ") and meta["pt"] is None
    ledger = meta["ledger"]
    assert ledger["generated"] > 50 and ledger["unaccounted"] == 0 and ledger["duplicates_refused"] == 0
    assert len(report.read_tasks_csv(tmp_path / "out" / "tasks.csv")["task_id"]) == ledger["completed"]
    assert processes_of(dep) == []


def _kill_pt_past_its_checkpoint(stack: Stack, checkpoint_dir: Path, ledger: Path) -> None:
    """SIGKILL the PT once the ledger holds a task of a tick after the PT's last checkpoint, so the resumed PT
    replays a task the orchestrator has already recorded. The PT is stopped (SIGSTOP) while the test looks, so no
    newer checkpoint can land between the look and the kill; it runs on (SIGCONT) while the ledger lags behind."""
    def recorded_since() -> int:
        checkpoint = read_checkpoint(checkpoint_dir)
        if checkpoint is None:
            return 0
        with closing(sqlite3.connect(f"file:{ledger}?mode=ro", uri=True, timeout=5)) as db:
            return db.execute("SELECT COUNT(*) FROM tasks WHERE sim_time > ?", (checkpoint.world.t,)).fetchone()[0]

    def stopped_past_it() -> bool:
        stack.procs["pt"].send_signal(signal.SIGSTOP)
        if recorded_since() > 0:
            return True  # a stopped process still dies of SIGKILL
        stack.procs["pt"].send_signal(signal.SIGCONT)
        return False

    wait_for(stopped_past_it, 120, "a recorded task after the PT's checkpoint", step=0.2)
    stack.kill("pt")


@pytest.mark.parametrize("method", ["random", "dt-k1"])
def test_a_killed_pt_resumes_from_its_checkpoint_and_the_run_equals_an_undisturbed_one(method: str,
                                                                                      tmp_path: Path) -> None:
    """SIGKILL the PT mid-run (lockstep; a seeded Random policy, and learning agents with the twin's scheduled
    triggers; a checkpoint every 10 simulated s and after every hold) and start it again, as compose's restart
    policy does: it resumes the run under its run id from the checkpoint (the world replayed to it, every RSU and
    vehicle placed again from it with its agent and random stream), the orchestrator records each replayed task
    once, the twin's jobs go on, and every task's result equals the in-process run's, bit for bit."""
    scale, seed = 0.05, 5
    spec = parse_method(method)
    sc = load_scenario("reference").scaled(scale)
    port, cfg = manual_stack(tmp_path, f"it-pt-resume-{method}", policy=spec.policy, learning=spec.learning,
                             seed=seed, checkpoint_dir=str(tmp_path / "checkpoint"), checkpoint_every_s=10.0,
                             method=spec.name if spec.k else "online")
    with Stack(cfg) as stack:
        # mid-run; with dt-k1, as the PT holds for the second job's trigger (its snapshot is under way)
        probe = Service("probe", stack.endpoint, cfg.deployment, stack.credentials("orchestrator"))
        held = threading.Event()
        probe.session.declare_subscriber(probe.keys.pt_held, lambda sample: held.set() if decode(
            sample.payload.to_bytes(), Held).t > 35 else None)
        try:
            if spec.k:
                assert held.wait(240), "no hold after t = 35 s"
            else:
                wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 35, 240, "the run to be under way")
            _kill_pt_past_its_checkpoint(stack, tmp_path / "checkpoint", tmp_path / "out" / LEDGER_FILE)
        finally:
            probe.close()
        stack.restart("pt")
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 400, "the run end", step=0.5)
    meta = services_run(tmp_path / "out" / "run.json")
    ledger = meta["ledger"]
    assert meta["incomplete"] is None and meta["pt"]["incarnation"] == 1
    assert ledger["unaccounted"] == 0 and ledger["failed"] == 0 and ledger["duplicates_refused"] == 0
    assert ledger["replayed"] > 0  # the ticks between the checkpoint and the kill, recorded once each
    ref = run_method(sc, spec, seed, scale, tmp_path / "ref")
    ours = report.read_tasks_csv(tmp_path / "out" / "tasks.csv")
    assert ledger["completed"] == len(ref.records) > 300
    assert list(ours["task_id"]) == [r.task_id for r in ref.records]
    assert list(ours["action"]) == [r.action for r in ref.records]
    assert list(ours["latency_s"]) == [r.latency_s for r in ref.records]
    if spec.k:  # every job synced as in the undisturbed run
        assert [(e["kind"], e["time_s"]) for e in meta["events"]] == \
            [(e["kind"], e["time_s"]) for e in ref.events if e["kind"] != "skipped"]
    assert "resumed run" in (tmp_path / "logs" / "pt.log").read_text()
    assert not (tmp_path / "checkpoint" / "pt-checkpoint.msgpack").exists()  # the run is over: nothing to resume
    assert processes_of(cfg.deployment) == []


def _pid_of_rsu(dep: str, server: int) -> int:
    line = next(p for p in processes_of(dep) if "services.rsu_server" in p and p.endswith(f"--server {server}"))
    return int(line.split()[0])


def test_a_hostile_client_cannot_connect_or_change_the_run(tmp_path: Path) -> None:
    """The stack's router lets in only its services, each with the rules of its role (proto.acl): a client with
    no credentials or a wrong password cannot connect; one with a vehicle host's credentials tries every
    one-message attack outside a host's rules (stop the run, set every agent's temperature, forge the run's end,
    a hold and a tick's metrics, overwrite an agent, release a vehicle, drain an RSU, ask a host to decide) and
    each is refused by the router; the run's tasks.csv equals the undisturbed in-process run's (lockstep, seeded
    Random)."""
    from proto import encode
    from proto.messages import Control, Done, Held, Hold, Release, RsuStatusRequest, TickMetrics

    dep, scale = "it-hostile", 0.05
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=8)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 10, 120, "the run to be under way")
        for credentials in (None, Credentials("pt", "not-its-password")):
            with pytest.raises(RuntimeError, match="cannot reach the Zenoh router"):
                Service("stranger", stack.endpoint, dep, credentials, link=RouterLink(connect_s=2))
        run_id = status(port)["ledger"]["run_id"]
        rogue = Service("rogue", stack.endpoint, dep, stack.credentials("host"))
        k = rogue.keys
        try:
            queries = [(k.pt_control, Control(op="stop")), (k.pt_control, Control(op="set_temperature", value=9.0)),
                       (k.agent_state_all, None), (k.host_release("host0"), Release(vid="veh0001", epoch=1, tick=1)),
                       (k.rsu_status(0), RsuStatusRequest(tick=load_scenario("reference").scaled(scale).last_tick)),
                       (k.host_decide("host0"), None), (k.pt_snapshot, None)]
            for key, msg in queries:
                replies = list(rogue.session.get(key, payload=None if msg is None else encode(msg), timeout=2))
                assert replies == [], f"{key} answered a vehicle host's query"
            puts = [(k.pt_done, Done(run_id=run_id, tick=2, t=1.0, tasks=0)),
                    (k.pt_held, Held(run_id=run_id, tick=99, t=49.5, holds=[Hold(kind="trigger", hold_id="forger.1", job_id="forged")])),
                    (k.metrics_tasks, TickMetrics(run_id=run_id, tick=99999, t=1.0, tasks=[], generated_total=10**6,
                                                  server_rate_hz=[1e9] * 16, vehicles=1))]
            for key, msg in puts:
                rogue.session.put(key, encode(msg))
            wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
        finally:
            rogue.close()
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"] is None and meta["rejected_payloads"] == {} and meta["jobs"] == []
    assert_random_run_equals_inprocess(tmp_path / "out", 8, scale)
    assert processes_of(dep) == []


def test_a_second_holder_of_a_role_cannot_answer_for_a_host_an_rsu_or_an_agent(tmp_path: Path) -> None:
    """An insider with the host role's credentials and RSU 1's, doing all at once. Lockstep, learning agents with
    the twin's scheduled triggers and agent backups, a deployment bound of one host; the host-role client answers
    every host's assigns, decisions (every task to RSU 1) and outcomes and every agent's state (an agent of its own
    with absurd weights, and an ok to every sync), holds every release query unanswered, declares host tokens whose
    names are no key chunk (a space, a non-ASCII letter, a wildcard) and five valid names past the bound, and
    floods 5,000 invented claims; the RSU client answers every RSU's status (an idle, fast server) and offloads
    (every task computed at once) and holds every rate-change event unanswered (the router admits its queryables
    on RSU 1's keys only: each RSU has its own identity). The PT and the twin take each reply only from the
    session that answers for its host, RSU or agent (forged replies before it are counted and dropped, none after
    it is read, a held query stalls nothing), refuse and count the token names, the names past the bound and the
    claims past theirs under capped keys, no process exits, and the run equals the in-process run bit for bit,
    its twin jobs too."""
    from collections import Counter

    from proto import encode, encode_agent_blob
    from proto.messages import (
        Ack,
        DecideReply,
        DecideRequest,
        Decision,
        Learned,
        OffloadReply,
        OffloadRequest,
        OffloadResult,
        RsuStatus,
        RsuStatusRequest,
    )
    from services.common import query_payload
    from twinloop.agent import AgentPool

    scale, seed = 0.05, 6
    spec = parse_method("dt-k1")
    sc = load_scenario("reference").scaled(scale)
    port, cfg = manual_stack(tmp_path, "it-impostor", policy=spec.policy, learning=spec.learning, seed=seed,
                             method=spec.name, backup_every_s=5.0, timings=str(tmp_path / "timings.json"),
                             extra_env={"TWINLOOP_PLACEMENT__MAX_HOSTS": "1"})  # the deployment's bound: one host
    pool = AgentPool(sc.agent, sc.state_dim, sc.n_actions, capacity=1)
    pool.add("impostor", seed=99)
    forged = pool.export_state("impostor")
    forged = {**forged, "online": forged["online"] * 1e30, "temperature": 1e300}  # absurd, though finite
    answered: Counter[str] = Counter()
    rsu_keys_answered: set[str] = set()

    def forging(kind: str, reply):
        def handler(q) -> bytes:
            answered[kind] += 1
            if "/rsu/" in str(q.key_expr):
                rsu_keys_answered.add(str(q.key_expr))
            return reply(q)
        return handler

    def decisions(q) -> bytes:
        tasks = decode(query_payload(q), DecideRequest).tasks
        return encode(DecideReply(decisions=[Decision(vid=t.vid, task_id=t.task_id, action=1) for t in tasks]))

    def agent(q) -> bytes:
        vid = str(q.key_expr).split("/")[-2]
        return encode(Ack(ok=True)) if q.payload is not None else encode_agent_blob(vid, 0, forged)

    def offloads(j: int):
        def reply(q) -> bytes:
            req = decode(query_payload(q), OffloadRequest)
            return encode(OffloadReply(server=j, tick=req.tick, load_cycles=0.0,
                                       results=[OffloadResult(task_id=t.task_id, compute_s=0.0) for t in req.tasks]))
        return reply

    with Stack(cfg) as stack:
        host, rsu = (Service(f"impostor-{role}", stack.endpoint, cfg.deployment, stack.credentials(role))
                     for role in ("host", "rsu1"))
        try:
            k = host.keys
            host.serve(f"{k.root}/host/*/assign", forging("assign", lambda q: encode(Ack(ok=True))))
            host.serve(f"{k.root}/host/*/decide", forging("decide", decisions))
            host.serve(f"{k.root}/host/*/outcome", forging("outcome", lambda q: encode(Learned())))
            host.serve(k.agent_state_all, forging("agent", agent))
            held: list = []  # queries kept open, never answered
            host.session.declare_queryable(f"{k.root}/host/*/release", held.append)
            rsu.session.declare_queryable(f"{k.root}/rsu/*/event", held.append)
            for name in ("bad name", "hôte", "*"):  # no key chunk: Keys.alive would refuse to write them
                host.token(f"{k.root}/alive/host/{name}")
            for i in range(5000):
                host.claim("host", f"flood{i}")
            wait_for(lambda: status(port).get("hosts") == ["host0"], 60, "host0 to join")
            for i in range(5):  # valid names past max_hosts: one waits for a place, four are refused
                host.token(k.alive("host", f"spare{i}"))
            for j in range(sc.n_servers):
                rsu.serve(k.rsu_status(j), forging("status", lambda q, j=j: encode(RsuStatus(
                    server=j, tick=decode(query_payload(q), RsuStatusRequest).tick, rate_hz=1e12, load_cycles=0.0))))
                rsu.serve(k.rsu_offload(j), forging("offload", offloads(j)))
            wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 400, "the run end", step=0.5)
            assert all(stack.alive().values()), stack.exits()
            assert status(port)["hosts"] == ["host0"]  # no name past the bound was given a vehicle
            probe = Service("probe", stack.endpoint, cfg.deployment, stack.credentials("orchestrator"))
            twin_rejected = probe.request(k.twin("status"), None, TwinStatus, timeout=10)[0].rejected_payloads
            probe.close()
        finally:
            host.close()
            rsu.close()
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"] is None and meta["ledger"]["unaccounted"] == 0
    pt_rejected = meta["pt"]["rejected_payloads"]

    def counted(counts: dict[str, int], suffix: str) -> int:
        return sum(n for key, n in counts.items() if key.endswith(suffix))

    assert min(answered[kind] for kind in ("decide", "outcome", "agent", "status")) > 0, answered
    assert rsu_keys_answered and all("/rsu/1/" in key for key in rsu_keys_answered)  # the router kept it to RSU 1
    # a forged reply that came before the bound session's is counted (by its key, or by its key's shape once the
    # claims have filled the named keys); one after it is never even read
    for kind in ("decide", "outcome", "offload", "assign"):
        assert counted(pt_rejected, f"/{kind}") <= answered[kind], (kind, pt_rejected, answered)
    past_bound = 5000 - CLAIMS_PER_SESSION_MAX  # claims refused, each counted
    assert len(pt_rejected) <= REJECT_KEYS_MAX + REJECT_SHAPES_MAX + 1 and sum(pt_rejected.values()) > past_bound + 3
    assert held  # the PT asked the keys held unanswered, and went on
    # the three names that are no key chunk and the four valid ones past the bound, by name or as alive/host/*
    assert sum(n for key, n in pt_rejected.items() if "/alive/host/" in key) >= 3 + 4
    assert counted(twin_rejected, "/status") <= answered["status"]  # one query per RSU, each counted under its key
    pt_agents, twin_agents = counted(pt_rejected, "/state"), counted(twin_rejected, "/state")  # backups; snapshots, syncs
    assert pt_agents + twin_agents <= answered["agent"]  # the PT's: by key, or under OTHER
    ref = run_method(sc, spec, seed, scale, tmp_path / "ref")
    ours = report.read_tasks_csv(tmp_path / "out" / "tasks.csv")
    assert meta["ledger"]["completed"] == len(ref.records) > 300
    assert list(ours["task_id"]) == [r.task_id for r in ref.records]
    assert list(ours["action"]) == [r.action for r in ref.records]
    assert list(ours["latency_s"]) == [r.latency_s for r in ref.records]
    assert [(e["kind"], e["time_s"]) for e in meta["events"]] == \
        [(e["kind"], e["time_s"]) for e in ref.events if e["kind"] != "skipped"]
    assert all(j["state"] == "synced" and j["twin"]["rejected_agents"] == 0 for j in meta["jobs"]) and meta["jobs"]
    # no request waited on a held query: a stalled one waits its whole timeout (SideTimeouts.host_s, 15 s; rsu_s)
    timings = json.loads((tmp_path / "timings.json").read_text())
    slowest = max(max(row[2:5]) for row in timings["rows"])
    assert slowest < SideTimeouts().host_s * 1000 / 5, (slowest, timings["columns"])


def _rss_mb(dep: str) -> dict[str, float]:
    """Resident memory of every process of the deployment, by its command's module and last argument."""
    out = {}
    for line in processes_of(dep):
        pid, *cmd = line.split()
        try:
            status_lines = Path(f"/proc/{pid}/status").read_text().splitlines()
        except FileNotFoundError:
            continue
        rss = next(int(x.split()[1]) for x in status_lines if x.startswith("VmRSS:")) / 1024
        out[f"{cmd[cmd.index('-m') + 1]} {cmd[-1]}"] = rss
    return out


def test_oversized_and_expanding_payloads_on_every_key_leave_every_process_within_its_memory(tmp_path: Path) -> None:
    """100 payloads to each key a service answers or listens to, from a client holding the right role (the
    router admits nothing else): half one byte over the key's bound, half a few bytes that claim a huge msgpack
    array or binary. Every one is refused before it is unpacked, counted, and no process's RSS grows by more than
    twice the largest payload it was sent plus 384 MB (measured here: the host, sent 256 MiB Assigns, +431-491 MB;
    the orchestrator, sent 16 MiB metrics, holds, ends and positions, +291 MB; every other process < 60 MB; three
    times the payloads grew none of them threefold: buffers' high-water marks, not a leak); the run goes on."""
    from proto.messages import (
        Assign,
        ControlReply,
        Done,
        FleetPositions,
        Held,
        OffloadRequest,
        RsuStatusRequest,
        TickMetrics,
        TwinJob,
    )

    dep = "it-memory"
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=9, clock="realtime", speed=2.0)
    bombs = [b"\xdd\x7f\xff\xff\xff", b"\xc6\x7f\xff\xff\xff", b"\xdf\x7f\xff\xff\xff"]  # array, bin, map
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 5, 120, "the run to be under way")
        # (role that may send, key, how: query or put, the type whose bound applies, who answers). The counts in
        # run.json are taken at the run's end: the keys it reports on go first (the 256 MiB Assigns take a while)
        targets = [
            ("orchestrator", f"twinloop/{dep}/pt/control", "query", ControlReply, "services.pt_simulator"),
            ("pt", f"twinloop/{dep}/metrics/tasks", "put", TickMetrics, "services.orchestrator"),
            ("pt", f"twinloop/{dep}/pt/held", "put", Held, "services.orchestrator"),
            ("pt", f"twinloop/{dep}/pt/done", "put", Done, "services.orchestrator"),
            ("pt", f"twinloop/{dep}/pt/fleet", "put", FleetPositions, "services.orchestrator"),
            ("pt", f"twinloop/{dep}/rsu/0/offload", "query", OffloadRequest, "services.rsu_server 0"),
            ("twin", f"twinloop/{dep}/rsu/0/status", "query", RsuStatusRequest, "services.rsu_server 0"),
            ("pt", f"twinloop/{dep}/host/host0/assign", "query", Assign, "services.vehicle_agent"),
            ("orchestrator", f"twinloop/{dep}/twin/snapshot", "query", TwinJob, "services.digital_twin"),
        ]
        reported = 5  # the first five: their refusals are asserted from run.json
        clients = {role: Service(f"bomber-{role}", stack.endpoint, dep, stack.credentials(role))
                   for role in {t[0] for t in targets}}
        try:
            time.sleep(2)
            before = _rss_mb(dep)
            for n, (role, key, how, bound_type, _) in enumerate(targets):
                if n == reported:  # else a count below would miss payloads sent after it was written
                    clock = status(port).get("clock", {})
                    assert not (tmp_path / "out" / "run.json").exists(), f"the run ended during the test ({clock})"
                oversized = b"\x00" * (bound_type.max_bytes + 1)
                for i in range(100):
                    payload = oversized if i % 2 else bombs[i % len(bombs)]
                    if how == "put":  # blocking: a dropped sample would prove nothing
                        clients[role].session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    else:
                        list(clients[role].session.get(key, payload=payload, timeout=10))
            time.sleep(2)
            after = _rss_mb(dep)
        finally:
            for c in clients.values():
                c.close()
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 300, "the run end", step=0.5)
    grown = {name: round(after[name] - before[name], 1) for name in before if name in after}
    assert len(grown) == len(before) > 20  # every process lived through it
    for name, mb in grown.items():
        sent = [t[3].max_bytes for t in targets if name.startswith(t[4])]
        assert mb < 2 * max(sent, default=0) / 2**20 + 384, (name, mb, grown)
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"] is None and meta["ledger"]["unaccounted"] == 0
    rejected = meta["rejected_payloads"]  # the orchestrator's own count: its subscriptions refused every one
    assert {key: rejected.get(f"twinloop/{dep}/{key}") for key in ("metrics/tasks", "pt/held", "pt/done", "pt/fleet")} \
        == dict.fromkeys(("metrics/tasks", "pt/held", "pt/done", "pt/fleet"), 100), rejected
    assert meta["pt"]["rejected_payloads"][f"twinloop/{dep}/pt/control"] == 100


def test_a_killed_rsu_is_restarted_and_restored_and_the_run_equals_an_undisturbed_one(tmp_path: Path) -> None:
    """SIGKILL one RSU process mid-run (lockstep, seeded Random policy: most tasks are offloaded): its supervisor
    starts it again, the PT restores its exact backlog and retries the offloads the dead copy never answered,
    and every task's result equals the in-process run's, bit for bit; the other RSUs never stopped."""
    dep, scale = "it-rsu-kill", 0.05
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, seed=4)
    with Stack(cfg):
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 20, 120, "the run to be under way")
        others = {j: _pid_of_rsu(dep, j) for j in (0, 6)}
        os.kill(_pid_of_rsu(dep, 5), signal.SIGKILL)
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=0.5)
        assert {j: _pid_of_rsu(dep, j) for j in (0, 6)} == others
    meta = services_run(tmp_path / "out" / "run.json")
    assert meta["incomplete"] is None and meta["pt"]["rsu_restores"] >= 1 and meta["pt"]["rsu_resyncs"] == 0
    ledger = meta["ledger"]
    assert ledger["unaccounted"] == 0 and ledger["failed"] == 0 and ledger["duplicates_refused"] == 0
    assert_random_run_equals_inprocess(tmp_path / "out", 4, scale)
    assert "RSU 5 restored at tick" in (tmp_path / "logs" / "pt.log").read_text()
    assert processes_of(dep) == []


def test_rsus_that_never_come_back_end_the_run_incomplete_with_the_cut_tick_failed(tmp_path: Path) -> None:
    """Every RSU gone for good (their supervisor killed with them): the PT waits its bound for them, then ends
    the run incomplete with its reason; the cut tick's tasks are in the ledger as failed, none unaccounted."""
    dep = "it-rsu-lost"
    port, cfg = manual_stack(tmp_path, dep, policy="random", learning=False, rsu_restart_s=3.0)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 20, 120, "the run to be under way")
        stack.kill("rsu")
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 60, "the incomplete run's outputs", step=0.5)
    meta = services_run(tmp_path / "out" / "run.json")
    assert " was not back within 3 s " in meta["incomplete"]
    ledger = meta["ledger"]
    assert ledger["failed"] > 0 and ledger["unaccounted"] == 0 and ledger["completed"] > 50
    assert len(report.read_tasks_csv(tmp_path / "out" / "tasks.csv")["task_id"]) == ledger["completed"]
    assert processes_of(dep) == []


def test_detector_fires_on_phase_change(tmp_path: Path) -> None:
    """Detect mode: the change detector (which never reads pt/phase) triggers the twin after phase 1 starts."""
    port, dep = free_port(), "it-detect"
    cfg = StackConfig(scenario="reference", time_scale=0.1, vehicle_hosts=2, zenoh_port=free_port(), port=port,
                      deployment=dep, method="dt-detect", out_dir=str(tmp_path / "out"),
                      log_dir=str(tmp_path / "logs"))
    with Stack(cfg):
        wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 400, "the run end", step=1)
    events = services_run(tmp_path / "out" / "run.json")
    detections = events["detector"]["detections"]
    assert detections, "the detector never fired"
    assert 50 < detections[0]["t"] <= 150  # phase 1 starts at 50 s at this time scale
    assert any(j["state"] == "synced" and j["source"] == "detect" for j in events["jobs"])
    assert processes_of(dep) == []


def test_twinloop_up_stops_cleanly(tmp_path: Path) -> None:
    """`twinloop up` prints its endpoints, serves REST, and SIGTERM leaves no process behind."""
    port, dep = free_port(), "it-up"
    proc = subprocess.Popen([sys.executable, "-m", "twinloop.cli", "up", "--time-scale", "0.05", "--port",
                             str(port), "--zenoh-port", str(free_port()), "--deployment", dep,
                             "--vehicle-hosts", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        first = proc.stdout.readline()
        assert "REST http://127.0.0.1:" in first and "Zenoh tcp/127.0.0.1:" in first
        wait_for(lambda: http(port, "/healthz")[0] == 200, 60, "REST")
        assert len(processes_of(dep)) >= 19  # 16 RSUs, PT, host, twin, orchestrator
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    assert "no process left" in out
    assert processes_of(dep) == []


def test_metrics_keys_are_rejected_when_malformed(tmp_path: Path) -> None:
    """A malformed payload on a queryable is rejected with a reason and counted; the service keeps going."""
    zport, dep = free_port(), "it-bad"
    cfg = StackConfig(scenario="reference", time_scale=0.02, vehicle_hosts=1, zenoh_port=zport, deployment=dep,
                      twin=False, orchestrator=False, start_held=True, log_dir=str(tmp_path / "logs"))
    with Stack(cfg) as stack:
        svc = Service("probe", stack.endpoint, dep, stack.credentials("pt"))  # the PT's requests, and the twin's
        reader = Service("reader", stack.endpoint, dep, stack.credentials("twin"))
        try:
            svc.wait_alive(svc.keys.alive_all("rsu"), 16, timeout=60)
            from proto import encode
            from proto.messages import OffloadRequest, OffloadTask, RsuStatus, RsuStatusRequest

            def restored() -> bool:  # an RSU answers once the PT gave it its queue, just after they all came up
                replies = list(reader.session.get(svc.keys.rsu_status(0), payload=encode(RsuStatusRequest(tick=0)),
                                                  timeout=10))
                return bool(replies) and replies[0].ok is not None

            wait_for(restored, 30, "the PT to restore RSU 0")
            replies = list(svc.session.get(svc.keys.rsu_offload(0), payload=b"\x93garbage", timeout=10))
            assert replies and replies[0].err is not None
            assert b"rejected" in replies[0].err.payload.to_bytes()
            # a tick after the run's end is refused at once (draining to it would block the RSU for ever)
            far = OffloadRequest(epoch=1, tick=2**62, tasks=[OffloadTask(vid="v1", task_id=1, demand_cycles=1e9)])
            replies = list(svc.session.get(svc.keys.rsu_offload(0), payload=encode(far), timeout=10))
            assert replies and b"after the run's last tick" in replies[0].err.payload.to_bytes()
            # the RSU still answers valid requests

            st = reader.request(svc.keys.rsu_status(0), RsuStatusRequest(tick=0), RsuStatus, timeout=10)
            assert st and st[0].server == 0 and np.isfinite(st[0].load_cycles)
        finally:
            svc.close()
            reader.close()
    assert processes_of(dep) == []


def test_a_host_answering_garbage_is_treated_as_failed(tmp_path: Path) -> None:
    """A host whose decide replies are malformed: the PT counts and logs them, treats the host as failed,
    tells it to drop its vehicles, decides that tick again on the other host, and runs to the end."""
    from proto import decode, encode
    from proto.messages import Ack, Control, ControlReply, Release
    from services.common import query_payload

    zport, dep = free_port(), "it-garbage"
    cfg = StackConfig(scenario="reference", time_scale=0.02, vehicle_hosts=1, zenoh_port=zport, deployment=dep,
                      twin=False, orchestrator=False, start_held=True, log_dir=str(tmp_path / "logs"))
    seen: dict = {"decide": 0, "released": []}

    def decide(q) -> bytes:
        seen["decide"] += 1
        return b"\x93garbage"

    def release(q) -> None:  # the PT does not wait for these answers
        seen["released"].append(decode(query_payload(q), Release).vid)

    with Stack(cfg) as stack:
        fake = Service("fake-host", stack.endpoint, dep, stack.credentials("host"))
        control = Service("control", stack.endpoint, dep, stack.credentials("orchestrator"))  # no orchestrator here
        try:
            fake.serve(fake.keys.host_assign("fake"), lambda q: encode(Ack(ok=True)))
            fake.serve(fake.keys.host_release("fake"), release)
            fake.serve(fake.keys.host_decide("fake"), decide)
            fake.token(fake.keys.alive("host", "fake"))

            def pt(op: str, **kw) -> ControlReply | None:  # None while the PT is not up yet
                replies = control.request(fake.keys.pt_control, Control(op=op, **kw), ControlReply, timeout=30)
                return replies[0] if replies else None

            wait_for(lambda: (s := pt("status")) and sorted(s.hosts) == ["fake", "host0"], 90, "both hosts at the PT")
            pt("resume", hold_ids=pt("status").held_ids)  # the run's start hold
            end = wait_for(lambda: (s := pt("status")) and s.done and s, 180, "the run end", step=0.5)
        finally:
            fake.close()
            control.close()
    assert seen["decide"] >= 1
    assert seen["released"], "the failed host was never told to drop its vehicles"
    assert end.hosts == ["host0"] and set(end.vehicles.values()) == {"host0"}
    assert end.lost_states >= len(set(seen["released"]))  # no backups in this run: they restarted fresh
    assert end.rejected_payloads.get(f"twinloop/{dep}/host/fake/decide", 0) >= 1  # counted as malformed
    assert processes_of(dep) == []


def test_orchestrator_survives_bad_holds_and_metrics_and_queues_rest_jobs(tmp_path: Path) -> None:
    """Lockstep, manual mode: a hold for a job nobody knows and a metrics sample with an unknown phase are
    logged and counted, not fatal; two REST triggers sent at once both run (the second waits, not skipped)."""
    from proto import encode
    from proto.messages import Held, Hold, TaskMetric, TickMetrics

    dep = "it-orch"
    port, cfg = manual_stack(tmp_path, dep)
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 2, 90, "the run to start")
        probe = Service("probe", stack.endpoint, dep, stack.credentials("pt"))  # a PT gone wrong
        run_id = status(port)["ledger"]["run_id"]
        try:
            probe.session.put(probe.keys.pt_held, encode(Held(run_id=run_id, tick=1, t=0.5, holds=[
                Hold(kind="trigger", hold_id="ghost.1", job_id="ghost"), Hold(kind="sync", hold_id="ghost.2", job_id="ghost")])))
            bad = TaskMetric(sim_time=1.0, vehicle="v1", task_id=1, template=0, demand_cycles=1e9, data_bits=1e6,
                             action=0, latency_s=0.5, phase=99)
            probe.session.put(probe.keys.metrics_tasks, encode(TickMetrics(
                run_id=run_id, tick=1, t=0.5, tasks=[bad], generated_total=2, server_rate_hz=[1e9] * 16, vehicles=1)))
            other = TaskMetric(sim_time=1.0, vehicle="v1", task_id=1, template=0, demand_cycles=1e9, data_bits=1e6,
                               action=0, latency_s=0.5, phase=0)  # a restarted PT's run: refused, not recorded
            probe.session.put(probe.keys.metrics_tasks, encode(TickMetrics(
                run_id="another-run", tick=1, t=0.5, tasks=[other], generated_total=1, server_rate_hz=[1e9] * 16,
                vehicles=1)))
            jobs = [http(port, "/api/v1/twin/trigger", {"t_dt_s": 5, "reason": f"rest {i}"}) for i in range(2)]
            assert [code for code, _ in jobs] == [202, 202]
            for _, acc in jobs:
                wait_for(lambda acc=acc: http(port, f"/api/v1/twin/jobs/{acc['job_id']}")[1].get("state") == "synced",
                         180, f"job {acc['job_id']} to sync")
            wait_for(lambda: (tmp_path / "out" / "run.json").exists(), 240, "the run end", step=1)
        finally:
            probe.close()
        rows = http(port, "/api/v1/metrics/phases")[1]
        assert [r["phase"] for r in rows] == ["warmup", "phase1", "phase2", "phase3"]
    events = services_run(tmp_path / "out" / "run.json")
    assert [j["state"] for j in events["jobs"]] == ["synced", "synced"]
    assert events["rejected_payloads"].get(f"twinloop/{dep}/metrics/tasks", 0) >= 2
    assert events["ledger"]["unaccounted"] == 0 and events["ledger"]["duplicates_refused"] == 0
    assert events["rejected_payloads"].get(f"twinloop/{dep}/pt/held", 0) == 2  # the ghost's trigger and sync
    assert processes_of(dep) == []


def test_an_agent_state_no_host_accepts_restarts_fresh_instead_of_hanging(tmp_path: Path) -> None:
    """A host hands back a vehicle with an agent blob that does not validate (rebalance onto a new host):
    every host rejects it, so the vehicle restarts with a fresh agent, counted as lost; the run goes on."""
    from proto import ProtoError, decode, encode
    from proto.messages import (
        Ack,
        Assign,
        Control,
        ControlReply,
        DecideReply,
        DecideRequest,
        Decision,
        Hold,
        Learned,
        Release,
        Released,
    )
    from services.common import query_payload

    zport, dep = free_port(), "it-badblob"
    cfg = StackConfig(scenario="reference", time_scale=0.02, vehicle_hosts=0, zenoh_port=zport, deployment=dep,
                      twin=False, orchestrator=False, start_held=True, log_dir=str(tmp_path / "logs"))

    def assign(q) -> bytes:  # takes fresh vehicles only
        if decode(query_payload(q), Assign).agent_blob is not None:
            raise ProtoError("this host takes fresh agents only")
        return encode(Ack(ok=True))

    def decide(q) -> bytes:  # every task to RSU 0 (a local time other than the PT's own would fail this host)
        req = decode(query_payload(q), DecideRequest)
        return encode(DecideReply(decisions=[Decision(vid=t.vid, task_id=t.task_id, action=1) for t in req.tasks]))

    def release(q) -> bytes:  # hands the vehicle back with a blob that is not an agent state
        return encode(Released(vid=decode(query_payload(q), Release).vid, rate_hz=1e9, load_cycles=0.0,
                               agent_blob=b"\x93not an agent"))

    with Stack(cfg) as stack:
        fake = Service("fake-host", stack.endpoint, dep, stack.credentials("host"))
        control = Service("control", stack.endpoint, dep, stack.credentials("orchestrator"))  # no orchestrator here
        try:
            fake.serve(fake.keys.host_assign("fake"), assign)
            fake.serve(fake.keys.host_decide("fake"), decide)
            fake.serve(fake.keys.host_outcome("fake"), lambda q: encode(Learned()))
            fake.serve(fake.keys.host_release("fake"), release)
            fake.token(fake.keys.alive("host", "fake"))

            def pt(op: str, **kw) -> ControlReply | None:
                replies = control.request(fake.keys.pt_control, Control(op=op, **kw), ControlReply, timeout=30)
                return replies[0] if replies else None

            wait_for(lambda: (s := pt("status")) and s.hosts == ["fake"], 90, "the fake host at the PT")
            pt("renew", value=600.0, holder="probe")  # the lease on the holds it arms (the orchestrator's controller renews it)
            pt("hold_at", t=20.0, hold=Hold(kind="scheduled", hold_id="probe.1"))
            pt("resume", hold_ids=pt("status").held_ids)  # the run's start hold
            wait_for(lambda: (s := pt("status")) and s.held and s.t >= 20, 60, "the hold at t = 20 s")
            stack.add_host("host0")
            joined = wait_for(lambda: (s := pt("status")) and "host0" in s.hosts and s, 90, "host0 at the PT")
            # a hold is where the twin reads and writes agents by vehicle key: nothing moves until it ends
            time.sleep(1.0)
            assert "host0" not in pt("status").vehicles.values() and joined.held
            pt("resume", hold_ids=["probe.1"])  # now the rebalance moves half of them: release -> assign
            moved = wait_for(lambda: (s := pt("status")) and "host0" in s.vehicles.values() and s, 90,
                             "vehicles on host0")
            end = wait_for(lambda: (s := pt("status")) and s.done and s, 180, "the run end", step=0.5)
        finally:
            fake.close()
            control.close()
    # the moved vehicle's state was refused by every host: it restarted fresh (lost), and the run went on
    assert moved.lost_states >= 1 and end.lost_states >= moved.lost_states and moved.moved_vehicles >= 1
    assert processes_of(dep) == []


def test_host_capacity_one_runs_every_vehicle_in_its_own_process(tmp_path: Path) -> None:
    """`host_capacity=1`: the launcher starts a host per vehicle of the largest fleet (plus a spare), no host
    ever holds two vehicles, and the fleet grows and shrinks across phases to the run's end."""
    import yaml

    from proto.messages import Control, ControlReply
    from services.launcher import hosts_needed

    data = load_scenario("reference").model_dump(mode="json")
    data["name"] = "capacity-one"
    for phase, n in zip(data["phases"], (3, 5, 4, 2), strict=True):
        phase["vehicles"] = n
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    dep = "it-cap1"
    cfg = StackConfig(scenario=str(path), time_scale=0.02, vehicle_hosts=1, host_capacity=1, zenoh_port=free_port(),
                      deployment=dep, twin=False, orchestrator=False, start_held=False, log_dir=str(tmp_path / "logs"))
    assert hosts_needed(5, 1, 1) == 6
    seen_counts = set()
    with Stack(cfg) as stack:
        assert stack.n_hosts == 6
        probe = Service("probe", stack.endpoint, dep, stack.credentials("orchestrator"))
        try:
            def poll() -> ControlReply | None:
                replies = probe.request(probe.keys.pt_control, Control(op="status"), ControlReply, timeout=30)
                if not replies:
                    return None
                s = replies[0]
                hosts = list(s.vehicles.values())
                assert len(hosts) == len(set(hosts)), f"a host holds two vehicles: {s.vehicles}"
                seen_counts.add(len(hosts))
                return s if s.done else None

            end = wait_for(poll, 240, "the run end", step=0.05)
        finally:
            probe.close()
        assert len(end.hosts) == 6
    assert {2, 5} <= seen_counts  # the largest and the smallest fleet were both seen
    assert processes_of(dep) == []
