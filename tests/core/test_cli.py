"""The command line (twinloop.cli): subcommands from the registry, the scenario commands, argument errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from twinloop import cli, plugins


def _help(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_cli_subcommands_and_their_choices_come_from_the_registry(capsys) -> None:
    top = _help(capsys)
    for command in ("experiment", "bench", "scenario", "up"):
        assert command in top
    assert "--engine {inprocess,services}" in " ".join(_help(capsys, "experiment").split())
    bench_help = " ".join(_help(capsys, "bench").split())
    assert all(name in bench_help for name in plugins.benchmark_names())
    assert "--vehicle-hosts" in _help(capsys, "up")  # registered by the services package


def test_cli_scenario_commands(capsys) -> None:
    assert cli.main(["scenario"]) == 0
    assert capsys.readouterr().out.split() == ["outages", "paper", "reference", "spider"]
    assert cli.main(["scenario", "paper"]) == 0
    assert "paper: valid (4 phases, 16 servers, 3500 s)" in capsys.readouterr().out
    assert cli.main(["scenario", "reference", "--show"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "reference"
    assert cli.main(["scenario", "nope_nothing"]) == 2
    assert "shipped ones" in capsys.readouterr().err


def test_cli_experiment_argument_errors(tmp_path: Path, capsys) -> None:
    out = tmp_path / "o"
    assert cli.main(["experiment", "--methods", "bogus", "--out", str(out), "--no-progress"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert cli.main(["experiment", "--time-scale", "2", "--out", str(out), "--no-progress"]) == 2
    assert "time scale" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--seeds", "0", "--out", str(out)])
    assert "--seeds: must be >= 1, not 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--engine", "warp", "--out", str(out)])
    assert "invalid choice: 'warp'" in capsys.readouterr().err
    assert cli.main(["experiment", "--set", "twin.nope=1", "--out", str(out), "--no-progress"]) == 2
    assert "--set twin.nope: the scenario has no twin.nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--set", "twin.t_dt_s", "--out", str(out)])
    assert "not KEY=VALUE" in capsys.readouterr().err
    assert not out.exists()


def test_cli_experiment_reports_each_failed_run_and_exits_1_after_the_others(tmp_path: Path, capsys,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from helpers import with_plugins

    with_plugins(monkeypatch, plugins.ENGINES, failing="helpers:FAILING_ENGINE")  # seed 2 raises
    out = tmp_path / "o"
    assert cli.main(["experiment", "--engine", "failing", "--methods", "random", "--seeds", "3", "--out", str(out),
                     "--time-scale", "0.02", "--no-progress"]) == 1
    assert "FAILED random seed 2: RuntimeError: seed 2 cannot run here" in capsys.readouterr().err
    meta = json.loads((out / "run.json").read_text())
    assert [(r["method"], r["seed"]) for r in meta["runs"]] == [("random", 1), ("random", 3)]
    assert meta["executor"] == "local" and len((out / "failing" / "attempts-s2").read_text().splitlines()) == 1


def test_cli_bench_unknown_name_lists_the_registered_ones(capsys) -> None:
    assert cli.main(["bench", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown benchmark 'nope'" in err and "twin_whatif" in err and "zenoh_floor" in err


def test_cli_bench_fleet_sizes_must_be_positive_integers(capsys) -> None:
    for bad in ("10,x", "0", ""):
        with pytest.raises(SystemExit):
            cli.main(["bench", "fleet_realtime", "--sizes", bad])
        assert "--sizes" in capsys.readouterr().err


def test_every_experiment_of_make_reproduce_names_valid_methods_and_overrides(tmp_path, monkeypatch) -> None:
    """`make reproduce` runs for hours: a typo in a method or a --set key must fail here, not after an hour."""
    import shlex
    import subprocess

    from twinloop import experiment
    from twinloop.methods import parse_methods
    from twinloop.scenario import load_scenario, with_overrides

    root = Path(__file__).resolve().parents[2]
    dry = subprocess.run(["make", "-n", "-s", "reproduce"], cwd=root, capture_output=True, text=True, check=True)
    commands = [shlex.split(line)[1:] for line in dry.stdout.replace("\\\n", " ").splitlines()
                if "twinloop experiment" in line]
    asked, engines = [], []

    def validate(scenario, methods, seeds, out, *args) -> dict:
        engine, overrides = args[4:6]  # after time_scale, first_seed, jobs, show_progress
        with_overrides(load_scenario(scenario), overrides)  # raises on a bad key or value
        asked.append((scenario, [m.name for m in parse_methods(methods)], seeds, out.name, overrides))
        engines.append(engine)
        out.mkdir(parents=True)
        (out / "table.md").write_text("")
        return {"wall_s_total": 0.0, "failed_runs": []}

    monkeypatch.setattr(experiment, "run_experiment", validate)
    monkeypatch.chdir(tmp_path)
    for argv in commands:
        assert cli.main(argv) == 0, argv
    assert len(asked) == 31 and len({out for *_, out, _ in asked}) == 31
    table_i = [m.name for m in parse_methods("all")]
    assert ("reference", table_i, 1, "reference-services", {}) in asked and engines.count("services") == 1
    assert ("reference", [*table_i, "offline-reference"], 10, "reference", {}) in asked
    assert ("paper", [*table_i, "offline-reference"], 10, "paper", {}) in asked
    assert ("reference", ["dt-k1"], 10, "twin-bias-arrival_rate-1.5", {"twin.bias.arrival_rate": 1.5}) in asked
    baselines = [m.name for m in parse_methods("baselines")]
    assert ("reference", baselines, 10, "reference-baselines", {}) in asked
    assert ("paper", baselines, 10, "paper-baselines", {}) in asked
    assert ("spider", ["random", "online", "dt-k1", "greedy-oracle"], 10, "spider", {}) in asked
    assert {key for *_, overrides in asked for key in overrides} == {
        "vehicles.newcomer_init", "twin.sync_carries", "twin.physical_while_training", "twin.speedup",
        "phases.0.arrival_mean_s", "twin.trigger_offsets_s", "twin.knowledge", "twin.bias.server_rate",
        "twin.bias.arrival_rate"}


def test_whatif_asks_a_finished_runs_replay_and_refuses_what_the_run_cannot_mean(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    fast = ["--set", "mobility.backend=grid-walk", "--set", "agent.hidden=32", "--set", "agent.head_hidden=16"]
    assert cli.main(["experiment", "--methods", "online", "--seeds", "1", "--time-scale", "0.05", *fast,
                     "--out", str(run), "--no-progress"]) == 0
    ask = ["whatif", str(run), "--method", "online", "--seed", "1", "--at", "100", "--horizon", "20"]
    answer = tmp_path / "answer.json"
    assert cli.main([*ask, "--rsus-out", "3,7", "--rsu-rate", "5=2e9", "--out", str(answer)]) == 0
    assert "what if, at t = 100 s of online seed 1, over 20 s" in capsys.readouterr().out
    record = json.loads(answer.read_text())
    assert record["at_s"] == 100.0 and record["current"]["tasks"] > 0 and record["retrained"] is None
    assert (record["change"]["rsus_out"], record["change"]["rsu_rate_hz"]) == ([3, 7], {"5": 2e9})
    assert len(record["current"]["rsu_load_cycles"][0]) == 16
    again = tmp_path / "again.json"
    assert cli.main([*ask, "--rsus-out", "3,7", "--rsu-rate", "5=2e9", "--out", str(again)]) == 0
    assert json.loads(again.read_text())["current"] == record["current"]  # a seeded replay: the same answer
    for wrong, why in ((["--method", "dt-k1"], "has no method 'dt-k1' (it has online)"),
                       (["--seed", "2"], "has no seed 2"), (["--at", "9999"], "the run lasts 175 simulated seconds"),
                       (["--rsus-out", "16"], "RSU(s) [16] do not exist"), (["--horizon", "99999"], "horizon_s")):
        argv = list(ask)
        flag = wrong[0]
        if flag in argv:
            argv[argv.index(flag) + 1] = wrong[1]
        else:
            argv += wrong
        assert cli.main(argv) == 2
        assert why in capsys.readouterr().err
