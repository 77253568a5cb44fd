"""twinloop.claims: per-seed statistics and the verdict on a claim from paired per-seed differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twinloop.claims import (
    EXCLUDES_PAPER,
    FAILS,
    HOLDS,
    PAPER_CLAIMS,
    TOO_NOISY,
    Claim,
    decide,
    holm,
    judge,
    judge_family,
    p_value,
    per_seed_stats,
)
from twinloop.methods import TABLE_I

UNIT = (np.arange(10.0) - 4.5) / np.std(np.arange(10.0), ddof=1)  # 10 per-seed values of mean 0 and sd 1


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
    assert judge(stats, Claim("same lower", "same", "online", "phase1", "p99")).verdict == TOO_NOISY
    assert judge(stats, Claim("same similar", "same", "online", "phase1", "mean", kind="similar")).verdict == "holds"
    far = judge(stats, Claim("worse similar", "worse", "online", "phase1", "mean", kind="similar", margin=0.01))
    assert far.verdict == "does not hold"
    assert judge(stats, Claim("absent", "nope", "online", "phase1", "mean")).verdict == TOO_NOISY


def test_the_paper_claims_name_table_i_methods_and_the_scenario_phases() -> None:
    assert {c.method for c in PAPER_CLAIMS} | {c.baseline for c in PAPER_CLAIMS} <= {*TABLE_I, "offline-reference"}
    assert {c.phase for c in PAPER_CLAIMS} <= {"phase1", "phase2", "phase3"}
    assert {c.stat for c in PAPER_CLAIMS} <= {"mean", "p90", "p99"} and {c.kind for c in PAPER_CLAIMS} == {"lower", "similar"}


def test_holm_adjusts_the_p_values_of_one_family() -> None:
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 under a running maximum: 0.02, 0.03, 0.06, 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    adjusted = holm([math.nan, 0.2, 0.5])  # no test: left out of the family (m = 2)
    assert math.isnan(adjusted[0]) and adjusted[1:] == pytest.approx([0.4, 0.5])
    assert holm([0.6, 0.7]) == [1.0, 1.0] and holm([]) == []


def test_a_lower_claims_p_is_the_two_sided_paired_t_test() -> None:
    lower = Claim("", "m", "b", "phase1", "mean")
    assert p_value(UNIT + 2.262 / math.sqrt(10), lower, math.nan) == pytest.approx(0.05, abs=2e-4)  # t, 9 dof
    assert p_value(UNIT - 2.262 / math.sqrt(10), lower, math.nan) == pytest.approx(0.05, abs=2e-4)
    assert p_value(UNIT, lower, math.nan) == pytest.approx(1.0)
    assert p_value(np.full(4, -1.0), lower, math.nan) == 0.0 and p_value(np.zeros(4), lower, math.nan) == 1.0
    assert math.isnan(p_value(np.array([-1.0]), lower, math.nan))  # one seed: no test


def test_a_similar_claims_p_is_the_larger_of_the_two_one_sided_tests() -> None:
    similar = Claim("", "m", "b", "phase1", "mean", kind="similar")
    se = 1 / math.sqrt(10)
    assert p_value(UNIT, similar, 1.8331 * se) == pytest.approx(0.05, abs=2e-4)  # t_{0.95, 9} to each edge
    # off centre the nearer edge decides: 1.8331 se to +band, 2 x 1.8331 se to -band
    assert p_value(UNIT + 0.5 * 1.8331 * se, similar, 1.5 * 1.8331 * se) == pytest.approx(0.05, abs=2e-4)
    assert p_value(UNIT + 3.0, similar, 1.0) > 0.99  # far outside the band


def test_the_verdicts_and_the_two_ways_of_not_telling() -> None:
    lower = Claim("", "m", "b", "phase1", "mean")
    similar = Claim("", "m", "b", "phase1", "mean", kind="similar")
    assert decide(lower, -0.3, 0.2, 0.01, math.nan, math.nan) == HOLDS
    assert decide(lower, +0.3, 0.2, 0.01, math.nan, math.nan) == FAILS
    # not decided after Holm: the interval -0.6..0 lies above the paper's -1.87, not above a paper's -0.5
    assert decide(lower, -0.3, 0.3, 0.4, math.nan, -1.87) == EXCLUDES_PAPER
    assert decide(lower, -0.3, 0.3, 0.4, math.nan, -0.5) == TOO_NOISY
    assert decide(lower, -0.3, 0.3, 0.4, math.nan, math.nan) == TOO_NOISY  # the paper has no such cell
    assert decide(lower, +0.5, 0.3, 0.2, math.nan, +0.1) == TOO_NOISY  # the paper shows no such effect
    assert decide(lower, -0.3, math.nan, math.nan, math.nan, -1.87) == TOO_NOISY  # one seed
    assert decide(similar, 0.1, 0.5, 0.01, 1.0, math.nan) == HOLDS
    assert decide(similar, 2.0, 0.5, 0.9, 1.0, math.nan) == FAILS  # the whole interval beyond +band
    assert decide(similar, 0.8, 0.5, 0.2, 1.0, -5.0) == TOO_NOISY  # straddles an edge


def _paired_stats(diffs: dict[str, np.ndarray]) -> dict[tuple[str, int, str], dict[str, float]]:
    """Per-seed phase-1 means: "base" at 10 + seed, each method at "base" plus its per-seed difference."""
    stats = {("base", s + 1, "phase1"): {"mean": 10.0 + s} for s in range(10)}
    for method, diff in diffs.items():
        stats |= {(method, s + 1, "phase1"): {"mean": 10.0 + s + d} for s, d in enumerate(diff)}
    return stats


def test_a_claim_that_holds_alone_may_not_hold_in_its_family() -> None:
    stats = _paired_stats({"strong": -5.0 + 0.1 * UNIT, "weak": UNIT - 2.5 / math.sqrt(10), "null": UNIT})
    family = [Claim(m, m, "base", "phase1", "mean") for m in ("strong", "weak", "null")]
    alone = judge(stats, family[1], paper_diff=-10.0)
    assert alone.p == alone.p_holm == pytest.approx(0.034, abs=1e-3) and alone.verdict == HOLDS
    strong, weak, null = judge_family(stats, family, [math.nan, -10.0, math.nan])
    assert strong.verdict == HOLDS and strong.p_holm == pytest.approx(3 * strong.p)
    assert weak.p == alone.p and weak.p_holm == pytest.approx(2 * weak.p)  # the second smallest of three
    assert weak.verdict == EXCLUDES_PAPER and weak.paper_diff == -10.0  # its interval lies above -10
    assert weak.diff_mean + weak.diff_ci95 < 0  # its raw interval is below 0: it held on that alone
    assert null.p_holm == pytest.approx(1.0) and null.verdict == TOO_NOISY
