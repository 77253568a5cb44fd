"""What-if queries (twinloop.whatif): the twin's answer to a change at Phi, bounded, refusing what cannot be."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import grid_scenario, snapshot_at
from pydantic import ValidationError

from twinloop.whatif import MAX_HORIZON_S, WhatIf, WhatIfError, reality_check, what_if

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


@pytest.fixture(scope="module")
def phi():
    """Learning agents in phase 1 (they offload: RSUs have work), and Phi there."""
    sc = grid_scenario(0.1, small_agent=True)
    return sc, snapshot_at(sc, 3, sc.phases[1].start_s + 20.0)


def test_rsus_out_of_service_raise_the_predicted_latency_and_phi_is_left_as_it_was(phi) -> None:
    sc, snap = phi
    before = {vid: state["online"].copy() for vid, state in snap.agents.items()}
    loads = snap.server_load_cycles.copy()
    same = what_if(sc, snap, WhatIf(horizon_s=30.0), seed=3)
    busiest = [int(j) for j in np.argsort(np.array(same.current.rsu_load_cycles).sum(axis=0))[-4:]]
    out = what_if(sc, snap, WhatIf(rsus_out=busiest, horizon_s=30.0), seed=3)
    assert same.current.tasks > 50 and out.current.tasks > 0
    assert out.current.mean > same.current.mean and out.current.p99 >= same.current.p99
    assert out.at_s == snap.time_s and out.retrained is None
    # each RSU's backlog every 10 s over the horizon; an RSU out of service completes nothing it was given
    assert len(out.current.load_t_s) == 3 and all(len(row) == sc.n_servers for row in out.current.rsu_load_cycles)
    assert all(out.current.rsu_load_cycles[-1][j] >= out.current.rsu_load_cycles[0][j] for j in busiest)
    assert what_if(sc, snap, WhatIf(rsus_out=busiest, horizon_s=30.0), seed=3).current == out.current  # seeded
    assert all(np.array_equal(snap.agents[vid]["online"], w) for vid, w in before.items())
    np.testing.assert_array_equal(snap.server_load_cycles, loads)


def test_more_vehicles_and_heavier_tasks_are_predicted_slower_and_retraining_is_answered_too(phi) -> None:
    sc, snap = phi
    base = what_if(sc, snap, WhatIf(horizon_s=30.0), seed=3).current
    heavy = what_if(sc, snap, WhatIf(vehicles=30, cycles=2.0, horizon_s=30.0, retrain=True), seed=3)
    assert heavy.current.tasks > base.tasks and heavy.current.mean > base.mean
    assert heavy.retrained is not None and heavy.retrained.tasks > 0
    assert heavy.retrained != heavy.current  # other agents, the same world


@pytest.mark.parametrize(("change", "why"), [
    (dict(rsus_out=[16]), r"RSU\(s\) \[16\] do not exist: the scenario has RSUs 0-15"),
    (dict(rsu_rate_hz={16: 1e9}), r"RSU\(s\) \[16\] do not exist"),
    (dict(vehicles=-1000), r"-1000 vehicles leaves none"),
])
def test_a_change_the_scenario_cannot_mean_is_refused_before_anything_runs(phi, change: dict, why: str) -> None:
    sc, snap = phi
    with pytest.raises(WhatIfError, match=why):
        what_if(sc, snap, WhatIf(horizon_s=10.0, **change), seed=3)


def test_the_horizon_and_the_changes_size_are_bounded() -> None:
    for bad in (dict(horizon_s=MAX_HORIZON_S + 1), dict(horizon_s=0.0), dict(horizon_s=10.0, cycles=0.0),
                dict(horizon_s=10.0, vehicles=5000), dict(horizon_s=10.0, rsus_out=list(range(65))),
                dict(horizon_s=10.0, rsu_rate_hz={3: -1.0}), dict(horizon_s=10.0, rsu_rate_hz={3: 2e12}),
                dict(horizon_s=10.0, surprise=1)):
        with pytest.raises(ValidationError):
            WhatIf(**bad)


def test_a_what_if_made_real_is_predicted_within_a_quarter_over_five_seeds() -> None:
    """"What if RSUs 3 and 7 fail now?" asked at 20 s into phase 1, then made to happen in a second run of each
    seed: the predicted mean latency over the 40 s after is, over five seeds, within 25 % of the realised one
    (geometric mean of predicted / realised; one seed's twin world draws other routes and tasks, so a single
    seed may be off by ~40 %), and the failure's effect, predicted and realised, is several-fold."""
    sc = grid_scenario(0.1, small_agent=True)
    at = sc.phases[1].start_s + 20.0
    ratios = []
    for seed in range(1, 6):
        failing = reality_check(sc, "online", seed, at, [3, 7], 40.0, time_scale=0.1)
        steady = reality_check(sc, "online", seed, at, [], 40.0, time_scale=0.1)
        assert failing.at_s == steady.at_s == at and failing.realised.tasks > 100
        assert failing.predicted.mean > 2 * steady.predicted.mean and failing.realised.mean > 2 * steady.realised.mean
        ratios.append(failing.predicted.mean / failing.realised.mean)
    assert 0.75 < float(np.exp(np.mean(np.log(ratios)))) < 1 / 0.75, ratios
