"""src/twinloop/host.py: the agent side of a tick (local queues, decide, outcome), without any transport."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from twinloop import physics
from twinloop.host import AgentHost, HostInputError

torch.set_num_threads(1)


def _decide(host: AgentHost, tick: int, vids: list[str], demand: float = 2e9, temperature: float | None = None):
    n, N = len(vids), host.sc.n_servers
    return host.decide(tick, vids, np.arange(n, dtype=np.int64) + 100 * tick, np.full(n, demand), np.full(n, 1e6),
                       np.full(N, 3e9), np.zeros(N), np.full((n, N), 5e6), temperature)


def test_a_local_task_joins_the_vehicles_queue_behind_its_drained_backlog() -> None:
    sc = grid_scenario()
    host = AgentHost(sc, "random", learning=False)
    host.add("v", 1, 1e9, 3e9, tick=0)
    out = None
    for tick in range(1, 200):  # the Random policy picks local now and then
        out = _decide(host, tick, ["v"])
        if out.actions[0] == 0:
            break
    assert out is not None and out.actions[0] == 0
    load = np.float64(3e9)
    for _ in range(tick):
        load = physics.drain(load, np.float64(1e9), sc.step_s)
    expected, _ = physics.enqueue(load, np.float64(1e9), 2e9)
    assert out.local_compute_s[0] == expected and host.queues["v"].load == load + 2e9


def test_outcomes_store_and_learn_only_decided_tasks() -> None:
    sc = grid_scenario(small_agent=True)
    host = AgentHost(sc, "d3qn", learning=True)
    host.add("v", 1, 1e9, 0.0, tick=0)
    slot = host.policy.slot("v")
    for tick in range(1, sc.agent.learning_starts + 3):
        d = _decide(host, tick, ["v"])
        host.outcome(["v"], [100 * tick], d.actions.tolist(), [1.0])
    assert int(host.policy.buf_size[slot]) == sc.agent.learning_starts + 2
    assert int(host.policy.updates[slot]) == 3  # a step once the buffer reached learning_starts
    host.outcome(["v"], [999_999], [0], [1.0])  # never decided here: ignored
    assert int(host.policy.buf_size[slot]) == sc.agent.learning_starts + 2


def test_bad_requests_change_nothing() -> None:
    sc = grid_scenario()
    host = AgentHost(sc, "d3qn", learning=True)
    host.add("v", 1, 1e9, 0.0, tick=0)
    with pytest.raises(HostInputError, match="already here"):
        host.add("v", 1, 1e9, 0.0, tick=0)
    with pytest.raises(HostInputError, match="not on this host"):
        _decide(host, 1, ["ghost"])
    with pytest.raises(HostInputError, match="at most one task"):
        _decide(host, 1, ["v", "v"])
    with pytest.raises(HostInputError, match="after the run's last tick"):
        _decide(host, sc.last_tick + 1, ["v"])
    d = _decide(host, 1, ["v"])
    with pytest.raises(HostInputError, match="action"):
        host.outcome(["v"], [100], [int(d.actions[0]) + 1], [1.0])
    assert host.queues["v"].tick == 1 and 100 in host.pending


def test_a_departure_carries_the_drained_queue_state_and_stream() -> None:
    sc = grid_scenario()
    host = AgentHost(sc, "d3qn", learning=True, capacity=1)
    host.add("v", 1, 1e9, 2e9, tick=0)
    assert host.full
    gone = host.remove("v", tick=2)
    assert "v" not in host and gone.state is not None and len(gone.stream) == 6
    assert gone.load_cycles == float(physics.drain(physics.drain(np.float64(2e9), 1e9, sc.step_s), 1e9, sc.step_s))
    assert not AgentHost(sc, "random", learning=True).learning  # a Random host never learns


def test_a_decision_whose_outcome_never_came_is_dropped_at_the_next_tick() -> None:
    sc = grid_scenario()
    host = AgentHost(sc, "d3qn", learning=True)
    host.add("v", 1, 1e9, 0.0, tick=0)
    host.add("w", 2, 1e9, 0.0, tick=0)
    first = _decide(host, 1, ["v", "w"])  # tasks 100, 101: their outcomes never come (decided again elsewhere)
    assert set(host.pending) == {100, 101}
    with pytest.raises(HostInputError):
        _decide(host, 2, ["v", "v"])  # a refused decide drops nothing
    assert set(host.pending) == {100, 101}
    second = _decide(host, 2, ["w"])  # task 200
    assert set(host.pending) == {200} and host.pending[200].tick == 2
    late = [int(a) for a in first.actions]
    host.outcome(["v", "w", "w"], [100, 101, 200], [*late, int(second.actions[0])], [1.0, 1.5, 2.0])
    assert host.pending == {}
    assert [int(host.policy.buf_size[host.policy.slot(v)]) for v in ("v", "w")] == [0, 1]  # only task 200 stored


def test_a_repeated_decide_of_a_tick_answers_as_before_and_a_repeated_outcome_learns_once() -> None:
    """The PT asks again when a reply was lost (a router restart): nothing is acted, queued or learned twice,
    so the run goes on exactly as if the reply had arrived."""
    sc = grid_scenario(small_agent=True)
    once, twice = AgentHost(sc, "d3qn", learning=True), AgentHost(sc, "d3qn", learning=True)
    for host in (once, twice):
        host.add("v", 1, 1e9, 0.0, tick=0)
        host.add("w", 2, 1e9, 0.0, tick=0)
    for tick in range(1, sc.agent.learning_starts + 6):
        a = _decide(once, tick, ["v", "w"])
        b = _decide(twice, tick, ["v", "w"])
        again = _decide(twice, tick, ["v", "w"])
        assert np.array_equal(a.actions, b.actions) and np.array_equal(b.actions, again.actions)
        assert np.array_equal(b.local_compute_s, again.local_compute_s, equal_nan=True)
        for host, repeats in ((once, 1), (twice, 2)):
            for _ in range(repeats):
                host.outcome(["v", "w"], [100 * tick, 100 * tick + 1], a.actions.tolist(), [1.0, 2.0])
    for vid in ("v", "w"):
        assert once.queues[vid].load == twice.queues[vid].load
        s1, s2 = once.policy.slot(vid), twice.policy.slot(vid)
        assert once.policy.buf_size[s1] == twice.policy.buf_size[s2] and once.policy.updates[s1] == twice.policy.updates[s2]


def test_a_copy_is_what_a_departure_would_carry_and_the_vehicle_stays() -> None:
    sc = grid_scenario()
    host = AgentHost(sc, "d3qn", learning=True)
    host.add("v", 1, 1e9, 2e9, tick=0)
    copy = host.copy("v", tick=2)
    assert "v" in host and host.queues["v"].tick == 0  # nothing moved: the copy drains a copy of the queue
    gone = host.remove("v", tick=2)
    assert (copy.rate_hz, copy.load_cycles, copy.stream) == (gone.rate_hz, gone.load_cycles, gone.stream)
    assert all(np.array_equal(copy.state[k], gone.state[k]) for k in ("online", "target", "adam_m"))
    with pytest.raises(HostInputError, match="not on this host"):
        host.copy("v", tick=2)
