"""`twinloop experiment`: runs handed to the engine named in the registry, and end to end: all ten methods of
Table I, its tasks.csv, tables, figures and run.json."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import with_plugins

from twinloop import cli, plugins
from twinloop.experiment import run_experiment
from twinloop.methods import TABLE_I, parse_methods
from twinloop.scenario import load_scenario, parse_scenario

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def test_run_experiment_hands_each_run_to_the_engine_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with_plugins(monkeypatch, plugins.ENGINES, fake="helpers:FAKE_ENGINE")  # not parallel
    meta = run_experiment("reference", "random,offline", 1, tmp_path, time_scale=0.02, jobs=2, show_progress=False,
                          engine="fake")
    runs = [json.loads(line) for line in (tmp_path / "fake" / "runs.jsonl").read_text().splitlines()]
    # Online added, and first: Offline of seed 1 waits for the Online run of seed 2, its source
    assert [(r["method"], r["seed"]) for r in runs] == [("online", 1), ("online", 2), ("random", 1), ("offline", 1)]
    assert {(r["scenario"], r["time_scale"], r["checkpoint_dir"]) for r in runs} == {
        ("reference", 0.02, str(tmp_path / "checkpoints"))}
    assert all(a["end"] <= b["start"] for a, b in pairwise(runs))  # one at a time although jobs=2
    assert meta["engine"] == "fake" and meta["offline_sources"] == {"1": 2}
    assert [(r["method"], r["seed"], r.get("reported", True)) for r in meta["runs"]] == [
        ("offline", 1, True), ("online", 1, True), ("online", 2, False), ("random", 1, True)]
    with (tmp_path / "tasks.csv").open() as fh:
        assert {(r["method"], r["seed"]) for r in csv.DictReader(fh)} == {("online", "1"), ("random", "1"), ("offline", "1")}


def test_offline_from_another_scenario_deploys_the_agents_of_online_runs_on_that_scenario(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with_plugins(monkeypatch, plugins.ENGINES, fake="helpers:FAKE_ENGINE")
    meta = run_experiment("reference", "offline-from-spider", 1, tmp_path, time_scale=0.02, show_progress=False,
                          engine="fake")
    runs = [json.loads(line) for line in (tmp_path / "fake" / "runs.jsonl").read_text().splitlines()]
    # no Online of the run's own scenario: the source is Online on spider, seed 2, its agents apart from any other
    assert [(r["method"], r["seed"], r["scenario"], r["checkpoint_dir"]) for r in runs] == [
        ("online@spider", 2, "spider", str(tmp_path / "checkpoints" / "spider")),
        ("offline-from-spider", 1, "reference", str(tmp_path / "checkpoints" / "spider"))]
    assert [(r["method"], r["seed"], r.get("reported", True)) for r in meta["runs"]] == [
        ("offline-from-spider", 1, True), ("online@spider", 2, False)]
    assert [(m["name"], m["label"], m["trained_on"]) for m in meta["methods"]] == [
        ("offline-from-spider", "Offline (from spider)", "spider")]
    with (tmp_path / "tasks.csv").open() as fh:
        assert {r["method"] for r in csv.DictReader(fh)} == {"offline-from-spider"}


def test_offline_from_a_scenario_its_agents_cannot_fit_or_from_its_own_fails_before_anything_is_written(
        tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="offline-from-spider: a d3qn agent of scenario 'spider' does not fit"):
        run_experiment("reference", "offline-from-spider", 1, tmp_path / "a", time_scale=0.02, show_progress=False,
                       overrides={"agent.hidden": 128})
    with pytest.raises(ValueError, match="offline-from-paper: the agents of scenario 'paper' read their observations "
                                         "otherwise \\(agent.server_feature_order: 'rate_load_uplink' against "
                                         "'load_rate_uplink'\\)"):
        run_experiment("reference", "offline-from-paper", 1, tmp_path / "d", show_progress=False)
    with pytest.raises(ValueError, match="the run's own scenario is `offline`"):
        run_experiment("reference", "offline-from-reference", 1, tmp_path / "b", show_progress=False)
    with pytest.raises(ValueError, match="unknown scenario|no scenario|nope"):
        run_experiment("reference", "offline-from-nope", 1, tmp_path / "c", show_progress=False)
    assert not any((tmp_path / d).exists() for d in "abcd")


def test_overrides_reach_every_run_as_one_scenario_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with_plugins(monkeypatch, plugins.ENGINES, fake="helpers:FAKE_ENGINE")
    meta = run_experiment("reference", "online", 1, tmp_path, time_scale=0.02, show_progress=False, engine="fake",
                          overrides={"twin.sync_carries": "weights", "phases.1.vehicles": 70})
    runs = [json.loads(line) for line in (tmp_path / "fake" / "runs.jsonl").read_text().splitlines()]
    assert {r["scenario"] for r in runs} == {str((tmp_path / "scenario.yaml").resolve())}
    written = load_scenario(tmp_path / "scenario.yaml")
    assert (written.twin.sync_carries, written.phases[1].vehicles) == ("weights", 70)
    assert meta["overrides"] == {"twin.sync_carries": "weights", "phases.1.vehicles": 70}
    assert meta["resolved_scenario"]["phases"][1]["vehicles"] == 70


def test_an_unknown_engine_fails_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(plugins.PluginError, match="unknown engine 'warp'"):
        run_experiment("reference", "online", 1, tmp_path / "o", engine="warp")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_experiment_all_methods_end_to_end(tmp_path: Path) -> None:
    rc = cli.main(["experiment", "--scenario", "reference", "--methods", "all", "--time-scale", "0.05",
                   "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    sc = load_scenario("reference").scaled(0.05)

    # tasks.csv
    with (tmp_path / "tasks.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert {"method", "seed", "sim_time", "vehicle", "task_id", "action", "latency_s", "phase"} <= set(
            reader.fieldnames)
        rows = list(reader)
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    assert set(by_method) == set(TABLE_I)
    for m, rs in by_method.items():
        assert len(rs) > 500, m
        assert {r["seed"] for r in rs} == {"1"}
        assert {int(r["phase"]) for r in rs} == {0, 1, 2, 3}, m
        for r in rs:
            assert int(r["phase"]) == sc.phase_index(float(r["sim_time"]))
            assert 0 <= int(r["action"]) < sc.n_actions
            assert float(r["latency_s"]) > 0
    # the same tasks for every method: the vehicles' streams do not depend on the decisions
    tasks_of = {m: [(r["sim_time"], r["vehicle"], r["demand_cycles"], r["data_bits"]) for r in rs]
                for m, rs in by_method.items()}
    assert all(t == tasks_of["random"] for t in tasks_of.values())
    # learning D3QN methods take identical decisions until a twin first changes an agent (first sync >= 27 s)
    early = {m: [r["action"] for r in by_method[m] if float(r["sim_time"]) < 26.9]
             for m in ("online", "dt-k1", "dt-k2", "dt-k4", "dt-multi-k1", "dt-multi-k2", "exploit-250",
                       "exploit-500")}
    assert len(early["online"]) > 50
    assert all(a == early["online"] for a in early.values())
    # random: local with probability 1/21, otherwise uniform over the 16 servers
    acts = np.array([int(r["action"]) for r in by_method["random"]])
    assert 0.015 < (acts == 0).mean() < 0.09
    assert len(np.unique(acts)) == 17

    # table.md: one line per method
    table = (tmp_path / "table.md").read_text()
    ours = table.split("## Paper Table I")[0]
    for spec in parse_methods("all"):
        assert sum(line.startswith(f"| {spec.label} |") for line in ours.splitlines()) == 1, spec.label

    for png in ("phase_means.png", "trajectory.png"):
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000

    # run.json
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["seeds"] == [1]
    assert meta["time_scale"] == 0.05
    assert {"numpy", "torch", "libsumo", "python", "twinloop"} <= set(meta["versions"])
    assert meta["versions"]["numpy"] == np.__version__
    resolved = parse_scenario(meta["resolved_scenario"])
    assert resolved == sc
    runs = {r["method"]: r for r in meta["runs"] if r.get("reported", True)}
    assert set(runs) == set(TABLE_I)
    assert [(r["method"], r["seed"]) for r in meta["runs"] if not r.get("reported", True)] == [("online", 2)]
    for m, r in runs.items():
        assert r["seed"] == 1 and r["wall_s"] > 0
        assert r["tasks"] == len(by_method[m])
    for m in ("random", "online", "offline"):
        assert runs[m]["events"] == [] and runs[m]["twin"] == []
    for spec in parse_methods("all"):
        if spec.k is None:
            continue
        events = runs[spec.name]["events"]
        kinds = [e["kind"] for e in events]
        assert set(kinds) <= {"trigger", "sync", "skipped"}
        assert "trigger" in kinds and "sync" in kinds, spec.name
        triggers = [e for e in events if e["kind"] in ("trigger", "skipped")]
        assert len(triggers) == len(sc.trigger_times(spec.k))
        for e, tt in zip(triggers, sc.trigger_times(spec.k), strict=True):
            assert tt - 1e-9 <= e["time_s"] < tt + sc.step_s  # on the first tick at or after the trigger time
        t_dt = spec.t_dt_s * 0.05 if spec.t_dt_s is not None else sc.twin.t_dt_s
        n_scen = len(sc.twin.multi_scenarios) if spec.multi else 1
        delay = n_scen * t_dt / sc.twin.speedup
        pending = None
        for e in events:
            if e["kind"] == "trigger":
                assert pending is None
                assert e["agents"] > 0  # in the snapshot
                pending = e["time_s"]
            elif e["kind"] == "sync":
                assert pending is not None
                assert e["time_s"] - pending == pytest.approx(delay, abs=sc.step_s)
                assert e["agents"] > 0
                pending = None
        n_sync = kinds.count("sync")
        assert len(runs[spec.name]["twin"]) == n_sync
        for tw in runs[spec.name]["twin"]:
            assert tw["sim_s"] == pytest.approx(n_scen * t_dt)
            assert len(tw["scenarios"]) == n_scen

    # the twin helps: the multi-scenario twin (k=2) ends far below Random and Online in phase 3
    def mean(m: str, phase: int) -> float:
        return float(np.mean([float(r["latency_s"]) for r in by_method[m] if int(r["phase"]) == phase]))

    assert mean("dt-multi-k2", 3) < 0.5 * mean("random", 3)
    assert mean("dt-multi-k2", 3) < 0.5 * mean("online", 3)
    assert mean("random", 2) > mean("random", 0)  # the degraded servers show
    assert (tmp_path / "checkpoints" / "online-seed1.msgpack").exists()


def test_an_unknown_or_non_learning_policy_fails_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown policy 'nope'.*registered policies: d3qn"):
        run_experiment("reference", "online", 1, tmp_path / "a", time_scale=0.02, show_progress=False, policy="nope")
    with pytest.raises(ValueError, match="does not learn"):
        run_experiment("reference", "online", 1, tmp_path / "b", time_scale=0.02, show_progress=False,
                       policy="local-only")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


RAISING_POLICY = '''
from twinloop.baselines import LocalOnly


class Raising(LocalOnly):
    learns = True

    def act(self, slots, obs):
        raise RuntimeError("this plug-in cannot decide")
'''


def test_a_plugin_that_raises_fails_its_run_with_the_traceback_and_the_other_runs_finish(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    site = tmp_path / "site"  # an installed distribution, as pip leaves one: its module and its entry point
    (site / "raising_policy-0.dist-info").mkdir(parents=True)
    (site / "raising_policy.py").write_text(RAISING_POLICY)
    (site / "raising_policy-0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: raising-policy\n"
                                                                  "Version: 0\n")
    (site / "raising_policy-0.dist-info" / "entry_points.txt").write_text(
        "[twinloop.policies]\nraising = raising_policy:Raising\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", str(site))  # the run's worker processes find it too
    meta = run_experiment("reference", "online,local-only", 1, tmp_path / "out", time_scale=0.02,
                          show_progress=False, policy="raising")
    [failed] = meta["failed_runs"]
    assert (failed["method"], failed["error"]) == ("online", "RuntimeError: this plug-in cannot decide")
    assert "raising_policy.py" in failed["traceback"] and "in act" in failed["traceback"]
    assert [r["method"] for r in meta["runs"]] == ["local-only"]
    assert json.loads((tmp_path / "out" / "run.json").read_text())["failed_runs"] == meta["failed_runs"]
