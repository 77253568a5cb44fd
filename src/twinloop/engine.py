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
from dataclasses import dataclass, field

import numpy as np

from twinloop import physics
from twinloop.agent import AgentPool, AgentState, RandomPolicy, build_states, server_load_feature
from twinloop.mobility import Mobility, make_mobility
from twinloop.scenario import Scenario

# keys of the independent random streams derived from one run seed
STREAM_SUMO, STREAM_VEHICLE, STREAM_AGENT, STREAM_TWIN, STREAM_MENTOR = 1, 2, 3, 4, 5


def stream_seed(seed: int, *key: int) -> int:
    """A 63-bit seed for the stream `key` of run `seed` (independent of every other stream)."""
    return int(np.random.SeedSequence([seed, *key]).generate_state(2, np.uint64)[0] >> np.uint64(1))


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
class VehicleSnapshot:
    vid: str
    number: int
    x: float
    y: float
    vx: float
    vy: float
    rate_hz: float
    load_cycles: float


@dataclass
class Snapshot:
    """Phi (eq. 9) at a tick boundary, plus what the twin needs to be faithful."""

    time_s: float
    phase: int
    server_xy: np.ndarray
    server_rate_hz: np.ndarray
    server_load_cycles: np.ndarray
    vehicles: list[VehicleSnapshot]
    arrival_mean_s: float
    weights: list[float]
    demand_multiplier: float
    data_multiplier: float
    speed_factor: float
    agents: dict[str, AgentState] = field(default_factory=dict)


class Fleet:
    """The vehicles present, as parallel arrays in join order (the deterministic processing order)."""

    def __init__(self) -> None:
        self.ids: list[str] = []
        self.number = np.zeros(0, dtype=np.int64)
        self.rate = np.zeros(0)
        self.load = np.zeros(0)
        self.next_task = np.zeros(0)
        self.rngs: list[np.random.Generator] = []

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, vid: str, number: int, rate: float, load: float, next_task: float, rng) -> None:
        self.ids.append(vid)
        self.number = np.append(self.number, number)
        self.rate = np.append(self.rate, rate)
        self.load = np.append(self.load, load)
        self.next_task = np.append(self.next_task, next_task)
        self.rngs.append(rng)

    def remove(self, vid: str) -> None:
        k = self.ids.index(vid)
        del self.ids[k], self.rngs[k]
        self.number = np.delete(self.number, k)
        self.rate = np.delete(self.rate, k)
        self.load = np.delete(self.load, k)
        self.next_task = np.delete(self.next_task, k)


Hook = Callable[["Engine"], None]


class Engine:
    """World + agents of one run. `policy` is "d3qn" or "random"; `learning` switches online updates."""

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
        self.step_s = scenario.step_s
        self.t = 0.0
        self.tick = 0
        self.phase = -1
        self.task_counter = 0
        self.vehicle_counter = 0
        self.temperature_override: float | None = None
        self.before_tasks: list[Hook] = []
        self.records: list[TaskRecord] = []
        self.removed_agents: dict[str, AgentState] = {}
        self.keep_removed_agents = False
        self.preset_agents: dict[str, AgentState] = {}  # vid -> state for vehicles created later (Offline)

        self.server_xy = np.array([[s.x, s.y] for s in scenario.servers], dtype=np.float64)
        self.base_rate = np.array([s.rate_hz for s in scenario.servers], dtype=np.float64)
        self.server_rate = self.base_rate.copy()
        self.server_load = np.zeros(scenario.n_servers)
        self.fleet = Fleet()
        self._mentor_rng = np.random.default_rng(stream_seed(seed, STREAM_MENTOR))
        if policy == "d3qn":
            self.agents: AgentPool | RandomPolicy = AgentPool(scenario.agent, scenario.state_dim, scenario.n_actions)
            if agent_temperature_decay is not None:
                self.agents.temperature_decay = agent_temperature_decay
        elif policy == "random":
            self.agents = RandomPolicy(scenario.random_policy.local_probability, scenario.n_actions)
        else:
            raise ValueError(f"unknown policy {policy!r}")
        # SUMO takes a 31-bit seed
        sumo_seed = stream_seed(seed, STREAM_SUMO) % (2**31 - 1)
        self.mobility = mobility or make_mobility(scenario.mobility, scenario.step_s, sumo_seed)
        self.mobility.start()
        self._apply_phase(0)
        if initial is not None:
            self._load_snapshot(initial, reset_temperature)

    # ---- vehicles -----------------------------------------------------------------------------
    def _add_vehicle(self, vid: str | None = None, state: VehicleSnapshot | None = None,
                     agent_state: AgentState | None = None) -> str:
        number = self.vehicle_counter if state is None else state.number
        self.vehicle_counter = max(self.vehicle_counter, number + 1)
        vid = vid or f"veh{number:04d}"
        rng = np.random.default_rng(stream_seed(self.seed, STREAM_VEHICLE, number))
        vc = self.sc.vehicles
        rate = float(rng.uniform(vc.local_rate_min_hz, vc.local_rate_max_hz))  # drawn even if replaced below
        load = 0.0
        if state is not None:
            rate, load = state.rate_hz, state.load_cycles
        first_mean = self.sc.tasks.first_task_mean_s or self.sc.phases[self.phase].arrival_mean_s
        self.fleet.add(vid, number, rate, load, self.t + rng.exponential(first_mean), rng)
        agent_seed = stream_seed(self.seed, STREAM_AGENT, number)
        if agent_state is None:
            agent_state = self.preset_agents.get(vid)
        if agent_state is None and self.sc.vehicles.newcomer_init == "clone" and len(self.agents) > 0 \
                and isinstance(self.agents, AgentPool):
            mentor = sorted(self.agents.slot_of)[int(self._mentor_rng.integers(len(self.agents)))]
            agent_state = self.agents.export_state(mentor)
        self.agents.add(vid, agent_seed, agent_state)
        if state is None:
            self.mobility.add_vehicle(vid)
        else:
            self.mobility.add_vehicle(vid, (state.x, state.y), float(np.hypot(state.vx, state.vy)))
        return vid

    def _remove_vehicle(self, vid: str) -> None:
        self.fleet.remove(vid)
        final = self.agents.remove(vid)
        if self.keep_removed_agents and final is not None:
            self.removed_agents[vid] = final
        self.mobility.remove_vehicle(vid)

    def _control_vehicle_count(self) -> None:
        if self.tick > 1 and self.t < self.sc.mobility.count_control_after_s:
            return  # the initial population is placed on the first tick
        target = self.sc.phases[self.phase].vehicles
        while len(self.fleet) < target:
            self._add_vehicle()
        while len(self.fleet) > target:
            self._remove_vehicle(self.fleet.ids[-1])  # the latest to join leaves first

    # ---- phases -------------------------------------------------------------------------------
    def _apply_phase(self, index: int) -> None:
        self.phase = index
        ph = self.sc.phases[index]
        self.server_rate = self.base_rate.copy()
        for j, rate in ph.server_rates_hz.items():
            self.server_rate[j] = rate
        self.mobility.set_speed_factor(ph.speed_factor)

    # ---- snapshot -----------------------------------------------------------------------------
    def snapshot(self, agents: bool = True) -> Snapshot:
        """Phi at this tick boundary (call from a before_tasks hook, or between ticks)."""
        pos = self.mobility.positions(self.fleet.ids)
        vel = self.mobility.velocities(self.fleet.ids)
        vehicles = []
        for k, vid in enumerate(self.fleet.ids):
            x, y = pos[k]
            if np.isnan(x):
                continue  # not on the road yet: the twin would not know where it is
            vehicles.append(VehicleSnapshot(vid, int(self.fleet.number[k]), float(x), float(y),
                                            float(vel[k, 0]), float(vel[k, 1]),
                                            float(self.fleet.rate[k]), float(self.fleet.load[k])))
        ph = self.sc.phases[self.phase]
        snap = Snapshot(
            time_s=self.t, phase=self.phase, server_xy=self.server_xy.copy(),
            server_rate_hz=self.server_rate.copy(), server_load_cycles=self.server_load.copy(),
            vehicles=vehicles, arrival_mean_s=ph.arrival_mean_s, weights=list(ph.weights),
            demand_multiplier=ph.demand_multiplier, data_multiplier=ph.data_multiplier,
            speed_factor=ph.speed_factor,
        )  # fmt: skip
        if agents and isinstance(self.agents, AgentPool):
            snap.agents = {v.vid: self.agents.export_state(v.vid) for v in vehicles}
        return snap

    def _load_snapshot(self, snap: Snapshot, reset_temperature: bool) -> None:
        """Start from Phi: server rates and backlogs, every vehicle where it was with its rate, backlog
        and agent."""
        self.server_rate = snap.server_rate_hz.copy()
        self.base_rate = snap.server_rate_hz.copy()
        self.server_load = snap.server_load_cycles.copy()
        for v in snap.vehicles:
            agent_state = snap.agents.get(v.vid)
            self._add_vehicle(v.vid, v, agent_state)
            if reset_temperature and isinstance(self.agents, AgentPool):
                self.agents.temperature[self.agents.slot(v.vid)] = self.sc.agent.temperature_start

    # ---- the tick -----------------------------------------------------------------------------
    def step(self) -> None:
        sc, dt = self.sc, self.step_s
        self.t = self.mobility.step()
        self.tick += 1
        phase = sc.phase_index(self.t)
        if phase != self.phase:
            self._apply_phase(phase)
        self._control_vehicle_count()
        self.server_load = physics.drain(self.server_load, self.server_rate, dt)
        self.fleet.load = physics.drain(self.fleet.load, self.fleet.rate, dt)
        for hook in self.before_tasks:
            hook(self)

        fleet = self.fleet
        due = np.flatnonzero(fleet.next_task <= self.t + 1e-9)
        if len(due) == 0:
            return
        pos = self.mobility.positions([fleet.ids[k] for k in due])
        on_road = ~np.isnan(pos[:, 0])
        due, pos = due[on_road], pos[on_road]
        if len(due) == 0:
            return  # tasks of vehicles still waiting to enter the road stay due

        ph = sc.phases[self.phase]
        tasks = sc.tasks
        weights = np.asarray(ph.weights, dtype=np.float64)
        weights = weights / weights.sum()
        n = len(due)
        template = np.empty(n, dtype=np.int64)
        demand = np.empty(n)
        data = np.empty(n)
        for i, k in enumerate(due):
            rng = fleet.rngs[k]
            template[i] = rng.choice(len(weights), p=weights)
            tt = tasks.templates[template[i]]
            demand[i] = max(tasks.demand_floor, rng.normal(tt.demand_mean, tt.demand_std)) * ph.demand_multiplier
            data[i] = max(tasks.data_floor, rng.normal(tt.data_mean, tt.data_std)) * ph.data_multiplier
            # exact: a true Poisson process (next from the scheduled time); step: the reference's, from now
            base = fleet.next_task[k] if tasks.arrival_clock == "exact" else self.t
            fleet.next_task[k] = base + rng.exponential(ph.arrival_mean_s)

        uplink = physics.rate_matrix(pos, self.server_xy, sc.channel)
        states = build_states(sc.agent, fleet.rate[due], fleet.load[due], data, demand,
                              self.server_load, self.server_rate, uplink)
        slots = np.array([self.agents.slot(fleet.ids[k]) for k in due], dtype=np.int64)
        temps = None
        if self.temperature_override is not None:
            temps = np.full(n, self.temperature_override)
        actions = self.agents.act(slots, states, temps)

        load_offset = 4 + server_load_feature(sc.agent)
        next_states = states.copy()
        for i, k in enumerate(due):
            a = int(actions[i])
            latency = physics.task_latency(a, demand[i], data[i], fleet.load[k], fleet.rate[k],
                                           self.server_load, self.server_rate, uplink[i])
            if a == 0:
                fleet.load[k] += demand[i]
                next_states[i, 1] += demand[i] / sc.agent.norm_load_cycles
            else:
                self.server_load[a - 1] += demand[i]
                next_states[i, load_offset + 3 * (a - 1)] += demand[i] / sc.agent.norm_load_cycles
            self.records.append(TaskRecord(self.t, fleet.ids[k], self.task_counter, int(template[i]),
                                           float(demand[i]), float(data[i]), a, latency, self.phase))
            self.task_counter += 1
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
        self.mobility.close()
