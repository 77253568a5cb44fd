"""src/twinloop/servers.py: one RSU's queue (drain, events, offloads, tick bounds) and the in-process server side."""

from __future__ import annotations

import numpy as np
import pytest

from twinloop import physics
from twinloop.servers import LocalServers, Offload, ServerInputError, ServerQueue


def accept(rsu: ServerQueue, demand: float) -> float:
    """One task offloaded at the server's current tick; its computation time."""
    task = len(accept.ids)
    accept.ids.append(task)
    return rsu.offload(rsu.tick, [Offload("veh0000", task, demand)]).compute_s[task]


accept.ids = []


def test_rsu_drain_per_tick_equals_the_engine_rule() -> None:
    step = 0.5
    rsu = ServerQueue(2, 2.0e9, step, last_tick=10_000)
    load, rate = np.float64(0.0), np.float64(2.0e9)
    rng = np.random.default_rng(3)
    tick = 0
    for _ in range(200):
        nxt = tick + int(rng.integers(0, 4))  # gaps of several ticks, and repeated ticks
        rsu.drain_to(nxt)
        for _k in range(tick, nxt):  # the in-process engine: one drain per tick
            load = physics.drain(load, rate, step)
        tick = nxt
        assert rsu.tick == tick
        assert rsu.load == load  # exact: the same operations in the same order
        for d in rng.uniform(1e8, 3e9, size=int(rng.integers(0, 3))):
            assert accept(rsu, d) == float(physics.computation_delay(load, d, rate))
            load = load + d
    assert rsu.load > 0


def test_rsu_event_applies_from_its_tick_before_that_ticks_drain() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    accept(rsu, 1.0e10)
    rsu.schedule(5, 1.0e9)
    rsu.drain_to(4)
    assert rsu.rate == 2.0e9  # not yet
    assert rsu.load == 1.0e10 - 4 * 1.0e9
    rsu.drain_to(5)
    assert rsu.rate == 1.0e9
    assert rsu.load == 1.0e10 - 4 * 1.0e9 - 0.5e9  # tick 5's drain already ran at the new rate
    assert rsu.events == {}
    # several events skipped over in one drain apply in tick order
    rsu.schedule(7, 4.0e9)
    rsu.schedule(9, 0.5e9)
    load = rsu.load
    rsu.drain_to(10)
    for rate in (1.0e9, 4.0e9, 4.0e9, 0.5e9, 0.5e9):  # ticks 6..10
        load = physics.drain(load, np.float64(rate), 0.5)
    assert rsu.load == load and rsu.rate == 0.5e9


def test_a_servers_state_at_a_later_tick_is_the_state_draining_there_gives_and_changes_nothing() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    accept(rsu, 1.0e10)
    rsu.schedule(3, 1.0e9)
    rsu.schedule(8, 3.0e9)
    before = (rsu.tick, rsu.rate, rsu.load, dict(rsu.events))
    seen = {t: rsu.state_at(t) for t in (0, 2, 3, 7, 9, 100)}
    assert (rsu.tick, rsu.rate, rsu.load, rsu.events) == before  # a read writes nothing
    for t, (rate, load) in seen.items():  # bit for bit what draining gives: the same steps in the same order
        twin = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
        accept(twin, 1.0e10)
        twin.schedule(3, 1.0e9)
        twin.schedule(8, 3.0e9)
        twin.drain_to(t)
        assert (twin.rate, twin.load) == (rate, load), t
    with pytest.raises(ServerInputError, match="after the run's last tick"):
        rsu.state_at(101)


def test_rsu_event_for_a_past_tick_raises() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    rsu.drain_to(5)
    with pytest.raises(ValueError, match="after the server reached tick 5"):
        rsu.schedule(5, 1e9)
    with pytest.raises(ValueError, match="after the server reached tick 5"):
        rsu.schedule(2, 1e9)
    with pytest.raises(ValueError, match="in the past"):
        rsu.drain_to(4)
    assert rsu.rate == 2.0e9 and rsu.events == {}


def test_rsu_rejects_ticks_after_the_run_and_stays_as_it_was() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    accept(rsu, 1.0e10)
    rsu.drain_to(3)
    load = rsu.load
    for bad in (101, 2**63 - 1):  # a huge tick would drain tick by tick on the callback thread for ever
        with pytest.raises(ServerInputError, match="after the run's last tick 100"):
            rsu.drain_to(bad)
        with pytest.raises(ServerInputError, match="after the run's last tick 100"):
            rsu.schedule(bad, 1e9)
    assert rsu.tick == 3 and rsu.load == load and rsu.events == {}
    rsu.drain_to(100)  # the last tick itself is fine
    assert rsu.tick == 100


def test_rsu_accept_returns_queue_plus_task_over_rate() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    assert accept(rsu, 1.0e9) == pytest.approx(0.5, rel=1e-15)  # (0 + 1e9) / 2e9
    assert rsu.load == 1.0e9
    assert accept(rsu, 3.0e9) == pytest.approx((1.0e9 + 3.0e9) / 2.0e9, rel=1e-15)
    assert rsu.load == 4.0e9


def test_offloads_queue_in_order_and_a_repeated_task_changes_nothing() -> None:
    rsu = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    reply = rsu.offload(2, [Offload("a", 1, 1.0e9), Offload("b", 2, 1.0e9)])
    assert reply.compute_s == {1: 0.5, 2: 1.0} and reply.load_cycles == 2.0e9
    with pytest.raises(ServerInputError, match="appears twice"):
        rsu.offload(3, [Offload("a", 3, 1.0e9), Offload("b", 3, 1.0e9)])
    assert rsu.tick == 2 and rsu.load == 2.0e9


def test_local_servers_start_from_phi_and_hear_rate_changes() -> None:
    servers = LocalServers(np.array([1.0e9, 2.0e9]), 0.5, 100, loads=np.array([0.0, 4.0e9]))
    servers.rate_change(1, 1, 4.0e9)
    replies = servers.offload(1, {1: [Offload("a", 0, 2.0e9)]})
    assert set(replies) == {1}
    assert replies[1].compute_s[0] == (4.0e9 - 0.5 * 4.0e9 + 2.0e9) / 4.0e9  # drained at the new rate first


def test_a_restored_queue_continues_exactly_as_the_copy_it_replaces() -> None:
    """A restarted RSU given the mirror's (tick, rate, load) answers every later offload bit for bit as the
    queue that died would have; a pending rate change of the old copy is not carried over."""
    alive = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    alive.offload(3, [Offload("a", 1, 3.3e9), Offload("b", 2, 1.7e9)])
    alive.schedule(9, 1.0e9)
    fresh = ServerQueue(0, 2.0e9, 0.5, last_tick=100)
    fresh.restore(alive.tick, float(alive.rate), float(alive.load))
    assert fresh.events == {}
    fresh.schedule(9, 1.0e9)  # the PT tells a restored RSU its rate changes again
    for tick in (4, 9, 12):
        batch = [Offload("c", 10 * tick, 2.1e9)]
        assert fresh.offload(tick, batch) == alive.offload(tick, batch)
    with pytest.raises(ServerInputError, match="outside the run's ticks"):
        fresh.restore(101, 1.0e9, 0.0)
    assert fresh.tick == 12 and fresh.load == alive.load
