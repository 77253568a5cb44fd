"""src/twinloop/tick.py: the one tick, with its sides swapped for others that must give the same results."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from twinloop.engine import Engine, LocalAgents
from twinloop.host import AgentHost
from twinloop.servers import LocalServers, Offload, ServerReply
from twinloop.tick import Decisions, MissingReply, PhysicalLoop, TaskBatch
from twinloop.world import STREAM_AGENT, DueTasks, World, stream_seed

torch.set_num_threads(1)


class SplitAgents:
    """The agent side as two hosts: even-numbered vehicles on one, odd on the other (as over the services)."""

    def __init__(self, world: World, sc) -> None:
        self.hosts = [AgentHost(sc, "d3qn", True), AgentHost(sc, "d3qn", True)]
        self.world = world
        world.on_join.append(self.join)
        world.on_leave.append(lambda vid: self.host_of(vid).remove(vid, world.tick))

    def host_of(self, vid: str) -> AgentHost:
        return self.hosts[int(vid[-4:]) % 2]

    def join(self, vid: str, number: int, state) -> None:
        f = self.world.fleet
        k = f.ids.index(vid)
        self.host_of(vid).add(vid, stream_seed(self.world.seed, STREAM_AGENT, number), float(f.rate[k]),
                              float(f.load[k]), self.world.tick)

    def _parts(self, batch: TaskBatch):
        for h, host in enumerate(self.hosts):
            idx = [i for i, v in enumerate(batch.due.vids) if self.hosts.index(self.host_of(v)) == h]
            yield host, np.array(idx, dtype=np.int64)

    def decide(self, batch: TaskBatch) -> Decisions:
        d, n = batch.due, len(batch.due)
        actions, local = np.zeros(n, dtype=np.int64), np.full(n, np.nan)
        for host, idx in self._parts(batch):
            if len(idx):
                out = host.decide(batch.tick, [d.vids[i] for i in idx], d.task_ids[idx], d.demand[idx], d.data[idx],
                                  batch.server_rate, batch.server_load, batch.uplink[idx], batch.temperature)
                actions[idx], local[idx] = out.actions, out.local_compute_s
        return Decisions(actions, local)

    def faulty(self, tick: int, vids: list[str]) -> None:
        raise AssertionError(f"tick {tick}: {vids}")

    def outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray) -> None:
        for host, idx in self._parts(batch):
            host.outcome([batch.due.vids[i] for i in idx], batch.due.task_ids[idx].tolist(), actions[idx].tolist(),
                         latency_s[idx].tolist())


def key(records) -> list[tuple]:
    return [(r.task_id, r.vehicle, r.action, r.latency_s) for r in records]


def test_two_hosts_give_the_results_of_one() -> None:
    sc = grid_scenario()
    e = Engine(sc, 3)
    e.run_until(60.0)
    e.close()
    world = World(sc, 3)
    agents = SplitAgents(world, sc)
    loop = PhysicalLoop(world, agents, LocalServers(world.base_rate, sc.step_s, sc.last_tick))
    records = []
    while world.t < 60.0 - 1e-9:
        records += loop.step()
    world.close()
    assert len(records) > 100 and key(records) == key(e.records)
    assert all(len(h) > 0 for h in agents.hosts) and loop.resyncs == 0


class LyingServers(LocalServers):
    """Server 3 reports one cycle more backlog than it has, server 5 each task's computation time doubled; each
    is told it is faulty (the PT restores such an RSU from the mirror)."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.faults: list[tuple[int, int]] = []

    def offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]:
        out = super().offload(tick, tasks)
        for j, r in out.items():
            if j == 3:
                out[j] = ServerReply(r.compute_s, r.load_cycles + 1.0)
            elif j == 5:
                out[j] = ServerReply({task: 2 * c for task, c in r.compute_s.items()}, r.load_cycles)
        return out

    def faulty(self, tick: int, server: int) -> None:
        self.faults.append((tick, server))


class LyingAgents(LocalAgents):
    """Reports every even-numbered vehicle's local computation time 1 ms longer than it is."""

    def __init__(self, host) -> None:
        super().__init__(host)
        self.faults: list[tuple[int, list[str]]] = []

    def decide(self, batch: TaskBatch) -> Decisions:
        out = super().decide(batch)
        even = np.array([int(v[-4:]) % 2 == 0 for v in batch.due.vids])
        return Decisions(out.actions, np.where(even & (out.actions == 0), out.local_compute_s + 1e-3,
                                               out.local_compute_s))

    def faulty(self, tick: int, vids: list[str]) -> None:
        self.faults.append((tick, vids))


class SilentServers(LocalServers):
    def offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]:
        return {}


def _loop(servers_cls, agents_cls=LocalAgents) -> tuple[PhysicalLoop, World]:
    sc = grid_scenario()
    e = Engine(sc, 3)  # its host and world, with other sides
    servers = servers_cls(e.world.base_rate, sc.step_s, sc.last_tick)
    return PhysicalLoop(e.world, agents_cls(e.host), servers), e.world


def test_the_mirror_is_the_authority_and_sides_that_report_otherwise_are_told_they_are_faulty() -> None:
    """Recorded latencies are the mirror's whatever the sides report: an honest run's, bit for bit."""
    sc = grid_scenario()
    honest = Engine(sc, 3)
    honest.run_until(30.0)
    honest.close()
    loop, world = _loop(LyingServers, LyingAgents)
    records = []
    while world.t < 30.0 - 1e-9:
        records += loop.step()
    world.close()
    assert len(records) > 50 and key(records) == key(honest.records)
    local_even = [r for r in records if r.action == 0 and int(r.vehicle[-4:]) % 2 == 0]
    told = [vid for _, vids in loop.agents.faults for vid in vids]
    assert local_even and sorted(told) == sorted(r.vehicle for r in local_even)
    faulty = {j for _, j in loop.servers.faults}
    assert faulty == {a - 1 for a in (3 + 1, 5 + 1) if any(r.action == a for r in records)} and faulty
    assert loop.resyncs == len(loop.servers.faults)


def test_the_in_process_sides_never_disagree_and_would_say_so() -> None:
    loop, world = _loop(LocalServers)
    world.close()
    with pytest.raises(AssertionError, match="same rule gave two answers"):
        loop.servers.faulty(1, 0)
    with pytest.raises(AssertionError, match="same rule gave two answers"):
        loop.agents.faulty(1, ["veh0001"])


def test_offloads_without_a_reply_stop_the_tick_and_leave_its_tasks_unresolved() -> None:
    loop, world = _loop(SilentServers)
    assert loop.unresolved() == []
    resolved = 0
    with pytest.raises(MissingReply, match="did not answer"):
        while world.t < 30.0:
            resolved += len(loop.step())
    cut = loop.unresolved()
    world.close()
    # the cut tick's tasks, exactly: the ones after every task resolved so far, drawn at this tick
    assert cut and [r.task_id for r in cut] == list(range(resolved, world.task_counter))
    assert {r.sim_time for r in cut} == {world.t} and {r.action for r in cut} == {-1}
    assert all(np.isnan(r.latency_s) for r in cut)


def test_a_rate_change_reaches_the_server_side_before_that_ticks_drain() -> None:
    told = []

    class Recording(LocalServers):
        def rate_change(self, tick: int, server: int, rate_hz: float) -> None:
            told.append((tick, server, rate_hz))
            super().rate_change(tick, server, rate_hz)

    sc = grid_scenario()
    e = Engine(sc, 3)
    loop = PhysicalLoop(e.world, LocalAgents(e.host), Recording(e.world.base_rate, sc.step_s, sc.last_tick))
    e.world.server_rate[0] *= 0.5  # as a phase change does in World.advance
    loop.step()
    loop.step()
    e.close()
    assert told == [(1, 0, float(e.world.base_rate[0] * 0.5))]  # once, for the tick it applies from


def test_timings_are_recorded_per_tick_with_tasks() -> None:
    sc = grid_scenario(small_agent=True)  # learning_starts 4: some vehicles pass it within 200 s
    e = Engine(sc, 3)
    loop = PhysicalLoop(e.world, LocalAgents(e.host), LocalServers(e.world.base_rate, sc.step_s, sc.last_tick),
                        record_timings=True)
    outcomes: dict[str, int] = {}
    learners = []  # vehicles past learning_starts after each tick with tasks, counted from the records
    for _ in range(400):
        if records := loop.step():
            for r in records:
                outcomes[r.vehicle] = outcomes.get(r.vehicle, 0) + 1
            learners.append(sum(n >= sc.agent.learning_starts for n in outcomes.values()))
    e.close()
    assert len(loop.timings) == len(learners) > 0 and all(t.decide_ms >= 0 and t.tasks > 0 for t in loop.timings)
    assert [t.learners for t in loop.timings] == learners and learners[-1] > 0


def test_an_empty_tick_asks_nobody() -> None:
    class Nobody:
        def decide(self, batch):
            raise AssertionError("asked")

    sc = grid_scenario()
    world = World(sc, 3)
    loop = PhysicalLoop(world, Nobody(), SilentServers(world.base_rate, sc.step_s, sc.last_tick))
    assert loop.step() == [] and isinstance(world.draw_tasks(), DueTasks)
    world.close()


def test_the_halves_of_a_tick_finish_only_the_batch_begun_last_and_once() -> None:
    sc = grid_scenario()
    e = Engine(sc, 3)
    loop = e.loop
    while (batch := loop.begin()) is None:
        pass
    records = loop.finish(batch, loop.agents.decide(batch))
    with pytest.raises(RuntimeError, match="not the one begun last, or is finished"):
        loop.finish(batch, loop.agents.decide(batch))
    e.close()
    assert [r.task_id for r in records] == batch.due.task_ids.tolist() and loop.unresolved() == []
