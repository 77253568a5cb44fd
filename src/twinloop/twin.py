"""The digital twin's what-if training (Algorithm 1, stage 2): rebuild the world from Phi, train all agents.

`train_in_twin` is a pure function of (scenario, snapshot, seed): the in-process experiment runs it in a
worker process (libsumo holds one simulation per process) and the digital_twin service calls it too.
Each what-if scenario starts from the same Phi; weights carry over from one scenario to the next.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from twinloop.curves import LearningCurve
from twinloop.engine import STREAM_TWIN, Engine, Snapshot, stream_seed
from twinloop.estimate import WorldParameters, estimate_world
from twinloop.latency import latency_stats
from twinloop.lifetime import die_with_parent
from twinloop.policies import DEFAULT_POLICY, AgentState, load_policy
from twinloop.records import TaskRecord
from twinloop.scenario import Scenario, TwinScenario


@dataclass
class TwinScenarioStats:
    name: str
    factors: dict[str, float]
    sim_s: float
    wall_s: float
    tasks: int
    mean_latency_s: float | None  # None: no task completed in it
    learning: dict[str, float] = field(default_factory=dict)  # its learning steps (twinloop.curves.LearningCurve.total)


@dataclass
class TwinResult:
    agents: dict[str, AgentState]
    scenarios: list[TwinScenarioStats] = field(default_factory=list)
    curves: dict[str, LearningCurve] = field(default_factory=dict)  # per what-if scenario: its learning steps
    estimates: dict[str, dict] = field(default_factory=dict)  # an estimated twin's: per parameter, against the truth
    prediction: dict[str, float | int] = field(default_factory=dict)  # `predict` of its last scenario

    @property
    def sim_s(self) -> float:
        return sum(s.sim_s for s in self.scenarios)

    @property
    def wall_s(self) -> float:
        return sum(s.wall_s for s in self.scenarios)


def scenario_factors(ts: TwinScenario, rng: np.random.Generator) -> dict[str, float]:
    """Speed, demand and data factors of one what-if scenario: fixed, times U[1-p, 1+p] when perturbed."""
    out = {"speed": ts.speed, "demand": ts.demand, "data": ts.data}
    if ts.perturb > 0:
        out = {k: v * float(rng.uniform(1 - ts.perturb, 1 + ts.perturb)) for k, v in out.items()}
    return out


PREDICTION_STREAM = 2**16  # the prediction's world: stream_seed(seed, STREAM_TWIN, this); scenarios take 0..63


def play(world: Scenario, snap: Snapshot, seed: int, policy: str, synced: dict[str, AgentState] | None = None,
         sample_every_s: float | None = None, learning: bool = True, progress: Callable[[float], None] | None = None,
         ) -> tuple[list[TaskRecord], list[tuple[float, list[float]]]]:
    """`world` from Phi for its whole length, Phi's agents going on as the physical side's do (at their own
    temperatures, learning online where `learning`) after `synced` (each a state the twin syncs, applied as a host
    applies it: `Policy.apply_sync`); its tasks and, every `sample_every_s`, each RSU's backlog. `progress`: as
    `Engine.run_until`'s."""
    start = Snapshot(**{**snap.__dict__, "server_rate_hz": np.array([s.rate_hz for s in world.servers])})
    engine = Engine(world, seed, policy, learning=learning, initial=start)
    for vid, state in (synced or {}).items():
        if vid in engine.agents:
            engine.agents.apply_sync(vid, state)
    samples: list[tuple[float, list[float]]] = []
    if sample_every_s is not None:
        every = max(1, round(sample_every_s / world.step_s))
        engine.after_tick.append(lambda e, _: samples.append((e.t, e.world.server_load.tolist()))
                                 if e.tick % every == 0 else None)
    try:
        engine.run_until(world.duration_s, progress)
    finally:
        engine.close()
    return engine.records, samples


def predict(base: Scenario, snap: Snapshot, seed: int, policy: str, known: WorldParameters, vehicles: int | None,
            trained: dict[str, AgentState]) -> dict[str, float | int]:
    """What the job predicts the physical side will see for `twin.predict_window_s` after its sync: the twin's
    world (as it knows it) played from Phi with the synced agents (each physical agent with what the sync carries,
    its own temperature kept), learning on as every DT method's physical agents do: the tasks' count, mean, P90 and
    P99 latency (NaN without a task)."""
    window = base.twin.predict_window_s
    world = twin_world(base, snap, window, {"speed": 1.0, "demand": 1.0, "data": 1.0}, known, vehicles)
    carried = {vid: load_policy(policy).sync_content(state, base.twin.sync_carries) for vid, state in trained.items()}
    records, _ = play(world, snap, stream_seed(seed, STREAM_TWIN, PREDICTION_STREAM), policy, carried)
    lat = np.array([r.latency_s for r in records])
    lat = lat[np.isfinite(lat)]
    return {"window_s": window, "tasks": len(lat), **latency_stats(lat)}


def twin_knowledge(base: Scenario, snap: Snapshot) -> WorldParameters:
    """What the twin takes the world to be at Phi: its true parameters (`oracle`, as the mirror settings copy them)
    or its estimates from the snapshot's observations (`estimated`, twinloop.estimate)."""
    tw = base.twin
    if tw.knowledge == "estimated":
        if snap.observed is None:
            raise ValueError("an estimated twin needs the snapshot's observations (the world records none)")
        return estimate_world(base, snap.observed)
    return WorldParameters(snap.arrival_mean_s, list(snap.weights),
                     snap.demand_multiplier if tw.mirror_task_multipliers else 1.0,
                     snap.data_multiplier if tw.mirror_task_multipliers else 1.0, list(snap.server_rate_hz))


def twin_world(base: Scenario, snap: Snapshot, t_dt_s: float, factors: dict[str, float],
               known: WorldParameters | None = None, vehicles: int | None = None) -> Scenario:
    """The twin's scenario: one phase of T_DT seconds holding the conditions it knows at Phi (`twin_knowledge`, or
    `known`: rates, lambda, w, multipliers) and Phi's fleet size (or `vehicles`: a what-if), each times the
    scenario's `twin.bias` (all 1 unless a sensitivity run says otherwise)."""
    tw, bias = base.twin, base.twin.bias
    known = known or twin_knowledge(base, snap)
    vehicles = len(snap.vehicles) if vehicles is None else vehicles
    speed = snap.speed_factor if tw.mirror_speed_factor and tw.knowledge == "oracle" else 1.0  # never estimated
    data = base.model_dump()
    data["name"] = f"{base.name}:twin"
    data["servers"] = [
        {"x": float(x), "y": float(y), "rate_hz": float(r) * bias.server_rate}
        for (x, y), r in zip(snap.server_xy, known.server_rate_hz, strict=True)
    ]
    data["phases"] = [{
        "name": "twin", "start_s": 0.0, "end_s": t_dt_s, "vehicles": max(1, round(vehicles * bias.fleet)),
        "arrival_mean_s": known.arrival_mean_s / bias.arrival_rate, "weights": known.weights,
        "speed_factor": speed * factors["speed"],
        "demand_multiplier": known.demand_multiplier * factors["demand"] * bias.cycles,
        "data_multiplier": known.data_multiplier * factors["data"] * bias.data,
        "twin_triggers": False,
    }]  # fmt: skip
    data["twin"]["knowledge"] = "oracle"  # the twin's own world records nothing for a twin of its own
    data["tasks"]["first_task_mean_s"] = None  # Phi holds no pending arrival times: draw from lambda
    data["outages"], data["failures"] = None, []  # the twin cannot know outages to come; one under way at Phi is in
    # Phi's server rates
    data["mobility"]["count_control_after_s"] = 0.0
    return Scenario.model_validate(data)


def train_in_twin(
    base: Scenario, snap: Snapshot, seed: int, multi: bool, t_dt_s: float, progress=None, policy: str = DEFAULT_POLICY,
    known: WorldParameters | None = None, vehicles: int | None = None, predicting: bool = True,
) -> TwinResult:
    """Run T_DT simulated seconds per what-if scenario from Phi with the physical agents' policy; return every
    agent's trained state and (`predicting`) the job's prediction (`predict`). `known`, `vehicles`: another world
    than the one the twin knows (twinloop.whatif)."""
    tw = base.twin
    plan = tw.multi_scenarios if multi else [TwinScenario(name="baseline")]
    agents = dict(snap.agents)
    result = TwinResult(agents={})
    if tw.knowledge == "estimated":
        estimated = twin_knowledge(base, snap)
        truth = {"arrival_mean_s": snap.arrival_mean_s, "demand_multiplier": snap.demand_multiplier,
                 "data_multiplier": snap.data_multiplier, "server_rate_hz": snap.server_rate_hz}
        result.estimates = {**estimated.errors(truth), "priors": estimated.priors}
    known = known or twin_knowledge(base, snap)
    for i, ts in enumerate(plan):
        rng = np.random.default_rng(stream_seed(seed, STREAM_TWIN, i))
        factors = scenario_factors(ts, rng)
        world = twin_world(base, snap, t_dt_s, factors, known, vehicles)
        # the twin's RSUs start at its world's rates (Phi's, times any bias), with Phi's backlogs
        start = Snapshot(**{**snap.__dict__, "agents": agents,
                            "server_rate_hz": np.array([s.rate_hz for s in world.servers])})
        wall = time.perf_counter()
        engine = Engine(world, stream_seed(seed, STREAM_TWIN, i, 1), policy, initial=start, in_twin=True)
        engine.keep_removed_agents = True
        try:
            engine.run_until(t_dt_s, progress)
        finally:
            engine.close()
        agents = {**agents, **engine.removed_agents}
        agents.update({vid: engine.agents.export_state(vid) for vid in engine.agents.slot_of})
        result.curves[ts.name] = engine.host.curve
        lat = np.array([r.latency_s for r in engine.records])
        result.scenarios.append(TwinScenarioStats(
            ts.name, factors, t_dt_s, time.perf_counter() - wall, len(lat),
            float(lat.mean()) if len(lat) else None, engine.host.curve.total(),
        ))  # fmt: skip
    result.agents = {vid: agents[vid] for vid in snap.agents if vid in agents}
    if predicting:
        result.prediction = predict(base, snap, seed, policy, known, vehicles, result.agents)
    return result


# ---- a twin in its own process (libsumo: one simulation per process) -------------------------------
def _worker_main(conn) -> None:
    import torch

    die_with_parent()  # a twin whose run is gone stops, mid-training too

    torch.set_num_threads(1)
    while True:
        request = conn.recv()
        if request is None:
            return
        try:
            conn.send(("ok", train_in_twin(*request)))
        except Exception as exc:  # report, don't die silently: the caller raises it
            conn.send(("error", repr(exc)))


class TwinWorker:
    """A long-lived twin process: submit() a training job, result() waits for it. One job at a time."""

    def __init__(self) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker_main, args=(child,), daemon=True, name="twinloop-twin")
        self._proc.start()
        child.close()
        self.busy = False

    def submit(self, base: Scenario, snap: Snapshot, seed: int, multi: bool, t_dt_s: float, policy: str) -> None:
        if self.busy:
            raise RuntimeError("the twin is still training")
        self._conn.send((base, snap, seed, multi, t_dt_s, None, policy))
        self.busy = True

    def result(self) -> TwinResult:
        status, payload = self._conn.recv()
        self.busy = False
        if status != "ok":
            raise RuntimeError(f"twin training failed: {payload}")
        return payload

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self._conn.send(None)
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
