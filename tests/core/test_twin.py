"""The twin (twinloop.twin): training in the twin from an engine snapshot, the twin world, scenario factors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from twinloop.agent import AgentPool
from twinloop.engine import Engine, Snapshot, VehicleSnapshot
from twinloop.policies import D3QN
from twinloop.scenario import Scenario, TwinScenario, load_scenario, parse_scenario, with_overrides
from twinloop.twin import PREDICTION_STREAM, play, scenario_factors, train_in_twin, twin_world
from twinloop.world import STREAM_TWIN, stream_seed

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def _tiny_snapshot(n: int = 6) -> tuple[Scenario, Snapshot]:
    data = grid_scenario(0.05, small_agent=True).model_dump()
    data["phases"][0]["vehicles"] = n
    data["phases"][1]["vehicles"] = n
    data["phases"][1]["arrival_mean_s"] = 1.5  # plenty of transitions in a few simulated seconds
    sc = parse_scenario(data)
    e = Engine(sc, 21)
    try:
        e.run_until(26.0)  # phase 1 (starts at 25 s)
        return sc, e.snapshot()
    finally:
        e.close()


def test_train_in_twin() -> None:
    sc, snap = _tiny_snapshot()
    assert len(snap.vehicles) == 6
    res = train_in_twin(sc, snap, seed=5, multi=True, t_dt_s=8.0)
    assert set(res.agents) == set(snap.agents)
    assert [s.name for s in res.scenarios] == [t.name for t in sc.twin.multi_scenarios]
    assert res.sim_s == pytest.approx(3 * 8.0)
    assert all(s.tasks > 0 for s in res.scenarios)
    pool = AgentPool(sc.agent, sc.state_dim, sc.n_actions)
    for vid, st in res.agents.items():
        pool.validate_state(st)  # fits a physical agent
        assert st["updates"] > snap.agents[vid]["updates"]
        assert st["adam_step"] > snap.agents[vid]["adam_step"]
        assert not np.array_equal(st["online"], snap.agents[vid]["online"])
    # a pure function of (scenario, snapshot, seed)
    again = train_in_twin(sc, snap, seed=5, multi=True, t_dt_s=8.0)
    for vid in res.agents:
        np.testing.assert_array_equal(again.agents[vid]["online"], res.agents[vid]["online"])
    single = train_in_twin(sc, snap, seed=5, multi=False, t_dt_s=8.0)
    assert [s.name for s in single.scenarios] == ["baseline"]
    # the snapshot itself is untouched
    assert all(snap.agents[vid]["updates"] < res.agents[vid]["updates"] for vid in snap.agents)


def _two_server_snapshot(vehicles: int) -> Snapshot:
    return Snapshot(time_s=600.0, phase=2, server_xy=np.array([[0.0, 0.0], [100.0, 0.0]]),
                    server_rate_hz=np.array([1e9, 2e9]), server_load_cycles=np.zeros(2),
                    vehicles=[VehicleSnapshot(f"veh{i:04d}", i, 0.0, 0.0, 0.0, 0.0, 1e9, 0.0) for i in range(vehicles)],
                    arrival_mean_s=5.0, weights=[1, 1, 1, 1, 1, 1], demand_multiplier=0.8, data_multiplier=1.5,
                    speed_factor=0.7)


def test_twin_world() -> None:
    snap = _two_server_snapshot(3)
    factors = {"speed": 0.9, "demand": 1.1, "data": 1.2}
    ref = twin_world(load_scenario("reference"), snap, 123.0, factors)  # mirrors neither
    assert len(ref.phases) == 1
    ph = ref.phases[0]
    assert (ph.start_s, ph.end_s, ph.vehicles, ph.arrival_mean_s) == (0.0, 123.0, 3, 5.0)
    assert ph.speed_factor == pytest.approx(0.9)
    assert ph.demand_multiplier == pytest.approx(1.1) and ph.data_multiplier == pytest.approx(1.2)
    assert [s.rate_hz for s in ref.servers] == [1e9, 2e9] and ref.n_servers == 2
    assert ref.tasks.first_task_mean_s is None and ref.mobility.count_control_after_s == 0.0
    pap = twin_world(load_scenario("paper"), snap, 123.0, factors)  # mirrors both
    ph = pap.phases[0]
    assert ph.speed_factor == pytest.approx(0.7 * 0.9)
    assert ph.demand_multiplier == pytest.approx(0.8 * 1.1) and ph.data_multiplier == pytest.approx(1.5 * 1.2)


def test_a_biased_twin_world_multiplies_each_parameter_and_an_unbiased_one_is_phis() -> None:
    snap = _two_server_snapshot(4)
    factors = {"speed": 1.0, "demand": 1.0, "data": 1.0}
    paper = load_scenario("paper")  # mirrors the multipliers: the bias multiplies Phi's values
    biased = with_overrides(paper, {"twin.bias.server_rate": 0.5, "twin.bias.arrival_rate": 2.0,
                                    "twin.bias.cycles": 1.5, "twin.bias.data": 0.5, "twin.bias.fleet": 1.5})
    ph, world = twin_world(biased, snap, 100.0, factors).phases[0], twin_world(biased, snap, 100.0, factors)
    assert [s.rate_hz for s in world.servers] == [0.5e9, 1e9]
    assert (ph.arrival_mean_s, ph.vehicles) == (2.5, 6)
    assert ph.demand_multiplier == pytest.approx(0.8 * 1.5) and ph.data_multiplier == pytest.approx(1.5 * 0.5)
    plain = twin_world(paper, snap, 100.0, factors)
    assert [s.rate_hz for s in plain.servers] == [1e9, 2e9] and plain.phases[0].arrival_mean_s == 5.0


def test_a_twin_that_underestimates_the_rsus_trains_in_a_slower_world() -> None:
    sc, snap = _tiny_snapshot()
    slow = with_overrides(sc, {"twin.bias.server_rate": 0.25})
    exact, under = (train_in_twin(s, snap, seed=5, multi=False, t_dt_s=8.0).scenarios[0] for s in (sc, slow))
    assert under.tasks == exact.tasks and under.mean_latency_s > exact.mean_latency_s  # the same tasks, served slower


def test_a_jobs_prediction_plays_the_window_after_its_sync_from_phi_with_the_synced_agents() -> None:
    sc, snap = _tiny_snapshot()
    res = train_in_twin(sc, snap, seed=5, multi=False, t_dt_s=8.0)
    p = res.prediction
    assert p["window_s"] == sc.twin.predict_window_s == 5.0 and p["tasks"] > 0 and p["p99"] >= p["p90"]
    assert train_in_twin(sc, snap, seed=5, multi=False, t_dt_s=8.0).prediction == p  # seeded
    world = twin_world(sc, snap, 5.0, {"speed": 1.0, "demand": 1.0, "data": 1.0})
    carried = {vid: D3QN.sync_content(state, sc.twin.sync_carries) for vid, state in res.agents.items()}
    seed = stream_seed(5, STREAM_TWIN, PREDICTION_STREAM)
    synced, _ = play(world, snap, seed, "d3qn", carried)
    assert p["mean"] == pytest.approx(np.mean([r.latency_s for r in synced]))
    unsynced, _ = play(world, snap, seed, "d3qn")
    assert [r.action for r in unsynced] != [r.action for r in synced]  # the synced agents decide otherwise
    assert not train_in_twin(sc, snap, seed=5, multi=False, t_dt_s=8.0, predicting=False).prediction


def test_scenario_factors() -> None:
    fixed = TwinScenario(name="f", speed=0.95, demand=1.05)
    assert scenario_factors(fixed, np.random.default_rng(0)) == {"speed": 0.95, "demand": 1.05, "data": 1.0}
    ts = TwinScenario(name="p", speed=1.0, demand=2.0, data=0.5, perturb=0.1)
    draws = [scenario_factors(ts, np.random.default_rng(s)) for s in range(200)]
    for d, base in (("speed", 1.0), ("demand", 2.0), ("data", 0.5)):
        vals = np.array([x[d] for x in draws]) / base
        assert vals.min() >= 0.9 and vals.max() <= 1.1
        assert vals.min() < 0.92 and vals.max() > 1.08  # really spread over the range
    assert scenario_factors(ts, np.random.default_rng(3)) == scenario_factors(ts, np.random.default_rng(3))
    assert scenario_factors(ts, np.random.default_rng(3)) != scenario_factors(ts, np.random.default_rng(4))
