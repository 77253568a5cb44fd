"""The server side of a tick: each RSU's queue, drained once per tick at the rate in force.

A `ServerQueue` is one RSU. The rsu_server service wraps one per process (rsu/<j>/offload, event, status);
the in-process engine holds all of them in `LocalServers`. Both run exactly this code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinloop import physics
from twinloop.errors import InputError


class ServerInputError(InputError):
    """A request the server refuses as malformed; nothing changed."""


@dataclass(frozen=True)
class Offload:
    """One task sent to a server: it joins the queue in the order it arrives within its tick."""

    vid: str
    task_id: int
    demand_cycles: float


@dataclass
class ServerReply:
    compute_s: dict[int, float]  # task id -> computation time (eq. 4)
    load_cycles: float  # the backlog after this tick's offloads


class ServerQueue:
    """One RSU: a fluid queue at rate f_j; rate changes are scheduled by tick and apply before that tick's drain
    (the world applies a phase's rates before draining, too)."""

    def __init__(self, server: int, rate_hz: float, step_s: float, last_tick: int):
        self.server = server
        self.last_tick = last_tick  # a later tick is malformed (draining up to it would never end)
        self.rate = np.float64(rate_hz)
        self.load = np.float64(0.0)
        self.tick = 0
        self.step_s = step_s
        self.events: dict[int, float] = {}  # tick -> rate from that tick on

    def check_tick(self, tick: int) -> None:
        if tick < self.tick:
            raise ServerInputError(f"tick {tick} is in the past (server is at tick {self.tick})")
        if tick > self.last_tick:
            raise ServerInputError(f"tick {tick} is after the run's last tick {self.last_tick}")

    def state_at(self, tick: int) -> tuple[np.float64, np.float64]:
        """(rate, backlog) this server has at `tick`, without advancing it: a read changes nothing (draining
        later runs the very same steps, so the answer is the state it will have)."""
        self.check_tick(tick)
        rate, load = self.rate, self.load
        for k in range(self.tick + 1, tick + 1):
            rate = np.float64(self.events.get(k, rate))
            load = physics.drain(load, rate, self.step_s)
        return rate, load

    def drain_to(self, tick: int) -> None:
        self.rate, self.load = self.state_at(tick)
        for k in [k for k in self.events if k <= tick]:  # applied
            del self.events[k]
        self.tick = tick

    def restore(self, tick: int, rate_hz: float, load_cycles: float) -> None:
        """Take up the state another copy of this server had at `tick` (a restarted RSU process: the PT's
        exact mirror of its queue), replacing all of its own; rate changes scheduled before are dropped."""
        if not 0 <= tick <= self.last_tick:
            raise ServerInputError(f"restore at tick {tick}: outside the run's ticks 0..{self.last_tick}")
        self.tick, self.rate, self.load = tick, np.float64(rate_hz), np.float64(load_cycles)
        self.events.clear()

    def schedule(self, tick: int, rate_hz: float) -> None:
        if tick <= self.tick:
            raise ServerInputError(f"event for tick {tick} arrived after the server reached tick {self.tick}")
        self.check_tick(tick)
        self.events[tick] = rate_hz

    def offload(self, tick: int, tasks: list[Offload]) -> ServerReply:
        """Accept a tick's tasks in order; each queues behind the ones before it."""
        if len({t.task_id for t in tasks}) != len(tasks):
            raise ServerInputError("offload: a task appears twice")
        self.drain_to(tick)
        compute = {}
        for t in tasks:
            c, self.load = physics.enqueue(self.load, self.rate, t.demand_cycles)
            compute[t.task_id] = float(c)
        return ServerReply(compute, float(self.load))


class LocalServers:
    """Every RSU of a run in this process: the in-process engine's server side."""

    def __init__(self, rates_hz: np.ndarray, step_s: float, last_tick: int, loads: np.ndarray | None = None):
        self.queues = [ServerQueue(j, float(r), step_s, last_tick) for j, r in enumerate(rates_hz)]
        if loads is not None:  # a world started from Phi: the backlogs it had
            for q, load in zip(self.queues, loads, strict=True):
                q.load = np.float64(load)

    def rate_change(self, tick: int, server: int, rate_hz: float) -> None:
        self.queues[server].schedule(tick, rate_hz)

    def offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]:
        return {j: self.queues[j].offload(tick, batch) for j, batch in tasks.items()}

    def faulty(self, tick: int, server: int) -> None:
        raise AssertionError(f"tick {tick}: server {server}'s queue differs from the world's mirror of it: the "
                             "same rule gave two answers")
