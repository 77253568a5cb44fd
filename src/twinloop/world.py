"""The physical world without its agents: SUMO mobility, servers, the fleet, phases, task generation, Phi.

Import-light on purpose (numpy + libsumo, no torch): the pt_simulator service drives a World directly;
the in-process `twinloop.engine.Engine` wraps one with the agents.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from twinloop import physics
from twinloop.errors import InputError
from twinloop.estimate import ObservationWindow, ObservedTotals, server_work
from twinloop.mobility import Mobility, make_mobility
from twinloop.scenario import Scenario

AgentState = dict  # one agent's state, as its policy exports it: str keys -> arrays, numbers, strs or such dicts

# keys of the independent random streams derived from one run seed
STREAM_SUMO, STREAM_VEHICLE, STREAM_AGENT, STREAM_TWIN, STREAM_MENTOR, STREAM_OUTAGE = 1, 2, 3, 4, 5, 6


Stream = list[int]  # a random stream's position: PCG64 state hi/lo, inc hi/lo, has_uint32, uinteger
_U64 = 2**64 - 1


class StreamError(InputError):
    """Six words that are not a PCG64 stream position."""


def export_stream(rng: np.random.Generator) -> Stream:
    """Where `rng` (a default_rng, PCG64) stands, as six uint64 words: what a moved agent takes along so that it
    draws exactly what it would have drawn on its old host, and what a checkpoint keeps of each vehicle's stream."""
    s = rng.bit_generator.state
    if s["bit_generator"] != "PCG64":
        raise StreamError(f"only PCG64 streams travel, not {s['bit_generator']}")
    state, inc = s["state"]["state"], s["state"]["inc"]
    return [state >> 64, state & _U64, inc >> 64, inc & _U64, int(s["has_uint32"]), int(s["uinteger"])]


def stream_from(words: Stream) -> np.random.Generator:
    """The generator `export_stream` described; StreamError (nothing built) for malformed words."""
    if not isinstance(words, (list, tuple)) or len(words) != 6 or \
            not all(isinstance(w, int) and 0 <= w <= _U64 for w in words):
        raise StreamError("a stream is six integers in 0..2**64-1")
    inc = (words[2] << 64) | words[3]
    if inc % 2 == 0 or words[4] not in (0, 1) or words[5] >= 2**32:
        raise StreamError("not a PCG64 stream (the increment is odd, has_uint32 0/1, uinteger 32 bits)")
    bg = np.random.PCG64()
    bg.state = {"bit_generator": "PCG64", "state": {"state": (words[0] << 64) | words[1], "inc": inc},
                "has_uint32": words[4], "uinteger": words[5]}
    return np.random.Generator(bg)


def stream_seed(seed: int, *key: int) -> int:
    """A 63-bit seed for the stream `key` of run `seed` (independent of every other stream)."""
    return int(np.random.SeedSequence([seed, *key]).generate_state(2, np.uint64)[0] >> np.uint64(1))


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
    observed: ObservedTotals | None = None  # an estimated twin's window of observations (twinloop.estimate)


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


@dataclass
class DueTasks:
    """The tasks drawn in one tick, in vehicle join order (the order they execute in)."""

    index: np.ndarray  # positions in the fleet arrays
    vids: list[str]
    numbers: np.ndarray
    xy: np.ndarray  # [n, 2] vehicle positions
    template: np.ndarray
    demand: np.ndarray
    data: np.ndarray
    task_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.vids)


class ResumeError(RuntimeError):
    """A world cannot be brought back to its checkpoint (another scenario or seed, or another SUMO build)."""


@dataclass
class WorldState:
    """The world between two ticks (`World.capture`): what a replay from the seed must arrive at, and the queues
    that decisions filled (server and vehicle backlogs), which no replay can recompute. Plain values only."""

    tick: int
    t: float
    phase: int
    task_counter: int
    vehicle_counter: int
    server_rate: list[float]
    server_load: list[float]
    vids: list[str]
    numbers: list[int]
    rates: list[float]
    loads: list[float]
    next_task: list[float]
    streams: list[Stream]  # each vehicle's random stream (`export_stream`)
    observed: list[list] = field(default_factory=list)  # an estimated twin's window (`ObservationWindow.export`)


@dataclass(frozen=True)
class Outage:
    server: int
    start_s: float
    end_s: float
    rate_factor: float  # the RSU's rate during it, as a fraction of its phase's


def draw_outages(sc: Scenario, seed: int) -> list[Outage]:
    """The run's RSU outages in time order: the unannounced ones (scenario `outages`), drawn from the run's own
    stream, and the scenario's `failures` at their known times."""
    out = [Outage(f.server, f.start_s, f.end_s, f.rate_factor) for f in sc.failures]
    cfg = sc.outages
    if cfg is not None:
        rng = np.random.default_rng(stream_seed(seed, STREAM_OUTAGE))
        for _ in range(cfg.count):
            server = int(rng.integers(sc.n_servers))
            start = float(rng.uniform(cfg.earliest_s, cfg.latest_s - cfg.duration_s))
            out.append(Outage(server, start, start + cfg.duration_s, cfg.rate_factor))
    return sorted(out, key=lambda o: o.start_s)


class World:
    """The physical world of one run without its agents: SUMO mobility, servers, the fleet, phases and
    task generation. The in-process `Engine` and the pt_simulator service both drive one of these.

    `on_join(vid, number, vehicle_snapshot_or_None)` and `on_leave(vid)` callbacks let the owner create
    and drop the vehicle's agent (locally, or on a vehicle host).
    """

    def __init__(self, scenario: Scenario, seed: int, initial: Snapshot | None = None,
                 mobility: Mobility | None = None):
        self.sc = scenario
        self.seed = seed
        self.step_s = scenario.step_s
        self.t = 0.0
        self.tick = 0
        self.phase = -1
        self.task_counter = 0
        self.vehicle_counter = 0
        self.on_join: list[Callable[[str, int, VehicleSnapshot | None], None]] = []
        self.on_leave: list[Callable[[str], None]] = []
        self.server_xy = np.array([[s.x, s.y] for s in scenario.servers], dtype=np.float64)
        self.base_rate = np.array([s.rate_hz for s in scenario.servers], dtype=np.float64)
        self.server_rate = self.base_rate.copy()
        self.server_load = np.zeros(scenario.n_servers)
        self.fleet = Fleet()
        self._initial = initial
        # SUMO takes a 31-bit seed
        sumo_seed = stream_seed(seed, STREAM_SUMO) % (2**31 - 1)
        self.mobility = mobility or make_mobility(scenario.mobility, scenario.step_s, sumo_seed)
        self.mobility.start()
        self.outages = draw_outages(scenario, seed)
        # what an estimated twin may know of this world (twinloop.estimate): recorded only where one reads it
        self.observed = ObservationWindow(scenario) if scenario.twin.knowledge == "estimated" else None
        self._work = (np.zeros(scenario.n_servers), np.zeros(scenario.n_servers))  # the last drain's, per RSU
        self._apply_phase(0)

    def place_initial(self) -> None:
        """Load Phi (server rates and backlogs, every vehicle where it was) if the world starts from one."""
        snap = self._initial
        if snap is None:
            return
        self.server_rate = snap.server_rate_hz.copy()
        self.base_rate = snap.server_rate_hz.copy()
        self.phase_rate = snap.server_rate_hz.copy()
        self.server_load = snap.server_load_cycles.copy()
        for v in snap.vehicles:
            self.add_vehicle(v.vid, v)

    # ---- vehicles -----------------------------------------------------------------------------
    def add_vehicle(self, vid: str | None = None, state: VehicleSnapshot | None = None) -> str:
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
        for cb in self.on_join:
            cb(vid, number, state)
        if state is None:
            self.mobility.add_vehicle(vid)
        else:
            self.mobility.add_vehicle(vid, (state.x, state.y), float(np.hypot(state.vx, state.vy)))
        return vid

    def remove_vehicle(self, vid: str) -> None:
        self.fleet.remove(vid)
        for cb in self.on_leave:
            cb(vid)
        self.mobility.remove_vehicle(vid)

    def _control_vehicle_count(self) -> None:
        if self.tick > 1 and self.t < self.sc.mobility.count_control_after_s:
            return  # the initial population is placed on the first tick
        target = self.sc.phases[self.phase].vehicles
        while len(self.fleet) < target:
            self.add_vehicle()
        while len(self.fleet) > target:
            self.remove_vehicle(self.fleet.ids[-1])  # the latest to join leaves first

    # ---- phases -------------------------------------------------------------------------------
    def _apply_phase(self, index: int) -> None:
        self.phase = index
        ph = self.sc.phases[index]
        self.phase_rate = self.base_rate.copy()
        for j, rate in ph.server_rates_hz.items():
            self.phase_rate[j] = rate
        self.server_rate = self.phase_rate.copy()
        self.mobility.set_speed_factor(ph.speed_factor)

    def _apply_outages(self) -> None:
        """Each RSU in an outage at t works at the outage's fraction of its phase rate (`outages`, `failures`)."""
        rate = self.phase_rate.copy()
        for out in self.outages:
            if out.start_s <= self.t < out.end_s:
                rate[out.server] = self.phase_rate[out.server] * out.rate_factor
        self.server_rate = rate

    # ---- the tick, first half: time, phase, fleet, drain ----------------------------------------
    def advance(self) -> None:
        self.t = self.mobility.step()
        self.tick += 1
        phase = self.sc.phase_index(self.t)
        if phase != self.phase:
            self._apply_phase(phase)
        if self.outages:
            self._apply_outages()
        self._control_vehicle_count()
        before, self.server_load = self.server_load, physics.drain(self.server_load, self.server_rate, self.step_s)
        self.fleet.load = physics.drain(self.fleet.load, self.fleet.rate, self.step_s)
        if self.observed is not None:
            self._work = server_work(before, self.server_load, self.server_rate, self.step_s)

    # ---- the tick, second half: tasks ----------------------------------------------------------
    def draw_tasks(self) -> DueTasks:
        """Every on-road vehicle whose next task is due draws it from its own stream."""
        fleet = self.fleet
        due = np.flatnonzero(fleet.next_task <= self.t + 1e-9)
        xy = self.mobility.positions([fleet.ids[k] for k in due]) if len(due) else np.zeros((0, 2))
        on_road = ~np.isnan(xy[:, 0])
        due, xy = due[on_road], xy[on_road]  # tasks of vehicles still waiting to enter the road stay due
        ph, tasks = self.sc.phases[self.phase], self.sc.tasks
        weights = np.asarray(ph.weights, dtype=np.float64)
        weights = weights / weights.sum()
        n = len(due)
        template = np.empty(n, dtype=np.int64)
        demand, data = np.empty(n), np.empty(n)
        for i, k in enumerate(due):
            rng = fleet.rngs[k]
            template[i] = rng.choice(len(weights), p=weights)
            tt = tasks.templates[template[i]]
            demand[i] = max(tasks.demand_floor, rng.normal(tt.demand_mean, tt.demand_std)) * ph.demand_multiplier
            data[i] = max(tasks.data_floor, rng.normal(tt.data_mean, tt.data_std)) * ph.data_multiplier
            # exact: a true Poisson process (next from the scheduled time); step: the reference's, from now
            base = fleet.next_task[k] if tasks.arrival_clock == "exact" else self.t
            fleet.next_task[k] = base + rng.exponential(ph.arrival_mean_s)
        task_ids = np.arange(self.task_counter, self.task_counter + n, dtype=np.int64)
        self.task_counter += n
        if self.observed is not None:
            self.observed.record(len(fleet), template, demand, data, *self._work)
        return DueTasks(due, [fleet.ids[k] for k in due], fleet.number[due].copy(), xy, template, demand, data,
                        task_ids)

    def uplink(self, xy: np.ndarray) -> np.ndarray:
        return physics.rate_matrix(xy, self.server_xy, self.sc.channel)

    # ---- checkpoint ---------------------------------------------------------------------------
    def capture(self) -> WorldState:
        """The world between two ticks, for a checkpoint (see `replay_to`)."""
        f = self.fleet
        return WorldState(
            tick=self.tick, t=self.t, phase=self.phase, task_counter=self.task_counter,
            vehicle_counter=self.vehicle_counter, server_rate=self.server_rate.tolist(),
            server_load=self.server_load.tolist(), vids=list(f.ids), numbers=f.number.tolist(),
            rates=f.rate.tolist(), loads=f.load.tolist(), next_task=f.next_task.tolist(),
            streams=[export_stream(rng) for rng in f.rngs],
            observed=self.observed.export() if self.observed is not None else [],
        )  # fmt: skip

    def replay_to(self, state: WorldState) -> None:
        """Bring a fresh world (same scenario and seed) to a captured tick: every tick up to it is simulated
        again without agents or servers (mobility, the fleet and every task draw depend only on the seed and the
        clock, never on a decision), then the queues, which decisions filled, are taken from the capture (and an
        estimated twin's window of observations, which holds the RSUs' work). SUMO's
        own saveState/loadState is not used: a loaded state does not step the same twice (docs/model.md). Raises
        ResumeError, with the world unusable, when the replay does not arrive at the captured fleet and streams."""
        if self.tick != 0:
            raise ResumeError(f"replay_to needs a fresh world (this one is at tick {self.tick})")
        joins, leaves = self.on_join, self.on_leave
        self.on_join, self.on_leave = [], []  # vehicles join and leave the replay, not the agent side
        try:
            while self.tick < state.tick:
                self.advance()
                self.draw_tasks()
        finally:
            self.on_join, self.on_leave = joins, leaves
        again = self.capture()
        for name in ("t", "phase", "task_counter", "vehicle_counter", "server_rate", "vids", "numbers", "rates",
                     "next_task", "streams"):
            if getattr(again, name) != getattr(state, name):
                raise ResumeError(f"the world replayed to tick {state.tick} differs from its checkpoint in {name}")
        self.server_load = np.array(state.server_load, dtype=np.float64)
        self.fleet.load = np.array(state.loads, dtype=np.float64)
        if self.observed is not None:  # the replay saw no RSU work: the window is the capture's
            self.observed.load(state.observed)

    # ---- snapshot -----------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        """Phi of the world at this tick boundary (agents are added by whoever holds them)."""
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
        return Snapshot(
            time_s=self.t, phase=self.phase, server_xy=self.server_xy.copy(),
            server_rate_hz=self.server_rate.copy(), server_load_cycles=self.server_load.copy(),
            vehicles=vehicles, arrival_mean_s=ph.arrival_mean_s, weights=list(ph.weights),
            demand_multiplier=ph.demand_multiplier, data_multiplier=ph.data_multiplier,
            speed_factor=ph.speed_factor, observed=self.observed.totals() if self.observed is not None else None,
        )  # fmt: skip

    def close(self) -> None:
        self.mobility.close()


