"""The record of one task, the one form every engine produces and every output is written from."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class TaskRecord:
    sim_time: float
    vehicle: str
    task_id: int
    template: int
    demand_cycles: float
    data_bits: float
    action: int
    latency_s: float
    phase: int


@dataclass
class RunRecords:
    """Everything one (method, seed) run hands to the output writer."""

    method: str
    seed: int
    records: list[TaskRecord]
    events: list[dict] = field(default_factory=list)  # trigger / sync / skipped, each with its time_s
