"""The physical side as a PettingZoo `ParallelEnv`: one agent per vehicle, deciding where its tasks run.

    env = TwinLoopEnv(load_scenario("reference").scaled(0.1))
    obs, infos = env.reset(seed=1)
    while env.agents:
        actions = {vid: policy(obs[vid]) for vid in env.agents if infos[vid]["has_task"]}
        obs, rewards, terminations, truncations, infos = env.step(actions)

The world and its tick are the engines' own, not a copy: `reset(seed=s)` builds a `World` from the scenario
and s (every random stream derived from s by SeedSequence keys, as in a run), the server side is the core's
`LocalServers`, and `step` is one tick of `PhysicalLoop`: its `finish` for the tasks the last observations
showed, with the caller's actions as the agent side's decisions, then its `begin` for the next tick. Fed the
actions an in-process run took, it gives that run's observations and latencies task for task
(tests/core/test_env.py).

* Agents: the vehicles present (ids as in tasks.csv, `vehNNNN`), in join order. A vehicle becomes an agent
  when the fleet grows and is terminated when it shrinks (it left the road); an id never comes back.
* Observation: eq. 7 as the project's agents see it (`observation.build_states`: the vehicle's CPU rate and
  backlog, its task's size and demand, per RSU its backlog, its rate and the vehicle's uplink to it), float32.
* Action: Discrete(n_actions): 0 runs the task locally, j offloads it to RSU j-1.
* Reward: minus the latency (eq. 5, seconds) of the agent's task of the tick just finished.

The no-task rule. A step is one tick (0.5 s) and a vehicle has a task due in about one tick in 16 (reference:
a task every 8 s), while PettingZoo lets no agent that left `agents` come back: so every vehicle present is an
agent at every tick, and `infos[vid]["has_task"]` says whether it decides this tick. Without a task its
observation is the same eq. 7 with the task's size and demand zero (and no uplink while the vehicle has not
entered the road yet), its action may be left out and is ignored (still checked), and its reward is 0. A
learner keeps the steps with a task (examples/cleanrl_dqn.py). A vehicle with a task needs an action.

Ends. A vehicle that leaves is terminated with an all-zero observation (nothing of it is left to observe). At
the scenario's end (the last tick `Engine.run_until(duration_s)` runs) every agent is truncated, observing the
world after that tick with no task. An action outside the action space, an action for an id that is not an
agent now, or a missing action for a task: `ActionError`, before anything changes.

`reset(seed=None)` runs the seed after the last episode's (the first episode: the constructor's seed); options
are not read. The episode's task records (the rows of tasks.csv) accumulate in `records`. A SUMO scenario
allows one live environment per process (libsumo holds one simulation); a `grid-walk` one has no such limit.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from twinloop import physics
from twinloop.errors import InputError
from twinloop.observation import build_states
from twinloop.records import TaskRecord
from twinloop.scenario import Scenario
from twinloop.servers import LocalServers
from twinloop.tick import Decisions, PhysicalLoop, TaskBatch
from twinloop.world import World


class ActionError(InputError):
    """Actions the environment refuses; nothing changed."""


def possible_vehicles(sc: Scenario) -> list[str]:
    """Every vehicle id a run of `sc` can have: the fleet grows to each phase's count with new numbers and
    shrinks by its latest (`World._control_vehicle_count`), so ids run up to the vehicles ever added."""
    present = added = 0
    for ph in sc.phases:
        added += max(0, ph.vehicles - present)
        present = ph.vehicles
    return [f"veh{n:04d}" for n in range(added)]


class HeldActions:
    """The agent side of the environment's tick: the caller's actions, and each local task's computation time
    from the world's mirror of the vehicle's CPU (these vehicles have no queue of their own to report)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.actions: dict[str, int] = {}

    def decide(self, batch: TaskBatch) -> Decisions:
        due, fleet = batch.due, self.world.fleet
        actions = np.array([self.actions[vid] for vid in due.vids], dtype=np.int64)
        local = np.full(len(due), np.nan)
        for i, k in enumerate(due.index):
            if actions[i] == 0:
                local[i], _ = physics.enqueue(fleet.load[k], fleet.rate[k], due.demand[i])
        return Decisions(actions, local)

    def outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray) -> None:
        """Nothing learns here: the caller's rewards come from the tick's records."""

    def faulty(self, tick: int, vids: list[str]) -> None:
        raise AssertionError(f"tick {tick}: local computation times of {vids} differ from the mirror's")


class TwinLoopEnv(ParallelEnv):
    """Runs of `scenario` as a PettingZoo parallel environment (module docstring: agents, no-task rule)."""

    metadata = {"name": "twinloop_v0", "render_modes": []}

    def __init__(self, scenario: Scenario, seed: int = 1) -> None:
        self.scenario = scenario
        self.render_mode = None
        self.possible_agents = possible_vehicles(scenario)
        self.agents: list[str] = []
        self.records: list[TaskRecord] = []
        self.world: World | None = None
        self._seed = seed - 1  # the first reset without a seed runs `seed`
        self._observation_space = spaces.Box(0.0, np.inf, (scenario.state_dim,), np.float32)
        self._action_space = spaces.Discrete(scenario.n_actions)
        self._loop: PhysicalLoop | None = None
        self._held: HeldActions | None = None
        self._batch: TaskBatch | None = None  # the tick begun and shown, until `step` finishes it
        self._left: list[str] = []  # vehicles that left while the next tick began
        self._over = False

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_space

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.close()
        self._seed = self._seed + 1 if seed is None else seed
        sc = self.scenario
        self.world = World(sc, self._seed)
        self.world.on_leave.append(self._left.append)
        self._held = HeldActions(self.world)
        servers = LocalServers(self.world.base_rate, sc.step_s, sc.last_tick, self.world.server_load)
        self._loop = PhysicalLoop(self.world, self._held, servers)
        self.records, self._over = [], False
        self._begin()
        return self._observe(), self._infos()

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        if self._loop is None or self._over:
            raise RuntimeError("no episode to step: call reset() first (after the scenario's end, again)")
        self._held.actions = self._checked(actions)
        before = self.agents
        rewards = dict.fromkeys(before, 0.0)
        if self._batch is not None:
            for r in self._loop.finish(self._batch, self._held.decide(self._batch)):
                rewards[r.vehicle] = -r.latency_s
                self.records.append(r)
        self._over = self.world.t >= self.scenario.duration_s - 1e-9  # Engine.run_until's last tick
        if self._over:
            self._batch, self.agents = None, []
        else:
            self._begin()
        obs, infos = self._observe(), self._infos()
        left = set(self._left)
        # every agent that stepped (those that left included), then the vehicles that joined
        keys = before + [vid for vid in self.agents if vid not in rewards]
        zero = np.zeros(self.scenario.state_dim, dtype=np.float32)
        return (
            {vid: obs.get(vid, zero) for vid in keys},
            {vid: rewards.get(vid, 0.0) for vid in keys},
            {vid: vid in left for vid in keys},
            dict.fromkeys(keys, self._over),
            {vid: infos.get(vid, {"has_task": False}) for vid in keys},
        )

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
        self.world = self._loop = self._held = self._batch = None
        self.agents = []

    # ---- one tick's halves around the caller -------------------------------------------------------------
    def _begin(self) -> None:
        """The next tick up to its decisions: the fleet as it now stands, its tasks drawn."""
        self._left.clear()
        self._batch = self._loop.begin()
        self.agents = list(self.world.fleet.ids)

    def _checked(self, actions: dict) -> dict[str, int]:
        """The actions of this tick's tasks, as ints; ActionError (nothing changed) for any bad one."""
        if unknown := sorted(set(actions) - set(self.agents)):
            raise ActionError(f"actions for {unknown[:3]}: not agents now (the agents: the vehicles present)")
        for vid, a in actions.items():
            if not self._action_space.contains(a):
                n = self._action_space.n
                raise ActionError(f"{vid}: action {a!r} is not in Discrete({n}) (0 local, j = RSU j-1)")
        due = [] if self._batch is None else self._batch.due.vids
        if missing := [vid for vid in due if vid not in actions]:
            raise ActionError(f"{missing[:3]} have a task due this tick and no action")
        return {vid: int(actions[vid]) for vid in due}

    def _observe(self) -> dict[str, np.ndarray]:
        """Eq. 7 of every vehicle present: with its task where it has one (the rows its agent would decide
        from), else with a zero task."""
        w, batch = self.world, self._batch
        fleet, n = w.fleet, len(w.fleet)
        data, demand = np.zeros(n), np.zeros(n)
        xy = w.mobility.positions(fleet.ids) if n else np.zeros((0, 2))
        on_road = ~np.isnan(xy[:, 0])
        uplink = np.zeros((n, self.scenario.n_servers))  # not on the road yet: no link to anyone
        uplink[on_road] = w.uplink(xy[on_road])
        if batch is not None:
            due = batch.due
            data[due.index], demand[due.index], uplink[due.index] = due.data, due.demand, batch.uplink
        states = build_states(
            self.scenario.agent, fleet.rate, fleet.load, data, demand, w.server_load, w.server_rate, uplink
        )
        return dict(zip(fleet.ids, states, strict=True))

    def _infos(self) -> dict[str, dict]:
        due = set() if self._batch is None else set(self._batch.due.vids)
        return {vid: {"has_task": vid in due} for vid in self.agents}
