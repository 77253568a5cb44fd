"""The agent side of a tick: vehicles, their local CPU queues and their policies, in one process.

An `AgentHost` is what decides and learns for the vehicles it holds. The in-process engine holds every
vehicle in one; the vehicle_agent service wraps one per process and carries its calls over Zenoh
(host/<h>/decide, outcome, assign, release). Both run exactly this code, so where a vehicle runs never
changes a result.

Per task: the vehicle observes (eq. 7), acts, and a local task joins its own CPU queue at once (eq. 3);
the latency comes back in `outcome`, which stores (s, a, -latency, s') and takes one batched learning
step for the agents that got a transition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from twinloop import physics
from twinloop.curves import LearningCurve, LearningStep
from twinloop.errors import InputError
from twinloop.observation import next_observations, observe
from twinloop.policies import AgentState, Policy, load_policy
from twinloop.scenario import Scenario
from twinloop.tick import Decisions
from twinloop.world import Stream


class HostInputError(InputError):
    """A request the host refuses as malformed; nothing changed."""


class PolicyActionError(RuntimeError):
    """The policy answered something other than one valid action per task: a bug in the policy, not the input."""


@dataclass
class LocalQueue:
    """A vehicle's own CPU: its rate and backlog, drained once per tick up to `tick` (as the world does)."""

    rate: np.float64
    load: np.float64
    tick: int

    def drain_to(self, tick: int, step_s: float) -> None:
        for _ in range(self.tick, tick):
            self.load = physics.drain(self.load, self.rate, step_s)
        self.tick = max(self.tick, tick)


@dataclass
class Departure:
    """What a vehicle takes with it when it leaves a host: its queue, agent state and random stream."""

    rate_hz: float
    load_cycles: float
    state: AgentState | None
    stream: Stream


class Pending(NamedTuple):
    """A decided task waiting for its outcome: the transition it will store, and the tick it belongs to."""

    tick: int
    slot: int
    state: np.ndarray
    action: int
    next_state: np.ndarray


class AgentHost:
    """Vehicles with their agents; `decide` and `outcome` are the two halves of the agent side of a tick."""

    def __init__(self, sc: Scenario, policy: str, learning: bool, capacity: int = 0, in_twin: bool = False):
        self.sc = sc
        self.policy_name, self.policy_class = policy, load_policy(policy)
        # room for every vehicle it may hold: the host's capacity, or the scenario's largest fleet
        self.policy: Policy = self.policy_class.build(sc, capacity or sc.peak_vehicles, in_twin)
        self.learning = learning and self.policy.learns
        self.capacity = capacity  # most vehicles held (0: no limit)
        self.queues: dict[str, LocalQueue] = {}
        self.pending: dict[int, Pending] = {}  # task -> its decision, until its outcome (within its tick)
        self.decided_tick = -1  # the tick of the last decide, and its answers by task: a repeat of it gets these
        self.decided: dict[int, tuple[int, float]] = {}
        self.curve = LearningCurve()  # what its learning steps report, over simulated time (this run's)

    def __contains__(self, vid: str) -> bool:
        return vid in self.queues

    def __len__(self) -> int:
        return len(self.queues)

    @property
    def full(self) -> bool:
        return bool(self.capacity) and len(self.queues) >= self.capacity

    def check_tick(self, what: str, tick: int) -> None:
        """A tick after the run's end is malformed (draining up to it would never end)."""
        if tick > self.sc.last_tick:
            raise HostInputError(f"{what}: tick {tick} is after the run's last tick {self.sc.last_tick}")

    # ---- vehicles arrive and leave ---------------------------------------------------------------
    def add(self, vid: str, seed: int, rate_hz: float, load_cycles: float, tick: int,
            state: AgentState | None = None, stream: Stream | None = None) -> None:
        """Take a vehicle: a fresh agent from `seed`, or `state`; its draws start from `seed` or continue
        from `stream`. Nothing changes when the state or the stream is bad (AgentStateError)."""
        self.check_tick("add", tick)
        if vid in self.queues:
            raise HostInputError(f"{vid} is already here")
        self.policy.add(vid, seed, state, stream)
        self.queues[vid] = LocalQueue(np.float64(rate_hz), np.float64(load_cycles), tick)

    def remove(self, vid: str, tick: int) -> Departure:
        self.check_tick("remove", tick)
        if vid not in self.queues:
            raise HostInputError(f"{vid} is not on this host")
        q = self.queues.pop(vid)
        q.drain_to(tick, self.sc.step_s)
        stream = self.policy.export_stream(vid)  # the next host continues its draws where they stand
        state = self.policy.remove(vid)
        return Departure(float(q.rate), float(q.load), state, stream)

    def copy(self, vid: str, tick: int) -> Departure:
        """What `remove` would hand back at `tick`, with the vehicle staying (a checkpoint of it)."""
        self.check_tick("copy", tick)
        if vid not in self.queues:
            raise HostInputError(f"{vid} is not on this host")
        q = self.queues[vid]
        drained = LocalQueue(q.rate, q.load, q.tick)
        drained.drain_to(tick, self.sc.step_s)
        return Departure(float(q.rate), float(drained.load), self.policy.export_state(vid),
                         self.policy.export_stream(vid))

    def drop_all(self) -> list[str]:
        """Forget every vehicle (their run is over: a new PT started another); returns who was dropped."""
        dropped = sorted(self.queues)
        for vid in dropped:
            self.policy.remove(vid)
        self.queues.clear()
        self.pending.clear()
        self.decided_tick, self.decided = -1, {}
        self.curve = LearningCurve()
        return dropped

    # ---- the tick ----------------------------------------------------------------------------------
    def decide(self, tick: int, vids: list[str], task_ids: np.ndarray, demand: np.ndarray, data: np.ndarray,
               server_rate: np.ndarray, server_load: np.ndarray, uplink: np.ndarray,
               temperature: float | None) -> Decisions:
        """Each vehicle's action for its task of this tick (observations at the tick's start). Asked again for
        tasks it decided at this tick (the reply was lost, say a router restart), it answers what it decided,
        acting and queueing nothing twice."""
        n, n_servers = len(vids), self.sc.n_servers
        self.check_tick("decide", tick)
        if tick == self.decided_tick and (ids := [int(t) for t in task_ids]) and set(ids) <= self.decided.keys():
            answers = [self.decided[t] for t in ids]
            return Decisions(np.array([a for a, _ in answers], dtype=np.int64), np.array([c for _, c in answers]))
        if len(server_rate) != n_servers or len(server_load) != n_servers or uplink.shape != (n, n_servers):
            raise HostInputError(f"decide: expected {n_servers} server rates, loads and uplink rates per task")
        if len(set(vids)) != n:
            raise HostInputError("decide: a vehicle has at most one task per tick")
        if missing := [v for v in vids if v not in self.queues]:
            raise HostInputError(f"decide: vehicle {missing[0]} is not on this host")
        queues = [self.queues[v] for v in vids]
        # an outcome comes within its own tick: a decision still pending from an earlier one never gets its outcome
        # (the vehicle moved, or its tick was decided again elsewhere after a host failed): drop it, do not hoard it
        self.pending = {task: p for task, p in self.pending.items() if p.tick >= tick}
        for q in queues:
            q.drain_to(tick, self.sc.step_s)
        obs = observe(self.sc.agent, np.array([q.rate for q in queues]), np.array([q.load for q in queues]), data,
                      demand, server_load, server_rate, uplink, None if temperature is None else np.full(n, temperature))
        slots = np.array([self.policy.slot(v) for v in vids], dtype=np.int64)
        actions = self.checked_actions(self.policy.act(slots, obs), n)
        states = obs.states
        next_states = next_observations(self.sc.agent, states, actions, demand)
        local = np.full(n, np.nan)
        for i, q in enumerate(queues):
            a = int(actions[i])
            if a == 0:  # runs on the vehicle's own CPU, behind its backlog
                local[i], q.load = physics.enqueue(q.load, q.rate, demand[i])
            if self.learning:
                self.pending[int(task_ids[i])] = Pending(tick, int(slots[i]), states[i], a, next_states[i])
        if tick != self.decided_tick:
            self.decided_tick, self.decided = tick, {}
        self.decided.update({int(task): (int(a), float(c)) for task, a, c in zip(task_ids, actions, local, strict=True)})
        return Decisions(actions, local)

    def checked_actions(self, actions: np.ndarray, n: int) -> np.ndarray:
        """The policy's answer as int64 actions, or PolicyActionError (before anything is queued)."""
        actions, top = np.asarray(actions), self.sc.n_actions - 1
        if actions.shape != (n,) or actions.dtype.kind not in "iu" or (n and not 0 <= actions.min() <= actions.max() <= top):
            raise PolicyActionError(f"policy {self.policy_class.__name__} answered {actions!r} for {n} tasks: "
                                    f"one integer action in 0..{top} each")
        return actions.astype(np.int64, copy=False)

    def check_outcomes(self, task_ids: list[int], actions: list[int]) -> None:
        """Before anything is stored: a task at most once, each with the action it was decided with."""
        if len(set(task_ids)) != len(task_ids):
            raise HostInputError("outcome: a task appears twice")
        for task, a in zip(task_ids, actions, strict=True):
            entry = self.pending.get(task)
            if entry is not None and entry.action != a:
                raise HostInputError(f"outcome for task {task}: action {a} != decided {entry.action}")

    def outcome(self, vids: list[str], task_ids: list[int], actions: list[int], latency_s: list[float]) -> LearningStep:
        """Rewards (-latency) for decided tasks: store each transition, then one batched learning step, whose
        statistics join the training curve; returns them (none: no learning step)."""
        self.check_outcomes(task_ids, actions)
        slots, rewards, tick = [], [], None
        for vid, task, lat in zip(vids, task_ids, latency_s, strict=True):
            entry = self.pending.pop(task, None)
            if entry is None or vid not in self.queues:
                continue  # not learning, or the vehicle moved away since it decided: nothing to learn from
            self.policy.store(entry.slot, entry.state, entry.action, -lat, entry.next_state)
            slots.append(entry.slot)
            rewards.append(-lat)
            tick = entry.tick
        if not (self.learning and slots):
            return LearningStep()
        step = LearningStep.of(self.policy.learn(np.array(slots, dtype=np.int64)), np.array(rewards))
        self.curve.add(tick * self.sc.step_s, step)
        return step
