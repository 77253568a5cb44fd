"""twinloop.offline: which seed's agents (final or warm-up) an Offline variant deploys, the reference variant's
clones and temperature, and where offline-warmup is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twinloop.checkpoint import save_agents
from twinloop.experiment import check_warmup_source
from twinloop.offline import OfflineAgents, online_checkpoint, source_seed
from twinloop.scenario import ScenarioError, load_scenario, parse_scenario


def _explore_again(state: dict) -> dict:
    return {**state, "temperature": 1.0}


def _agents() -> dict[str, dict]:
    return {vid: {"online": np.full(3, i, dtype=np.float32), "temperature": 0.1} for i, vid in
            enumerate(["veh0000", "veh0001", "veh0002"])}


def test_an_offline_run_never_deploys_its_own_seeds_agents(tmp_path: Path) -> None:
    assert [source_seed(s) for s in (1, 2, 10)] == [2, 3, 11]
    save_agents(online_checkpoint(tmp_path, 2), _agents(), {"seed": 2})
    save_agents(online_checkpoint(tmp_path, 1), {}, {"seed": 1})
    loaded = OfflineAgents.load(tmp_path, 1, "paired", explore_again=_explore_again)
    assert sorted(loaded.agents) == ["veh0000", "veh0001", "veh0002"]  # seed 2's, not seed 1's (empty)


@pytest.mark.parametrize(("variant", "warmup", "reference"),
                         [("paired", False, False), ("learning", False, False), ("warmup", True, False),
                          ("reference", False, True)])
def test_each_variant_loads_the_source_seeds_final_or_warmup_agents(tmp_path: Path, variant: str, warmup: bool,
                                                                    reference: bool) -> None:
    assert online_checkpoint(tmp_path, 2, warmup=True) == tmp_path / "online-seed2-warmup.msgpack"
    assert online_checkpoint(tmp_path, 2) == tmp_path / "online-seed2.msgpack"
    final, at_warmup = _agents(), {"veh0000": {"online": np.zeros(3, dtype=np.float32), "temperature": 0.5}}
    save_agents(online_checkpoint(tmp_path, 2), final)
    save_agents(online_checkpoint(tmp_path, 2, warmup=True), at_warmup)
    loaded = OfflineAgents.load(tmp_path, 1, variant, explore_again=_explore_again)
    assert sorted(loaded.agents) == sorted(at_warmup if warmup else final)
    assert loaded.reference == reference and loaded.seed == 1


def test_offline_warmup_is_refused_where_its_source_leaves_no_warmup_agents() -> None:
    sc = load_scenario("reference")
    check_warmup_source(sc, "inprocess", "local")
    for engine, executor in (("services", "local"), ("inprocess", "ray")):
        with pytest.raises(ScenarioError, match="offline-warmup runs on --engine inprocess"):
            check_warmup_source(sc, engine, executor)
    data = sc.model_dump()
    data["phases"] = data["phases"][:1]
    with pytest.raises(ScenarioError, match="a phase after the warm-up"):
        check_warmup_source(parse_scenario(data), "inprocess", "local")


def test_paired_offline_deploys_each_vehicles_own_agent_unchanged() -> None:
    agents = _agents()
    paired = OfflineAgents(agents, seed=1, reference=False, explore_again=_explore_again)
    assert paired.state_for("veh0001", 1) is agents["veh0001"]
    assert paired.state_for("veh0007", 7) is None  # a vehicle the source run never had: a fresh agent


def test_the_reference_variant_resets_the_temperature_and_clones_for_missing_ids() -> None:
    agents = _agents()
    ref = OfflineAgents(agents, seed=1, reference=True, explore_again=_explore_again)
    own = ref.state_for("veh0001", 1)
    assert own["temperature"] == 1.0 and own["online"] is agents["veh0001"]["online"]
    assert agents["veh0001"]["temperature"] == 0.1  # the checkpoint's state is not changed
    clones = [ref.state_for(f"veh{n:04d}", n) for n in range(3, 40)]
    sources = {int(c["online"][0]) for c in clones}
    assert sources == {0, 1, 2} and all(c["temperature"] == 1.0 for c in clones)  # random agents of the checkpoint
    again = OfflineAgents(agents, seed=1, reference=True, explore_again=_explore_again)
    assert [int(again.state_for(f"veh{n:04d}", n)["online"][0]) for n in range(3, 40)] == \
        [int(c["online"][0]) for c in clones]  # drawn from the run's seeded stream
    other_seed = OfflineAgents(agents, seed=2, reference=True, explore_again=_explore_again)
    assert [int(other_seed.state_for(f"veh{n:04d}", n)["online"][0]) for n in range(3, 40)] != \
        [int(c["online"][0]) for c in clones]
    assert OfflineAgents({}, seed=1, reference=True, explore_again=_explore_again).state_for("veh0000", 0) is None
