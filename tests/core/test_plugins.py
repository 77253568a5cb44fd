"""twinloop.plugins: the entry-point registry finds what the core and the services package provide."""

from __future__ import annotations

import pytest
from helpers import with_plugins

import services.bench
import services.engine
import services.launcher
import services.orchestrator.dashboard
from twinloop import bench, cli, experiment, plugins

BENCHMARKS = {"twin_whatif", "grid_wall", "decision_rtt", "insider", "zenoh_floor", "snapshot_sync", "services_ratio",
              "fleet_realtime", "twin_cycle", "compose", "first_touch", "soak", "dashboard", "pt_resume", "sites",
              "whatif_reality"}


def test_the_registry_finds_the_inprocess_and_services_engines() -> None:
    assert set(plugins.engine_names()) >= {"inprocess", "services"}
    inprocess = plugins.load_engine("inprocess")
    assert inprocess is experiment.INPROCESS and inprocess.parallel
    on_services = plugins.load_engine("services")
    assert on_services is services.engine.SERVICES and not on_services.parallel  # a stack uses every core


def test_an_unknown_engine_is_a_clear_error_listing_the_known_ones() -> None:
    with pytest.raises(plugins.PluginError, match=r"unknown engine 'warp'; known engines: .*inprocess") as exc:
        plugins.load_engine("warp")
    assert "services" in str(exc.value)


def test_an_engine_registered_as_something_else_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    with_plugins(monkeypatch, plugins.ENGINES, bare="helpers:fake_run")  # a function, not a RunEngine
    with pytest.raises(plugins.PluginError, match=r"'bare' \(helpers:fake_run\) is not a twinloop.plugins.RunEngine"):
        plugins.load_engine("bare")


def test_the_registry_finds_the_commands_up_among_them() -> None:
    found = plugins.commands()
    assert set(found) >= {"experiment", "bench", "scenario", "up", "view"}
    assert found["up"] is services.launcher.add_up_command
    assert found["view"] is services.orchestrator.dashboard.add_view_command
    assert found["experiment"] is cli.add_experiment


def test_the_registry_finds_the_benchmarks_of_both_layers() -> None:
    assert set(plugins.benchmark_names()) == BENCHMARKS
    every = plugins.load_benchmarks([])
    assert list(every) == plugins.benchmark_names()
    assert every["twin_whatif"] is bench.bench_twin_whatif and every["grid_wall"] is bench.bench_grid_wall
    assert every["zenoh_floor"] is services.bench.bench_zenoh_floor
    assert list(plugins.load_benchmarks(["zenoh_floor", "grid_wall"])) == ["zenoh_floor", "grid_wall"]  # as asked
    with pytest.raises(plugins.PluginError, match=r"unknown benchmark 'nope', 'nix'; known benchmarks: compose, "):
        plugins.load_benchmarks(["grid_wall", "nope", "nix"])
