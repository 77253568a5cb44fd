"""src/twinloop/world.py: seeded streams, the fleet following each phase, server rates, tasks only on the road."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from twinloop.engine import Engine, stream_seed
from twinloop.mobility import GridWalkMobility
from twinloop.scenario import load_scenario, parse_scenario, with_overrides
from twinloop.world import Outage, ResumeError, World, draw_outages

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def test_stream_seed() -> None:
    a = stream_seed(1, 2, 3)
    assert a == stream_seed(1, 2, 3)
    assert 0 <= a < 2**63
    assert len({stream_seed(1, 2, 3), stream_seed(1, 2, 4), stream_seed(2, 2, 3), stream_seed(1, 3, 3),
                stream_seed(1, 2)}) == 5


def test_vehicle_count_follows_phase_target() -> None:
    sc = grid_scenario(0.02, small_agent=True)  # phases 0-10-30-50-70 s, 45 / 65 / 60 / 55 vehicles
    e = Engine(sc, 1)
    seen = set()
    try:
        while e.t < sc.duration_s - 1e-9:
            e.step()
            if e.t < sc.mobility.count_control_after_s and e.tick > 1:
                continue
            target = sc.phases[sc.phase_index(e.t)].vehicles
            assert e.phase == sc.phase_index(e.t)
            assert len(e.fleet) == target
            assert len(e.agents) == target
            assert e.mobility.on_road() == set(e.fleet.ids)
            seen.add(target)
    finally:
        e.close()
    assert seen == {45, 65, 60, 55}
    # the latest to join leave first: veh0045..veh0064 joined in phase 1, the last five left in phase 2, ...
    assert e.fleet.ids == [f"veh{i:04d}" for i in range(55)]


def test_server_rates_follow_phase() -> None:
    sc = grid_scenario(0.02, small_agent=True)
    e = Engine(sc, 1)
    base = np.array([s.rate_hz for s in sc.servers])
    try:
        np.testing.assert_array_equal(e.server_rate, base)
        e.run_until(31.0)  # phase 2
        expected = base.copy()
        for j, r in sc.phases[2].server_rates_hz.items():
            expected[j] = r
        np.testing.assert_array_equal(e.server_rate, expected)
        e.run_until(51.0)  # phase 3 restores capacity
        np.testing.assert_array_equal(e.server_rate, base)
    finally:
        e.close()


def test_outages_slow_one_rsu_for_their_duration_and_differ_by_seed() -> None:
    data = grid_scenario(0.02, small_agent=True).model_dump()  # phases 0-10-30-50-70 s
    data["outages"] = {"count": 2, "duration_s": 6.0, "rate_factor": 0.1, "earliest_s": 32.0, "latest_s": 68.0}
    data["failures"] = [{"server": 5, "start_s": 12.0, "end_s": 15.0, "rate_factor": 0.1}]  # known: every seed's
    sc = parse_scenario(data)
    assert draw_outages(sc, 1) != draw_outages(sc, 2) and draw_outages(sc, 1) == draw_outages(sc, 1)
    assert all(Outage(5, 12.0, 15.0, 0.1) in draw_outages(sc, seed) for seed in (1, 2))
    e = Engine(sc, 1)
    try:
        outages = e.world.outages
        drawn = [o for o in outages if o.start_s != 12.0]
        assert len(drawn) == 2 and all(o.start_s >= 32.0 and o.end_s <= 68.0 for o in drawn)
        base = np.array([s.rate_hz for s in sc.servers])
        slowed = 0
        while e.t < sc.duration_s - 1e-9:
            e.step()
            expected = base.copy()  # the phase's rates (phase 2 degrades eight RSUs) ...
            for j, rate in sc.phases[e.phase].server_rates_hz.items():
                expected[j] = rate
            for o in outages:  # ... and a tenth of them for an RSU in an outage
                if o.start_s <= e.t < o.end_s:
                    expected[o.server] *= 0.1
                    slowed += 1
            np.testing.assert_array_equal(e.server_rate, expected)
            assert e.phase == sc.phase_index(e.t)  # unannounced: the phases do not change for them
    finally:
        e.close()
    assert slowed == 2 * 12 + 6  # two outages of 6 s, 12 ticks each, and the failure's 3 s
    assert sc.scaled(0.5).outages.latest_s == 34.0  # a time scale shrinks them with everything else
    assert (sc.scaled(0.5).failures[0].start_s, sc.scaled(0.5).failures[0].end_s) == (6.0, 7.5)
    assert draw_outages(grid_scenario(0.02), 1) == []


class HidingMobility(GridWalkMobility):
    """Grid walk where some vehicles are 'not on the road yet' until `release_at`."""

    def __init__(self, *args, hidden: set[str], release_at: float, **kw):
        super().__init__(*args, **kw)
        self.hidden, self.release_at = hidden, release_at

    def _rows(self, vids, values):
        out = super()._rows(vids, values)
        if self.time < self.release_at:
            for k, vid in enumerate(vids):
                if vid in self.hidden:
                    out[k] = np.nan
        return out

    def on_road(self) -> set[str]:
        return super().on_road() - (self.hidden if self.time < self.release_at else set())

    def pending(self) -> set[str]:
        return self.hidden & super().on_road() if self.time < self.release_at else set()


def test_tasks_only_from_vehicles_on_the_road() -> None:
    data = grid_scenario(small_agent=True).model_dump()
    data["phases"] = [{**data["phases"][0], "end_s": 40.0, "vehicles": 10, "arrival_mean_s": 2.0}]
    data["tasks"]["first_task_mean_s"] = 1.0
    sc = parse_scenario(data)
    hidden = {"veh0002", "veh0005"}
    mob = HidingMobility(sc.mobility, sc.step_s, 5, hidden=hidden, release_at=20.0)
    e = Engine(sc, 5, mobility=mob)
    try:
        e.run_until(19.5)  # the last tick before the release at t = 20
        assert e.records and not {r.vehicle for r in e.records} & hidden
        # their tasks stay due meanwhile, and the snapshot leaves them out (position unknown)
        for vid in hidden:
            assert e.fleet.next_task[e.fleet.ids.index(vid)] <= e.t
        assert {v.vid for v in e.snapshot().vehicles} == set(e.fleet.ids) - hidden
        n_before = len(e.records)
        e.step()  # released: their overdue tasks fire now
        fired = {r.vehicle for r in e.records[n_before:]}
        assert hidden <= fired
        e.run_until(40.0)
    finally:
        e.close()
    assert {r.vehicle for r in e.records} & hidden == hidden


def test_sumo_tasks_only_from_vehicles_on_the_road() -> None:
    sc = load_scenario("reference").scaled(0.02)
    e = Engine(sc, 2, policy="random")
    on_road_at: dict[int, set[str]] = {}
    pending_seen = []
    e.before_tasks.append(lambda eng: on_road_at.__setitem__(eng.tick, eng.mobility.on_road()))
    try:
        while e.t < 8.0:
            n = len(e.records)
            e.step()
            pending_seen.append(len(e.mobility.pending()))
            for r in e.records[n:]:
                assert r.vehicle in on_road_at[e.tick]
    finally:
        e.close()
    assert len(e.records) > 0
    assert max(pending_seen) > 0  # SUMO really did hold some vehicles back


def test_a_world_replayed_to_a_capture_continues_as_the_original() -> None:
    """A fresh world of the same scenario and seed, replayed to a captured tick (SUMO included) and given the
    capture's queues (and an estimated twin's window of observations, RSU work included), draws exactly the tasks
    the original draws from there on and observes what it observes."""
    sc = with_overrides(load_scenario("reference").scaled(0.02), {"twin.knowledge": "estimated"})

    def next_draws(w: World) -> list:
        out = []
        for _ in range(20):
            w.advance()
            d = w.draw_tasks()
            out.append((d.vids, d.demand.tolist(), d.xy.tolist(), w.server_load.tolist(), w.observed.totals()))
        return out

    original = World(sc, 4)  # libsumo: one simulation per process, so one world at a time
    try:
        for _ in range(30):
            original.advance()
            original.draw_tasks()
        original.server_load[3] = 7e9  # queues are what decisions filled: only the capture knows them
        for _ in range(5):  # RSU 3 works on it: what the window observed, no replay can see again
            original.advance()
            original.draw_tasks()
        original.fleet.load[0] = 2e9
        state = original.capture()
        assert state.observed and original.observed.totals().busy_s[3] > 0
        expected = next_draws(original)
    finally:
        original.close()
    replayed = World(sc, 4)
    joined: list[str] = []
    replayed.on_join.append(lambda vid, number, snap: joined.append(vid))
    try:
        replayed.replay_to(state)
        assert joined == [] and len(replayed.on_join) == 1  # the replay's vehicles joined no agent side
        assert replayed.capture() == state
        assert next_draws(replayed) == expected
    finally:
        replayed.close()


def test_a_replay_that_does_not_arrive_at_the_capture_is_refused() -> None:
    sc = load_scenario("reference").scaled(0.02)
    w = World(sc, 4)
    for _ in range(10):
        w.advance()
        w.draw_tasks()
    state = w.capture()
    with pytest.raises(ResumeError, match="fresh world"):
        w.replay_to(state)
    w.close()
    other = World(sc, 5)  # another seed: another fleet
    try:
        with pytest.raises(ResumeError, match="differs from its checkpoint"):
            other.replay_to(state)
    finally:
        other.close()
