"""What-if queries: the twin's answer to "what if this changed now?" from a snapshot Phi, without touching the
physical side.

A change (`WhatIf`) names RSUs out of service (failing as the scenario's outages do) or at another rate, vehicles
more or fewer, heavier or lighter tasks, and a horizon. The twin's world is what it knows at Phi
(`twinloop.twin.twin_knowledge`: the true parameters or its estimates, times any `twin.bias`) with the change
applied (`changed`); `what_if` plays it for the horizon with Phi's agents going on as the physical side's do
(their own temperatures, learning online where the run's agents learn) and, if asked, with agents first
retrained in that changed world for T_DT (`train_in_twin`, one scenario) and synced as a sync would (each agent
keeps its own temperature). The answer is the predicted mean, P90 and P99 latency over the horizon and each RSU's
backlog over time. Bounded: the horizon, the change's size. `reality_check` makes a what-if of failing RSUs real
in a second run of the same seed (scenario `failures`) and measures it.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_serializer

from twinloop.engine import STREAM_TWIN, Snapshot, stream_seed
from twinloop.errors import InputError
from twinloop.estimate import WorldParameters
from twinloop.latency import latency_stats
from twinloop.methods import parse_method
from twinloop.policies import DEFAULT_POLICY, AgentState, load_policy
from twinloop.scenario import FAILURE_RATE_FACTOR, Failure, Scenario, parse_scenario
from twinloop.twin import PREDICTION_STREAM, play, train_in_twin, twin_knowledge, twin_world

MAX_HORIZON_S = 3600.0  # simulated seconds a what-if may look ahead
MAX_VEHICLE_CHANGE = 1000
LOAD_SAMPLE_S = 10.0  # each RSU's backlog is sampled this often over the horizon
WHATIF_STREAM = PREDICTION_STREAM + 1  # the what-if's world: stream_seed(run seed, STREAM_TWIN, this)


class WhatIfError(InputError):
    """A what-if that cannot be asked of this scenario (an RSU it does not have, a fleet below one vehicle)."""


class WhatIf(BaseModel):
    """A change to the world as the twin knows it, and how far to look ahead."""

    model_config = ConfigDict(extra="forbid")

    rsus_out: list[int] = Field([], max_length=64, description="RSUs out of service (their indices)")
    rsu_rate_hz: dict[int, Annotated[float, Field(gt=0, le=1e12)]] = Field(
        {}, max_length=64, description="RSU index -> its new service rate (Hz; one also out of service fails at it)",
        json_schema_extra={"propertyNames": {"pattern": "^[0-9]{1,5}$"}})  # JSON's keys: an index in digits
    vehicles: int = Field(0, ge=-MAX_VEHICLE_CHANGE, le=MAX_VEHICLE_CHANGE, description="vehicles more (or fewer)")
    cycles: float = Field(1.0, gt=0, le=10, description="each task's CPU cycles, times this")
    data: float = Field(1.0, gt=0, le=10, description="each task's input size, times this")
    horizon_s: float = Field(gt=0, le=MAX_HORIZON_S, description="simulated seconds to look ahead")
    retrain: bool = Field(False, description="also answer for agents retrained in the changed world for T_DT")

    @field_serializer("rsu_rate_hz")
    def _rsu_names(self, rates: dict[int, float]) -> dict[str, float]:  # msgpack's and JSON's keys are strings
        return {str(j): r for j, r in rates.items()}

    def check(self, sc: Scenario, vehicles_now: int | None) -> None:
        """Refuse what this scenario cannot mean, before anything runs (the fleet's change only where its size is
        known)."""
        named = [*self.rsus_out, *self.rsu_rate_hz]
        if bad := sorted({j for j in named if not 0 <= j < sc.n_servers}):
            raise WhatIfError(f"RSU(s) {bad} do not exist: the scenario has RSUs 0-{sc.n_servers - 1}")
        if vehicles_now is not None and vehicles_now + self.vehicles < 1:
            raise WhatIfError(f"{self.vehicles:+d} vehicles leaves none of the {vehicles_now} present")

    def work_s(self, t_dt_s: float) -> float:
        """The simulated seconds answering it plays: the horizon, and with `retrain` T_DT and the horizon again."""
        return self.horizon_s + (t_dt_s + self.horizon_s if self.retrain else 0.0)


@dataclass
class Outcome:
    """One play of the horizon: the tasks' latency, each RSU's backlog every LOAD_SAMPLE_S."""

    tasks: int
    mean: float
    p90: float
    p99: float
    load_t_s: list[float] = field(default_factory=list)
    rsu_load_cycles: list[list[float]] = field(default_factory=list)  # [sample][rsu]


@dataclass
class WhatIfAnswer:
    change: WhatIf
    at_s: float  # Phi's time
    current: Outcome  # Phi's agents as they are
    retrained: Outcome | None  # agents retrained in the changed world first (`retrain`)
    wall_s: float

    def record(self) -> dict:
        """The answer as plain values (JSON)."""
        return {"change": self.change.model_dump(), "at_s": self.at_s, "current": dataclasses.asdict(self.current),
                "retrained": dataclasses.asdict(self.retrained) if self.retrained else None, "wall_s": self.wall_s}


def changed(sc: Scenario, known: WorldParameters, change: WhatIf, vehicles_now: int) -> tuple[WorldParameters, int]:
    """The world the twin knows with the change applied, and the fleet size it holds. An RSU out of service fails
    as the scenario's outages do (`outages.rate_factor`; without outages FAILURE_RATE_FACTOR, a `failures` entry's
    default): it still accepts the offloads its agents send it (they do not know) and serves them slowly."""
    rates = list(known.server_rate_hz)
    for j, rate in change.rsu_rate_hz.items():
        rates[j] = rate
    factor = sc.outages.rate_factor if sc.outages is not None else FAILURE_RATE_FACTOR
    for j in change.rsus_out:
        rates[j] = rates[j] * factor
    return dataclasses.replace(known, server_rate_hz=rates, demand_multiplier=known.demand_multiplier * change.cycles,
                               data_multiplier=known.data_multiplier * change.data), vehicles_now + change.vehicles


def what_if(sc: Scenario, snap: Snapshot, change: WhatIf, seed: int, policy: str = DEFAULT_POLICY,
            learning: bool = True, progress: Callable[[float], None] | None = None) -> WhatIfAnswer:
    """The twin's answer to `change` at Phi (module docstring), the agents learning on over the horizon where the
    physical side's do (`learning`); Phi is left as it is. `progress` is told the simulated seconds played so far
    (of `change.work_s`)."""
    wall = time.perf_counter()
    change.check(sc, len(snap.vehicles))
    known, vehicles = changed(sc, twin_knowledge(sc, snap), change, len(snap.vehicles))
    world = twin_world(sc, snap, change.horizon_s, {"speed": 1.0, "demand": 1.0, "data": 1.0}, known, vehicles)
    world_seed = stream_seed(seed, STREAM_TWIN, WHATIF_STREAM)

    def after(done_s: float) -> Callable[[float], None] | None:  # progress counted on from what is done
        return None if progress is None else lambda t: progress(done_s + t)

    current = _outcome(world, snap, world_seed, policy, learning=learning, progress=after(0.0))
    retrained = None
    if change.retrain:  # the retrained agents as a sync would leave them (each keeps its own temperature)
        t_dt = sc.twin.t_dt_s
        trained = train_in_twin(sc, snap, seed, multi=False, t_dt_s=t_dt, progress=after(change.horizon_s),
                                policy=policy, known=known, vehicles=vehicles, predicting=False)
        carried = {vid: load_policy(policy).sync_content(state, sc.twin.sync_carries)
                   for vid, state in trained.agents.items()}
        retrained = _outcome(world, snap, world_seed, policy, carried, learning, after(change.horizon_s + t_dt))
    return WhatIfAnswer(change, snap.time_s, current, retrained, time.perf_counter() - wall)


def _outcome(world: Scenario, snap: Snapshot, seed: int, policy: str, synced: dict[str, AgentState] | None = None,
             learning: bool = True, progress: Callable[[float], None] | None = None) -> Outcome:
    """The horizon played (twinloop.twin.play) and summarised."""
    records, samples = play(world, snap, seed, policy, synced, LOAD_SAMPLE_S, learning, progress)
    lat = np.array([r.latency_s for r in records])
    lat = lat[np.isfinite(lat)]
    return Outcome(len(lat), **latency_stats(lat), load_t_s=[t for t, _ in samples],
                   rsu_load_cycles=[load for _, load in samples])


def ask_run(run_dir: Path, method: str, seed: int, at_s: float, change: dict) -> WhatIfAnswer:
    """`change` asked at `at_s` of a finished in-process experiment's run (`run_dir`'s run.json: its scenario as it
    ran, the method's policy): the run is replayed to there, seeded as it was, and the twin answers from its Phi.
    What the run cannot mean is refused before anything runs."""
    from twinloop.inprocess import run_method  # torch: only once a question is asked

    meta_file = Path(run_dir) / "run.json"
    if not meta_file.is_file():
        raise WhatIfError(f"{run_dir} has no run.json: not a finished experiment")
    meta = json.loads(meta_file.read_text())
    if meta.get("engine") != "inprocess":
        raise WhatIfError(f"{run_dir} ran on engine {meta.get('engine')!r}: replays are in-process runs only")
    methods = {m["name"]: m for m in meta["methods"]}
    if method not in methods:
        raise WhatIfError(f"{run_dir} has no method {method!r} (it has {', '.join(methods)})")
    if seed not in meta["seeds"]:
        raise WhatIfError(f"{run_dir} has no seed {seed} (it has {meta['seeds']})")
    sc = parse_scenario(meta["resolved_scenario"])
    if not 0 <= at_s < sc.duration_s:
        raise WhatIfError(f"--at {at_s:g}: the run lasts {sc.duration_s:g} simulated seconds")
    try:
        question = WhatIf(**change)
    except ValidationError as exc:
        raise WhatIfError("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())) from None
    spec = parse_method(method, methods[method].get("policy", DEFAULT_POLICY))
    replayed = run_method(sc, spec, seed, meta["time_scale"], Path(run_dir) / "checkpoints", snapshot_at_s=at_s)
    return what_if(sc, replayed.snapshot, question, seed, spec.policy, spec.learning)


@dataclass
class RealityCheck:
    """A what-if made real: the twin's prediction for RSUs failing at Phi, and what a second run of the same seed,
    in which exactly those RSUs fail then for the horizon, measured over it."""

    seed: int
    at_s: float
    predicted: Outcome
    realised: Outcome
    whatif_wall_s: float

    @property
    def relative_error(self) -> float:
        """(predicted - realised) / realised, of the mean latency."""
        return self.predicted.mean / self.realised.mean - 1.0


def reality_check(sc: Scenario, method: str, seed: int, at_s: float, rsus_out: list[int], horizon_s: float,
                  time_scale: float = 1.0, policy: str = DEFAULT_POLICY) -> RealityCheck:
    """Ask "what if `rsus_out` fail now" at `at_s` of a run of `method`, then run the same seed again with those
    RSUs failing from Phi's time for `horizon_s` (scenario `failures`, at the rate factor the what-if assumes) and
    measure its tasks of that window."""
    from twinloop.inprocess import run_method  # torch: only once a question is asked

    spec = parse_method(method, policy)
    replayed = run_method(sc, spec, seed, time_scale, snapshot_at_s=at_s)
    answer = what_if(sc, replayed.snapshot, WhatIf(rsus_out=rsus_out, horizon_s=horizon_s), seed, spec.policy,
                     spec.learning)
    start, end = answer.at_s, answer.at_s + horizon_s
    factor = sc.outages.rate_factor if sc.outages is not None else FAILURE_RATE_FACTOR
    failing = sc.model_copy(update={"failures": [*sc.failures, *(
        Failure(server=j, start_s=start, end_s=end, rate_factor=factor) for j in rsus_out)]})
    real = run_method(Scenario.model_validate(failing.model_dump()), spec, seed, time_scale, snapshot_at_s=end)
    lat = np.array([r.latency_s for r in real.records if start - 1e-9 <= r.sim_time < end])
    lat = lat[np.isfinite(lat)]
    return RealityCheck(seed, start, answer.current, Outcome(len(lat), **latency_stats(lat)), answer.wall_s)
