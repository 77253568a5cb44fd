"""The orchestrator's task ledger: every task the world generates, its one recorded outcome, the twin's jobs and
events, kept in SQLite (standard library, WAL journal) as they arrive, so what was recorded survives the process.

A task is recorded once (its run id and task id are the key; a second report of it is refused and counted). A PT
resumed from its checkpoint runs the ticks since that checkpoint again, as its next incarnation: a task of such a
tick replaces the record of the incarnation before (whose world was undone) and is marked replayed. The
PT says in every tick's metrics how many tasks the run has generated so far, so the ledger can tell tasks it never
heard of (a lost metrics message) from tasks it has: `unaccounted` = generated - completed - failed - in flight.
Each tick's tasks are resolved within the tick that generated them, so nothing is in flight between ticks.
`tasks.csv` is exported from here (through the one writer, `twinloop.report`).
"""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path

from pydantic import BaseModel, Field

from twinloop.records import OUTCOME_FIELDS, TASK_FIELDS, TaskRecord

FILE = "ledger.sqlite"
TASK_COLUMNS = tuple(TASK_FIELDS)  # the task record's fields, declared once (twinloop.records)
SQL_TYPES = {float: "REAL", int: "INTEGER", str: "TEXT"}
SCHEMA = f"""
CREATE TABLE IF NOT EXISTS tasks (
    run_id TEXT NOT NULL, {", ".join(f"{name} {SQL_TYPES[kind]}{'' if name in OUTCOME_FIELDS else ' NOT NULL'}"
                                     for name, kind in TASK_FIELDS.items())}, outcome TEXT NOT NULL, reason TEXT,
    incarnation INTEGER NOT NULL DEFAULT 0, replayed INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (run_id, task_id),
    CHECK ((outcome = 'completed' AND latency_s IS NOT NULL AND action IS NOT NULL AND reason IS NULL)
        OR (outcome = 'failed' AND latency_s IS NULL AND action IS NULL AND reason IS NOT NULL)));
CREATE TABLE IF NOT EXISTS ticks (
    run_id TEXT NOT NULL, tick INTEGER NOT NULL, t REAL NOT NULL, generated_total INTEGER NOT NULL,
    incarnation INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (run_id, tick));
CREATE TABLE IF NOT EXISTS jobs (run_id TEXT NOT NULL, job_id TEXT NOT NULL, job TEXT NOT NULL,
    PRIMARY KEY (run_id, job_id));
CREATE TABLE IF NOT EXISTS events (run_id TEXT NOT NULL, seq INTEGER NOT NULL, event TEXT NOT NULL,
    PRIMARY KEY (run_id, seq));
"""


class LedgerView(BaseModel):
    """Where every task of the run stands; `unaccounted` is 0 unless a report of tasks was lost."""

    run_id: str
    generated: int = Field(ge=0, description="tasks the world has generated so far (the PT's count)")
    completed: int = Field(ge=0, description="tasks recorded with their latency")
    failed: int = Field(ge=0, description="tasks recorded as failed, with a reason")
    in_flight: int = Field(ge=0, description="tasks generated and not yet resolved (none between ticks)")
    unaccounted: int = Field(description="generated - completed - failed - in flight: tasks the ledger never got")
    duplicates_refused: int = Field(ge=0, description="reports of a task already recorded (not counted again)")
    replayed: int = Field(0, ge=0, description="tasks recorded again by a PT resumed from its checkpoint (each once)")


class Ledger:
    """One run's ledger in `path` (":memory:" when the run writes no outputs). Thread-safe: the metrics callback,
    the controller and the REST handlers share it."""

    def __init__(self, path: Path | str, run_id: str):
        self.run_id = run_id
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")  # WAL: a commit survives a killed process
            self._db.executescript(SCHEMA)
        self.duplicates_refused = 0

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def record_tick(self, tick: int, t: float, generated_total: int, tasks: list[TaskRecord],
                    incarnation: int = 0) -> list[int]:
        """One tick's resolved tasks and the run's generated count, in one transaction. Returns the ids of tasks
        already recorded by this incarnation or a later one (refused, not counted twice); a task an earlier
        incarnation recorded is replaced (a resumed PT's replay)."""
        return self._record(tick, t, generated_total, tasks, None, incarnation)

    def record_failed(self, tick: int, t: float, generated_total: int, tasks: list[TaskRecord],
                      reason: str) -> list[int]:
        """Tasks that will never have a latency (the tick they were drawn in was cut short), each as failed with
        `reason`; as record_tick otherwise."""
        return self._record(tick, t, generated_total, tasks, reason)

    def _record(self, tick: int, t: float, generated_total: int, tasks: list[TaskRecord], failed: str | None,
                incarnation: int = 0) -> list[int]:
        ids = sorted({r.task_id for r in tasks})
        columns = (*TASK_COLUMNS, "outcome", "reason", "incarnation", "replayed")
        with self._lock:
            self._db.execute("BEGIN")
            try:
                recorded = dict(self._db.execute(
                    f"SELECT task_id, incarnation FROM tasks WHERE run_id = ? AND task_id IN "
                    f"({', '.join('?' * len(ids))})", (self.run_id, *ids)).fetchall())
                fresh, replays, refused = [], [], []
                for r in tasks:  # a second copy, in this report or an earlier one of this incarnation, is refused
                    before = recorded.get(r.task_id)
                    if before is None:
                        fresh.append(r)
                    elif before < incarnation:
                        replays.append(r)
                    else:
                        refused.append(r.task_id)
                        continue
                    recorded[r.task_id] = incarnation
                outcome = ("completed", None) if failed is None else ("failed", failed)
                replayed = {r.task_id for r in replays}
                rows = [(self.run_id, *(getattr(r, c) for c in TASK_COLUMNS), *outcome, incarnation,
                         int(r.task_id in replayed)) for r in fresh + replays]
                if failed is not None:  # no action and no latency: the task never ran to its end
                    rows = [(*row[:7], None, None, *row[9:]) for row in rows]
                self._db.executemany(f"INSERT OR REPLACE INTO tasks ({', '.join(('run_id', *columns))}) VALUES "
                                     f"({', '.join('?' * (len(columns) + 1))})", rows)
                self._db.execute("INSERT OR REPLACE INTO ticks VALUES (?, ?, ?, ?, ?)",
                                 (self.run_id, tick, t, generated_total, incarnation))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self.duplicates_refused += len(refused)
        return refused

    def failed(self) -> list[tuple[int, str]]:
        """(task id, reason) of every failed task, in task_id order."""
        with self._lock:
            rows = self._db.execute("SELECT task_id, reason FROM tasks WHERE run_id = ? AND outcome = 'failed' "
                                    "ORDER BY task_id", (self.run_id,)).fetchall()
        return [(int(i), str(why)) for i, why in rows]

    def has_tick(self, tick: int) -> bool:
        return self.tick_incarnation(tick) is not None

    def tick_incarnation(self, tick: int) -> int | None:
        """The PT incarnation that recorded `tick` last; None when it is not recorded."""
        with self._lock:
            row = self._db.execute("SELECT incarnation FROM ticks WHERE run_id = ? AND tick = ?",
                                   (self.run_id, tick)).fetchone()
        return None if row is None else int(row[0])

    def last_tick(self) -> tuple[int, float]:
        """(tick, t) of the last tick recorded; (0, 0.0) before any."""
        with self._lock:
            row = self._db.execute("SELECT tick, t FROM ticks WHERE run_id = ? ORDER BY tick DESC LIMIT 1",
                                   (self.run_id,)).fetchone()
        return (int(row[0]), float(row[1])) if row else (0, 0.0)

    def tasks(self) -> list[TaskRecord]:
        """Every completed task, in task_id order."""
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(TASK_COLUMNS)} FROM tasks WHERE run_id = ? AND "
                                    "outcome = 'completed' ORDER BY task_id", (self.run_id,)).fetchall()
        return [TaskRecord(**dict(zip(TASK_COLUMNS, row, strict=True))) for row in rows]

    def save_job(self, job_id: str, job: dict) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO jobs VALUES (?, ?, ?)", (self.run_id, job_id, json.dumps(job)))

    def jobs(self) -> dict[str, dict]:
        with self._lock:
            rows = self._db.execute("SELECT job_id, job FROM jobs WHERE run_id = ? ORDER BY rowid",
                                    (self.run_id,)).fetchall()
        return {job_id: json.loads(job) for job_id, job in rows}

    def add_event(self, event: dict) -> None:
        with self._lock:
            seq = self._db.execute("SELECT COALESCE(MAX(seq) + 1, 0) FROM events WHERE run_id = ?",
                                   (self.run_id,)).fetchone()[0]
            self._db.execute("INSERT INTO events VALUES (?, ?, ?)", (self.run_id, seq, json.dumps(event)))

    def remove_events(self, job_id: str) -> None:
        """A job's events are gone from the run's history (a resumed PT undid its trigger, and the tasks after it)."""
        with self._lock:
            self._db.execute("DELETE FROM events WHERE run_id = ? AND json_extract(event, '$.job') = ?",
                             (self.run_id, job_id))

    def events(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT event FROM events WHERE run_id = ? ORDER BY seq", (self.run_id,)).fetchall()
        return [json.loads(e) for (e,) in rows]

    def view(self) -> LedgerView:
        with self._lock:
            generated = self._db.execute("SELECT COALESCE(MAX(generated_total), 0) FROM ticks WHERE run_id = ?",
                                         (self.run_id,)).fetchone()[0]
            counts = dict(self._db.execute("SELECT outcome, COUNT(*) FROM tasks WHERE run_id = ? GROUP BY outcome",
                                           (self.run_id,)).fetchall())
            replayed = self._db.execute("SELECT COUNT(*) FROM tasks WHERE run_id = ? AND replayed = 1",
                                        (self.run_id,)).fetchone()[0]
        completed, failed = counts.get("completed", 0), counts.get("failed", 0)
        return LedgerView(run_id=self.run_id, generated=generated, completed=completed, failed=failed, in_flight=0,
                          unaccounted=generated - completed - failed, duplicates_refused=self.duplicates_refused,
                          replayed=replayed)
