"""Scenario files: the shipped ones, validation errors naming the field, the phase schedule, triggers, scaling,
road networks and RSU placement."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
import yaml

from twinloop.mobility import network_info, network_path, spread_junctions
from twinloop.scenario import (
    SCENARIO_DIR,
    NetworkConfig,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
    with_overrides,
)


@pytest.fixture(scope="module")
def ref() -> Scenario:
    return load_scenario("reference")


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario("paper")


def _write(tmp_path: Path, data: dict, name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _ref_data() -> dict:
    return load_scenario("reference").model_dump()


# ---- shipped scenarios -------------------------------------------------------------------------------------


def test_shipped_scenarios_load(ref: Scenario, paper: Scenario) -> None:
    assert shipped_scenarios() == ["outages", "paper", "reference", "spider"]
    for sc, name in ((ref, "reference"), (paper, "paper")):
        assert sc.name == name
        assert sc.n_servers == 16
        assert sc.n_actions == 17
        assert sc.state_dim == 4 + 3 * 16
        assert [p.name for p in sc.phases] == ["warmup", "phase1", "phase2", "phase3"]
        assert sc.duration_s == 3500.0
        assert len(sc.tasks.templates) == 6
        assert all(len(p.weights) == 6 for p in sc.phases)


def test_load_by_path_equals_load_by_name(ref: Scenario) -> None:
    assert load_scenario(SCENARIO_DIR / "reference.yaml") == ref


def test_paper_vs_reference_documented_differences(ref: Scenario, paper: Scenario) -> None:
    assert paper.phases[0].arrival_mean_s == 8.0
    assert ref.phases[0].arrival_mean_s == 10.0
    assert paper.phases[2].vehicles == 65
    assert ref.phases[2].vehicles == 60
    assert paper.random_policy.local_probability == pytest.approx(1 / 17)
    assert ref.random_policy.local_probability == pytest.approx(1 / 21)
    # further documented differences of the reference
    assert ref.tasks.first_task_mean_s == 8.0 and paper.tasks.first_task_mean_s is None
    assert ref.tasks.arrival_clock == "step" and paper.tasks.arrival_clock == "exact"
    assert ref.twin.sync_carries == "full" and paper.twin.sync_carries == "weights"
    assert ref.phases[3].speed_factor == 0.85 and paper.phases[3].speed_factor == 1.0
    # ... and what they share
    assert ref.servers == paper.servers
    assert ref.tasks.templates == paper.tasks.templates
    assert ref.twin.trigger_offsets_s == paper.twin.trigger_offsets_s


def test_parse_scenario_round_trip(ref: Scenario) -> None:
    assert parse_scenario(ref.model_dump()) == ref


# ---- bad files -----------------------------------------------------------------------------------------------


def test_wrong_number_of_weights_names_weights(tmp_path: Path) -> None:
    data = _ref_data()
    data["phases"][1]["weights"] = [1, 2, 3]
    with pytest.raises(ScenarioError, match="weights") as info:
        load_scenario(_write(tmp_path, data))
    assert "phase1" in str(info.value) or "phases[1]" in str(info.value)


def test_negative_rate_names_rate_hz(tmp_path: Path) -> None:
    data = _ref_data()
    data["servers"][3]["rate_hz"] = -1.0e9
    with pytest.raises(ScenarioError, match="rate_hz") as info:
        load_scenario(_write(tmp_path, data))
    assert "servers.3.rate_hz" in str(info.value)


def test_unknown_key_is_named(tmp_path: Path) -> None:
    data = _ref_data()
    data["channel"]["bogus_knob_xyz"] = 3
    with pytest.raises(ScenarioError, match="bogus_knob_xyz"):
        load_scenario(_write(tmp_path, data))
    data = _ref_data()
    data["totally_unknown_top"] = 1
    with pytest.raises(ScenarioError, match="totally_unknown_top"):
        load_scenario(_write(tmp_path, data, "top.yaml"))


def test_gap_between_phases(tmp_path: Path) -> None:
    data = _ref_data()
    data["phases"][2]["start_s"] = 1600.0  # phase1 ends at 1500
    with pytest.raises(ScenarioError, match="start_s") as info:
        load_scenario(_write(tmp_path, data))
    assert "1500" in str(info.value)


def test_invalid_yaml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nservers: [ {x: 1, y: 2\nphases: :\n")
    with pytest.raises(ScenarioError, match="YAML"):
        load_scenario(path)


def test_non_mapping_top_level(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(path)


def test_unknown_shipped_name_lists_shipped() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("no_such_scenario_name")
    msg = str(info.value)
    assert "no_such_scenario_name" in msg
    assert "paper" in msg and "reference" in msg


def test_scenario_error_is_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


def test_trigger_offsets_must_match_k() -> None:
    data = _ref_data()
    data["twin"]["trigger_offsets_s"] = {2: [25.5]}
    with pytest.raises(ScenarioError, match="trigger_offsets_s"):
        parse_scenario(data)


# ---- phase schedule, triggers ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("t", "phase"),
    [
        (0.0, 0),
        (499.5, 0),
        (500.0, 1),
        (1499.99, 1),
        (1500.0, 2),
        (2499.5, 2),
        (2500.0, 3),
        (3500.0, 3),
        (4000.0, 3),
    ],
)
def test_phase_index(ref: Scenario, t: float, phase: int) -> None:
    assert ref.phase_index(t) == phase


def test_trigger_times(ref: Scenario) -> None:
    assert ref.trigger_times(1) == [525.5, 1525.5, 2525.5]
    assert ref.trigger_times(2) == [525.5, 1000.5, 1525.5, 2000.5, 2525.5, 3000.5]
    k4 = ref.trigger_times(4)
    expected = [start + o for start in (500.0, 1500.0, 2500.0) for o in (25.5, 250.5, 500.5, 750.5)]
    assert k4 == expected
    assert len(k4) == 12
    with pytest.raises(ScenarioError, match="k=3"):
        ref.trigger_times(3)


def test_trigger_times_skip_phases_without_triggers() -> None:
    data = _ref_data()
    data["phases"][2]["twin_triggers"] = False
    sc = parse_scenario(data)
    assert sc.trigger_times(1) == [525.5, 2525.5]


# ---- scaling -----------------------------------------------------------------------------------------------


def test_scaled(ref: Scenario) -> None:
    sc = ref.scaled(0.05)
    assert [(p.start_s, p.end_s) for p in sc.phases] == [
        pytest.approx((0.05 * p.start_s, 0.05 * p.end_s)) for p in ref.phases
    ]
    assert sc.duration_s == pytest.approx(175.0)
    assert sc.twin.t_dt_s == pytest.approx(25.0)
    for k, offs in ref.twin.trigger_offsets_s.items():
        assert sc.twin.trigger_offsets_s[k] == pytest.approx([0.05 * o for o in offs])
    assert sc.trigger_times(1) == pytest.approx([25 + 1.275, 75 + 1.275, 125 + 1.275])
    assert sc.mobility.count_control_after_s == pytest.approx(0.25)
    # what is not a time stays
    assert sc.phases[2].vehicles == ref.phases[2].vehicles
    assert sc.phases[0].arrival_mean_s == ref.phases[0].arrival_mean_s
    assert sc.step_s == ref.step_s
    assert sc.name != ref.name
    # the original is untouched (frozen model)
    assert ref.duration_s == 3500.0 and ref.twin.t_dt_s == 500.0
    assert ref.scaled(1) is ref or ref.scaled(1) == ref


@pytest.mark.parametrize("factor", [0, 0.0, -0.5, 1.5])
def test_scaled_out_of_range_raises(ref: Scenario, factor: float) -> None:
    with pytest.raises(ScenarioError):
        ref.scaled(factor)


def test_overrides_set_dotted_keys_and_refuse_what_the_scenario_lacks(ref: Scenario) -> None:
    sc = with_overrides(
        ref, {"twin.sync_carries": "weights", "phases.1.vehicles": 80, "vehicles.newcomer_init": "clone"}
    )
    assert (sc.twin.sync_carries, sc.phases[1].vehicles, sc.vehicles.newcomer_init) == (
        "weights",
        80,
        "clone",
    )
    assert ref.twin.sync_carries == "full" and ref.phases[1].vehicles == 65  # the original is unchanged
    with pytest.raises(ScenarioError, match="no twin.sync_carrie"):
        with_overrides(ref, {"twin.sync_carrie": "weights"})
    with pytest.raises(ScenarioError, match="no phases.9"):
        with_overrides(ref, {"phases.9.vehicles": 3})
    with pytest.raises(ScenarioError, match="sync_carries"):
        with_overrides(ref, {"twin.sync_carries": "everything"})  # the model's own validation names the key


def test_a_failure_must_name_an_rsu_and_end_after_it_starts(ref: Scenario) -> None:
    with pytest.raises(ScenarioError, match="failures name server\\(s\\) \\[16\\], only 0..15 exist"):
        with_overrides(ref, {"failures": [{"server": 16, "start_s": 10.0, "end_s": 20.0}]})
    with pytest.raises(ScenarioError, match="a failure must end after it starts"):
        with_overrides(ref, {"failures": [{"server": 3, "start_s": 10.0, "end_s": 10.0}]})
    assert with_overrides(ref, {"failures": [{"server": 3, "start_s": 1.0, "end_s": 2.0}]}).failures[0].rate_factor == 0.05


def test_outages_must_fit_their_window(ref: Scenario) -> None:
    data = ref.model_dump()
    data["outages"] = {
        "count": 2,
        "duration_s": 300.0,
        "rate_factor": 0.05,
        "earliest_s": 600.0,
        "latest_s": 800.0,
    }
    with pytest.raises(ScenarioError, match="outages: .*fit between earliest_s and latest_s"):
        parse_scenario(data)
    assert load_scenario("outages").outages.count == 4 and load_scenario("reference").outages is None


# ---- road networks and RSU placement -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def spider() -> Scenario:
    return load_scenario("spider")


@pytest.fixture(scope="module")
def net_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A user's network file: a 1.2 km spider (3 rings 200 m apart), smaller than the reference's RSU lattice."""
    path = tmp_path_factory.mktemp("nets") / "city.net.xml"
    shutil.copy(network_path(NetworkConfig(type="spider", spider={"circles": 3})), path)
    return path


def _on_network(network: dict, servers: list[dict] | None = None) -> dict:
    data = _ref_data()
    data["mobility"]["network"] = network
    if servers is not None:
        data["servers"] = servers
    return data


def _unplaced(n: int = 16) -> list[dict]:
    return [{"rate_hz": 3.0e9} for _ in range(n)]


def test_spider_is_the_reference_on_another_network(ref: Scenario, spider: Scenario) -> None:
    assert spider.mobility.network.type == "spider" and ref.mobility.network.type == "grid"
    # the 4 x 4 lattice rule over the same 2 km box puts the RSUs where the reference has them
    assert spider.servers == ref.servers
    same = ("step_s", "channel", "vehicles", "tasks", "phases", "agent", "twin", "detector", "random_policy")
    for key in same:
        assert getattr(spider, key) == getattr(ref, key), key
    assert spider.mobility.route_waypoints == ref.mobility.route_waypoints
    assert parse_scenario(spider.model_dump(mode="json")) == spider  # a resolved scenario keeps its places
    assert ref.mobility.network.rsu_placement is None  # the grids' RSUs stay as their files give them


def test_file_network_relative_to_the_scenario_and_junction_rule(
    tmp_path: Path, net_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "maps").mkdir()
    shutil.copy(net_file, tmp_path / "maps" / "city.net.xml")
    network = {"type": "file", "file": "maps/city.net.xml", "rsu_placement": {"rule": "junctions"}}
    path = _write(tmp_path, _on_network(network, _unplaced()))
    monkeypatch.chdir(tmp_path.parent)  # the path is the scenario file's, not the working directory's
    sc = load_scenario(path)
    assert sc.mobility.network.file == tmp_path / "maps" / "city.net.xml"
    placed = [(s.x, s.y) for s in sc.servers]
    assert placed == spread_junctions(network_info(sc.mobility.network.file), 16)
    assert load_scenario(path) == sc  # the rule is deterministic
    assert with_overrides(sc, {"phases.1.vehicles": 70}).servers == sc.servers  # placed once, kept


def test_explicit_positions_are_used_as_given(tmp_path: Path) -> None:
    servers = _unplaced()
    servers[5] = {"x": 610.0, "y": 1420.0, "rate_hz": 1.0e9}
    network = {"type": "spider", "rsu_placement": {"rule": "lattice", "rows": 4, "cols": 4}}
    sc = load_scenario(_write(tmp_path, _on_network(network, servers)))
    placed = [(s.x, s.y) for s in sc.servers]
    assert placed[5] == (610.0, 1420.0) and sc.servers[5].rate_hz == 1.0e9  # as given, the others by the rule
    assert placed[4:7] == [(250.0, 750.0), (610.0, 1420.0), (1250.0, 750.0)]
    raw = yaml.safe_load((SCENARIO_DIR / "reference.yaml").read_text())["servers"]
    assert [(s.x, s.y) for s in load_scenario("reference").servers] == [(r["x"], r["y"]) for r in raw]


@pytest.mark.parametrize(
    ("network", "error"),
    [
        ({"type": "hexagon"}, r"mobility.network.type: Input should be 'grid', 'spider', 'random' or 'file'"),
        ({"type": "spider", "spider": {"rings": 3}}, r"mobility.network.spider.rings: Extra inputs"),
        ({"type": "spider", "spider": {"arms": 2}}, r"mobility.network.spider.arms"),
        ({"type": "random", "random": {"min_distance_m": 300.0}}, r"max_distance_m must be >= min_distance"),
        ({"type": "file"}, r"mobility.network: .*file names the network of type file"),
        ({"file": "city.net.xml"}, r"mobility.network: .*file names the network of type file"),
        ({"type": "file", "file": "city.osm.xml"}, r"must be a SUMO network \(.net.xml\)"),
        ({"type": "file", "file": "nowhere.net.xml"}, r"mobility.network: no network file .*nowhere.net.xml"),
        ({"rsu_placement": {"rule": "centroid"}}, r"mobility.network.rsu_placement: Input tag 'centroid'"),
    ],
)
def test_bad_network_is_named(tmp_path: Path, network: dict, error: str) -> None:
    with pytest.raises(ScenarioError, match=error):
        load_scenario(_write(tmp_path, _on_network(network)))


def test_grid_walk_walks_grids_only() -> None:
    data = _on_network({"type": "spider"})
    data["mobility"]["backend"] = "grid-walk"
    with pytest.raises(ScenarioError, match="grid-walk walks a grid, not a network of type spider"):
        parse_scenario(data)


def test_network_without_roads_for_cars(tmp_path: Path, net_file: Path) -> None:
    walk = tmp_path / "walk.net.xml"
    walk.write_text(re.sub(r"<lane ", '<lane disallow="passenger" ', net_file.read_text()))
    servers = [{"x": 600.0, "y": 600.0, "rate_hz": 3.0e9}] * 16
    with pytest.raises(ScenarioError, match="mobility.network: .*no roads a passenger car can drive on"):
        load_scenario(_write(tmp_path, _on_network({"type": "file", "file": str(walk)}, servers)))


def test_placement_needs_a_rule_that_fits(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="servers.0.x: Field required"):
        load_scenario(_write(tmp_path, _on_network({"type": "spider"}, _unplaced())))
    lattice = {"type": "spider", "rsu_placement": {"rule": "lattice", "rows": 3, "cols": 3}}
    with pytest.raises(ScenarioError, match="rsu_placement: a 3 x 3 lattice places 9 servers, .* lists 16"):
        load_scenario(_write(tmp_path, _on_network(lattice, _unplaced())))
    junctions = {"type": "spider", "spider": {"circles": 1}, "rsu_placement": {"rule": "junctions"}}
    with pytest.raises(ScenarioError, match="rsu_placement: the network's roads have 9 junctions"):
        load_scenario(_write(tmp_path, _on_network(junctions, _unplaced())))


def test_a_bad_network_fails_before_anything_is_written(tmp_path: Path) -> None:
    from twinloop.experiment import run_experiment

    bad = _write(tmp_path, _on_network({"type": "file", "file": "nowhere.net.xml"}))
    with pytest.raises(ScenarioError, match="no network file"):
        run_experiment(str(bad), "random", 1, tmp_path / "out", time_scale=0.05)
    assert not (tmp_path / "out").exists()
