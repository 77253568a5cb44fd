"""src/twinloop/bench.py: `twinloop bench` runs benchmarks from the registry (one JSON line each)."""

from __future__ import annotations

import json

import pytest
from helpers import with_plugins

from twinloop import bench, plugins
from twinloop.bench import run_benchmarks


def test_run_benchmarks_prints_one_json_line_each_and_passes_only_what_a_benchmark_takes(
        monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    with_plugins(monkeypatch, plugins.BENCHMARKS, fake="helpers:fake_bench")
    results = run_benchmarks(["fake"], repeats=3, time_scale=0.1)  # fake takes no time_scale
    assert results == [{"name": "fake", "repeats": 3, "machine": bench.machine()}]  # where it was measured
    assert [json.loads(line) for line in capsys.readouterr().out.splitlines()] == results
    assert run_benchmarks(["fake"], repeats=None) == [{"name": "fake", "repeats": 1, "machine": bench.machine()}]


def test_a_saved_baseline_compares_each_figure_as_a_ratio(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from twinloop.bench import compare, numeric_figures, save_results

    base = tmp_path / "base.json"
    save_results(base, [{"name": "fake", "repeats": 2, "runs": [{"wall_s": 4.0}], "ok": True, "label": "x"}])
    saved = json.loads(base.read_text())
    assert {"date", "commit", "platform", "cpus", "cpu_model", "torch_cpu_capability"} <= set(saved["measured"])
    assert saved["measured"]["cpu_model"] and saved["measured"]["torch_cpu_capability"] in ("DEFAULT", "AVX2", "AVX512",
                                                                                            "ZVECTOR", "VSX")
    assert numeric_figures(saved["results"][0]) == {"repeats": 2.0, "runs.0.wall_s": 4.0}  # no bools, no text
    rows = compare([{"name": "fake", "repeats": 3, "runs": [{"wall_s": 2.0}]}, {"name": "other", "x": 1}], base)
    assert rows == [{"name": "fake", "figure": "repeats", "baseline": 2.0, "now": 3.0, "ratio": 1.5},
                    {"name": "fake", "figure": "runs.0.wall_s", "baseline": 4.0, "now": 2.0, "ratio": 0.5}]


def test_bench_cli_saves_and_compares(tmp_path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from twinloop import cli

    with_plugins(monkeypatch, plugins.BENCHMARKS, fake="helpers:fake_bench")
    assert cli.main(["bench", "fake", "--repeats", "2", "--save", str(tmp_path / "b.json")]) == 0
    assert cli.main(["bench", "fake", "--repeats", "4", "--compare", str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert "repeats" in out and "2.000" in out and "WARNING" not in out  # the same machine
    saved = json.loads((tmp_path / "b.json").read_text())
    saved["measured"]["cpu_model"] = "Another CPU"
    (tmp_path / "c.json").write_text(json.dumps(saved))
    assert cli.main(["bench", "fake", "--compare", str(tmp_path / "c.json")]) == 0
    captured = capsys.readouterr()
    assert "WARNING: the baseline was measured on another CPU (cpu_model 'Another CPU' there" in captured.err
    assert "these ratios compare two machines" in captured.out
    assert cli.main(["bench", "fake", "--compare", str(tmp_path / "missing.json")]) == 2  # checked before running


def test_first_touch_times_each_pass_in_a_fresh_process_by_quarter() -> None:
    res = bench.bench_first_touch(gb=0.02, chunk_mb=1.0, passes=2)
    assert (res["name"], res["gb"], res["chunk_mb"]) == ("first_touch", 0.02, 1.0) and len(res["passes"]) == 2
    for run in res["passes"]:
        assert len(run["ms_per_GB_by_quarter"]) == 4 and all(v > 0 for v in run["ms_per_GB_by_quarter"])
        assert run["wall_s"] > 0
