"""twinloop.claims: per-seed statistics and the verdict on a claim from paired per-seed differences."""

from __future__ import annotations

import numpy as np
import pytest

from twinloop.claims import PAPER_CLAIMS, Claim, judge, per_seed_stats
from twinloop.methods import TABLE_I


def _tasks(shift: dict[str, float], seeds: int = 6, n: int = 200) -> dict[str, np.ndarray]:
    """Methods whose phase-1 latencies are a seed's common draws plus a per-method shift (common random numbers)."""
    rng = np.random.default_rng(0)
    cols: dict[str, list] = {"method": [], "seed": [], "phase_name": [], "latency_s": []}
    for seed in range(1, seeds + 1):
        common = rng.exponential(5.0 + seed, n)  # seeds differ a lot, methods within a seed little
        for method, d in shift.items():
            noise = rng.normal(0.0, 0.05, n)
            for phase in ("phase1", "phase2"):
                cols["method"] += [method] * n
                cols["seed"] += [seed] * n
                cols["phase_name"] += [phase] * n
                cols["latency_s"] += list(common + noise + (d if phase == "phase1" else 0.0))
    return {k: np.array(v) for k, v in cols.items()}


def test_per_seed_stats_are_each_runs_own() -> None:
    tasks = _tasks({"online": 0.0})
    tasks["latency_s"][0] = np.nan  # a non-finite latency is left out
    stats = per_seed_stats(tasks)
    sel = (tasks["seed"] == 1) & (tasks["phase_name"] == "phase1")
    assert stats[("online", 1, "phase1")]["n"] == 199
    assert stats[("online", 1, "phase1")]["mean"] == pytest.approx(np.nanmean(tasks["latency_s"][sel]))
    assert len(stats) == 6 * 2


def test_a_paired_difference_is_judged_by_its_interval() -> None:
    stats = per_seed_stats(_tasks({"online": 0.0, "dt": -0.5, "worse": 0.5, "same": 0.0}))
    lower = judge(stats, Claim("dt lower", "dt", "online", "phase1", "mean"))
    assert lower.verdict == "holds" and lower.seeds == 6
    assert lower.diff_mean == pytest.approx(-0.5, abs=0.02) and 0 < lower.diff_ci95 < 0.1  # pairing removes the seeds
    assert lower.relative == pytest.approx(-0.5 / lower.baseline_mean, rel=0.02)
    assert judge(stats, Claim("worse lower", "worse", "online", "phase1", "mean")).verdict == "does not hold"
    assert judge(stats, Claim("same lower", "same", "online", "phase1", "p99")).verdict == "cannot tell"
    assert judge(stats, Claim("same similar", "same", "online", "phase1", "mean", kind="similar")).verdict == "holds"
    far = judge(stats, Claim("worse similar", "worse", "online", "phase1", "mean", kind="similar", margin=0.01))
    assert far.verdict == "does not hold"
    assert judge(stats, Claim("absent", "nope", "online", "phase1", "mean")).verdict == "cannot tell"


def test_the_paper_claims_name_table_i_methods_and_the_scenario_phases() -> None:
    assert {c.method for c in PAPER_CLAIMS} | {c.baseline for c in PAPER_CLAIMS} <= {*TABLE_I, "offline-reference"}
    assert {c.phase for c in PAPER_CLAIMS} <= {"phase1", "phase2", "phase3"}
    assert {c.stat for c in PAPER_CLAIMS} <= {"mean", "p90", "p99"} and {c.kind for c in PAPER_CLAIMS} == {"lower", "similar"}
