"""twinloop.results: keeping an experiment compactly under results/ and regenerating RESULTS.md from it alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from twinloop import cli, report
from twinloop.experiment import write_outputs
from twinloop.inprocess import MethodResult
from twinloop.methods import parse_methods
from twinloop.records import TaskRecord
from twinloop.results import (
    ResultsError,
    binned_means,
    detection_lines,
    keep,
    load,
    table_lines,
    write_results_md,
)
from twinloop.scenario import load_scenario, with_overrides
from twinloop.world import draw_outages


def _experiment(out: Path, seeds: list[int], methods: str = "online,dt-k1,random", scale: float = 0.1,
                shifts: dict[str, float] | None = None, overrides: dict | None = None) -> Path:
    """Online, DT k=1 and Random: DT 1 s below Online in phase 1 on every seed's common draws (`shifts`: other
    offsets); `dt-detect` detects each phase change 20 s late and raises one false alarm at 10 s."""
    base = with_overrides(load_scenario("reference"), overrides) if overrides else load_scenario("reference")
    sc = base.scaled(scale)
    specs = parse_methods(methods)
    results = {}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        times = np.sort(rng.uniform(0, sc.duration_s, 400))
        common = rng.exponential(4.0 * seed, times.size)
        for spec in specs:
            shift = ({"online": 0.0, "dt-k1": -1.0, "random": 20.0, "dt-detect": -0.5} | (shifts or {}))[spec.name]
            records = []
            for i, t in enumerate(times):
                phase = max(p for p, ph in enumerate(sc.phases) if ph.start_s <= t)
                t = round(t / sc.step_s) * sc.step_s
                latency = common[i] + 5.0 + (shift if phase == 1 or spec.name == "random" else 0.0)
                records.append(TaskRecord(t, f"veh{i % 7:04d}", i, 0, 1e9, 1e6, 1, float(latency), phase))
            events = [{"kind": "detected", "time_s": t, "feature": "demand", "change": 0.5}
                      for t in [10.0, *(p.start_s + 20.0 for p in sc.phases[1:])]] if spec.detect else []
            results[(spec.name, seed)] = MethodResult(spec.name, seed, records, events, 1.0)
    write_outputs(base, sc, specs, seeds, results, out, scale, 60.0, overrides=overrides)
    return out


@pytest.fixture(scope="module")
def experiment(tmp_path_factory) -> Path:
    return _experiment(tmp_path_factory.mktemp("exp"), [1, 2, 3])


def test_kept_results_hold_every_task_and_the_runs_metadata(experiment: Path, tmp_path: Path) -> None:
    kept = keep([experiment], tmp_path / "exp")
    tasks, meta = load(tmp_path / "exp")
    full = report.read_tasks_csv(experiment / "tasks.csv")
    assert len(tasks["latency_s"]) == len(full["latency_s"]) == 3 * 3 * 400
    order = np.lexsort((full["task_id"], full["seed"], [["online", "dt-k1", "random"].index(m) for m in full["method"]]))
    for col in ("method", "seed", "phase", "phase_name"):
        assert (tasks[col] == full[col][order]).all(), col
    assert np.allclose(tasks["sim_time"], full["sim_time"][order])
    assert np.allclose(tasks["latency_s"], full["latency_s"][order], rtol=1e-7)  # float32 is what is kept
    assert meta["seeds"] == [1, 2, 3] and meta["kept"]["from"][0]["commit"] == meta["commit"]
    assert kept["kept"]["runs"][0] == {"method": "online", "seed": 1}
    assert sum(f.stat().st_size for f in (tmp_path / "exp").glob("*.tasks.npz")) < 40_000


def test_report_regenerates_tables_claims_and_figures_from_results_alone(experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")
    (root / "NOTES.md").write_text("## Discussion\n\nWritten by hand.\n")
    out = tmp_path / "docs" / "RESULTS.md"
    assert cli.main(["report", str(root), "--out", str(out)]) == 0
    md = out.read_text()
    online = next(line for line in md.splitlines() if line.startswith("| Online |"))
    assert online.count("±") == 12 and "(18.29)" in online  # 4 phases x 3 statistics, the paper's phase-1 mean
    assert "Tasks per phase (mean over seeds):" in md
    dt = next(line for line in md.splitlines() if line.startswith("| DT (k=1) lowers the phase-1 mean"))
    assert "**holds**" in dt and "-1.00 ± 0.00 s" in dt  # the same 1 s on every seed's common draws
    assert "| -8.11 s | < 0.001 | < 0.001 |" in dt  # the paper's 10.19 - 18.29 s, the raw and the Holm p
    same = next(line for line in md.splitlines() if "phase-2 mean against Online" in line)
    assert "| -1.33 s | 1.000 | 1.000 | **excludes the paper's effect** |" in same  # exactly 0 on every seed
    assert "Offline is worse" not in md  # a claim about a method this grid did not run is left out
    assert "Written by hand." in md and "int(n*q)" in md
    for fig in ("reference-inprocess-phase-means.png", "reference-inprocess-over-time.png"):
        assert (tmp_path / "docs" / "results" / fig).stat().st_size > 10_000


def test_a_paper_cell_outside_the_prediction_interval_of_one_run_is_marked_and_counted() -> None:
    # every cell's per-seed values are 1, 2, 3 (mean 2, sd 1): one more run lies in 2 +- 4.3027 x sqrt(4/3)
    phases = ["warmup", "phase1", "phase2", "phase3"]
    stats = {(m, s, p): {"n": 10, "mean": float(s), "p90": float(s), "p99": float(s)}
             for m in ("online", "offline-reference") for s in (1, 2, 3) for p in phases}
    paper = {"Online": [6.9, 7.0, -2.9, *[2.0] * 9], "Offline": [7.0] * 12}
    lines = table_lines(stats, ["online", "offline-reference"], phases, {"online": "Online"}, paper)
    online = lines[2].split(" | ")
    assert online[1:4] == ["2.00 ± 2.48 (6.90)", "2.00 ± 2.48 (7.00†)", "2.00 ± 2.48 (-2.90)"]
    assert lines[3].count("†") == 12  # Offline (reference), against the paper's Offline row
    count = next(line for line in lines if line.startswith("Paper cells"))
    assert "from these 3 seeds" in count and "**11 of 12** (Online 11/12)" in count
    assert count.endswith("; offline-reference against the paper's Offline row: 0 of 12.")


def test_report_refuses_a_folder_without_kept_results_and_writes_nothing(tmp_path: Path, capsys) -> None:
    (tmp_path / "results" / "broken").mkdir(parents=True)
    (tmp_path / "results" / "broken" / "run.json").write_text(json.dumps({}))
    out = tmp_path / "docs" / "RESULTS.md"
    with pytest.raises(ResultsError, match="tasks.npz"):
        write_results_md(tmp_path / "results", out)
    assert not (tmp_path / "docs").exists()
    assert cli.main(["report", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no kept results" in capsys.readouterr().err
    with pytest.raises(ResultsError, match="not a finished experiment"):
        keep([tmp_path], tmp_path / "kept")
    assert not (tmp_path / "kept").exists()


def test_experiments_of_one_grid_are_kept_as_one(experiment: Path, tmp_path: Path) -> None:
    more = _experiment(tmp_path / "more", [4, 5])
    kept = keep([experiment, more], tmp_path / "both")
    tasks, meta = load(tmp_path / "both")
    assert meta["seeds"] == [1, 2, 3, 4, 5] and sorted(set(tasks["seed"].tolist())) == [1, 2, 3, 4, 5]
    assert [f["seeds"] for f in kept["kept"]["from"]] == [[1, 2, 3], [4, 5]] and meta["wall_s_total"] == 120.0
    with pytest.raises(ResultsError, match="more than one folder"):
        keep([experiment, more, experiment], tmp_path / "twice")
    other = _experiment(tmp_path / "other", [6], methods="online,random")
    with pytest.raises(ResultsError, match="methods differs"):
        keep([experiment, other], tmp_path / "mixed")
    assert not (tmp_path / "twice").exists() and not (tmp_path / "mixed").exists()


def test_the_references_traces_are_drawn_next_to_full_length_runs_only(experiment: Path, tmp_path: Path) -> None:
    ref = tmp_path / "reference"
    ref.mkdir()
    (ref / "online.csv").write_text("sim_time,vid,latency_s\n1.0,init_1,3.5\n700.0,init_2,9.0\n")
    keep([experiment], tmp_path / "scaled" / "a")
    write_results_md(tmp_path / "scaled", tmp_path / "d1" / "RESULTS.md", ref)
    assert "no reference traces" in (tmp_path / "d1" / "RESULTS.md").read_text()  # a 0.1-length grid
    keep([_experiment(tmp_path / "full", [1, 2], scale=1.0)], tmp_path / "long" / "a")
    write_results_md(tmp_path / "long", tmp_path / "d2" / "RESULTS.md", ref)
    assert "dashed: the reference's own runs (online.csv)" in (tmp_path / "d2" / "RESULTS.md").read_text()


def test_binned_means() -> None:
    t = np.array([10.0, 20.0, 150.0, 999.0])
    means = binned_means(t, np.array([1.0, 3.0, 5.0, np.nan]), 100.0, 3)
    assert means[0] == 2.0 and means[1] == 5.0 and np.isnan(means[2])


def test_seeds_are_added_to_a_kept_grid_only_when_asked(experiment: Path, tmp_path: Path) -> None:
    dest = tmp_path / "grid"
    keep([experiment], dest)
    more = _experiment(tmp_path / "more", [4, 5])
    before = (dest / "seed1.tasks.npz").read_bytes()
    with pytest.raises(ResultsError, match="pass --add"):
        keep([more], dest)
    with pytest.raises(ResultsError, match="more than one folder"):
        keep([experiment], dest, add=True)
    with pytest.raises(ResultsError, match="methods differs"):
        keep([_experiment(tmp_path / "other", [6], methods="online,random")], dest, add=True)
    with pytest.raises(ResultsError, match="keeps nothing yet"):
        keep([more], tmp_path / "new", add=True)
    assert json.loads((dest / "run.json").read_text())["seeds"] == [1, 2, 3] and not (dest / "seed4.tasks.npz").exists()
    assert cli.main(["keep", str(more), str(dest), "--add"]) == 0
    tasks, meta = load(dest)
    assert meta["seeds"] == [1, 2, 3, 4, 5] and sorted(set(tasks["seed"].tolist())) == [1, 2, 3, 4, 5]
    assert [f["seeds"] for f in meta["kept"]["from"]] == [[1, 2, 3], [4, 5]] and meta["wall_s_total"] == 120.0
    assert len(tasks["latency_s"]) == 5 * 3 * 400 and (dest / "seed1.tasks.npz").read_bytes() == before


def test_an_ablation_is_paired_seed_by_seed_with_the_grid_it_is_kept_against(experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")
    clone = _experiment(tmp_path / "clone", [1, 2, 3], methods="online", shifts={"online": -0.25},
                        overrides={"vehicles.newcomer_init": "clone"})
    with pytest.raises(ResultsError, match="time_scale"):
        keep([clone], root / "x", against=_kept(tmp_path / "full", scale=1.0))
    keep([clone], root / "ablation-clone", against=root / "reference-inprocess")
    out = tmp_path / "RESULTS.md"
    write_results_md(root, out)
    md = out.read_text()
    assert "Scenario `reference` with `vehicles.newcomer_init=clone`" in md
    vs_online = next(line for line in md.splitlines() if line.startswith("| Online (ablation-clone) - Online ("))
    assert vs_online.split(" | ")[1:4] == ["3", "-0.25 ± 0.00 (-2 %) **lower**", "-0.25 ± 0.00 (-1 %) **lower**"]
    vs_dt = next(line for line in md.splitlines() if line.startswith("| Online (ablation-clone) - DT k=1"))
    assert "+0.75 ± 0.00" in vs_dt and "**higher**" in vs_dt  # DT k=1 is 1 s lower in phase 1
    (root / "reference-inprocess" / "run.json").unlink()
    (root / "reference-inprocess" / "seed1.tasks.npz").unlink()
    with pytest.raises(ResultsError, match="not under"):
        write_results_md(root, out)


def test_baselines_kept_against_a_grid_on_its_seeds_are_rows_of_its_table(experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")
    bound = _experiment(tmp_path / "bound", [1, 2, 3], methods="greedy-oracle", shifts={"greedy-oracle": -3.0})
    keep([bound], root / "reference-baselines", against=root / "reference-inprocess")
    fewer = _experiment(tmp_path / "fewer", [1, 2], methods="local-only", shifts={"local-only": 0.0})
    keep([fewer], root / "reference-local", against=root / "reference-inprocess")
    out = tmp_path / "RESULTS.md"
    write_results_md(root, out)
    grid = out.read_text().split("## reference-inprocess")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0][2:]: line.split(" | ") for line in grid.splitlines() if line.startswith("| ")}
    assert "Greedy oracle (reference-baselines)" in rows  # same seeds: next to the grid's own rows
    assert not any(label.startswith("Local only") for label in rows)  # other seeds: only in its own section
    online, oracle = rows["Online"], rows["Greedy oracle (reference-baselines)"]
    assert float(oracle[4].split()[0]) == pytest.approx(float(online[4].split()[0]) - 3.0, abs=0.011)  # phase 1


def test_twin_bias_folders_make_a_sensitivity_curve_of_dt_k1_against_the_grids_online(
        experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")  # DT k=1 is 1 s below Online in phase 1 on every seed
    for factor, shift in ((0.5, 2.0), (1.5, -0.5)):  # a twin at half the RSU rate hurts; at 1.5 it still helps
        run = _experiment(tmp_path / f"bias-{factor}", [1, 2, 3], methods="dt-k1", shifts={"dt-k1": shift},
                          overrides={"twin.bias.server_rate": factor})
        keep([run], root / f"bias-rate-{factor}", against=root / "reference-inprocess")
    noisy = _experiment(tmp_path / "two", [1, 2], methods="dt-k1", overrides={"twin.bias.server_rate": 0.75})
    keep([noisy], root / "bias-rate-two-seeds", against=root / "reference-inprocess")  # other seeds: not a point
    out = tmp_path / "RESULTS.md"
    written = write_results_md(root, out)
    section = out.read_text().split("## How wrong may the twin be?")[1]
    rows = [line.split(" | ") for line in section.splitlines() if line.startswith("| ") and "folder" not in line]
    assert [(r[0], r[1]) for r in rows] == [("| 0.5", "bias-rate-0.5"), ("| 1", "reference-inprocess"),
                                            ("| 1.5", "bias-rate-1.5")]
    assert [r[2].split(" (")[0] for r in rows] == ["+2.00 ± 0.00", "-1.00 ± 0.00", "-0.50 ± 0.00"]  # phase 1
    assert "**hurts**" in rows[0][2] and "**helps**" in rows[1][2] and "**helps**" in rows[2][2]
    assert "Helps (the whole interval below 0) at factors: phase1 1, 1.5;" in section
    assert "Hurts at: phase1 0.5;" in section
    assert (tmp_path / "results" / "twin-bias-sensitivity.png") in written


def test_an_estimated_twin_kept_against_a_grid_is_a_row_against_its_online_and_its_oracle(
        experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")  # DT k=1 is 1 s below Online in phase 1 on every seed
    run = _experiment(tmp_path / "est", [1, 2, 3], methods="dt-k1", shifts={"dt-k1": -0.5},
                      overrides={"twin.knowledge": "estimated"})
    keep([run], root / "twin-estimated", against=root / "reference-inprocess")
    out = tmp_path / "RESULTS.md"
    write_results_md(root, out)
    section = out.read_text().split("## The estimated twin on each grid")[1].split("\n## ")[0]
    row = next(line.split(" | ") for line in section.splitlines() if "| phase1 |" in line)
    assert row[:4] == ["| reference-inprocess", "twin-estimated", "3", "phase1"]
    assert row[4].startswith("-0.50 ± 0.00") and "**lower**" in row[4]  # it still helps, by half as much
    assert row[5].startswith("+0.50 ± 0.00") and "**higher**" in row[5]


def test_each_twin_jobs_prediction_is_scored_against_the_window_after_its_sync(experiment: Path,
                                                                              tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")
    meta_file = root / "reference-inprocess" / "run.json"
    meta = json.loads(meta_file.read_text())
    tasks, _ = load(root / "reference-inprocess")
    sync_t, window = 60.0, 20.0  # phase 1 of the fixture's scaled reference (50-150 s)
    for run in (r for r in meta["runs"] if r["method"] == "dt-k1"):
        sel = (tasks["method"] == "dt-k1") & (tasks["seed"] == run["seed"]) & (tasks["sim_time"] >= sync_t) & \
            (tasks["sim_time"] < sync_t + window)
        realised = float(tasks["latency_s"][sel].mean())
        run["events"] = [{"kind": "sync", "time_s": sync_t, "job": f"j{run['seed']}", "agents": 3}]
        run["twin"] = [{"job_id": f"j{run['seed']}", "trigger": 0, "sim_s": 1.0, "wall_s": 1.0, "scenarios": [],
                        "prediction": {"window_s": window, "tasks": 9, "mean": realised / 1.1, "p90": 1.0,
                                       "p99": 1.0}}]
    meta_file.write_text(json.dumps(meta))
    out = tmp_path / "RESULTS.md"
    written = write_results_md(root, out)
    section = out.read_text().split("## Are the twin's predictions right?")[1]
    row = next(line.split(" | ") for line in section.splitlines() if line.startswith("| reference-inprocess"))
    assert row[1:4] == ["DT k=1 (T_DT=500)", "phase1", "3"]
    assert row[6] == "1.10 ± 0.00" and row[7] == "3 of 3"  # realised 10 % above predicted on every job
    assert (tmp_path / "results" / "twin-calibration.png") in written


def _kept(folder: Path, scale: float) -> Path:
    keep([_experiment(folder.with_name(folder.name + "-run"), [1], scale=scale)], folder)
    return folder


def test_the_detector_is_judged_against_the_phase_changes(tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([_experiment(tmp_path / "exp", [1, 2], methods="online,dt-k1,dt-detect")], root / "detect")
    out = tmp_path / "RESULTS.md"
    written = write_results_md(root, out)
    md = out.read_text()
    # 3 changes x 2 seeds, 20 s late; a random detector's 4 alarms in 350 s: each span 100 s, 1 - (5/7)^4 = 74 %
    assert "| phase change | 6 | 6 (100 %) | 74 % | 6 (100 %) | 74 % | 20.0 / 20.0 | 20.0 ± 0.0 |" in md
    assert "False alarms: 2 in 2 runs (1.0 per run), at 10, 10 s; feature matched 2. Features that fired: demand 8." in md
    vs_k1 = next(line for line in md.splitlines() if line.startswith("| DT detect (T_DT=500) - DT k=1"))
    assert vs_k1.split(" | ")[1:3] == ["2", "+0.50 ± 0.00 (+5 %) **higher**"]  # phase 1: -0.5 against -1
    assert tmp_path / "results" / "detect-dt-detect-delays.png" in written


def test_a_detection_by_a_feature_the_change_does_not_move_is_not_credited_when_matched(tmp_path: Path) -> None:
    sc = load_scenario("outages").scaled(0.1)
    outages = draw_outages(sc, 1)
    events = [{"kind": "detected", "time_s": 60.0, "feature": "vehicles"},  # the phase change at 50 s
              {"kind": "detected", "time_s": outages[0].start_s + 5.0, "feature": "arrival_rate"},  # noise
              {"kind": "detected", "time_s": outages[0].start_s + 9.0, "feature": "capacity"},
              {"kind": "detected", "time_s": outages[1].end_s + 1.0, "feature": "latency"}]
    meta = {"resolved_scenario": json.loads(sc.model_dump_json()),
            "runs": [{"method": "dt-detect", "seed": 1, "events": events}]}
    lines = detection_lines(meta, "dt-detect", tmp_path / "delays.png")
    row = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in lines if line.startswith("| ")}
    assert row["phase change"][1:4:2] == ["1 (100 %)", "1 (100 %)"]
    assert row["outage start"][1:4:2] == ["1 (25 %)", "1 (25 %)"] and row["outage start"][5] == "5.0 / 9.0"
    assert row["outage end"][1:4:2] == ["1 (25 %)", "0 (0 %)"]
    assert row["all"][1:4:2] == ["3 (33 %)", "2 (22 %)"]
    assert any("; feature matched 2. Features that fired: arrival_rate 1, capacity 1, latency 1, vehicles 1." in line
               for line in lines)


def test_a_detector_is_paired_with_the_oracle_and_schedules_kept_against_its_grid(tmp_path: Path) -> None:
    """Other folders kept against the same grid of the same world (not an ablation's) give the detector its
    oracle and a schedule of another k; each comparison's twin jobs per run are stated."""
    root = tmp_path / "results"
    keep([_experiment(tmp_path / "grid", [1, 2, 3], methods="online,dt-k1,dt-k4", shifts={"dt-k4": -0.8})],
         root / "reference-inprocess")
    for name, methods, shift, overrides, syncs in [
            ("reference-detect", "dt-detect", -0.5, None, [2, 3, 4]),
            ("reference-dt-oracle", "dt-oracle", -0.75, None, [3, 3, 3]),
            ("ablation-clone", "dt-k1", 0.0, {"vehicles.newcomer_init": "clone"}, [3, 3, 3])]:
        run = _experiment(tmp_path / name, [1, 2, 3], methods=methods, shifts={methods: shift}, overrides=overrides)
        meta = json.loads((run / "run.json").read_text())
        for r, n in zip(meta["runs"], syncs, strict=True):
            r["events"] += [{"kind": "sync", "time_s": 100.0 + i, "job": f"j{i}", "agents": 5} for i in range(n)]
        (run / "run.json").write_text(json.dumps(meta))
        keep([run], root / name, against=root / "reference-inprocess")
    out = tmp_path / "RESULTS.md"
    write_results_md(root, out)
    section = out.read_text().split("## reference-detect")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0]: line.split(" | ")[1:3] for line in section.splitlines() if " - " in line}
    detect = "| DT detect (T_DT=500) (reference-detect) - "
    assert rows[detect + "DT oracle (T_DT=500) (reference-dt-oracle)"] == ["3", "+0.25 ± 0.00 (+2 %) **higher**"]
    assert rows[detect + "DT k=4 (T_DT=500) (reference-inprocess)"] == ["3", "+0.30 ± 0.00 (+3 %) **higher**"]
    assert detect + "DT k=1 (T_DT=500) (reference-inprocess)" in rows and "ablation-clone" not in section
    assert ("Twin jobs that synced per run (mean, fewest-most over seeds): DT detect (T_DT=500) (reference-detect) "
            "3.0 (2-4); DT oracle (T_DT=500) (reference-dt-oracle) 3.0.") in section


def test_a_grid_of_another_engine_is_compared_task_by_task(experiment: Path, tmp_path: Path) -> None:
    root = tmp_path / "results"
    keep([experiment], root / "reference-inprocess")
    services = _experiment(tmp_path / "services", [1], methods="online,dt-k1,random", shifts={"dt-k1": -0.75})
    meta = json.loads((services / "run.json").read_text())
    (services / "run.json").write_text(json.dumps({**meta, "engine": "services"}))
    keep([services], root / "reference-services", against=root / "reference-inprocess")
    out = tmp_path / "RESULTS.md"
    write_results_md(root, out)
    md = out.read_text()
    assert "### Task by task against reference-inprocess (engine `inprocess`)" in md
    assert "| Online | 1 | 400 / 400 | **yes** | 0 |" in md and "| Random | 1 | 400 / 400 | **yes** | 0 |" in md
    assert "| DT k=1 (T_DT=500) | 1 | 400 / 400 | **no** | 0.25 |" in md  # phase 1 differs by 0.25 s
    assert "Paired per-seed differences" not in md.split("## reference-services")[1]  # not across engines


def test_a_scenario_or_method_field_added_at_its_default_keeps_one_grid(experiment: Path, tmp_path: Path) -> None:
    more = _experiment(tmp_path / "more", [4])
    meta = json.loads((more / "run.json").read_text())
    del meta["resolved_scenario"]["twin"]["physical_while_training"]  # as an older version wrote it
    for m in meta["methods"]:
        del m["detect"]
    (more / "run.json").write_text(json.dumps(meta))
    assert keep([experiment, more], tmp_path / "both")["seeds"] == [1, 2, 3, 4]
    meta["resolved_scenario"]["twin"]["speedup"] = 50.0
    (more / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ResultsError, match="resolved_scenario differs"):
        keep([experiment, more], tmp_path / "other")
