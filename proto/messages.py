"""One typed schema per message. `proto.codec.encode(msg)` / `decode(payload, Type)` put them on the wire."""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from twinloop.whatif import WhatIf


def _finite(x: float) -> float:
    if not math.isfinite(x):
        raise ValueError("must be finite")
    return x


# Every quantity on the wire (cycles, bits, Hz, bits/s, seconds: latencies too) is at most MAX_QUANTITY, far above
# any this model makes (a phase-2 backlog of Random is ~1e13 cycles, its worst latencies ~1e4 s) and far below
# float32's 3.4e38, where the agents' replay buffers and states would turn a value that passed validation into inf.
MAX_QUANTITY = 1e18
Finite = Annotated[float, AfterValidator(_finite)]
NonNeg = Annotated[float, Field(ge=0, le=MAX_QUANTITY), AfterValidator(_finite)]
Positive = Annotated[float, Field(gt=0, le=MAX_QUANTITY), AfterValidator(_finite)]
Vid = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]+$", max_length=64)]
StatName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]+$", max_length=32)]  # a learning statistic's
# per statistic (at most twinloop.curves.STATS_MAX), with "updates" and "reward" beside them
LearningSums = Annotated[dict[StatName, Finite], Field(max_length=18)]
# a PCG64 random stream position (twinloop.world.export_stream): six uint64 words
Stream = Annotated[list[Annotated[int, Field(ge=0, lt=2**64)]], Field(min_length=6, max_length=6)]
# how many times the run's PT was resumed from its checkpoint (0: the PT that started the run): a host or RSU that
# hears of a later incarnation drops what it held of the earlier one, whose ticks after the checkpoint are undone
Incarnation = Annotated[int, Field(ge=0, lt=2**31)]
# a Zenoh session's id (hex): who answers for a vehicle's agent or an RSU (services.common.Repliers)
Zid = Annotated[str, Field(pattern=r"^[0-9a-f]{1,32}$")]


# The largest payload `decode` unpacks for a message (checked before unpacking: msgpack turns each byte of input
# into up to ~30 bytes of Python objects). A message whose size grows with the fleet (a tick's tasks, the
# vehicles' positions, Phi) may take FLEET_MESSAGE_BYTES; one that carries an agent's state AGENT_MESSAGE_BYTES.
MESSAGE_BYTES = 2**20
FLEET_MESSAGE_BYTES = 16 * 2**20
AGENT_MESSAGE_BYTES = 256 * 2**20


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    max_bytes: ClassVar[int] = MESSAGE_BYTES


# ---- run description ----------------------------------------------------------------------------
PolicyName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]+$", max_length=64)]  # an entry-point name


class RunInfo(Message):
    """pt/scenario: everything a service needs to join the run."""

    deployment: str
    run_id: str = Field(min_length=1)  # drawn by the PT at start: every ledger record carries it
    scenario: dict  # the resolved twinloop Scenario (JSON)
    seed: int
    policy: PolicyName = "d3qn"  # a registered policy (twinloop.policies); a service without it refuses the run
    learning: bool = True
    temperature_override: Positive | None = None
    clock: Literal["lockstep", "realtime"] = "lockstep"
    speed: Positive = 1.0
    time_scale: Annotated[float, Field(gt=0, le=1)] = 1.0  # the scenario is shrunk by it: so is a method's own T_DT
    preset_agents: bool = False  # Offline: hosts load agents from the checkpoint the PT sends


class Clock(Message):
    tick: int = Field(ge=0)
    t: NonNeg
    phase: int = Field(ge=0)
    vehicles: int = Field(ge=0)
    hosts: int = Field(ge=0)
    late_decisions: int = Field(0, ge=0)


class PhaseAnnouncement(Message):
    phase: int = Field(ge=0)
    name: str
    t: NonNeg


JobId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]+$", max_length=64)]
# who armed a hold: one orchestrator process (a restarted one is another holder), or the PT itself ("pt")
Holder = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", max_length=32)]
HoldId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+\.[A-Za-z0-9_.\-]+$", max_length=80)]  # <holder>.<n>


class Hold(Message):
    """Why the PT holds at a tick boundary: the run's start, a scheduled trigger, a job's trigger or sync, or a
    boundary where the twin protocol decides on what the orchestrator has observed (a detection). Its id names
    its holder (`<holder>.<n>`): only that holder's renewals keep it (services.pt_simulator.lease), and a resume
    names the holds it ends."""

    kind: Literal["start", "resume", "scheduled", "trigger", "sync", "observe"]  # resume: a PT resumed from its checkpoint
    hold_id: HoldId
    job_id: JobId | None = None  # set for trigger and sync

    @property
    def holder(self) -> str:
        return self.hold_id.split(".", 1)[0]


class Control(Message):
    # checkpoint: at this tick's end; renew: the orchestrator's lease on the holds it arms (services.pt_simulator.lease)
    op: Literal["hold_at", "resume", "status", "stop", "set_temperature", "checkpoint", "renew"]
    t: NonNeg | None = None  # hold_at: hold at the first tick with time >= t (before its tasks)
    hold: Hold | None = None  # hold_at: why
    value: Positive | None = None  # set_temperature: every agent acts at this temperature from now on; renew: the
    # lease's seconds from now
    holder: Holder | None = None  # renew: the holds of this holder (and no other's) are kept
    hold_ids: list[HoldId] = Field([], max_length=64)  # resume: the holds this resume ends (those the PT is in)


class ControlReply(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    ok: bool
    tick: int = Field(ge=0)
    t: NonNeg
    held: bool
    done: bool = False
    phase: int = Field(0, ge=0)
    holds: list[NonNeg] = []
    held_ids: list[HoldId] = []  # the holds the PT is in now (a resume must name them)
    vehicles: dict[str, str] = {}  # vid -> host
    hosts: list[str] = []
    late_decisions: int = 0
    lost_states: int = 0  # vehicles re-homed with a fresh agent (host killed, no backup yet)
    restored_states: int = 0  # vehicles re-homed from their last periodic backup (host killed)
    moved_vehicles: int = 0  # vehicles moved to a new host by rebalancing (each with its whole agent)
    rsu_resyncs: int = 0  # offload replies whose backlog differed from the PT's mirror (never expected)
    rsu_restores: int = 0  # RSUs given their queue again after the start (failed a request, or restarted)
    incarnation: Incarnation = 0  # resumes of this run's PT from its checkpoint
    holds_lapsed: int = Field(0, ge=0)  # holds the PT went on from because the orchestrator's lease lapsed
    rejected_payloads: dict[str, int] = {}  # the PT's own count of refused requests and replies, per key
    error: str = ""


class Held(Message):
    """The PT reached a hold and waits for resume; every hold due at this tick boundary, in arming order."""

    run_id: str = Field(min_length=1)  # the PT's run (RunInfo.run_id): a restarted PT's messages are another run's
    tick: int = Field(ge=0)
    t: NonNeg
    holds: list[Hold]
    incarnation: Incarnation = 0


class DrawnTask(Message):
    """A task as the world drew it; on its own in `Done.failed_tasks`: its latency never became known (the tick
    it was drawn in was cut short)."""

    sim_time: NonNeg
    vehicle: Vid
    task_id: int = Field(ge=0)
    template: int = Field(ge=0)
    demand_cycles: Positive
    data_bits: Positive
    phase: int = Field(ge=0)  # the receiver also checks it against its scenario's phases


class Done(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    run_id: str = Field(min_length=1)
    tick: int = Field(ge=0)
    t: NonNeg
    tasks: int = Field(ge=0)
    status: ControlReply | None = None  # the PT's counters at the end of the run
    incomplete: str | None = Field(default=None, max_length=1000)  # the run ended early: why (e.g. an RSU lost)
    failed_tasks: list[DrawnTask] = []  # an early end's cut tick: its tasks, drawn and never resolved


# ---- RSUs ---------------------------------------------------------------------------------------
class RsuStatusRequest(Message):
    tick: int = Field(ge=0)


class RsuStatus(Message):
    server: int = Field(ge=0)
    tick: int = Field(ge=0)
    rate_hz: Positive
    load_cycles: NonNeg


class RsuRestore(Message):
    """The PT gives an RSU process its queue as the PT's mirror holds it at `tick` (at the start, and after a
    restart). `epoch` counts the PT's restores of this RSU: offloads and events carry the epoch they are for,
    so a request meant for the RSU's previous copy (one the PT gave up on) is refused, never applied twice."""

    run_id: str = Field(min_length=1, max_length=64)  # a restore of a new run starts the epochs again
    incarnation: Incarnation = 0  # and so does one of a resumed PT of the same run
    epoch: int = Field(ge=1, lt=2**63)
    tick: int = Field(ge=0)
    rate_hz: Positive
    load_cycles: NonNeg


class RsuEvent(Message):
    """Infrastructure change: the server runs at `rate_hz` from tick `tick` on (its drain included)."""

    epoch: int = Field(ge=1, lt=2**63)
    tick: int = Field(ge=0)
    rate_hz: Positive
    reason: str = ""


class OffloadTask(Message):
    vid: Vid
    task_id: int = Field(ge=0)
    demand_cycles: Positive


class OffloadRequest(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    epoch: int = Field(ge=1, lt=2**63)  # RsuRestore.epoch
    tick: int = Field(ge=0)
    tasks: list[OffloadTask]  # in execution order


class OffloadResult(Message):
    task_id: int
    compute_s: NonNeg


class OffloadReply(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    server: int = Field(ge=0)
    tick: int = Field(ge=0)
    results: list[OffloadResult]
    load_cycles: NonNeg


# ---- vehicle hosts ------------------------------------------------------------------------------
class Assign(Message):
    max_bytes: ClassVar[int] = AGENT_MESSAGE_BYTES
    run_id: str = Field(min_length=1, max_length=64)  # a host holding vehicles of another run drops them first
    incarnation: Incarnation = 0  # ... and of an earlier incarnation of this run
    epoch: int = Field(ge=1, lt=2**63)  # the PT's count of this vehicle's placements: its copy's fence
    vid: Vid
    number: int = Field(ge=0)
    rate_hz: Positive
    load_cycles: NonNeg = 0.0
    tick: int = Field(0, ge=0)  # the local backlog is as of this tick
    agent_seed: int = Field(ge=0, lt=2**64)
    agent_blob: bytes | None = None  # None: a fresh agent from agent_seed
    stream: Stream | None = None  # a moved agent's random stream (None: it starts from agent_seed)


class Release(Message):
    """Hand back the copy of `vid` placed with `epoch`. Asked again, a host answers the same Released; for a copy
    it does not hold it refuses, and refuses a later Assign of that epoch or an older one (a fence)."""

    vid: Vid
    epoch: int = Field(ge=1, lt=2**63)
    tick: int = Field(ge=0)
    keep: bool = False  # the PT's checkpoint: the copy's state is handed back and the vehicle stays where it is


class Released(Message):
    max_bytes: ClassVar[int] = AGENT_MESSAGE_BYTES
    vid: Vid
    rate_hz: Positive
    load_cycles: NonNeg
    agent_blob: bytes | None
    stream: Stream | None = None  # where the agent's random stream stands, for the next host


class Ack(Message):
    ok: bool
    error: str = ""
    version: int = 0


class Learned(Message):
    """host/<h>/outcome's answer: the outcomes are taken, and what the learning step they made reports
    (twinloop.curves.LearningStep: sums, so that the PT adds its hosts' up into the tick's)."""

    updates: int = Field(0, ge=0)
    sums: Annotated[dict[StatName, Finite], Field(max_length=16)] = {}
    outcomes: int = Field(0, ge=0)
    reward_sum: Finite = 0.0


class TaskIn(Message):
    vid: Vid
    task_id: int = Field(ge=0)
    data_bits: Positive
    demand_cycles: Positive
    uplink_bps: list[NonNeg]


class DecideRequest(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    tick: int = Field(ge=0)
    t: NonNeg
    server_rate_hz: list[Positive]
    server_load_cycles: list[NonNeg]
    tasks: list[TaskIn]
    temperature_override: Positive | None = None


class Decision(Message):
    vid: Vid
    task_id: int
    action: int = Field(ge=0)
    local_compute_s: NonNeg | None = None  # set for action 0: the host ran it on the vehicle


class DecideReply(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    decisions: list[Decision]


class Outcome(Message):
    vid: Vid
    task_id: int
    action: int = Field(ge=0)
    latency_s: NonNeg


class OutcomeRequest(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    tick: int = Field(ge=0)
    outcomes: list[Outcome]


# ---- metrics ------------------------------------------------------------------------------------
class TaskMetric(DrawnTask):
    """A completed task: as drawn, with the action taken and its latency."""

    action: int = Field(ge=0)
    latency_s: NonNeg


class TickMetrics(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    run_id: str = Field(min_length=1)
    tick: int = Field(ge=0)
    t: NonNeg
    tasks: list[TaskMetric]
    generated_total: int = Field(ge=0)  # tasks the run has generated up to this tick: the ledger's check
    incarnation: Incarnation = 0  # a tick of a later incarnation replays one recorded before: it replaces it
    server_rate_hz: list[Positive]
    vehicles: int = Field(ge=0)
    # monitoring (the orchestrator's /metrics): what only the PT knows
    server_load_cycles: list[NonNeg] = []  # each RSU's backlog after the tick
    vehicles_per_host: dict[Vid, Annotated[int, Field(ge=0)]] = {}
    late_decisions: int = Field(0, ge=0)  # so far in the run
    decide_ms: NonNeg | None = None  # the tick's legs when it had tasks: decisions, offloads, outcomes
    offload_ms: NonNeg | None = None
    outcome_ms: NonNeg | None = None
    lost_states: int = Field(0, ge=0)  # so far in the run: vehicles re-homed with a fresh agent
    restored_states: int = Field(0, ge=0)  # so far in the run: vehicles re-homed from their last backup
    learned: Learned | None = None  # the tick's learning steps over every host (the run's training curve)


class FleetPositions(Message):
    """pt/fleet (monitoring: the dashboard's map): where every vehicle is at the end of a tick."""

    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    run_id: str = Field(min_length=1)
    tick: int = Field(ge=0)
    t: NonNeg
    vehicles: list[Vid]
    x: list[Finite]
    y: list[Finite]

    @model_validator(mode="after")
    def _columns_align(self) -> FleetPositions:
        if not len(self.vehicles) == len(self.x) == len(self.y):
            raise ValueError(f"{len(self.vehicles)} vehicles with {len(self.x)} x and {len(self.y)} y")
        return self


# ---- snapshot and twin --------------------------------------------------------------------------
class VehicleState(Message):
    vid: Vid
    number: int
    x: Finite
    y: Finite
    vx: Finite
    vy: Finite
    rate_hz: Positive
    load_cycles: NonNeg


class Observed(Message):
    """An estimated twin's window of observations at the snapshot (twinloop.estimate.ObservedTotals)."""

    seconds: NonNeg
    vehicle_seconds: NonNeg
    tasks: int = Field(ge=0)
    demand_cycles: NonNeg
    data_bits: NonNeg
    nominal_demand_cycles: NonNeg
    nominal_data_bits: NonNeg
    template_counts: Annotated[list[Annotated[int, Field(ge=0)]], Field(max_length=64)]
    completed_cycles: Annotated[list[NonNeg], Field(max_length=2**16)]  # per RSU
    busy_s: Annotated[list[NonNeg], Field(max_length=2**16)]


class Estimate(Message):
    """One parameter an estimated twin estimated: its value, the truth at the snapshot, the relative error (the
    RSU rates: per RSU, and their mean absolute relative error; NaN where no RSU's truth is positive)."""

    estimate: Finite | Annotated[list[Finite], Field(max_length=2**16)]
    truth: Finite | Annotated[list[Finite], Field(max_length=2**16)]
    relative_error: float


class WorldSnapshot(Message):
    """The world part of Phi (eq. 9); servers' loads come from the RSUs, agents from the hosts."""

    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    time_s: NonNeg
    tick: int = Field(ge=0)
    phase: int = Field(ge=0)
    server_xy: list[list[Finite]]
    server_rate_hz: list[Positive]
    server_load_cycles: list[NonNeg]
    vehicles: list[VehicleState]
    arrival_mean_s: Positive
    weights: list[NonNeg]
    demand_multiplier: Positive
    data_multiplier: Positive
    speed_factor: Positive
    observed: Observed | None = None  # an estimated twin's observations (none for an oracle twin)
    # the session that answers for each vehicle's agent (its host's) and each RSU, as the PT knows them: the twin
    # takes agent states, sync acknowledgements and RSU statuses from these sessions only
    agent_sessions: dict[Vid, Zid] = {}
    server_sessions: list[Zid | None] = Field([], max_length=2**16)  # by RSU; None: no session known


class TwinTrigger(Message):
    job_id: JobId
    trigger_index: int = Field(ge=0, lt=2**31)  # the run's n-th accepted trigger: its training seed (the schedule's)
    t_dt_s: Positive | None = None
    multi: bool = False
    reason: str = "manual"


class TwinScenario(Message):
    """One what-if scenario a twin job trained on (twinloop.twin.TwinScenarioStats)."""

    name: Annotated[str, Field(max_length=64)]
    factors: Annotated[dict[Annotated[str, Field(max_length=64)], NonNeg], Field(max_length=16)]
    sim_s: NonNeg
    wall_s: NonNeg
    tasks: int = Field(ge=0)
    mean_latency_s: NonNeg | None  # None: no task completed in it
    learning: LearningSums = {}  # its learning steps: updates, each statistic's mean, the mean reward


class Prediction(Message):
    """The latency a twin job predicts for the window after its sync (twinloop.twin.predict; NaN: no task)."""

    window_s: NonNeg
    tasks: int = Field(ge=0)
    mean: float
    p90: float
    p99: float


EstimatedName = Literal["arrival_mean_s", "demand_multiplier", "data_multiplier", "server_rate_hz"]


class TwinJob(Message):
    job_id: str
    trigger_index: int = 0
    state: Literal["snapshotted", "training", "trained", "syncing", "synced", "failed"]
    reason: str = ""
    snapshot_t: NonNeg | None = None
    vehicles: int = 0
    t_dt_s: NonNeg = 0.0
    multi: bool = False
    progress_sim_s: NonNeg = 0.0
    train_wall_s: NonNeg = 0.0
    snapshot_wall_s: NonNeg = 0.0
    sync_wall_s: NonNeg = 0.0
    snapshot_bytes: int = 0
    sync_bytes: int = 0  # the blobs the sync sent
    synced_agents: int = 0
    rejected_agents: int = 0
    applied_agents: list[Vid] = []  # the agents this job's sync changed (their hosts acknowledged the state)
    unconfirmed_agents: list[Vid] = []  # sent, never acknowledged: the sync was cut (each may or may not hold it)
    scenarios: Annotated[list[TwinScenario], Field(max_length=64)] = []  # what it trained on, once trained
    estimates: Annotated[dict[EstimatedName, Estimate], Field(max_length=8)] = {}  # an estimated twin's, once trained
    estimate_priors: Annotated[list[Annotated[str, Field(max_length=64)]], Field(max_length=2**16 + 8)] = []
    prediction: Prediction | None = None  # once trained
    error: str = ""


class TwinJobRequest(Message):
    job_id: str


# ---- what-if queries (twinloop.whatif) ---------------------------------------------------------------
SnapshotChoice = Literal["latest", "fresh"]  # Phi of the twin's last job, or one taken for the question


class WhatIfAsk(Message):
    """twin/whatif: answer `change` from Phi (`snapshot`), the agents learning over the horizon where `learning`."""

    whatif_id: JobId
    change: WhatIf
    snapshot: SnapshotChoice = "fresh"
    learning: bool = True


class WhatIfRequest(Message):
    """twin/whatif_result, twin/whatif_cancel: the what-if asked about."""

    whatif_id: JobId


class WhatIfOutcome(Message):
    """One play of the horizon (twinloop.whatif.Outcome): latency (NaN without a task), each RSU's backlog."""

    tasks: int = Field(ge=0)
    mean: float
    p90: float
    p99: float
    load_t_s: Annotated[list[NonNeg], Field(max_length=2**16)] = []
    rsu_load_cycles: Annotated[list[list[NonNeg]], Field(max_length=2**16)] = []  # [sample][rsu]


class WhatIfRun(Message):
    """The twin's record of a what-if: in twin/status without its outcomes, whole from twin/whatif_result."""

    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    whatif_id: JobId
    state: Literal["running", "answered", "preempted", "failed"]  # preempted: a twin job started and stopped it
    snapshot: SnapshotChoice
    snapshot_t: NonNeg | None = None
    work_s: NonNeg = 0.0  # the simulated seconds answering it plays (twinloop.whatif.WhatIf.work_s)
    progress_sim_s: NonNeg = 0.0
    wall_s: NonNeg = 0.0
    current: WhatIfOutcome | None = None  # Phi's agents as they are
    retrained: WhatIfOutcome | None = None  # agents retrained in the changed world first (the change's `retrain`)
    error: str = ""


class TwinStatus(Message):
    max_bytes: ClassVar[int] = FLEET_MESSAGE_BYTES
    busy: bool
    jobs: list[TwinJob]
    rejected_payloads: dict[str, int] = {}  # the twin's own count of refused requests and replies, per key
    whatif: WhatIfRun | None = None  # the last what-if, without its outcomes
