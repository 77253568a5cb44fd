"""The in-process engine: the whole system of one run in one process (world, every agent, every server).

One `Engine` runs the physical twin (from a scenario's phases) or the digital twin (from a snapshot Phi,
eq. 9). Its tick is the core's one tick (`twinloop.tick.PhysicalLoop`, where the order of a tick is
written down) with both sides in this process: the agents in a core `AgentHost`, the RSUs in
`LocalServers`. The services carry the same two sides over Zenoh instead.

Every random stream is derived from the run seed with numpy SeedSequence keys (see `stream_seed`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from twinloop.host import AgentHost
from twinloop.mobility import Mobility
from twinloop.offline import OfflineAgents
from twinloop.policies import DEFAULT_POLICY, AgentState, Policy, PolicyClass
from twinloop.records import TaskRecord
from twinloop.scenario import Scenario
from twinloop.servers import LocalServers
from twinloop.tick import Decisions, PhysicalLoop, TaskBatch
from twinloop.world import (  # noqa: F401  (re-exported: the engine's public vocabulary)
    STREAM_AGENT,
    STREAM_MENTOR,
    STREAM_SUMO,
    STREAM_TWIN,
    STREAM_VEHICLE,
    DueTasks,
    Fleet,
    Snapshot,
    VehicleSnapshot,
    World,
    stream_seed,
)

Hook = Callable[["Engine"], None]
TickHook = Callable[["Engine", list[TaskRecord]], None]  # after a tick, with its task records


class LocalAgents:
    """The agent side of a tick in this process: a core AgentHost called directly."""

    def __init__(self, host: AgentHost):
        self.host = host

    def decide(self, batch: TaskBatch) -> Decisions:
        d = batch.due
        return self.host.decide(batch.tick, d.vids, d.task_ids, d.demand, d.data, batch.server_rate,
                                batch.server_load, batch.uplink, batch.temperature)

    def outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray) -> None:
        self.host.outcome(batch.due.vids, batch.due.task_ids.tolist(), actions.tolist(), latency_s.tolist())

    def faulty(self, tick: int, vids: list[str]) -> None:
        raise AssertionError(f"tick {tick}: the local computation times of {vids} differ from the world's mirror: "
                             "the same rule gave two answers")


class Engine:
    """World + agents + servers of one run in one process. `policy` names a registered policy
    (twinloop.policies); `learning` switches online updates; `temperature_override` makes every agent act at that
    temperature (Exploit, Offline); `in_twin`: the twin's copy (its agents start from Phi's exploring again,
    `PolicyClass.explore_again`, and learn with the twin's settings)."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int,
        policy: str = DEFAULT_POLICY,
        learning: bool = True,
        initial: Snapshot | None = None,
        mobility: Mobility | None = None,
        in_twin: bool = False,
    ):
        self.sc = scenario
        self.seed = seed
        self.before_tasks: list[Hook] = []
        self.after_tick: list[TickHook] = []
        self.records: list[TaskRecord] = []
        self.removed_agents: dict[str, AgentState] = {}
        self.keep_removed_agents = False
        self.preset: OfflineAgents | None = None  # the agents vehicles start from as they join (Offline)
        self._mentor_rng = np.random.default_rng(stream_seed(seed, STREAM_MENTOR))
        self.in_twin = in_twin
        self.host = AgentHost(scenario, policy, learning, in_twin=in_twin)
        self.world = World(scenario, seed, initial, mobility)
        self.world.on_join.append(self._agent_joins)
        self.world.on_leave.append(self._agent_leaves)
        self.world.place_initial()
        servers = LocalServers(self.world.base_rate, scenario.step_s, scenario.last_tick, self.world.server_load)
        self.loop = PhysicalLoop(self.world, LocalAgents(self.host), servers)
        self.loop.before_tasks.append(self._run_hooks)

    # the world's clock and state, for hooks and callers
    @property
    def agents(self) -> Policy:
        return self.host.policy

    @property
    def policy_name(self) -> str:
        return self.host.policy_name

    @property
    def policy_class(self) -> PolicyClass:
        return self.host.policy_class

    @property
    def learning(self) -> bool:
        return self.host.learning

    @property
    def temperature_override(self) -> float | None:
        return self.loop.temperature

    @temperature_override.setter
    def temperature_override(self, value: float | None) -> None:
        self.loop.temperature = value

    @property
    def t(self) -> float:
        return self.world.t

    @property
    def tick(self) -> int:
        return self.world.tick

    @property
    def phase(self) -> int:
        return self.world.phase

    @property
    def fleet(self) -> Fleet:
        return self.world.fleet

    @property
    def mobility(self) -> Mobility:
        return self.world.mobility

    @property
    def server_load(self) -> np.ndarray:
        return self.world.server_load

    @property
    def server_rate(self) -> np.ndarray:
        return self.world.server_rate

    # ---- agents follow their vehicles ------------------------------------------------------------
    def _agent_joins(self, vid: str, number: int, state: VehicleSnapshot | None) -> None:
        initial = self.world._initial
        agent_state = initial.agents.get(vid) if (initial is not None and state is not None) else None
        if agent_state is None and self.preset is not None:
            agent_state = self.preset.state_for(vid, number)
        policy = self.host.policy
        # a newcomer is a vehicle that joins mid-run, after the initial fleet placed on the first tick: that one
        # starts cold (cloning it from its first member would give every agent the same weights, and herd their
        # offloads onto the same servers)
        mid_run = self.world.tick > 1
        if (agent_state is None and self.sc.vehicles.newcomer_init == "clone" and mid_run and len(policy) > 0
                and policy.learns):
            mentor = sorted(policy.slot_of)[int(self._mentor_rng.integers(len(policy)))]
            agent_state = policy.export_state(mentor)
        if agent_state is not None and self.in_twin and state is not None:
            agent_state = self.host.policy_class.explore_again(self.sc, agent_state)
        fleet = self.world.fleet
        k = fleet.ids.index(vid)
        self.host.add(vid, stream_seed(self.seed, STREAM_AGENT, number), float(fleet.rate[k]), float(fleet.load[k]),
                      self.world.tick, agent_state)

    def _agent_leaves(self, vid: str) -> None:
        final = self.host.remove(vid, self.world.tick).state
        if self.keep_removed_agents and final is not None:
            self.removed_agents[vid] = final

    def snapshot(self, agents: bool = True) -> Snapshot:
        """Phi at this tick boundary (call from a before_tasks hook, or between ticks)."""
        snap = self.world.snapshot()
        if agents and self.host.policy.learns:
            snap.agents = {v.vid: self.host.policy.export_state(v.vid) for v in snap.vehicles}
        return snap

    # ---- the tick -----------------------------------------------------------------------------
    def _run_hooks(self) -> None:
        for hook in self.before_tasks:
            hook(self)

    def step(self) -> None:
        records = self.loop.step()
        self.records.extend(records)
        for hook in self.after_tick:  # what the PT publishes after each tick (TickMetrics), for observers
            hook(self, records)

    def run_until(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        while self.t < t_end - 1e-9:
            self.step()
            if progress is not None and self.tick % 200 == 0:
                progress(self.t)

    def close(self) -> None:
        self.world.close()
