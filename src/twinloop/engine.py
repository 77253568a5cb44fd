"""The deterministic discrete-time simulation of the whole system in one process: world + all agents.

One `Engine` runs the physical twin (from a scenario's phases) or the digital twin (from a snapshot Phi,
eq. 9). A tick of `step_s` seconds does, in this order:

1. mobility step (SUMO) -> time t;
2. the phase active at t: server rates, speed factor, task mix and rate, vehicle count (join / leave);
3. backlogs drain at their current rates over the step;
4. `before_tasks` hooks (twin triggers take their snapshot here, syncs land here);
5. every vehicle whose next task is due draws it from its own random stream;
6. all those vehicles observe the same tick-start state (eq. 7) and decide in one batched call;
7. tasks execute in vehicle order: each adds its cycles to the chosen queue, so a later vehicle in the
   same tick queues behind an earlier one; latency (eq. 5) is recorded and is the negated reward;
8. each agent stores (s, a, r, s') with s' = s plus its own task's cycles on the queue it chose, and
   the agents that got a transition take one batched gradient step.

Every random stream is derived from the run seed with numpy SeedSequence keys (see `stream_seed`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from twinloop import physics
from twinloop.agent import AgentPool, AgentState, RandomPolicy, build_states, server_load_feature
from twinloop.mobility import Mobility
from twinloop.scenario import Scenario
from twinloop.world import (  # noqa: F401  (re-exported: the engine's public vocabulary)
    STREAM_AGENT,
    STREAM_MENTOR,
    STREAM_SUMO,
    STREAM_TWIN,
    STREAM_VEHICLE,
    DueTasks,
    Fleet,
    Snapshot,
    TaskRecord,
    VehicleSnapshot,
    World,
    stream_seed,
)

Hook = Callable[["Engine"], None]


class Engine:
    """World + agents of one run in one process. `policy` is "d3qn" or "random"; `learning` switches
    online updates; `temperature_override` makes every agent act at that temperature (Exploit, Offline)."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int,
        policy: str = "d3qn",
        learning: bool = True,
        initial: Snapshot | None = None,
        mobility: Mobility | None = None,
        agent_temperature_decay: float | None = None,
        reset_temperature: bool = False,
    ):
        self.sc = scenario
        self.seed = seed
        self.learning = learning and policy == "d3qn"
        self.temperature_override: float | None = None
        self.before_tasks: list[Hook] = []
        self.records: list[TaskRecord] = []
        self.removed_agents: dict[str, AgentState] = {}
        self.keep_removed_agents = False
        self.preset_agents: dict[str, AgentState] = {}  # vid -> state for vehicles created later (Offline)
        self._mentor_rng = np.random.default_rng(stream_seed(seed, STREAM_MENTOR))
        self._reset_temperature = reset_temperature
        if policy == "d3qn":
            self.agents: AgentPool | RandomPolicy = AgentPool(scenario.agent, scenario.state_dim, scenario.n_actions)
            if agent_temperature_decay is not None:
                self.agents.temperature_decay = agent_temperature_decay
        elif policy == "random":
            self.agents = RandomPolicy(scenario.random_policy.local_probability, scenario.n_actions)
        else:
            raise ValueError(f"unknown policy {policy!r}")
        self.world = World(scenario, seed, initial, mobility)
        self.world.on_join.append(self._agent_joins)
        self.world.on_leave.append(self._agent_leaves)
        self.world.place_initial()

    # the world's clock and state, for hooks and callers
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
        if agent_state is None:
            agent_state = self.preset_agents.get(vid)
        if agent_state is None and self.sc.vehicles.newcomer_init == "clone" and len(self.agents) > 0 \
                and isinstance(self.agents, AgentPool):
            mentor = sorted(self.agents.slot_of)[int(self._mentor_rng.integers(len(self.agents)))]
            agent_state = self.agents.export_state(mentor)
        self.agents.add(vid, stream_seed(self.seed, STREAM_AGENT, number), agent_state)
        if self._reset_temperature and state is not None and isinstance(self.agents, AgentPool):
            self.agents.temperature[self.agents.slot(vid)] = self.sc.agent.temperature_start

    def _agent_leaves(self, vid: str) -> None:
        final = self.agents.remove(vid)
        if self.keep_removed_agents and final is not None:
            self.removed_agents[vid] = final

    def snapshot(self, agents: bool = True) -> Snapshot:
        """Phi at this tick boundary (call from a before_tasks hook, or between ticks)."""
        snap = self.world.snapshot()
        if agents and isinstance(self.agents, AgentPool):
            snap.agents = {v.vid: self.agents.export_state(v.vid) for v in snap.vehicles}
        return snap

    # ---- the tick -----------------------------------------------------------------------------
    def step(self) -> None:
        sc, world = self.sc, self.world
        world.advance()
        for hook in self.before_tasks:
            hook(self)
        due = world.draw_tasks()
        if len(due) == 0:
            return
        fleet = world.fleet
        uplink = world.uplink(due.xy)
        states = build_states(sc.agent, fleet.rate[due.index], fleet.load[due.index], due.data, due.demand,
                              world.server_load, world.server_rate, uplink)
        slots = np.array([self.agents.slot(v) for v in due.vids], dtype=np.int64)
        temps = None if self.temperature_override is None else np.full(len(due), self.temperature_override)
        actions = self.agents.act(slots, states, temps)
        next_states = next_observations(sc.agent, states, actions, due.demand)
        for i, k in enumerate(due.index):
            a = int(actions[i])
            latency = physics.task_latency(a, due.demand[i], due.data[i], fleet.load[k], fleet.rate[k],
                                           world.server_load, world.server_rate, uplink[i])
            if a == 0:
                fleet.load[k] += due.demand[i]
            else:
                world.server_load[a - 1] += due.demand[i]
            self.records.append(TaskRecord(world.t, due.vids[i], int(due.task_ids[i]), int(due.template[i]),
                                           float(due.demand[i]), float(due.data[i]), a, latency, world.phase))
            if self.learning:
                self.agents.store(int(slots[i]), states[i], a, -latency, next_states[i])
        if self.learning:
            self.agents.learn(slots)

    def run_until(self, t_end: float, progress: Callable[[float], None] | None = None) -> None:
        while self.t < t_end - 1e-9:
            self.step()
            if progress is not None and self.tick % 200 == 0:
                progress(self.t)

    def close(self) -> None:
        self.world.close()


def next_observations(cfg, states: np.ndarray, actions: np.ndarray, demand: np.ndarray) -> np.ndarray:
    """s' = s with each task's own cycles added to the queue it chose (local or server)."""
    out = states.copy()
    load_offset = 4 + server_load_feature(cfg)
    for i, a in enumerate(actions):
        col = 1 if a == 0 else load_offset + 3 * (int(a) - 1)
        out[i, col] += demand[i] / cfg.norm_load_cycles
    return out
