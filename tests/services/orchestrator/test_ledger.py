"""services.orchestrator.ledger: every task recorded once, the counts that prove none was lost, and what survives
a killed process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from services.orchestrator.ledger import Ledger, LedgerView
from twinloop.records import TaskRecord


def _task(task_id: int, t: float = 1.0, latency: float = 0.3) -> TaskRecord:
    return TaskRecord(t, f"veh{task_id % 3:04d}", task_id, 0, 1e9, 1e6, 1, latency, 0)


def test_each_task_is_recorded_once_and_a_second_report_is_refused(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.sqlite", "run-a")
    assert ledger.record_tick(1, 0.5, 3, [_task(2), _task(0), _task(1)]) == []
    assert ledger.record_tick(2, 1.0, 5, [_task(3), _task(1, latency=9.0), _task(4), _task(4)]) == [1, 4]
    assert [r.task_id for r in ledger.tasks()] == [0, 1, 2, 3, 4]
    assert ledger.tasks()[1].latency_s == 0.3  # the first report of task 1 stands
    assert ledger.view() == LedgerView(run_id="run-a", generated=5, completed=5, failed=0, in_flight=0,
                                       unaccounted=0, duplicates_refused=2)


def test_tasks_the_ledger_never_heard_of_are_unaccounted() -> None:
    ledger = Ledger(":memory:", "run-b")
    ledger.record_tick(1, 0.5, 2, [_task(0), _task(1)])
    ledger.record_tick(3, 1.5, 6, [_task(5)])  # tick 2's report (tasks 2-4) was lost
    view = ledger.view()
    assert (view.generated, view.completed, view.unaccounted) == (6, 3, 3)


def test_a_cut_ticks_tasks_are_recorded_failed_with_their_reason_and_never_exported() -> None:
    ledger = Ledger(":memory:", "run-f")
    ledger.record_tick(1, 0.5, 2, [_task(0), _task(1)])
    cut = [TaskRecord(1.0, "veh0001", i, 2, 1e9, 1e6, -1, float("nan"), 0) for i in (2, 3)]
    assert ledger.record_failed(2, 1.0, 4, [*cut, _task(1)], "RSU 3 was not back within 30 s") == [1]
    assert ledger.failed() == [(2, "RSU 3 was not back within 30 s"), (3, "RSU 3 was not back within 30 s")]
    assert [r.task_id for r in ledger.tasks()] == [0, 1]  # tasks.csv holds completed tasks only
    assert ledger.view() == LedgerView(run_id="run-f", generated=4, completed=2, failed=2, in_flight=0,
                                       unaccounted=0, duplicates_refused=1)
    assert ledger.record_tick(3, 1.5, 4, [_task(3)]) == [3]  # a failed task cannot complete later


def test_runs_sharing_a_file_keep_their_own_tasks_jobs_and_events(tmp_path: Path) -> None:
    a, b = (Ledger(tmp_path / "ledger.sqlite", run) for run in ("a", "b"))
    a.record_tick(1, 0.5, 1, [_task(0)])
    b.record_tick(1, 0.5, 2, [_task(0, latency=2.0), _task(1)])
    a.save_job("j1", {"state": "queued"})
    a.save_job("j1", {"state": "synced"})
    b.add_event({"kind": "trigger"})
    assert [r.latency_s for r in a.tasks()] == [0.3] and len(b.tasks()) == 2
    assert a.jobs() == {"j1": {"state": "synced"}} and b.jobs() == {}
    assert a.events() == [] and b.events() == [{"kind": "trigger"}]


WRITER = """
import os, sys
from services.orchestrator.ledger import Ledger
from twinloop.records import TaskRecord
ledger = Ledger(sys.argv[1], "run-k")
for tick in range(1, 51):
    ledger.record_tick(tick, tick * 0.5, 2 * tick, [TaskRecord(tick * 0.5, "veh0000", 2 * tick - 2 + i, 0, 1e9, 1e6,
                                                               1, 0.5, 0) for i in range(2)])
ledger.save_job("j", {"state": "training"})
ledger.add_event({"kind": "trigger", "time_s": 25.0})
print("written", flush=True)
os.kill(os.getpid(), 9)  # no close, no exit handlers: a killed orchestrator
"""


def test_what_was_recorded_survives_a_killed_process(tmp_path: Path) -> None:
    path = tmp_path / "out" / "ledger.sqlite"
    proc = subprocess.run([sys.executable, "-c", WRITER, str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9 and proc.stdout == "written\n"
    again = Ledger(path, "run-k")
    assert [r.task_id for r in again.tasks()] == list(range(100))
    assert again.view().unaccounted == 0 and again.view().generated == 100
    assert again.jobs() == {"j": {"state": "training"}} and again.events() == [{"kind": "trigger", "time_s": 25.0}]
