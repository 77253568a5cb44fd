"""The estimated twin's world (twinloop.estimate): what the physical side records, and the estimates from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import grid_scenario, snapshot_at

from twinloop.estimate import ObservationWindow, ObservedTotals, estimate_world, server_work
from twinloop.scenario import with_overrides
from twinloop.twin import twin_knowledge, twin_world

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


@pytest.fixture(scope="module")
def observed_run():
    """A Random run (it offloads, so RSUs work) with an estimated twin's window, to the middle of phase 1."""
    sc = with_overrides(grid_scenario(0.1, small_agent=True), {"twin.knowledge": "estimated",
                                                               "twin.estimate_window_s": 40.0})
    return sc, snapshot_at(sc, 3, sc.phases[1].start_s + 45.0, policy="random", learning=False)


def test_the_window_holds_the_last_window_s_of_ticks_only(observed_run) -> None:
    sc, snap = observed_run
    seen = snap.observed
    assert seen.seconds == pytest.approx(40.0) and seen.tasks == sum(seen.template_counts) > 50
    assert seen.vehicle_seconds == pytest.approx(sc.phases[1].vehicles * 40.0, rel=0.15)  # phase 1's fleet


def test_estimates_recover_phase_ones_world_from_its_observations_alone(observed_run) -> None:
    sc, snap = observed_run
    est = estimate_world(sc, snap.observed)
    phase = sc.phases[1]
    assert est.arrival_mean_s == pytest.approx(phase.arrival_mean_s, rel=0.25)  # a Poisson count over 40 s
    assert sum(est.weights) == pytest.approx(1.0)
    assert est.demand_multiplier == pytest.approx(phase.demand_multiplier, rel=0.15)
    busy = [j for j in range(sc.n_servers) if f"server_rate_hz[{j}]" not in est.priors]
    assert len(busy) >= 4  # the RSUs Random offloaded to: their rates exactly (one rate all window)
    np.testing.assert_allclose(np.array(est.server_rate_hz)[busy], snap.server_rate_hz[busy], rtol=1e-9)
    idle = [j for j in range(sc.n_servers) if j not in busy]
    assert [est.server_rate_hz[j] for j in idle] == [sc.servers[j].rate_hz for j in idle]  # their prior
    errors = est.errors({"arrival_mean_s": phase.arrival_mean_s, "demand_multiplier": phase.demand_multiplier,
                         "data_multiplier": phase.data_multiplier, "server_rate_hz": snap.server_rate_hz})
    assert abs(errors["arrival_mean_s"]["relative_error"]) < 0.25
    assert errors["arrival_mean_s"]["truth"] == phase.arrival_mean_s


def test_the_twin_world_of_an_estimated_twin_is_built_from_the_estimates_not_phi(observed_run) -> None:
    sc, snap = observed_run
    known = twin_knowledge(sc, snap)
    world = twin_world(sc, snap, 50.0, {"speed": 1.0, "demand": 1.0, "data": 1.0})
    assert world.phases[0].arrival_mean_s == known.arrival_mean_s != snap.arrival_mean_s
    assert [s.rate_hz for s in world.servers] == known.server_rate_hz
    assert world.phases[0].speed_factor == 1.0 and world.twin.knowledge == "oracle"  # it records nothing itself
    oracle = with_overrides(sc, {"twin.knowledge": "oracle"})
    assert twin_world(oracle, snap, 50.0, {"speed": 1.0, "demand": 1.0, "data": 1.0}).phases[0].arrival_mean_s == \
        snap.arrival_mean_s


def test_an_empty_window_falls_back_to_the_stated_priors() -> None:
    sc = grid_scenario(0.1)
    empty = ObservationWindow(with_overrides(sc, {"twin.knowledge": "estimated"})).totals()
    est = estimate_world(sc, empty)
    assert (est.arrival_mean_s, est.weights, est.demand_multiplier) == (
        sc.phases[0].arrival_mean_s, list(sc.phases[0].weights), 1.0)
    assert est.server_rate_hz == [s.rate_hz for s in sc.servers]
    assert est.priors[:4] == ["arrival_mean_s", "weights", "demand_multiplier", "data_multiplier"]
    assert len(est.priors) == 4 + sc.n_servers


def test_server_work_is_the_drain_and_the_time_busy() -> None:
    before, rate = np.array([0.0, 5e8, 2e9]), np.array([1e9, 1e9, 1e9])
    after = np.maximum(0.0, before - rate * 1.0)
    completed, busy = server_work(before, after, rate, 1.0)
    np.testing.assert_allclose(completed, [0.0, 5e8, 1e9])
    np.testing.assert_allclose(busy, [0.0, 0.5, 1.0])
    seen = ObservedTotals(1.0, 1.0, 0, 0.0, 0.0, 0.0, 0.0, [0], completed.tolist(), busy.tolist())
    sc = grid_scenario(0.1)
    rates = estimate_world(sc, seen).server_rate_hz
    assert rates[1:3] == [1e9, 1e9] and rates[0] == sc.servers[0].rate_hz and not math.isnan(rates[0])
