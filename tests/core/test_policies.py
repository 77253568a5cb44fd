"""twinloop.policies: the registry, the D3QN entry's answers, the shared per-vehicle bookkeeping."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import numpy as np
import pytest
from helpers import grid_scenario

from twinloop import policies
from twinloop.baselines import LocalOnly
from twinloop.layout import Layout
from twinloop.policies import (
    D3QN,
    OPTIMIZER_KEYS,
    REPLAY_KEYS,
    AgentStateError,
    PolicyError,
    check_policy_name,
    load_policy,
    policy_names,
)


def test_the_core_registers_its_policies_through_the_entry_point_group() -> None:
    assert {"d3qn", "random", "greedy-oracle", "least-loaded", "nearest-rsu", "local-only"} <= set(policy_names())
    assert load_policy("d3qn") is D3QN and load_policy("local-only") is LocalOnly


def test_an_unknown_policy_is_refused_with_the_registered_names() -> None:
    with pytest.raises(PolicyError, match=r"unknown policy 'nope'.*d3qn.*random"):
        check_policy_name("nope")


def test_a_registration_that_is_not_a_policy_class_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    broken = {"bad": EntryPoint("bad", "twinloop.errors:InputError", policies.POLICIES),
              "missing": EntryPoint("missing", "twinloop_no_such_module:Policy", policies.POLICIES)}
    monkeypatch.setattr(policies, "_registered", lambda: broken)
    with pytest.raises(PolicyError, match="lacks learns, signature, build, check_state"):
        load_policy("bad")
    with pytest.raises(PolicyError, match="does not import"):
        load_policy("missing")


def test_d3qn_answers_without_building_its_torch_pool() -> None:
    sc = grid_scenario(0.02, small_agent=True)
    assert D3QN.learns and D3QN.signature(sc) == Layout.of(sc).signature
    state = {"arch": "x", "online": np.zeros(2), "target": np.zeros(2), "adam_m": np.zeros(2), "adam_v": np.zeros(2),
             "adam_step": 3, "replay": {}, "replay_ptr": 0, "temperature": 0.5, "updates": 4}
    weights = D3QN.sync_content(state, "weights")
    assert set(weights) == {"arch", "online", "target", "temperature", "updates"}
    assert not set(OPTIMIZER_KEYS + REPLAY_KEYS) & set(weights)
    assert D3QN.sync_content(state, "full") is state
    again = D3QN.explore_again(sc, state)
    assert again["temperature"] == sc.agent.temperature_start and state["temperature"] == 0.5


def test_the_twins_d3qn_pool_cools_at_the_twins_rate() -> None:
    sc = grid_scenario(0.02, small_agent=True)
    assert D3QN.build(sc, 4).temperature_decay == sc.agent.temperature_decay
    assert D3QN.build(sc, 4, in_twin=True).temperature_decay == sc.twin.temperature_decay


def test_a_policy_without_state_refuses_one_and_reuses_freed_slots() -> None:
    pol = LocalOnly(grid_scenario(0.02, small_agent=True))
    a = pol.add("a", 1)
    with pytest.raises(AgentStateError, match="has no agent state"):
        pol.add("b", 2, state={"arch": "x"})
    assert "b" not in pol and len(pol) == 1
    with pytest.raises(KeyError):
        pol.add("a", 3)
    assert pol.remove("a") is None and pol.add("c", 4) == a
    with pytest.raises(TypeError, match="does not learn"):
        pol.learn(np.array([a]))
