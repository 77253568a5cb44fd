"""src/twinloop/bench.py: `twinloop bench` runs benchmarks from the registry (one JSON line each)."""

from __future__ import annotations

import json

import pytest
from helpers import with_plugins

from twinloop import plugins
from twinloop.bench import run_benchmarks


def test_run_benchmarks_prints_one_json_line_each_and_passes_only_what_a_benchmark_takes(
        monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    with_plugins(monkeypatch, plugins.BENCHMARKS, fake="helpers:fake_bench")
    results = run_benchmarks(["fake"], repeats=3, time_scale=0.1)  # fake takes no time_scale
    assert results == [{"name": "fake", "repeats": 3}]
    assert [json.loads(line) for line in capsys.readouterr().out.splitlines()] == results
    assert run_benchmarks(["fake"], repeats=None) == [{"name": "fake", "repeats": 1}]  # None: its default
