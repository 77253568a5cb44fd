"""services/bench.py: `zenoh_floor` on a small scale (real router, real echo processes, none left behind)."""

from __future__ import annotations

import subprocess

import pytest

from services.bench import bench_zenoh_floor


@pytest.mark.slow
def test_zenoh_floor_measures_both_legs_and_stops_its_processes() -> None:
    out = bench_zenoh_floor(rounds=40, processes=5, cadence_ms=1.0)
    assert out["name"] == "zenoh_floor" and out["rounds"] == 40
    for leg in ("leg1_2x1kB", "leg2_3x100B"):
        assert 0 < out[f"{leg}_ms_median"] <= out[f"{leg}_ms_p99"]
    # both legs are timed back to back in one round, so their sum is the round's time
    assert out["both_legs_ms_median"] >= max(out["leg1_2x1kB_ms_median"], out["leg2_3x100B_ms_median"])
    ps = subprocess.run(["ps", "-eww", "-o", "args"], capture_output=True, text=True).stdout
    assert "services.echo" not in ps
