"""The orchestrator's REST contract: every request and response model of its routes (the dashboard's are in
`services.orchestrator.dashboard`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from proto.messages import TwinJob, TwinStatus
from services.orchestrator.jobs import JobState
from services.orchestrator.ledger import LedgerView
from twinloop.manifest import TwinJobRecord
from twinloop.protocol import Source, TwinEvent

EventView = TwinEvent  # the core's record, the same in run.json and in the ledger


class TriggerRequest(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")  # `0` is no boolean, `2.0` no count, no unknown field

    t_dt_s: float | None = Field(None, gt=0, le=100_000, description="twin training budget (simulated s)")
    scenarios: int = Field(1, ge=1, le=16, description="1: single scenario; more: the scenario's multi list")
    exploit: bool = Field(False, description="agents act at tau_min after the sync")
    reason: str = Field("manual", max_length=200)


def trigger_request(n_scenarios: int) -> type[TriggerRequest]:
    """TriggerRequest with `scenarios` limited to what this run takes: 1, or its what-if list's length."""
    allowed = tuple(sorted({1, n_scenarios}))
    return create_model("TriggerRequest", __base__=TriggerRequest, scenarios=(
        Literal[allowed], Field(1, description=f"1: the single scenario; {allowed[-1]}: the scenario's what-if "
                                               "list" if len(allowed) > 1 else "1: the single scenario")))


class TriggerAccepted(BaseModel):
    job_id: str
    state: JobState


class JobView(BaseModel):
    job_id: str
    source: Source
    reason: str
    state: JobState
    trigger_t: float | None = None
    sync_t: float | None = None
    synced_agents: int = 0
    twin: TwinJob | None = Field(None, description="the twin's record of the job (after its snapshot)")
    error: str = ""


def synced_twin_jobs(jobs: list[JobView]) -> list[TwinJobRecord]:
    """run.json's record of each job that synced (`twinloop.manifest.TwinJobRecord`, as in-process)."""
    return [TwinJobRecord(job_id=j.job_id, trigger=j.twin.trigger_index, sim_s=j.twin.progress_sim_s,
                          wall_s=j.twin.train_wall_s, scenarios=[s.model_dump() for s in j.twin.scenarios],
                          estimates={**{k: e.model_dump() for k, e in j.twin.estimates.items()},
                                     "priors": j.twin.estimate_priors} if j.twin.estimates else {},
                          prediction=j.twin.prediction.model_dump() if j.twin.prediction is not None else {})
            for j in jobs if j.state == "synced" and j.twin is not None]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class ClockView(BaseModel):
    tick: int
    t: float
    held: bool
    done: bool
    incarnation: int = Field(0, description="how many times the PT resumed this run from its checkpoint")


class PhaseView(BaseModel):
    index: int
    name: str


class AgentStatesView(BaseModel):
    lost: int = Field(description="vehicles of failed hosts restarted with a fresh agent")
    restored_from_backup: int = Field(description="vehicles of failed hosts restarted from their last backup")


class TwinUnavailable(BaseModel):
    error: str


class DetectionView(BaseModel):
    t: float
    feature: str
    change: float


class DetectorView(BaseModel):
    window_s: float
    thresholds: dict[str, float]
    reference: dict[str, float] | None
    last_window: dict[str, float] | None
    detections: list[DetectionView]


class StatusView(BaseModel):
    clock: ClockView
    phase: PhaseView
    vehicles: dict[str, str] = Field(description="vehicle id -> its host")
    hosts: list[str]
    rsus: int = Field(description="RSU processes alive")
    late_decisions: int
    agent_states: AgentStatesView
    method: str = Field(description="what the twin does by itself (twinloop.methods; online: REST triggers only)")
    twin: TwinStatus | TwinUnavailable
    jobs: list[JobView]
    detector: DetectorView
    outputs_written: bool = Field(description="the run's output files are complete")
    rejected_payloads: dict[str, int] = Field(description="per key, payloads refused as malformed")
    pt_rejected_payloads: dict[str, int] = Field(description="per key, requests and replies the PT refused "
                                                             "(malformed, or from a session that does not answer "
                                                             "for that host or RSU); the twin's are in `twin`")
    ledger: LedgerView
    status_age_s: float = Field(description="how long ago the PT gave the clock and fleet shown")


class PhaseRow(BaseModel):
    """One row of the live phase table; a statistic of a phase without tasks is null."""

    method: str
    phase: str
    n: int
    n_nonfinite: int
    seeds: int
    mean: float | None
    p90: float | None
    p99: float | None


class Problem(BaseModel):
    detail: str


class FieldProblem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationProblem(BaseModel):
    detail: list[FieldProblem]
