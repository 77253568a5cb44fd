"""One tick of the physical side, written once for both engines (numpy only: the PT imports it without torch).

A tick of `step_s` seconds, in this order:

1. the world advances (`World.advance`: SUMO step -> t, the phase at t, vehicles join and leave, every
   backlog drains over the step); server rate changes are told to the server side;
2. `before_tasks` hooks run (twin triggers take their snapshot here, syncs land here, the PT holds here);
3. every vehicle whose next task is due draws it from its own random stream (`World.draw_tasks`);
4. the agent side decides all of them from the same tick-start observations (eq. 7); a local task joins
   its vehicle's CPU queue at once;
5. the server side accepts each server's offloads in vehicle order, so a later vehicle in the same tick
   queues behind an earlier one;
6. latency (eq. 5) = the local computation time, or upload + the server's computation time;
7. the agent side gets the latencies: each agent stores (s, a, -latency, s') and learns.

`step` is the whole tick; it is `begin` (1-3) and `finish` (5-7) around the agent side's decisions (4), so a
caller that decides for the agents itself (the PettingZoo environment, `twinloop.env`) runs this same tick.

The two sides are ports. In-process they are a core `AgentHost` and `LocalServers`; in the services they
are the PT's adapters that carry the same calls to the vehicle hosts and RSUs over Zenoh. The world keeps
an exact mirror of every queue (for observations and Phi), updated with the same rule (`physics.enqueue`),
and it is the authority: every computation time and backlog recorded is the mirror's. A side that reports
another (a local computation time, a server's computation time or backlog) is told so (`faulty`): over the
services such a host is failed and such an RSU restored from the mirror; in-process it cannot happen.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from twinloop import physics
from twinloop.records import TaskRecord
from twinloop.servers import Offload, ServerReply
from twinloop.world import DueTasks, World


@dataclass
class Decisions:
    """The agent side's answer for a TaskBatch, in its order."""

    actions: np.ndarray  # int64 [n]: 0 local, j = server j-1
    local_compute_s: np.ndarray  # float64 [n]: eq. 3 for local tasks, NaN for offloaded ones


@dataclass
class TaskBatch:
    """This tick's tasks and the observations every deciding vehicle shares."""

    tick: int
    t: float
    due: DueTasks
    uplink: np.ndarray  # [n, servers] bits/s
    server_rate: np.ndarray  # [servers] at the tick's start
    server_load: np.ndarray
    temperature: float | None  # every agent acts at this temperature (Exploit, Offline); None: its own


class AgentSide(Protocol):
    def decide(self, batch: TaskBatch) -> Decisions: ...

    def outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray) -> None: ...

    def faulty(self, tick: int, vids: list[str]) -> None:
        """These vehicles' decisions reported a local computation time other than the mirror's."""


class ServerSide(Protocol):
    def rate_change(self, tick: int, server: int, rate_hz: float) -> None: ...

    def offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]: ...

    def faulty(self, tick: int, server: int) -> None:
        """The server's offload reply gave a computation time or a backlog other than the mirror's."""


class MissingReply(RuntimeError):
    """A side did not answer for some of this tick's tasks: they have no result, so the tick cannot finish."""


@dataclass
class TickTiming:
    tick: int
    tasks: int
    decide_ms: float
    offload_ms: float
    outcome_ms: float
    learners: int  # vehicles with at least learning_starts outcomes so far: past it, every task is a gradient step


class PhysicalLoop:
    """Drives a World tick by tick against an agent side and a server side."""

    def __init__(self, world: World, agents: AgentSide, servers: ServerSide, record_timings: bool = False):
        self.world, self.agents, self.servers = world, agents, servers
        self.temperature: float | None = None
        self.before_tasks: list[Callable[[], None]] = []
        self.resyncs = 0  # servers whose reply differed from the mirror (the mirror stands; never expected)
        self.timings: list[TickTiming] | None = [] if record_timings else None
        self.last_timing: TickTiming | None = None  # the last tick's, when it had tasks (monitoring)
        self._outcomes: dict[str, int] = defaultdict(int)  # per vehicle, for TickTiming.learners
        self._learners = 0
        self._rates_told = world.base_rate.copy()  # what the server side was created with
        self._unresolved: DueTasks | None = None  # this tick's tasks until their latencies are known
        self._drawn_at = 0.0  # when `begin` drew them (perf_counter)

    def step(self) -> list[TaskRecord]:
        """One tick; returns its task records in execution order."""
        batch = self.begin()
        if batch is None:
            return []
        return self.finish(batch, self.agents.decide(batch))

    def begin(self) -> TaskBatch | None:
        """The tick's first half: the world advances, rate changes are told, hooks run, due tasks are drawn.
        Returns the tasks to decide, or None when none is due (the tick is then over)."""
        w = self.world
        self.last_timing = None
        w.advance()
        self._tell_rate_changes()
        for hook in self.before_tasks:
            hook()
        due = w.draw_tasks()
        if len(due) == 0:
            return None
        self._unresolved = due
        self._drawn_at = time.perf_counter()  # decide_ms runs from here to `finish`, however decisions come
        return TaskBatch(w.tick, w.t, due, w.uplink(due.xy), w.server_rate.copy(), w.server_load.copy(),
                         self.temperature)

    def finish(self, batch: TaskBatch, decided: Decisions) -> list[TaskRecord]:
        """The tick's second half, for the batch `begin` returned and its decisions: local tasks join their
        vehicles' queues, offloads go to the server side, latencies are computed (the mirror's) and the agent
        side gets them. Returns the tick's task records in execution order."""
        if batch.due is not self._unresolved:
            raise RuntimeError(f"finish: tick {batch.tick}'s batch is not the one begun last, or is finished")
        w, due = self.world, batch.due
        t1 = time.perf_counter()
        actions = decided.actions
        latency = np.empty(len(due))
        offloads: dict[int, list[Offload]] = defaultdict(list)
        fleet = w.fleet
        disagreeing: list[str] = []  # vehicles whose decision's local computation time is not the mirror's
        for i, k in enumerate(due.index):
            a = int(actions[i])
            if a == 0:
                latency[i], fleet.load[k] = physics.enqueue(fleet.load[k], fleet.rate[k], due.demand[i])
                if decided.local_compute_s[i] != latency[i]:
                    disagreeing.append(due.vids[i])
            else:
                offloads[a - 1].append(Offload(due.vids[i], int(due.task_ids[i]), float(due.demand[i])))
        replies = self.servers.offload(w.tick, offloads)
        if missing := sorted(set(offloads) - set(replies)):
            raise MissingReply(f"tick {w.tick}: server(s) {missing} did not answer their offloads")
        wrong: set[int] = set()  # servers whose reply is not the mirror's
        for i in range(len(due)):
            a = int(actions[i])
            if a > 0:
                compute, w.server_load[a - 1] = physics.enqueue(w.server_load[a - 1], w.server_rate[a - 1],
                                                                due.demand[i])
                latency[i] = physics.offload_latency(due.data[i], batch.uplink[i, a - 1], compute)
                if replies[a - 1].compute_s[int(due.task_ids[i])] != compute:
                    wrong.add(a - 1)
        wrong.update(j for j, reply in replies.items() if reply.load_cycles != w.server_load[j])
        for j in sorted(wrong):
            self.resyncs += 1
            self.servers.faulty(w.tick, j)
        if disagreeing:
            self.agents.faulty(w.tick, disagreeing)
        t2 = time.perf_counter()
        self._unresolved = None  # every latency is known: an outcome lost from here on costs learning, not tasks
        self.agents.outcome(batch, actions, latency)
        t3 = time.perf_counter()
        if self.timings is not None:
            self._count_learners(due.vids)
        self.last_timing = TickTiming(w.tick, len(due), 1e3 * (t1 - self._drawn_at), 1e3 * (t2 - t1),
                                      1e3 * (t3 - t2), self._learners)
        if self.timings is not None:
            self.timings.append(self.last_timing)
        return [TaskRecord(w.t, due.vids[i], int(due.task_ids[i]), int(due.template[i]), float(due.demand[i]),
                           float(due.data[i]), int(actions[i]), float(latency[i]), w.phase) for i in range(len(due))]

    def resumed(self) -> None:
        """The world was brought back to a checkpoint and the server side restored at its rates: nothing to tell."""
        self._rates_told = self.world.server_rate.copy()

    def unresolved(self) -> list[TaskRecord]:
        """The tasks of a tick cut short before their latencies were known (action -1, latency NaN): the tasks
        a run that ends there must record as failed."""
        due, w = self._unresolved, self.world
        if due is None:
            return []
        return [TaskRecord(w.t, due.vids[i], int(due.task_ids[i]), int(due.template[i]), float(due.demand[i]),
                           float(due.data[i]), -1, float("nan"), w.phase) for i in range(len(due))]

    def _count_learners(self, vids: list[str]) -> None:
        starts = self.world.sc.agent.learning_starts
        for vid in vids:
            self._outcomes[vid] += 1
            self._learners += self._outcomes[vid] == starts

    def _tell_rate_changes(self) -> None:
        w = self.world
        for j in np.flatnonzero(w.server_rate != self._rates_told):
            self.servers.rate_change(w.tick, int(j), float(w.server_rate[j]))
        self._rates_told = w.server_rate.copy()
