"""twinloop.baselines: Random and the four baselines that bound the problem, from their observations alone."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_scenario

from twinloop import physics
from twinloop.baselines import GreedyOracle, LeastLoaded, LocalOnly, NearestRsu, Random, expected_latency
from twinloop.engine import Engine
from twinloop.host import AgentHost, PolicyActionError
from twinloop.observation import observe
from twinloop.scenario import parse_scenario


def _scenario(local_probability: float = 0.25):
    data = grid_scenario(0.02).model_dump()
    data["random_policy"]["local_probability"] = local_probability
    return parse_scenario(data)


def _observations(sc, rng: np.random.Generator, n: int = 40):
    N = sc.n_servers
    return observe(sc.agent, rng.uniform(1e9, 2e9, n), rng.uniform(0, 5e9, n), rng.uniform(1e5, 2e6, n),
                   rng.uniform(1e8, 3e9, n), rng.uniform(0, 3e10, N), rng.uniform(2e9, 8e9, N),
                   rng.uniform(1e6, 3e7, (n, N)))


def test_random_draws_local_with_its_probability_and_every_rsu_from_its_own_stream() -> None:
    sc = _scenario(0.25)
    obs = _observations(sc, np.random.default_rng(0), 1)
    pol = Random(sc)
    slot = pol.add("v", 1)
    acts = np.concatenate([pol.act(np.array([slot]), obs) for _ in range(4000)])
    assert acts.min() >= 0 and acts.max() <= sc.n_servers
    assert abs((acts == 0).mean() - 0.25) < 0.03 and len(np.unique(acts[acts > 0])) == sc.n_servers
    other = Random(sc)
    other_slot = other.add("v", 1)
    np.testing.assert_array_equal(np.concatenate([other.act(np.array([other_slot]), obs) for _ in range(4000)]), acts)


def test_random_moves_to_another_host_with_its_stream() -> None:
    sc = _scenario()
    obs = _observations(sc, np.random.default_rng(0), 1)
    src, dst = Random(sc), Random(sc)
    slot = src.add("v", 7)
    for _ in range(13):
        src.act(np.array([slot]), obs)
    moved = dst.add("v", 0, None, src.export_stream("v"))
    assert [int(dst.act(np.array([moved]), obs)[0]) for _ in range(50)] == \
        [int(src.act(np.array([slot]), obs)[0]) for _ in range(50)]


def test_the_fixed_rules_choose_local_the_best_uplink_and_the_queue_that_clears_first() -> None:
    sc = _scenario()
    obs = _observations(sc, np.random.default_rng(1))
    slots = np.arange(len(obs))
    assert (LocalOnly(sc).act(slots, obs) == 0).all()
    np.testing.assert_array_equal(NearestRsu(sc).act(slots, obs), 1 + obs.uplink_bps.argmax(axis=1))
    clears = obs.server_load_cycles / obs.server_rate_hz
    assert (LeastLoaded(sc).act(slots, obs) == 1 + clears.argmin()).all()


def test_the_oracle_takes_the_action_of_least_eq5_latency_and_its_estimate_is_the_physics() -> None:
    sc = _scenario()
    obs = _observations(sc, np.random.default_rng(2))
    est = expected_latency(obs)
    for i in range(len(obs)):
        exact = [physics.task_latency(a, obs.demand_cycles[i], obs.data_bits[i], obs.local_load_cycles[i],
                                      obs.local_rate_hz[i], obs.server_load_cycles, obs.server_rate_hz,
                                      obs.uplink_bps[i]) for a in range(sc.n_actions)]
        np.testing.assert_array_equal(est[i], exact)
    actions = GreedyOracle(sc).act(np.arange(len(obs)), obs)
    np.testing.assert_array_equal(actions, est.argmin(axis=1))
    assert 0 < (actions == 0).sum() < len(obs)  # both local and offloaded choices occur in this draw


def test_the_oracle_is_the_best_baseline_over_a_run() -> None:
    sc = grid_scenario(0.02)

    def mean_latency(policy: str) -> float:
        e = Engine(sc, 3, policy=policy, learning=False)
        try:
            e.run_until(sc.duration_s)
        finally:
            e.close()
        return float(np.mean([r.latency_s for r in e.records]))

    means = {p: mean_latency(p) for p in ("greedy-oracle", "least-loaded", "nearest-rsu", "local-only", "random")}
    assert means["greedy-oracle"] == min(means.values()), means


class _Answers(LocalOnly):
    answer: np.ndarray = np.array([0])

    def act(self, slots, obs):
        return self.answer


@pytest.mark.parametrize("answer", [np.array([17]), np.array([-1]), np.array([0.0]), np.array([0, 0])])
def test_a_policy_answering_an_invalid_action_fails_before_anything_is_queued(answer) -> None:
    sc = _scenario()
    host = AgentHost(sc, "local-only", learning=False)
    host.policy = _Answers(sc)
    host.policy.answer = answer
    host.add("v", 1, 1e9, 0.0, tick=0)
    N = sc.n_servers
    with pytest.raises(PolicyActionError, match="one integer action"):
        host.decide(1, ["v"], np.array([5]), np.array([1e9]), np.array([1e6]), np.full(N, 3e9), np.zeros(N),
                    np.full((1, N), 5e6), None)
    assert host.queues["v"].load == 0.0 and host.decided == {}
