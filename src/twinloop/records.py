"""The record of one task, the one form every engine produces and every output is written from."""

from __future__ import annotations

from dataclasses import dataclass, field, fields


@dataclass
class TaskRecord:
    """Its fields are declared here once: the wire form (`proto.messages.TaskMetric`, checked field for field), the
    ledger's columns and tasks.csv's are derived from them."""

    sim_time: float
    vehicle: str
    task_id: int
    template: int
    demand_cycles: float
    data_bits: float
    action: int
    latency_s: float
    phase: int


TASK_FIELDS: dict[str, type] = {f.name: {"float": float, "int": int, "str": str}[str(f.type)] for f in fields(TaskRecord)}
OUTCOME_FIELDS = ("action", "latency_s")  # what only a completed task has (a failed one was drawn, never decided)


def task_record(row: dict) -> TaskRecord:
    """A TaskRecord from a mapping of its fields (a REST row, a CSV row), each cast to its declared type."""
    return TaskRecord(**{name: kind(row[name]) for name, kind in TASK_FIELDS.items()})


@dataclass
class RunRecords:
    """Everything one (method, seed) run hands to the output writer."""

    method: str
    seed: int
    records: list[TaskRecord]
    events: list[dict] = field(default_factory=list)  # trigger / sync / skipped, each with its time_s
