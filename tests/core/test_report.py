"""Tests for twinloop.report: lossless CSV, phase statistics, tables and plots."""

import csv
import math

import numpy as np
import pytest

from twinloop import report
from twinloop.latency import percentile_rank
from twinloop.report import (
    TASK_COLUMNS,
    ci95_half_width,
    paper_table_i,
    phase_table,
    plot_phase_means,
    plot_trajectory,
    read_tasks_csv,
    write_table,
    write_tasks_csv,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PHASES = ["Warmup", "Phase 1"]


def _row(method, seed, t, latency, phase, task_id=0):
    return {"method": method, "seed": seed, "sim_time": t, "vehicle": f"veh{task_id % 3}", "task_id": task_id,
            "template": task_id % 2, "demand_cycles": 1.0e9 / 3.0, "data_bits": 8.0e6 * math.pi, "action": 1,
            "latency_s": latency, "phase": phase, "phase_name": PHASES[phase]}


def _as_tasks(rows):
    return {col: np.array([r[col] for r in rows]) for col in TASK_COLUMNS}


def test_csv_round_trip_is_lossless(tmp_path):
    rng = np.random.default_rng(0)
    rows = [_row("Online", s, float(rng.uniform(0, 3000)), float(rng.exponential(5.0)), int(rng.integers(0, 2)),
                 task_id=i) for i, s in enumerate([0, 0, 1, 1, 2])]
    rows[0]["latency_s"] = float("inf")
    rows[1]["sim_time"] = np.float64(0.1) + np.float64(0.2)  # numpy scalar, not a "nice" decimal
    path = tmp_path / "tasks.csv"
    write_tasks_csv(path, rows)

    with path.open() as fh:
        assert next(csv.reader(fh)) == TASK_COLUMNS
    back = read_tasks_csv(path)
    assert back["latency_s"].dtype == np.float64 and back["seed"].dtype == np.int64
    assert back["method"].dtype.kind == "U" and back["phase_name"].dtype.kind == "U"
    for col in TASK_COLUMNS:
        expected = np.array([r[col] for r in rows])
        if col in report.FLOAT_COLUMNS:
            assert back[col].tobytes() == expected.astype(np.float64).tobytes(), col  # bit-identical
        else:
            assert back[col].tolist() == expected.tolist(), col
    assert len(path.read_text().splitlines()) == len(rows) + 1


def test_phase_table_single_seed():
    rows = [_row("A", 0, float(i), float(i + 1), 0, i) for i in range(10)]  # A warmup: 1..10
    rows += [_row("A", 0, 100.0 + i, 2.0 * (i + 1), 1, i) for i in range(5)]  # A phase 1: 2,4,6,8,10
    rows += [_row("A", 0, 200.0, float("nan"), 1, 99)]
    rows += [_row("B", 0, float(i), 3.0, 0, i) for i in range(4)]  # B warmup only
    table = phase_table(_as_tasks(rows), ["B", "A"], PHASES)

    assert [(r["method"], r["phase"]) for r in table] == [("B", "Warmup"), ("B", "Phase 1"),
                                                          ("A", "Warmup"), ("A", "Phase 1")]
    b_warm, b_p1, a_warm, a_p1 = table
    assert (a_warm["n"], a_warm["mean"], a_warm["p90"], a_warm["p99"]) == (10, 5.5, 10.0, 10.0)
    assert (a_p1["n"], a_p1["n_nonfinite"], a_p1["mean"], a_p1["p90"]) == (5, 1, 6.0, 10.0)
    assert (b_warm["n"], b_warm["mean"], b_warm["p90"], b_warm["seeds"]) == (4, 3.0, 3.0, 1)
    assert b_p1["n"] == 0 and math.isnan(b_p1["mean"]) and math.isnan(b_p1["p99"])
    assert "mean_ci95" not in a_warm


def test_ci95_half_width_three_seeds():
    assert ci95_half_width(np.array([1.0, 2.0, 3.0])) == pytest.approx(4.303 / math.sqrt(3), rel=1e-4)
    assert report.t95(1) == pytest.approx(12.706, abs=1e-3)
    assert report.t95(31) == 1.96
    assert math.isnan(ci95_half_width(np.array([1.0])))


def test_pi95_half_width_is_for_one_more_run():
    assert report.pi95_half_width(np.array([1.0, 2.0, 3.0])) == pytest.approx(4.3027 * math.sqrt(4 / 3))
    assert report.pi95_half_width(np.array([1.0, 2.0, 3.0])) > ci95_half_width(np.array([1.0, 2.0, 3.0]))
    assert math.isnan(report.pi95_half_width(np.array([5.0])))


def test_t_cdf_matches_closed_forms_and_the_quantile_table():
    assert report.t_cdf(1.0, 1) == pytest.approx(0.75)  # Cauchy: 1/2 + atan(t)/pi
    assert report.t_cdf(2.0, 2) == pytest.approx(0.5 + 2.0 / (2 * math.sqrt(6.0)))  # 1/2 + t/2/sqrt(2 + t^2)
    assert report.t_cdf(0.0, 7) == 0.5
    assert report.t_cdf(-math.inf, 3) == 0.0 and report.t_cdf(math.inf, 3) == 1.0
    assert 2 * (1 - report.t_cdf(2.262, 9)) == pytest.approx(0.05, abs=1e-4)  # the two-sided 5 % point, 9 dof
    for dof in range(1, 31):
        assert report.t_cdf(report.t95(dof), dof) == pytest.approx(0.975, abs=1e-5)
        assert report.t_cdf(-report.t95(dof), dof) == pytest.approx(0.025, abs=1e-5)
    assert report.t_cdf(1.959964, 1e6) == pytest.approx(0.975, abs=1e-5)  # the normal limit


def test_regularized_beta():
    # I_x(2, 3) = P(Binomial(4, x) >= 2); x = 0.8 takes the branch of the symmetry I_x(a, b) = 1 - I_1-x(b, a)
    for x in (0.3, 0.8):
        assert report.regularized_beta(x, 2.0, 3.0) == pytest.approx(1 - (1 - x) ** 4 - 4 * x * (1 - x) ** 3)
    assert report.regularized_beta(0.0, 2.0, 3.0) == 0.0 and report.regularized_beta(1.0, 2.0, 3.0) == 1.0

    # per-seed means 1, 2, 3 (each seed: two tasks) -> pooled mean 2, CI half-width t(2)*1/sqrt(3)
    rows = [_row("A", s, float(j), lat, 0, j) for s, lats in enumerate([(0.5, 1.5), (2.0, 2.0), (1.0, 5.0)])
            for j, lat in enumerate(lats)]
    (row,) = phase_table(_as_tasks(rows), ["A"], ["Warmup"])
    assert row["seeds"] == 3 and row["n"] == 6
    assert row["mean"] == pytest.approx(2.0) and row["mean_seed_mean"] == pytest.approx(2.0)
    assert row["mean_ci95"] == pytest.approx(4.3027 / math.sqrt(3), rel=1e-6)
    assert row["p90_seed_mean"] == pytest.approx((1.5 + 2.0 + 5.0) / 3)  # per-seed max of two values
    assert row["p90"] == 5.0


def _table_rows():
    rows = []
    for m, scale in (("random", 100.0), ("online", 1.0)):
        for s in range(3):
            rows += [_row(m, s, float(10 * p + j), scale * (1 + j + s), p, j) for p in range(2) for j in range(5)]
    return phase_table(_as_tasks(rows), ["random", "online"], PHASES)


def test_write_table(tmp_path):
    rows = _table_rows()
    labels = {"random": "Random", "online": "Online"}
    write_table(rows, tmp_path, labels=labels, paper=paper_table_i())

    with (tmp_path / "table.csv").open() as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == len(rows)
    assert {"method", "phase", "n", "mean", "p90", "p99", "seeds", "mean_ci95"} <= set(csv_rows[0])

    md = (tmp_path / "table.md").read_text().splitlines()
    assert md[2] == "| Method | Warmup Mean | P90 | P99 | Phase 1 Mean | P90 | P99 |"
    assert any(line.startswith("| Random | ") for line in md)
    online = next(line for line in md if line.startswith("| Online | "))
    assert online.count("±") == 6  # 3 seeds -> mean ± ci in every cell
    # warm-up P99: per seed 5, 6, 7 -> their mean 6 (the pooled P99 of all 15 tasks would be 7)
    assert online.split(" | ")[3].startswith("6.000 ± ")
    assert any("Paper Table I" in line for line in md)
    assert "| Random | 7.404 | 15.180 | 37.575 | 113.712 |" in "\n".join(md)
    assert any("Ratio ours / paper" in line for line in md)
    assert "int(n*q)" in md[-1]


def test_write_table_single_seed_no_paper(tmp_path):
    rows = phase_table(_as_tasks([_row("A", 0, 0.0, 1.25, 0), _row("A", 0, 1.0, 2.5, 1)]), ["A"], PHASES)
    write_table(rows, tmp_path)
    md = (tmp_path / "table.md").read_text()
    assert "| A | 1.250 | 1.250 | 1.250 | 2.500 | 2.500 | 2.500 |" in md
    assert "±" not in md and "Paper" not in md


def test_paper_table_i_shape():
    paper = paper_table_i()
    assert list(paper) == ["Random", "Online", "Offline", "Exploit (T_DT=250)", "Exploit (T_DT=500)",
                           "DT k=1 (T_DT=500)", "DT k=2 (T_DT=500)", "DT k=4 (T_DT=500)",
                           "DT multi k=1 (T_DT=500)", "DT multi k=2 (T_DT=500)"]
    assert all(len(v) == 12 for v in paper.values())
    assert paper["DT multi k=2 (T_DT=500)"][-1] == 18.401


def test_plots_write_png(tmp_path):
    rows = _table_rows()
    bars = tmp_path / "bars.png"
    plot_phase_means(rows, bars, labels={"random": "Random"})
    assert bars.read_bytes()[:8] == PNG_MAGIC

    rng = np.random.default_rng(1)
    task_rows = [_row(m, s, float(t), float(rng.exponential(3.0)), int(t >= 500), i)
                 for m in ("online", "dt") for s in range(2) for i, t in enumerate(rng.uniform(0, 1000, 200))]
    task_rows[0]["latency_s"] = 1.0e4  # a spike that must not flatten the plot
    events = {"dt": [{"kind": "trigger", "time_s": 520.0}, {"kind": "sync", "time_s": 250.0},
                     {"kind": "sync", "time_s": 750.0}]}
    traj = tmp_path / "sub" / "traj.png"
    plot_trajectory(_as_tasks(task_rows), ["online", "dt", "missing"], traj, phase_bounds=[500.0],
                    events=events, bin_s=50.0, labels={"dt": "DT k=1"})
    assert traj.stat().st_size > 1000 and traj.read_bytes()[:8] == PNG_MAGIC


def test_latency_bins_leave_out_bins_without_finite_latencies_and_follow_the_percentile_rule():
    rng = np.random.default_rng(2)
    # bin_s 2: bin 0 (0-2 s) and bins 3-4 (6-10 s) have tasks; bin 1 only NaN latencies; bin 2 none at all
    t = np.concatenate([rng.uniform(0.0, 2.0, 7), [2.5, 3.9], rng.uniform(6.0, 10.0, 40)])
    latency = np.concatenate([rng.exponential(2.0, 7), [math.nan, math.nan], rng.exponential(2.0, 40)])
    latency[10] = math.nan  # a lost task among the others: skipped, not a NaN statistic
    latency[11] = math.inf
    t[12] = math.nan  # a task without a time: no bin
    order = rng.permutation(len(t))  # the input's order does not matter
    bins = report.latency_bins(t[order], latency[order], 2.0)
    assert bins["start_s"].tolist() == [0.0, 6.0, 8.0] and bins["n"].dtype.kind == "i"
    ok = np.isfinite(latency) & np.isfinite(t)
    for k, start in enumerate(bins["start_s"]):
        cell = latency[ok & (t >= start) & (t < start + 2.0)]
        assert bins["n"][k] == cell.size > 0
        assert bins["mean"][k] == pytest.approx(cell.mean(), rel=1e-12)
        assert bins["p90"][k] == percentile_rank(cell, 0.90) and bins["p99"][k] == percentile_rank(cell, 0.99)
    assert bins["n"].sum() == ok.sum()
    # by hand: element int(n q) of the sorted latencies (no interpolation)
    small = report.latency_bins(np.array([0.4, 0.1, 0.3, 0.2, 5.5]), np.array([4.0, 1.0, 3.0, 2.0, 9.0]), 1.0)
    assert small["start_s"].tolist() == [0.0, 5.0] and small["n"].tolist() == [4, 1]
    assert small["mean"].tolist() == [2.5, 9.0] and small["p90"].tolist() == [4.0, 9.0]
    assert small["p99"].tolist() == [4.0, 9.0]


def test_latency_bins_of_no_finite_latency_are_empty_arrays():
    for t, latency in ((np.array([]), np.array([])), (np.array([1.0, 2.0]), np.array([math.nan, math.inf]))):
        bins = report.latency_bins(t, latency, 0.5)
        assert set(bins) == {"start_s", "n", "mean", "p90", "p99"}
        assert all(v.shape == (0,) for v in bins.values()) and bins["n"].dtype.kind == "i"
