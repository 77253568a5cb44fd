"""twinloop.observation: the eq.-7 observation's layout and feature order, s', and what decides its meaning."""

import numpy as np

from twinloop.observation import build_states, next_observations, observation_meaning, server_load_feature
from twinloop.scenario import AgentConfig, load_scenario


def test_build_states_layout_and_order() -> None:
    n, N = 2, 3
    args = dict(local_rate=np.array([8e8, 1.6e9]), local_load=np.array([1e9, 0.0]), data_bits=np.array([5e7, 1e7]),
                demand_cycles=np.array([5e9, 1e9]), server_load=np.array([1e9, 2e9, 3e9]),
                server_rate=np.array([3.6e9, 1.8e9, 0.9e9]), uplink_bps=np.array([[8e6, 4e6, 2e6], [1e6, 2e6, 4e6]]))
    cfg = AgentConfig()
    st = build_states(cfg, **args)
    assert st.shape == (n, 4 + 3 * N) and st.dtype == np.float32
    np.testing.assert_allclose(st[0, :4], [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(st[1, :4], [2.0, 0.0, 0.2, 0.2])
    np.testing.assert_allclose(st[:, 4::3], [[1, 2, 3]] * 2)  # load first
    np.testing.assert_allclose(st[:, 5::3], [[1, 0.5, 0.25]] * 2)
    np.testing.assert_allclose(st[:, 6::3], [[1, 0.5, 0.25], [0.125, 0.25, 0.5]])
    assert server_load_feature(cfg) == 0
    cfg2 = AgentConfig(server_feature_order="rate_load_uplink")
    st2 = build_states(cfg2, **args)
    np.testing.assert_allclose(st2[:, 4::3], st[:, 5::3])
    np.testing.assert_allclose(st2[:, 5::3], st[:, 4::3])
    assert server_load_feature(cfg2) == 1


def test_next_observations_add_each_tasks_cycles_to_the_queue_it_chose() -> None:
    cfg = AgentConfig()
    states = np.zeros((2, 4 + 3 * 2), dtype=np.float32)
    out = next_observations(cfg, states, np.array([0, 2]), np.array([2e9, 1e9]))
    assert out[0, 1] == 2e9 / cfg.norm_load_cycles and out[1, 4 + 3] == 1e9 / cfg.norm_load_cycles
    assert np.count_nonzero(out) == 2 and np.count_nonzero(states) == 0  # a copy


def test_an_observations_meaning_is_its_normalisers_and_feature_order() -> None:
    reference, paper = (observation_meaning(load_scenario(n).agent) for n in ("reference", "paper"))
    assert set(reference) == {"server_feature_order", *(k for k in AgentConfig.model_fields if k.startswith("norm_"))}
    assert {k for k in reference if reference[k] != paper[k]} == {"server_feature_order"}
    assert observation_meaning(AgentConfig(hidden=16)) == observation_meaning(AgentConfig())  # not the network's
